"""Photometric pose refinement (issue 9, photoloc.maploc.refine): accuracy and time from perturbed starts.

    .venv/bin/python benchmarks/bench_refine.py --plain ROOT_A --kinect ROOT_B   # synthetic rooms already made
    .venv/bin/python benchmarks/bench_refine.py                                  # makes them under --work
    .venv/bin/python benchmarks/bench_refine.py --quick                          # 3 queries, checks the script

The synthetic rooms are `photoloc synth ROOT --scene room --seed 0` (640x480, exact depth) and the same with
`--kinect-depth --lighting-change`. Queries: every --every-th frame of the test sequence; keyframes: the
nearest training frames by pose (position distance + 0.01 m per degree of rotation); starts: the ground truth
composed with a random camera-frame offset of exactly 1 cm / 0.5 deg (what PnP gives) and 10 cm / 5 deg (what the
regressor gives). Each variant of RefineConfig is one row: median / 75th percentile errors after refinement,
the share of queries that got better, and wall and CPU milliseconds per query on one thread.
The real sample (FrameStore defaults: registered depth) starts from each test frame's ground truth: how far the
photometric optimum lies from it (the ground-truth floor of issue 9), median and quartiles.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from benchmarks.common import REPO, command_line, default_root, machine, write_results
from photoloc.data.cache import FrameStore
from photoloc.data.sevenscenes import FrameSettings
from photoloc.maploc.refine import RefineConfig, RefineView, refine_pose

STARTS = {"pnp_1cm_0.5deg": (0.01, 0.5), "regressor_10cm_5deg": (0.10, 5.0)}
#: the variants also run from the regressor's start (the others only from PnP's, to keep the run short)
BOTH_STARTS = ("default", "adam")


def variants(quick: bool) -> dict[str, RefineConfig]:
    """The settings compared (name -> config). "default" is RefineConfig(); the "lm ..." rows below the old
    defaults' line vary that earlier setting (40x30 -> 160x120, 2 keyframes, 8/6/4 iterations)."""
    base = RefineConfig()
    old = RefineConfig(scales=(0.0625, 0.125, 0.25), iterations=(8, 6, 4), max_keyframes=2)
    out = {
        "default": base,
        "default with 2 keyframes": dataclasses.replace(base, max_keyframes=2),
        "default with lambda_p=0.5 lambda_s=0.5": dataclasses.replace(base, lambda_p=0.5, lambda_s=0.5),
        "default with SSIM only": dataclasses.replace(base, lambda_p=0.0, lambda_s=1.0),
        "default with affine brightness": dataclasses.replace(base, affine_brightness=True),
        "default with 4/3/1 iterations": dataclasses.replace(base, iterations=(4, 3, 1)),
        "default with 3/2/1 iterations": dataclasses.replace(base, iterations=(3, 2, 1)),
        "default with 4/4/4 iterations": dataclasses.replace(base, iterations=(4, 4, 4)),
        "lm 40x30 to 160x120 2 keyframes 8/6/4": old,
        "lm 3 keyframes": dataclasses.replace(old, max_keyframes=3),
        "lm + 320x240 level": dataclasses.replace(old, scales=old.scales + (0.5,), iterations=(8, 6, 4, 3)),
        "lm to 80x60 only": dataclasses.replace(old, scales=old.scales[:2], iterations=(8, 6)),
        "lm after PnP: 80x60 + 160x120 1 keyframe": dataclasses.replace(
            old, scales=(0.125, 0.25), iterations=(4, 3), max_keyframes=1),
        "lm after PnP: 80x60 + 160x120 2 keyframes": dataclasses.replace(old, scales=(0.125, 0.25), iterations=(4, 3)),
        "lm after PnP: 80x60 to 320x240 1 keyframe": dataclasses.replace(
            old, scales=(0.125, 0.25, 0.5), iterations=(4, 3, 2), max_keyframes=1),
        "adam": dataclasses.replace(old, method="adam", iterations=None),
    }
    if quick:
        out = {k: out[k] for k in ("default", "adam")}
    return out


def to_view(store: FrameStore, i: int) -> RefineView:
    f = store.frame(i)
    return RefineView(torch.from_numpy(f.image).permute(2, 0, 1).float() / 255, torch.from_numpy(f.depth)[None],
                      torch.from_numpy(f.K).float(), torch.from_numpy(f.pose))


def pose_error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    R_ab = a[:3, :3].T @ b[:3, :3]
    return (float(np.linalg.norm(a[:3, 3] - b[:3, 3])),
            math.degrees(math.acos(float(np.clip((np.trace(R_ab) - 1) / 2, -1, 1)))))


