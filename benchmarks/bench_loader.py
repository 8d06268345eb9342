"""Loader throughput: a PairDataset through a DataLoader on the real 7-Scenes sample, with the preprocessing
cache (memory-mapped arrays) vs without it (decode + register + resize every frame, every time).

    .venv/bin/python -m benchmarks.bench_loader            # full: all training pairs, 3 repeats
    .venv/bin/python -m benchmarks.bench_loader --quick    # a 48-pair subset, 2 repeats (checks the script)

Writes benchmarks/results/loader.json and .md (loader_quick.* with --quick). Throughput counts frames delivered
(2 per pair); the reported number is the median over repeats, and the speed-up is the ratio of the two
medians for the same worker count, measured in the same run. The cache is built in a fresh temporary
folder (its build time is reported too) unless --cache-dir is given.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader, Subset

from benchmarks.common import REPO, default_root, record, run, write_results
from photoloc.data.cache import FrameStore
from photoloc.data.depth import depth_mm_to_m, register_depth, resize_depth
from photoloc.data.frames import FrameSettings, resize_image
from photoloc.data.images import read_color
from photoloc.data.pairs import PairDataset
from photoloc.data.sevenscenes import read_depth_mm, read_pose


def time_epoch(dataset, batch_size: int, workers: int, seed: int) -> tuple[float, int]:
    """Seconds to iterate one shuffled epoch, and the number of frames delivered."""
    gen = torch.Generator().manual_seed(seed)
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=True, num_workers=workers, generator=gen,
                        persistent_workers=False)
    start = time.perf_counter()
    frames = 0
    for batch in loader:
        frames += 2 * batch["image_prev"].shape[0]
    return time.perf_counter() - start, frames


def stage_breakdown(store_plain: FrameStore, store_cached: FrameStore, n: int) -> dict[str, float]:
    """Median milliseconds per frame of each preparation step, and of reading one cached frame."""
    cal, s = store_plain.calibration, store_plain.settings
    steps = ("read_color", "read_depth", "read_pose", "register_depth", "resize", "cached_frame")
    times: dict[str, list[float]] = {k: [] for k in steps}
    for rec_i in np.linspace(0, len(store_plain) - 1, n).astype(int):
        rec = store_plain.records[rec_i]
        t0 = time.perf_counter()
        image = read_color(rec.color_path)
        t1 = time.perf_counter()
        depth = depth_mm_to_m(read_depth_mm(rec.depth_path))
        t2 = time.perf_counter()
        read_pose(rec.pose_path)
        t3 = time.perf_counter()
        depth = register_depth(depth, cal)
        t4 = time.perf_counter()
        resize_image(image, s.width, s.height)
        resize_depth(depth, s.width, s.height)
        t5 = time.perf_counter()
        store_cached.frame(int(rec_i))
        t6 = time.perf_counter()
        for key, dt in zip(times, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5)):
            times[key].append(dt * 1000)
    return {k: statistics.median(v) for k, v in times.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=default_root())
    p.add_argument("--scene", default="redkitchen")
    p.add_argument("--split", default="train")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--batch-size", type=int, default=12, help="the paper's mini-batch")
    p.add_argument("--workers", default="0,2", help="comma-separated DataLoader num_workers values")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--pairs", type=int, default=None, help="use a fixed random subset of this many pairs")
    p.add_argument("--quick", action="store_true", help="48 pairs, 2 repeats, workers 0 (validates the script)")
    p.add_argument("--cache-dir", type=Path, default=None, help="reuse this cache dir (default: fresh temp dir)")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = p.parse_args(argv)
    if args.quick:
        args.pairs, args.repeats, args.workers = args.pairs or 48, min(args.repeats, 2), "0"
    workers = [int(w) for w in args.workers.split(",")]
    settings = FrameSettings(width=args.width, height=args.height)

    info = {
        **record(__spec__.name, argv),
        "root": str(args.root), "scene": args.scene, "split": args.split,
        "settings": {"width": settings.width, "height": settings.height,
                     "register_depth": settings.register_depth, "max_depth_m": settings.max_depth_m},
        "batch_size": args.batch_size, "repeats": args.repeats, "quick": args.quick,
    }

    with tempfile.TemporaryDirectory(prefix="photoloc-bench-cache-") as tmp:
        cache_dir = args.cache_dir or Path(tmp)
        plain = FrameStore.open(args.root, args.scene, args.split, settings, use_cache=False)
        sources, label = plain.records, args.split
        if args.pairs is not None:
            # The subset's frames only, so the cache build is proportionate too.
            pairs_all = PairDataset(plain).pairs
            rng = np.random.default_rng(0)
            chosen = sorted(rng.choice(len(pairs_all), min(args.pairs, len(pairs_all)), replace=False))
            needed = sorted({i for k in chosen for i in pairs_all[k]})
            sources, label = [plain.records[i] for i in needed], f"{args.split}-subset{len(needed)}"
        t0 = time.perf_counter()
        cached = FrameStore.from_records(sources, plain.calibration, settings, cache_dir=cache_dir, split=label)
        build_s = time.perf_counter() - t0
        plain = FrameStore.from_records(sources, plain.calibration, settings, use_cache=False, split=label)
        datasets = {"cached": PairDataset(cached), "uncached": PairDataset(plain)}
        n_pairs = len(datasets["cached"])
        info["pairs"] = n_pairs
        info["frames_in_store"] = len(sources)
        info["cache_build"] = {"seconds": build_s, "frames_per_s": len(sources) / build_s}

        runs = []
        for w in workers:
            for mode, ds in datasets.items():
                # Untimed warm-up (first-touch of the memory maps, worker start-up paths, lazy imports).
                time_epoch(Subset(ds, range(min(len(ds), 2 * args.batch_size))), args.batch_size, w, seed=99)
                for r in range(args.repeats):
                    seconds, frames = time_epoch(ds, args.batch_size, w, seed=r)
                    runs.append({"mode": mode, "workers": w, "repeat": r, "seconds": seconds, "frames": frames,
                                 "frames_per_s": frames / seconds})
                    print(f"{mode:9s} workers={w} repeat={r}: {frames / seconds:8.1f} frames/s", flush=True)
        info["runs"] = runs
        summary = []
        for w in workers:
            med = {m: statistics.median(x["frames_per_s"] for x in runs if x["mode"] == m and x["workers"] == w)
                   for m in datasets}
            summary.append({"workers": w, "cached_frames_per_s": med["cached"],
                            "uncached_frames_per_s": med["uncached"], "speedup": med["cached"] / med["uncached"]})
        info["summary"] = summary
        info["stage_ms_per_frame"] = stage_breakdown(plain, cached, n=min(20, len(sources)))

    write_results(args.out, "loader_quick" if args.quick else "loader", info, markdown(info))
    return 0


def markdown(info: dict) -> str:
    lines = [
        "# Loader throughput (PairDataset through a DataLoader)",
        "",
        f"{info['scene']}/{info['split']}: {info['pairs']} pairs over {info['frames_in_store']} frames, "
        f"{info['settings']['width']}x{info['settings']['height']}, depth registered, batch {info['batch_size']}, "
        f"median of {info['repeats']} epochs after a 2-batch warm-up{' (QUICK run)' if info['quick'] else ''}.",
        "",
        "| DataLoader workers | cached frames/s | uncached frames/s | speed-up |",
        "|---:|---:|---:|---:|",
    ]
    for row in info["summary"]:
        lines.append(f"| {row['workers']} | {row['cached_frames_per_s']:.0f} | {row['uncached_frames_per_s']:.1f} "
                     f"| {row['speedup']:.1f}x |")
    b = info["cache_build"]
    st = info["stage_ms_per_frame"]
    lines += [
        "",
        f"Cache build (once): {b['seconds']:.1f} s = {b['frames_per_s']:.1f} frames/s.",
        "",
        "Median ms per frame: " + ", ".join(f"{k} {v:.2f}" for k, v in st.items()) + ".",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    run(main)
