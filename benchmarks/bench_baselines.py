"""Reference rows on the real 7-Scenes sample (issue 5): mean pose, nearest-position oracle, image retrieval.

    .venv/bin/python -m benchmarks.bench_baselines            # train 650 / test 200 frames, 320x240
    .venv/bin/python -m benchmarks.bench_baselines --quick    # every 10th frame at 160x120 (checks the script)

Writes benchmarks/results/baselines.json and benchmarks/results/baselines.md: for each baseline the median
translation (m) and rotation (deg) errors, means and recall, overall and per test sequence, with the
ground truth of photoloc.data (depth registered: colour-camera poses). The oracle is also reported with the
depth camera's poses as stored (register_depth off), the convention of the sample README's numbers.
Retrieval descriptors: photoloc.baselines.global_features (ImageNet EfficientNet-Lite0 by default); the
test-descriptor pass is timed --repeats times (median images/s); top-k averaging for each --top-k value
reuses the same descriptors; --bf16 adds a run under bfloat16 autocast.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import REPO, default_root, record, run, summary, write_results
from photoloc.baselines import (
    BASELINE_DESCRIPTIONS,
    feature_model,
    global_features,
    mean_pose,
    nearest_position_oracle,
    retrieval_predictions,
)
from photoloc.data.cache import FrameStore
from photoloc.data.camera import load_calibration
from photoloc.data.frames import FrameSettings
from photoloc.data.sevenscenes import list_frames
from photoloc.evaluate import Predictions


def timed_summary(pred: Predictions) -> dict:
    """pose_metrics overall and per sequence (benchmarks.common.summary), plus the prediction's seconds."""
    return {**summary(pred), "seconds": pred.seconds}


def open_stores(args, settings: FrameSettings) -> tuple[FrameStore, FrameStore]:
    calibration = load_calibration(args.root / args.scene)
    stores = []
    for split in ("train", "test"):
        records = list_frames(args.root, args.scene, split)[::args.every]
        stores.append(FrameStore.from_records(records, calibration, settings, cache_dir=args.cache_dir,
                                              use_cache=args.cache_dir is not None, progress=False,
                                              split=split if args.every == 1 else f"{split}-every{args.every}"))
    return stores[0], stores[1]


