"""Training throughput (issue 6, "Training"): our training loop vs the loop our peers ship, same model, same data,
same run, for the paper and cpu presets; plus the ablation of each speed-up, loader-only vs step throughput, the
share of L_P + L_S (benchmarks.training.throughput), the peak memory of a paper-preset step (.memory) and how the
cost grows with the number of frames (.scaling).

    .venv/bin/python -m benchmarks.bench_training                  # full (~12-15 min on the 2-core machine)
    .venv/bin/python -m benchmarks.bench_training --quick          # checks the script (numbers mean little)
    .venv/bin/python -m benchmarks.bench_training --threads 1      # one intra-op thread (steadier on a shared CPU)

Variants: see benchmarks.training.loops. Presets: "paper" (ResNet-50, 320x240, 6 pairs = 12 images, measured with
runtime.bf16=true) and "cpu" (photoloc.train.PRESETS["cpu"]: its backbone, resolution and batch). Weights: random
init (model.pretrained=none; speed does not depend on them). Writes benchmarks/results/training.{json,md}
(training_quick.* with --quick). Data: the real 7-Scenes sample ($PHOTOLOC_7SCENES_SAMPLE or
../shared/data/7scenes-sample, scene redkitchen), else a synthetic scene (said so in the output).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

from benchmarks.common import comma_ints, default_root, record, run, write_results
from benchmarks.training import memory, scaling, throughput
from benchmarks.training.loops import VARIANTS, find_data, preset_config, preset_data
from photoloc.data.synth import SynthConfig
from photoloc.errors import ConfigError


def markdown(result: dict) -> str:
    s = result["settings"]
    lines = [
        "# bench_training: training throughput, ours vs the peers' loop",
        "",
        f"- data: {s['data']}; DataLoader workers {s['workers']}; peer depth registration: "
        f"{'on' if s['peer_register'] else 'off (as stored, colour intrinsics)'}; weights: random init",
        f"- medians of >= {s['repeats']} interleaved rounds (per preset below) after {s['warmup']} warm-up round(s); "
        f"took {result['seconds'] / 60:.1f} min{'; QUICK run: numbers mean little' if s['quick'] else ''}",
    ]
    for p in result["presets"]:
        lines += throughput.markdown(p)
    if result.get("memory"):
        lines += memory.markdown(result["memory"])
    if result.get("scaling"):
        lines += scaling.markdown(result["scaling"])
    lines += ["", "images/s counts the images through the network (2 per pair) per wall-clock second of the whole "
              "step, data loading included. A block's wall time includes starting its DataLoader iterator."]
    return "\n".join(lines) + "\n"


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, got {text!r}") from None
    return w, h



def parse_args(argv: list[str] | None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="1 warm-up + 1 timed round, few batches, tiny scaling sizes")
    p.add_argument("--presets", default="paper,cpu", help="comma-separated presets (default paper,cpu)")
    p.add_argument("--root", type=Path, default=default_root())
    p.add_argument("--scene", default="redkitchen")
    p.add_argument("--synthetic", action="store_true", help="use a synthetic scene even if the sample exists")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="TrainConfig override for every preset and training (repeatable), e.g. optim.batch_pairs=4")
    p.add_argument("--workers", type=int, default=0, help="DataLoader workers, same for every variant (default 0, "
                   "train's default data.num_workers)")
    p.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0 = torch's default)")
    p.add_argument("--repeats", type=int, default=None, help="timed rounds (default 5, quick 1)")
    p.add_argument("--warmup", type=int, default=None, help="warm-up rounds (default 1)")
    p.add_argument("--min-block-seconds", type=float, default=2.0,
                   help="steps per block = ceil(this / the fastest warm-up step), so fast presets run a few steps")
    p.add_argument("--timed-seconds", type=float, default=None,
                   help="per preset, run more timed rounds (up to --max-repeats) while they fit in this many seconds "
                        "by the warm-up round's time (default 150, quick 0)")
    p.add_argument("--max-repeats", type=int, default=None, help="most timed rounds per preset (default 4 x repeats)")
    p.add_argument("--loader-batches", type=int, default=None,
                   help="batches per loader-only pass (default 20, quick 3)")
    p.add_argument("--loader-repeats", type=int, default=None, help="loader-only passes (default 3, quick 1)")
    p.add_argument("--peer-register", action="store_true", help="the peers' loader registers depth (default: not)")
    p.add_argument("--no-memory", action="store_true", help="skip the peak-RSS measurement")
    p.add_argument("--memory-variants", default="peer,ours", help="variants whose paper-preset step RSS is measured")
    p.add_argument("--no-scaling", action="store_true", help="skip the frames-count study")
    p.add_argument("--scaling-frames", type=comma_ints, default=None,
                   help="training frames (default 200,800,3200; quick 20,40)")
    p.add_argument("--scaling-render", type=_size, default=(320, 240), help="render size of the scaling scene")
    p.add_argument("--scaling-preset", default="cpu")
    p.add_argument("--epoch-steps", type=int, default=None,
                   help="training steps measured per scaling size, the epoch extrapolated when capped (0 = whole "
                        "epochs; default 20, quick 2)")
    p.add_argument("--cache-dir", type=Path, default=None, help="frame cache dir (default photoloc's)")
    p.add_argument("--out", type=Path, default=None, help="result folder (default benchmarks/results)")
    args = p.parse_args(argv)
    q = args.quick
    args.repeats = args.repeats if args.repeats is not None else (1 if q else 5)
    args.warmup = args.warmup if args.warmup is not None else 1
    args.timed_seconds = args.timed_seconds if args.timed_seconds is not None else (0.0 if q else 150.0)
    args.max_repeats = args.max_repeats if args.max_repeats is not None else 4 * args.repeats
    args.loader_batches = args.loader_batches if args.loader_batches is not None else (3 if q else 20)
    args.loader_repeats = args.loader_repeats if args.loader_repeats is not None else (1 if q else 3)
    args.scaling_frames = args.scaling_frames or ([20, 40] if q else [200, 800, 3200])
    args.epoch_steps = args.epoch_steps if args.epoch_steps is not None else (2 if q else 20)
    args.presets = [s for s in args.presets.split(",") if s]
    if args.repeats < 1 or args.warmup < 0:
        p.error("--repeats must be >= 1 and --warmup >= 0")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    started = time.perf_counter()
    info = record(__spec__.name, argv)
    device = torch.device("cpu")
    with tempfile.TemporaryDirectory(prefix="bench_training-") as tmp_name:
        tmp = Path(tmp_name)
        root, scene, label = find_data(args.root, args.scene, args.synthetic, tmp,
                                       SynthConfig(sequences=3, frames=20 if args.quick else 60))
        presets = []
        for preset in args.presets:
            cfg = preset_config(preset, root, scene, args.set)
            print(f"preset {preset}: {cfg.model.backbone} {cfg.data.width}x{cfg.data.height}, "
                  f"{2 * cfg.optim.batch_pairs} images per step; data: {label}", flush=True)
            data = preset_data(cfg, args.cache_dir, args.peer_register)
            presets.append(throughput.bench_preset(preset, cfg, data, args, device))
        mem = []
        if not args.no_memory and "paper" in args.presets:
            for variant in [v for v in args.memory_variants.split(",") if v]:
                if variant not in VARIANTS:
                    raise ConfigError(f"--memory-variants: unknown variant {variant!r}; one of {sorted(VARIANTS)}")
                print(f"peak memory: paper preset, {variant}", flush=True)
                mem.append(memory.measure_memory("paper", variant, args, root, scene))
        study = None
        if not args.no_scaling:
            print(f"scaling: {args.scaling_frames} synthetic frames", flush=True)
            study = scaling.scaling_study(args, preset_config(args.scaling_preset, root, scene, args.set), tmp, device)
    result = {
        "benchmark": "bench_training", **info, "seconds": time.perf_counter() - started,
        "settings": {"data": label, "workers": args.workers, "threads": torch.get_num_threads(),
                     "repeats": args.repeats, "warmup": args.warmup, "quick": args.quick, "set": args.set,
                     "peer_register": args.peer_register, "pretrained": "none"},
        "presets": presets, "memory": mem, "scaling": study,
    }
    write_results(args.out, "training_quick" if args.quick else "training", result, markdown(result))
    return 0


if __name__ == "__main__":
    run(main)
