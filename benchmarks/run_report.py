"""A finished training run folder as a results file: the command that trains it again, its speed, its validation
curve and its test error (for a long run made with `photoloc train`, e.g. the paper preset's 50 epochs).

    .venv/bin/python -m benchmarks.run_report --run RUN --stem NAME [--preset paper] [--note TEXT]

The command is rebuilt from RUN/config.yaml: `photoloc train --preset P --data ROOT --scene NAME` plus every
setting whose value differs from the preset (so the listed overrides are exactly what the run changed). Speed:
the median of log.csv's images/s over the logged intervals (the first one, with its warm-up, left out) and the
training time that eval/metrics.json records (one session; a resumed run counts its last session only). The
machine is the one the report runs on (same as the run's unless said in --note).

Writes benchmarks/results/NAME.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import shlex
from pathlib import Path

from benchmarks.common import RESULTS, logged_images_per_s, read_log, record, run, write_results
from photoloc.config import changed_settings, config_to_dict, load_run_config, resolve_config
from photoloc.errors import DataError


def rebuild_command(cfg, preset: str, out: Path) -> str:
    """`photoloc train` with the preset and the result-shaping settings of `cfg` that differ from it
    (photoloc.config.changed_settings: threads, logging and checkpoint intervals are left out)."""
    changed = changed_settings(resolve_config(preset), cfg)
    over = [f"{k}={new}" for k, (_, new) in changed.items() if k not in ("data.root", "data.scene")]
    args = ["photoloc", "train", "--preset", preset, "--data", cfg.data.root, "--scene", cfg.data.scene,
            "--out", str(out), *over]
    return " ".join(shlex.quote(str(a)) for a in args)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--stem", required=True, help="results file name (benchmarks/results/STEM.{json,md})")
    ap.add_argument("--preset", default="paper", help="the preset the run was trained from")
    ap.add_argument("--title", default=None)
    ap.add_argument("--note", default="", help="a sentence for the report (e.g. the load while it trained)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    metrics_path = args.run / "eval" / "metrics.json"
    if not metrics_path.is_file():
        raise DataError("the run has not finished (no eval/metrics.json)", metrics_path)
    cfg = load_run_config(args.run / "config.yaml")
    metrics = json.loads(metrics_path.read_text())
    log = read_log(args.run, "log.csv")
    curve = [{k: float(v) for k, v in r.items()} for r in read_log(args.run, "val.csv")]
    steps = int(float(log[-1]["step"])) if log else None
    result = {**record("benchmarks.run_report", argv), "train_command": rebuild_command(cfg, args.preset, args.run),
              "run": str(args.run), "config": config_to_dict(cfg), "note": args.note, "global_steps": steps,
              "images_per_step": 2 * cfg.optim.batch_pairs, "images_per_s_median": logged_images_per_s(args.run),
              "train_seconds": metrics.get("train_seconds"), "curve": curve,
              "test": {k: metrics[k] for k in ("split", "frames", "median_translation_m", "median_rotation_deg",
                                               "mean_translation_m", "mean_rotation_deg", "recall", "per_sequence")
                       if k in metrics}}
    t = result["test"]
    lines = [f"# {args.title or args.stem}", "", f"- trained with: `{result['train_command']}`"
             + (f"; {args.note}" if args.note else ""),
             f"- {cfg.model.backbone} (weights: {cfg.model.pretrained}), {cfg.data.width}x{cfg.data.height}, "
             f"{cfg.optim.epochs} epochs, {result['images_per_step']} images per step, {steps} steps; bf16 "
             f"{cfg.runtime.bf16}, channels_last {cfg.runtime.channels_last}",
             f"- speed: {result['images_per_s_median']:.2f} images/s (median of logged intervals); training "
             f"{(result['train_seconds'] or 0) / 60:.1f} min", "",
             "| split | frames | median translation m | median rotation deg | mean m | mean deg | 5cm/5° | 10cm/10° | "
             "25cm/10° |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
             f"| {t.get('split', 'test')} | {t['frames']} | **{t['median_translation_m']:.3f}** | "
             f"**{t['median_rotation_deg']:.2f}** | {t['mean_translation_m']:.3f} | {t['mean_rotation_deg']:.2f} | "
             + " | ".join(f"{100 * t['recall'].get(k, float('nan')):.1f} %" for k in ("5cm_5deg", "10cm_10deg",
                                                                                     "25cm_10deg")) + " |"]
    for seq, s in t.get("per_sequence", {}).items():
        lines.append(f"| {seq} | {s['frames']} | {s['median_translation_m']:.3f} | {s['median_rotation_deg']:.2f} | "
                     f"{s['mean_translation_m']:.3f} | {s['mean_rotation_deg']:.2f} | | | |")
    if curve:
        lines += ["", "Validation on the test split during training (no checkpoint was chosen by it: the model is "
                  "the last one):", "", "| epoch | median m | median deg |", "|---:|---:|---:|"]
        lines += [f"| {int(c['epoch'])} | {c['median_translation_m']:.3f} | {c['median_rotation_deg']:.2f} |"
                  for c in curve]
    write_results(args.out, args.stem, result, "\n".join(lines))
    return 0


if __name__ == "__main__":
    run(main)
