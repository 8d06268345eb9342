"""int8 formats on this CPU: for each photoloc.export.INT8_FORMATS format, the per-frame deviation of the
onnx-int8 engine's poses from eager fp32 (max / p99 / median, on the calibration frames that the build-time
check uses and on the real test split) and its batch-1 latency, for each --checkpoint (trained on the real
sample) and each --fit-head backbone (a trunk with a pose head trained on its frozen features of the real
training frames: see `head_fitted`; minutes instead of a training run).

    .venv/bin/python -m benchmarks.bench_int8 --checkpoint RUN/checkpoints/final.pt [--checkpoint ...]
    .venv/bin/python -m benchmarks.bench_int8 --fit-head resnet50 --fit-head efficientnet_lite0 --height 120 --width 160
    .venv/bin/python -m benchmarks.bench_int8 --checkpoint ... --every 4 --stem int8_formats_avx512_novnni

Writes benchmarks/results/<stem>.{json,md} (default stem int8_formats). The check is measured here with the
tolerance off (int8_tolerance=None) so that a format that the engine would refuse is still measured.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import torch

from benchmarks.common import default_root, evenly, open_store, record, run, timing_model, to_tensor, write_results
from photoloc.checkpoint import Checkpoint
from photoloc.cpu import cpu_features
from photoloc.export import (
    INT8_FORMATS,
    INT8_TOLERANCE,
    Localizer,
    choose_int8_format,
    pose_deviation,
    within_tolerance,
)
from photoloc.models import PoseRegressor, unit_quaternion


def head_fitted(backbone: str, train, steps: int = 100, every: int = 2) -> PoseRegressor:
    """A pose regressor whose trunk is that of benchmarks.common.timing_model (EfficientNet-Lite0: ImageNet; the
    others: random, BatchNorm statistics of the real frames, as the paper preset has no ImageNet weights here)
    and whose head (position prior = the training positions) is trained on the trunk's frozen features of every
    `every`-th training frame: Adam 1e-3, `steps` full-batch steps of L1 position + 3 x L1 unit quaternion
    (beta = 3)."""
    frames = list(range(0, len(train), every))
    images = to_tensor([train.image(i) for i in frames])
    model = timing_model(backbone, images[::4])
    model.set_position_prior(train.positions())
    with torch.no_grad():
        features = torch.cat([model.features(images[i:i + 32]) for i in range(0, len(images), 32)])
    gt_p = torch.from_numpy(train.positions()[frames]).float()
    gt_q = torch.from_numpy(train.quaternions()[frames]).float()
    head = [p for n, p in model.named_parameters() if not n.startswith("backbone.")]
    optimizer = torch.optim.Adam(head, lr=1e-3)
    model.train()
    for _ in range(steps):
        p, q = model.head(features)
        loss = (p - gt_p).abs().sum(1).mean() + 3 * (unit_quaternion(q) - gt_q).abs().sum(1).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return model.eval()


def measure(source: str, root: Path, scene: str, formats: list[str], calibration_frames: int, every: int,
            repeats: int, batch: int, size: tuple[int, int]) -> dict:
    """source: a checkpoint path, or "fit-head:BACKBONE" (head_fitted at `size`, height x width)."""
    if source.startswith("fit-head:"):
        (height, width), register = size, True
        train = open_store(root, scene, "train", width, height, register_depth=register)
        model = head_fitted(source.split(":", 1)[1], train)
    else:
        ckpt = Checkpoint.read(source)
        height, width, register = ckpt.data.height, ckpt.data.width, ckpt.data.register_depth
        train = open_store(root, scene, "train", width, height, register_depth=register)
        model = ckpt.build_model()
    test = open_store(root, scene, "test", width, height, register_depth=register)
    calibration = to_tensor(evenly(train, calibration_frames))
    frames = list(range(0, len(test), every))
    images = to_tensor([test.image(i) for i in frames])
    gt_p = torch.from_numpy(test.positions()[frames])
    eager = Localizer(model, "eager")
    chunks = range(0, len(frames), batch)
    ref = [eager(images[s:s + batch]) for s in chunks]
    ref_p, ref_q = torch.cat([p for p, _ in ref]), torch.cat([q for _, q in ref])
    out = {"checkpoint": source, "backbone": model.backbone_name, "size": [height, width],
           "test_frames": len(frames), "calibration_frames": len(calibration),
           "fp32_median_translation_m": float((ref_p.double() - gt_p).norm(dim=1).median()),
           "fp32_position_spread_m": float(ref_p.std(dim=0).norm()), "formats": {}}
    for fmt in formats:
        start = time.perf_counter()
        loc = Localizer(model, "onnx-int8", calibration_images=calibration, int8_format=fmt, int8_tolerance=None)
        build_s = time.perf_counter() - start
        got = [loc(images[s:s + batch]) for s in chunks]
        p, q = torch.cat([a for a, _ in got]), torch.cat([b for _, b in got])
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            loc(images[:1])
            times.append(time.perf_counter() - t0)
        check = loc.int8_check
        row = {"calibration": {k: v for k, v in check.items() if "diff" in k},
               "test": pose_deviation(p, q, ref_p, ref_q),
               "batch1_ms": 1e3 * statistics.median(times), "build_s": build_s}
        row["within_tolerance"] = within_tolerance(check, *INT8_TOLERANCE)
        out["formats"][fmt] = row
        print(f"  {source} {fmt}: calibration max {1e3 * check['max_position_diff_m']:.1f} mm / "
              f"{check['max_rotation_diff_deg']:.2f} deg; test max {1e3 * row['test']['max_position_diff_m']:.1f} mm"
              f" / {row['test']['max_rotation_diff_deg']:.2f} deg", flush=True)
    return out


def markdown(result: dict) -> str:
    tol = result["settings"]["tolerance"]
    lines = ["# int8 formats (photoloc.export.INT8_FORMATS) on this CPU", "",
             f"This CPU's format (photoloc.export.choose_int8_format): **{result['chosen_format']}**. Build-time "
             f"check: every calibration frame within {1e3 * tol[0]:.0f} mm / {tol[1]:g} deg of fp32, else the "
             "engine is refused (measured here with the check off). Deviations are per frame, from eager fp32.", ""]
    for acc in result["checkpoints"]:
        lines += [f"## {acc['backbone']} {acc['size'][0]}x{acc['size'][1]}: {acc['checkpoint']}", "",
                  f"{acc['calibration_frames']} calibration (training) frames, {acc['test_frames']} test frames; "
                  f"fp32 median error {acc['fp32_median_translation_m']:.3f} m, spread of its positions "
                  f"{acc['fp32_position_spread_m']:.2f} m.", "",
                  "| format | calibration max mm / deg | test max mm / deg | test p99 mm / deg | test median mm / deg "
                  "| passes the check | batch 1 ms |", "|---|---|---|---|---|---|---|"]
        for fmt, r in acc["formats"].items():
            c, t = r["calibration"], r["test"]
            lines.append(
                f"| {fmt} | {1e3 * c['max_position_diff_m']:.1f} / {c['max_rotation_diff_deg']:.2f} | "
                f"{1e3 * t['max_position_diff_m']:.1f} / {t['max_rotation_diff_deg']:.2f} | "
                f"{1e3 * t['p99_position_diff_m']:.1f} / {t['p99_rotation_diff_deg']:.2f} | "
                f"{1e3 * t['median_position_diff_m']:.1f} / {t['median_rotation_diff_deg']:.2f} | "
                f"{'yes' if r['within_tolerance'] else 'no (refused)'} | {r['batch1_ms']:.1f} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", action="append", default=[], help="a trained checkpoint (repeatable)")
    ap.add_argument("--fit-head", action="append", default=[], metavar="BACKBONE",
                    help="a trunk with a head trained on its features (head_fitted; repeatable)")
    ap.add_argument("--height", type=int, default=120, help="input height of --fit-head models")
    ap.add_argument("--width", type=int, default=160, help="input width of --fit-head models")
    ap.add_argument("--formats", default=",".join(INT8_FORMATS))
    ap.add_argument("--calibration-frames", type=int, default=32, help="training frames for int8 calibration")
    ap.add_argument("--every", type=int, default=1, help="use every N-th test frame")
    ap.add_argument("--repeats", type=int, default=11, help="batch-1 latency repeats")
    ap.add_argument("--batch", type=int, default=12)
    ap.add_argument("--root", default=None, help="7-Scenes-layout root (default: the real sample)")
    ap.add_argument("--scene", default="redkitchen")
    ap.add_argument("--stem", default="int8_formats", help="result file name (without extension)")
    ap.add_argument("--out", default=None, help="folder of the result files (default benchmarks/results)")
    args = ap.parse_args(argv)
    root = Path(args.root) if args.root else default_root()
    formats = [f for f in args.formats.split(",") if f]
    result = {**record(__spec__.name, argv),
              "settings": {"formats": formats, "calibration_frames": args.calibration_frames, "every": args.every,
                           "repeats": args.repeats, "tolerance": list(INT8_TOLERANCE)},
              "chosen_format": choose_int8_format(), "cpu_features": cpu_features().describe(),
              "checkpoints": [measure(c, root, args.scene, formats, args.calibration_frames, args.every, args.repeats,
                                      args.batch, (args.height, args.width))
                              for c in args.checkpoint + [f"fit-head:{b}" for b in args.fit_head]]}
    write_results(args.out, args.stem, result, markdown(result))
    return 0


if __name__ == "__main__":
    run(main)