def timed_features(store: FrameStore, model, batch_size: int, bf16: bool,
                   repeats: int) -> tuple[np.ndarray, list[float]]:
    seconds, features = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        features = global_features(store, model, batch_size=batch_size, bf16=bf16)
        seconds.append(time.perf_counter() - start)
    return features, seconds


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=default_root())
    p.add_argument("--scene", default="redkitchen")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--every", type=int, default=1, help="use every n-th frame of each split")
    p.add_argument("--backbone", default="efficientnet_lite0")
    p.add_argument("--top-k", default="1,3,5", help="comma-separated k of top-k pose averaging (1 = nearest)")
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--bf16", action="store_true", help="also run retrieval under bfloat16 autocast")
    p.add_argument("--repeats", type=int, default=3, help="timed passes over the test images")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: torch's default)")
    p.add_argument("--cache-dir", type=Path, default=None, help="read frames via this cache (default: uncached)")
    p.add_argument("--quick", action="store_true", help="every 10th frame, 160x120, top-k 1, 1 repeat")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = p.parse_args(argv)
    if args.quick:
        args.every, args.width, args.height, args.top_k, args.repeats = 10, 160, 120, "1", 1
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    top_ks = [int(k) for k in args.top_k.split(",")]
    info = {**record(__spec__.name, argv), "torch_threads": torch.get_num_threads(),
            "settings": {"root": str(args.root), "scene": args.scene, "width": args.width, "height": args.height,
                         "every": args.every, "backbone": args.backbone, "pretrained": "imagenet",
                         "batch_size": args.batch_size, "repeats": args.repeats, "top_k": top_ks,
                         "register_depth": True, "cached": args.cache_dir is not None},
            "descriptions": BASELINE_DESCRIPTIONS, "baselines": {}}
    wall = time.perf_counter()
    train, test = open_stores(args, FrameSettings(args.width, args.height))
    info["frames"] = {"train": len(train), "test": len(test)}
    rows = info["baselines"]
    rows["mean_pose"] = timed_summary(mean_pose(train, test))
    rows["nearest_position_oracle"] = timed_summary(nearest_position_oracle(train, test))
    raw = open_stores(args, FrameSettings(args.width, args.height, register_depth=False))
    rows["nearest_position_oracle (depth-camera poses)"] = timed_summary(nearest_position_oracle(*raw))

    start = time.perf_counter()
    model = feature_model(args.backbone, "imagenet")
    load_s = time.perf_counter() - start
    for bf16 in ([False, True] if args.bf16 else [False]):
        train_s = time.perf_counter()
        train_feats = global_features(train, model, batch_size=args.batch_size, bf16=bf16)
        train_s = time.perf_counter() - train_s
        test_feats, test_s = timed_features(test, model, args.batch_size, bf16, args.repeats)
        for k in top_ks:
            pred = retrieval_predictions(train, test, train_feats, test_feats, top_k=k,
                                         seconds=statistics.median(test_s))
            name = f"retrieval {args.backbone}" + (f" top-{k} mean" if k > 1 else "") + (" bf16" if bf16 else "")
            rows[name] = timed_summary(pred)
            rows[name]["timing"] = {"model_load_s": load_s, "train_descriptors_s": train_s,
                                    "test_descriptors_s": test_s,
                                    "test_images_per_s_median": len(test) / statistics.median(test_s)}
    info["wall_seconds"] = time.perf_counter() - wall
    write_results(args.out, "baselines_quick" if args.quick else "baselines", info, markdown(info))
    return 0


def markdown(info: dict) -> str:
    s = info["settings"]
    seqs = sorted(next(iter(info["baselines"].values()))["per_sequence"])
    every = "" if s["every"] == 1 else f" (every {s['every']}th frame)"
    lines = ["# Reference rows (real 7-Scenes sample)", "",
             f"{s['scene']}: train {info['frames']['train']} / test {info['frames']['test']} frames{every}, "
             f"{s['width']}x{s['height']}, ground truth = "
             "colour-camera poses (depth registered) unless noted. Errors: median translation (m) / median "
             "rotation (deg).", "",
             "| baseline | all | " + " | ".join(seqs) + " | <=25cm,10deg | test s |",
             "|---|---|" + "---|" * len(seqs) + "---:|---:|"]
    for name, m in info["baselines"].items():
        cells = [f"{m['median_translation_m']:.3f} / {m['median_rotation_deg']:.1f}"]
        for q in seqs:
            sm = m["per_sequence"][q]
            cells.append(f"{sm['median_translation_m']:.3f} / {sm['median_rotation_deg']:.1f}")
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {100 * m['recall']['25cm_10deg']:.1f}% | "
                     f"{m['seconds']:.2f} |")
    lines += ["", "Oracle rows read the test ground truth (no method can); 'test s' for retrieval is the median "
              "time of the test-descriptor pass plus matching."]
    for name, m in info["baselines"].items():
        if "timing" in m and " top-" not in name:  # the top-k rows share the top-1 row's descriptors
            t = m["timing"]
            lines.append(f"- {name}: model load {t['model_load_s']:.1f} s, training descriptors "
                         f"{t['train_descriptors_s']:.1f} s, test descriptors {t['test_images_per_s_median']:.1f} "
                         f"images/s (median of {len(t['test_descriptors_s'])}).")
    lines += ["", f"Torch threads {info['torch_threads']}; wall time {info['wall_seconds']:.0f} s."]
    return "\n".join(lines)


if __name__ == "__main__":
    run(main)
