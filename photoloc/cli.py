"""`photoloc <command>`: the command-line interface. Each command parses its arguments here and calls the
stage module that does the work; errors photoloc raises on purpose are printed as one line (exit 2)."""

from __future__ import annotations

import argparse
import sys

from photoloc.errors import PhotolocError


# --- synth -------------------------------------------------------------------------------------------
def _add_synth(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="render a synthetic RGB-D scene in 7-Scenes layout")
    p.add_argument("root", help="dataset root; the scene is written to ROOT/NAME")
    p.add_argument("--scene", required=True, help="scene name (folder under ROOT)")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_run_synth)


def _run_synth(args: argparse.Namespace) -> int:
    raise PhotolocError("synth is not implemented yet")


# --- main --------------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="photoloc", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_synth(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except PhotolocError as exc:
        print(f"photoloc {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