def nearest_keyframes(train_poses: np.ndarray, pose: np.ndarray, k: int) -> list[int]:
    dt = np.linalg.norm(train_poses[:, :3, 3] - pose[:3, 3], axis=1)
    R_rel = np.einsum("nji,jk->nik", train_poses[:, :3, :3], pose[:3, :3])
    angle = np.degrees(np.arccos(np.clip((np.trace(R_rel, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return [int(i) for i in np.argsort(dt + 0.01 * angle)[:k]]


def perturb(c2w: np.ndarray, t_m: float, r_deg: float, rng: np.random.Generator) -> np.ndarray:
    d, a = rng.normal(size=3), rng.normal(size=3)
    P = np.eye(4)
    P[:3, :3] = Rotation.from_rotvec(a / np.linalg.norm(a) * math.radians(r_deg)).as_matrix()
    P[:3, 3] = d / np.linalg.norm(d) * t_m
    return c2w @ P


def stats(values: list[float]) -> dict:
    v = np.asarray(values, dtype=np.float64)
    return {"median": float(np.median(v)), "p25": float(np.percentile(v, 25)), "p75": float(np.percentile(v, 75)),
            "mean": float(v.mean()), "max": float(v.max())}


def run_queries(train: FrameStore, test: FrameStore, queries: list[int], cfg: RefineConfig, starts: dict,
                seed: int) -> dict:
    """Refine every query from every start; errors (m, deg), times (ms) and flags."""
    train_poses = train.poses()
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
            t0, r0 = pose_error(init, f.pose)
            t1, r1 = pose_error(res.c2w, f.pose)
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


def ensure_synth(root: Path, kinect: bool) -> Path:
    if (root / "room" / "TestSplit.txt").is_file():
        return root
    cmd = [sys.executable, "-m", "photoloc.cli", "synth", str(root), "--scene", "room", "--seed", "0"]
    if kinect:
        cmd += ["--kinect-depth", "--lighting-change"]
    subprocess.run(cmd, check=True, cwd=REPO)
    return root


def fmt(x: float, unit: str) -> str:
    return f"{1000 * x:.2f} mm" if unit == "m" else f"{x:.3f}°"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--plain", type=Path, default=None, help="root of the exact-depth synthetic room")
    parser.add_argument("--kinect", type=Path, default=None, help="root of the --kinect-depth --lighting-change room")
    parser.add_argument("--work", type=Path, default=REPO / ".bench_refine", help="where missing rooms are made")
    parser.add_argument("--root", type=Path, default=default_root(), help="the real 7-Scenes sample")
    parser.add_argument("--every", type=int, default=10, help="every N-th test frame is a query (default 10)")
    parser.add_argument("--only", default="", help="comma-separated variant names to run (default all)")
    parser.add_argument("--quick", action="store_true", help="3 queries, 2 variants: checks the script")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-real", action="store_true", help="skip the real sample's ground-truth floor")
    parser.add_argument("--no-synth", action="store_true", help="only the real sample's ground-truth floor")
    parser.add_argument("--stem", default="refine", help="result file name: OUT/STEM.json and OUT/STEM.md")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    info = machine()
    settings = FrameSettings(640, 480)
    rooms = []
    if not args.no_synth:
        rooms = [("room (exact depth)", args.plain or ensure_synth(args.work / "plain", False)),
                 ("room (--kinect-depth --lighting-change)", args.kinect or ensure_synth(args.work / "kinect", True))]
    configs = variants(args.quick)
    if args.only:
        configs = {k: v for k, v in configs.items() if k in args.only.split(",")}
    result = {"machine": info, "command": command_line("benchmarks.bench_refine", argv),
              "settings": "640x480 queries and keyframes", "starts": STARTS,
              "variants": {k: dataclasses.asdict(v) for k, v in configs.items()}, "synthetic": {}, "real": None}
    lines = ["# bench_refine: photometric pose refinement (photoloc.maploc.refine)", "",
             f"Machine: {info['cpu']}, {info['usable_cores']} usable cores, load average at start "
             f"{info['load_average_at_start']}; one torch thread; torch {info['torch']}.",
             f"Command: `{result['command']}`", "",
             "Queries: every %d-th test frame at 640x480; keyframes: nearest training frames by pose; starts: ground "
             "truth offset by exactly 1 cm / 0.5° and 10 cm / 5° in a random direction. Median (75th percentile) "
             "errors after refinement; improved = both errors went down; ms per query: wall (CPU) median on one "
             "thread, on a 2-core machine shared with other jobs (wall times vary with the load)." % args.every, ""]
    for scene_name, root in rooms:
        train = FrameStore.open(root, "room", "train", settings, progress=False)
        test = FrameStore.open(root, "room", "test", settings, progress=False)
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
        train = FrameStore.open(args.root, "redkitchen", "train", settings, progress=False)
        test = FrameStore.open(args.root, "redkitchen", "test", settings, progress=False)
        queries = list(range(0, len(test), args.every))[: 3 if args.quick else None]
        cfg = RefineConfig()
        floor = run_queries(train, test, queries, cfg, {"ground_truth": (0.0, 0.0)}, args.seed)["ground_truth"]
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
    from common import run

    run(main)
