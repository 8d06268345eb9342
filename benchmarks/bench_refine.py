"""Photometric pose refinement (issue 9, photoloc.maploc.refine): accuracy and time from perturbed starts.

    .venv/bin/python -m benchmarks.bench_refine --plain ROOT_A --kinect ROOT_B   # synthetic rooms already made
    .venv/bin/python -m benchmarks.bench_refine                                  # makes them under --work
    .venv/bin/python -m benchmarks.bench_refine --quick                          # 3 queries, checks the script
    .venv/bin/python -m benchmarks.bench_refine --only none --variant "lm: scales=(0.0625,0.125,0.25) \
        iterations=(8,6,4) max_keyframes=2"                                      # any other RefineConfig

The synthetic rooms are `photoloc synth ROOT --scene room --seed 0` (640x480, exact depth) and the same with
`--kinect-depth --lighting-change`. Queries: every --every-th frame of the test sequence; keyframes: the
nearest training frames by pose (position distance + 0.01 m per degree of rotation); starts: the ground truth
composed with a random camera-frame offset of exactly 1 cm / 0.5 deg (what PnP gives) and 10 cm / 5 deg (what the
regressor gives). Each variant of RefineConfig is one row: median / 75th percentile errors after refinement,
the share of queries that got better, and wall and CPU milliseconds per query on one thread. VARIANTS are the
default and its variations; `--variant "NAME: field=value ..."` (Python literals) adds any other setting.
The real sample (FrameStore defaults: registered depth) starts from each test frame's ground truth: how far the
photometric optimum lies from it (the ground-truth floor of issue 9), median and quartiles.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import math
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from benchmarks.common import REPO, default_root, open_store, record, run, stats, synth_room, write_results
from photoloc.errors import ConfigError
from photoloc.maploc.refine import RefineConfig, RefineView, refine_pose
from photoloc.poses import pose_error, rotation_angle_deg

STARTS = {"pnp_1cm_0.5deg": (0.01, 0.5), "regressor_10cm_5deg": (0.10, 5.0)}
#: the variants also run from the regressor's start (the others only from PnP's, to keep the run short)
BOTH_STARTS = ("default", "adam")
#: name -> RefineConfig fields changed from the default (the rows of refine.md and refine_iterations.md)
VARIANTS = {
    "default": {},
    "default with 2 keyframes": {"max_keyframes": 2},
    "default with lambda_p=0.5 lambda_s=0.5": {"lambda_p": 0.5, "lambda_s": 0.5},
    "default with SSIM only": {"lambda_p": 0.0, "lambda_s": 1.0},
    "default with affine brightness": {"affine_brightness": True},
    "default with 4/3/1 iterations": {"iterations": (4, 3, 1)},
    "default with 3/2/1 iterations": {"iterations": (3, 2, 1)},
    "default with 4/4/4 iterations": {"iterations": (4, 4, 4)},
}


def variant(text: str) -> tuple[str, dict]:
    """--variant "NAME: field=value field=value" (values are Python literals, e.g. scales=(0.125,0.25))."""
    name, _, fields = text.partition(":")
    try:
        changes = {k: ast.literal_eval(v) for k, v in (f.split("=", 1) for f in fields.split())}
        dataclasses.replace(RefineConfig(), **changes)  # an unknown field raises TypeError
        return name.strip(), changes
    except (ValueError, SyntaxError, TypeError) as exc:
        raise argparse.ArgumentTypeError(f"--variant {text!r}: {exc}") from None


def to_view(store, i: int) -> RefineView:
    f = store.frame(i)
    return RefineView(torch.from_numpy(f.image).permute(2, 0, 1).float() / 255, torch.from_numpy(f.depth)[None],
                      torch.from_numpy(f.K).float(), torch.from_numpy(f.pose))


def nearest_keyframes(train_poses: np.ndarray, pose: np.ndarray, k: int) -> list[int]:
    """The k training poses nearest `pose` by position distance + 0.01 m per degree of rotation (this benchmark's
    choice since issue 9, kept so its rows stay comparable; the localizer picks keyframes its own way)."""
    dt = np.linalg.norm(train_poses[:, :3, 3] - pose[:3, 3], axis=1)
    angle = rotation_angle_deg(train_poses[:, :3, :3], pose[:3, :3])
    return [int(i) for i in np.argsort(dt + 0.01 * angle)[:k]]


def perturb(c2w: np.ndarray, t_m: float, r_deg: float, rng: np.random.Generator) -> np.ndarray:
    d, a = rng.normal(size=3), rng.normal(size=3)
    P = np.eye(4)
    P[:3, :3] = Rotation.from_rotvec(a / np.linalg.norm(a) * math.radians(r_deg)).as_matrix()
    P[:3, 3] = d / np.linalg.norm(d) * t_m
    return c2w @ P


def run_queries(train, test, queries: list[int], cfg: dict, starts: dict, seed: int) -> dict:
    """Refine every query from every start; errors (m, deg), times (ms) and flags."""
    train_poses = train.poses()
    cfg = dataclasses.replace(RefineConfig(), **cfg)
    out = {}
    for name, (t_m, r_deg) in starts.items():
        rng = np.random.default_rng(seed)
        rows = []
        for qi in queries:
            f = test.frame(qi)
            views = [to_view(train, i) for i in nearest_keyframes(train_poses, f.pose, cfg.max_keyframes)]
            query = torch.from_numpy(f.image).permute(2, 0, 1).float() / 255
            init = perturb(f.pose, t_m, r_deg, rng) if t_m > 0 else f.pose.copy()
            cpu = time.process_time()
            res = refine_pose(query, torch.from_numpy(f.K).float(), views, init, cfg)
            cpu = time.process_time() - cpu
            t0, r0 = map(float, pose_error(init, f.pose))
            t1, r1 = map(float, pose_error(res.c2w, f.pose))
            rows.append({"query": qi, "t_init_m": t0, "r_init_deg": r0, "t_m": t1, "r_deg": r1,
                         "wall_ms": 1000 * res.seconds, "cpu_ms": 1000 * cpu, "iterations": res.iterations,
                         "converged": res.converged, "cost_init": res.cost_init, "cost": res.cost,
                         "valid_fraction": res.valid_fraction})
        out[name] = {
            "translation_m": stats([r["t_m"] for r in rows]), "rotation_deg": stats([r["r_deg"] for r in rows]),
            "improved_fraction": float(np.mean([(r["t_m"] < r["t_init_m"]) and (r["r_deg"] < r["r_init_deg"])
                                                 for r in rows])),
            "converged_fraction": float(np.mean([r["converged"] for r in rows])),
            "wall_ms": stats([r["wall_ms"] for r in rows]), "cpu_ms": stats([r["cpu_ms"] for r in rows]),
            "iterations": stats([r["iterations"] for r in rows]), "rows": rows,
        }
    return out


def fmt(x: float, unit: str) -> str:
    return f"{1000 * x:.2f} mm" if unit == "m" else f"{x:.3f}°"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--plain", type=Path, default=None, help="root of the exact-depth synthetic room")
    parser.add_argument("--kinect", type=Path, default=None, help="root of the --kinect-depth --lighting-change room")
    parser.add_argument("--work", type=Path, default=REPO / ".bench_refine", help="where missing rooms are made")
    parser.add_argument("--root", type=Path, default=default_root(), help="the real 7-Scenes sample")
    parser.add_argument("--every", type=int, default=10, help="every N-th test frame is a query (default 10)")
    parser.add_argument("--only", default="", help="comma-separated VARIANTS to run (default all; none)")
    parser.add_argument("--variant", type=variant, action="append", default=[], metavar='"NAME: FIELD=VALUE ..."',
                        help="a RefineConfig variant of the default to run as well (repeatable)")
    parser.add_argument("--quick", action="store_true", help="3 queries, 2 variants: checks the script")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-real", action="store_true", help="skip the real sample's ground-truth floor")
    parser.add_argument("--no-synth", action="store_true", help="only the real sample's ground-truth floor")
    parser.add_argument("--stem", default="refine", help="result file name: OUT/STEM.json and OUT/STEM.md")
    parser.add_argument("--out", type=Path, default=None, help="result folder (default benchmarks/results)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rooms = []
    if not args.no_synth:
        rooms = [("room (exact depth)", args.plain or synth_room(args.work / "plain")),
                 ("room (--kinect-depth --lighting-change)",
                  args.kinect or synth_room(args.work / "kinect", kinect_depth=True, lighting_change=True))]
    names = ["default", "default with 2 keyframes"] if args.quick else list(VARIANTS)
    configs = {k: VARIANTS[k] for k in (args.only.split(",") if args.only else names) if k in VARIANTS}
    configs.update(args.variant)
    if not configs:
        raise ConfigError(f"no variant to run: --only takes names of {list(VARIANTS)} (or none with --variant)")
    result = {**record("benchmarks.bench_refine", argv), "settings": "640x480 queries and keyframes",
              "starts": STARTS, "variants": {k: dataclasses.asdict(dataclasses.replace(RefineConfig(), **v))
                                             for k, v in configs.items()}, "synthetic": {}, "real": None}
    lines = ["# bench_refine: photometric pose refinement (photoloc.maploc.refine)", "",
             f"One torch thread. Queries: every {args.every}-th test frame at 640x480; keyframes: nearest training "
             "frames by pose; starts: ground truth offset by exactly 1 cm / 0.5° and 10 cm / 5° in a random "
             "direction. Median (75th percentile) errors after refinement; improved = both errors went down; ms per "
             "query: wall (CPU) median on one thread.", ""]
    for scene_name, root in rooms:
        train, test = (open_store(root, "room", split, 640, 480) for split in ("train", "test"))
        queries = list(range(0, len(test), args.every))[: 3 if args.quick else None]
        lines += [f"## {scene_name}: {len(queries)} queries", "",
                  "| variant | start | translation | rotation | improved | ms wall (CPU) | iterations |",
                  "|---|---|---|---|---|---|---|"]
        per_variant = {}
        for name, cfg in configs.items():
            starts = STARTS if name in BOTH_STARTS else {k: v for k, v in STARTS.items() if k.startswith("pnp")}
            per_variant[name] = run_queries(train, test, queries, cfg, starts, args.seed)
            for start, r in per_variant[name].items():
                lines.append(f"| {name} | {start} | {fmt(r['translation_m']['median'], 'm')} "
                             f"({fmt(r['translation_m']['p75'], 'm')}) | {fmt(r['rotation_deg']['median'], 'deg')} "
                             f"({fmt(r['rotation_deg']['p75'], 'deg')}) | {100 * r['improved_fraction']:.0f} % | "
                             f"{r['wall_ms']['median']:.0f} ({r['cpu_ms']['median']:.0f}) | "
                             f"{r['iterations']['median']:.0f} |")
            print("\n".join(lines[-len(starts):]), flush=True)
        result["synthetic"][scene_name] = {"root": str(root), "queries": queries, "variants": per_variant}
        lines.append("")
    if not args.no_real and (args.root / "redkitchen" / "TrainSplit.txt").is_file():
        train, test = (open_store(args.root, "redkitchen", split, 640, 480) for split in ("train", "test"))
        queries = list(range(0, len(test), args.every))[: 3 if args.quick else None]
        floor = run_queries(train, test, queries, {}, {"ground_truth": (0.0, 0.0)}, args.seed)["ground_truth"]
        result["real"] = {"root": str(args.root), "queries": queries, "config": "default", "floor": floor}
        t, r = floor["translation_m"], floor["rotation_deg"]
        lines += [f"## Real sample (RedKitchen, registered depth): the ground-truth floor, {len(queries)} test frames",
                  "", "Start = ground truth, default settings: the distance of the photometric optimum from the "
                  "KinectFusion ground truth. Errors below this are not accuracy.", "",
                  "| | median | 25 % | 75 % | max |", "|---|---|---|---|---|",
                  f"| translation | {fmt(t['median'], 'm')} | {fmt(t['p25'], 'm')} | {fmt(t['p75'], 'm')} | "
                  f"{fmt(t['max'], 'm')} |",
                  f"| rotation | {fmt(r['median'], 'deg')} | {fmt(r['p25'], 'deg')} | {fmt(r['p75'], 'deg')} | "
                  f"{fmt(r['max'], 'deg')} |",
                  f"| ms wall (CPU) | {floor['wall_ms']['median']:.0f} ({floor['cpu_ms']['median']:.0f}) | | | |", ""]
    write_results(args.out, args.stem + ("_quick" if args.quick else ""), result, "\n".join(lines))
    return 0


if __name__ == "__main__":
    run(main)
