"""bf16 autocast on this CPU: the time of the network part of a training step (forward + backward of a preset's
PoseRegressor on a batch, channels_last, an L1 pose loss) with bf16 autocast against fp32, interleaved, for the
paper preset's ResNet-50 and the cpu preset's EfficientNet-Lite0. On a CPU without native bf16 (photoloc.cpu:
no AMX / AVX512-BF16) autocast is emulated; the ratio is what photoloc.cpu.emulated_bf16_warning quotes.

    .venv/bin/python -m benchmarks.bench_bf16_cpu                   # 120x160, batch 12, 5 rounds
    .venv/bin/python -m benchmarks.bench_bf16_cpu --repeats 3 --stem bf16_emulated

Writes benchmarks/results/<stem>.{json,md} (default bf16_cpu). The geometry terms (L_P, L_S) run in fp32 in
either case and are left out: the ratio is that of the network, which is most of a step.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from benchmarks.common import record, run, write_results
from photoloc.models import PoseRegressor

BACKBONES = {"paper": "resnet50", "cpu": "efficientnet_lite0"}


def step_seconds(model: PoseRegressor, images: torch.Tensor, bf16: bool) -> float:
    """One forward + backward (L1 of the outputs) of `model` on `images`, seconds."""
    start = time.perf_counter()
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        position, quaternion = model(images)
    (position.float().abs().mean() + quaternion.float().abs().mean()).backward()
    model.zero_grad(set_to_none=True)
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", default="paper,cpu")
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--batch", type=int, default=12, help="images per step")
    ap.add_argument("--repeats", type=int, default=5, help="timed rounds (after one warm-up round)")
    ap.add_argument("--stem", default="bf16_cpu")
    ap.add_argument("--out", default=None, help="folder of the result files (default benchmarks/results)")
    args = ap.parse_args(argv)
    result = {**record(__spec__.name, argv), "settings": vars(args).copy(),
              "presets": {}}
    images = torch.rand(args.batch, 3, args.height, args.width, generator=torch.Generator().manual_seed(0))
    images = images.contiguous(memory_format=torch.channels_last)
    for preset in [p for p in args.presets.split(",") if p]:
        torch.manual_seed(0)
        model = PoseRegressor(BACKBONES[preset]).train().to(memory_format=torch.channels_last)
        times: dict[str, list[float]] = {"fp32": [], "bf16": []}
        for r in range(args.repeats + 1):
            for mode in ("fp32", "bf16"):
                t = step_seconds(model, images, mode == "bf16")
                if r:  # round 0 warms up
                    times[mode].append(t)
        fp32, bf16 = statistics.median(times["fp32"]), statistics.median(times["bf16"])
        result["presets"][preset] = {"backbone": BACKBONES[preset], "fp32_s": fp32, "bf16_s": bf16,
                                     "bf16_over_fp32": bf16 / fp32, "runs": times}
        print(f"{preset}: fp32 {fp32:.2f} s, bf16 {bf16:.2f} s ({bf16 / fp32:.2f}x)", flush=True)
    lines = ["# bf16 autocast vs fp32: network forward + backward per training step", "",
             f"{args.batch} images at {args.height}x{args.width}, channels_last, medians of {args.repeats} "
             "interleaved rounds after one warm-up.", "",
             "| preset | backbone | fp32 s | bf16 s | bf16 / fp32 |", "|---|---|---|---|---|"]
    for preset, r in result["presets"].items():
        lines.append(f"| {preset} | {r['backbone']} | {r['fp32_s']:.2f} | {r['bf16_s']:.2f} | "
                     f"{r['bf16_over_fp32']:.2f}x |")
    write_results(args.out, args.stem, result, "\n".join(lines))
    return 0


if __name__ == "__main__":
    run(main)
