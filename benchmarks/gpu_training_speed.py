"""GPU variant of the training benchmark (issue 6): images/s of the paper preset (ResNet-50, 320x240, 6 pairs =
12 images per step, full L_D + L_P + L_S step with Adam) on one CUDA device, fp32 and bf16 autocast.

    PHOTOLOC_7SCENES_SAMPLE=/path/to/7scenes-sample .venv/bin/python -m benchmarks.gpu_training_speed
    .venv/bin/python -m benchmarks.gpu_training_speed --synthetic          # no sample there: a rendered scene
    .venv/bin/python -m benchmarks.gpu_training_speed --allow-cpu --quick  # check the script without a GPU

Modes (each its own freshly initialised model, the same seeded sample order, photoloc.train.TrainStep +
make_optimizer as train() runs them): "fp32" (the paper preset as it is: NCHW, no autocast; cuDNN's TF32 setting
is torch's default and recorded), "fp32 channels_last", "bf16" (autocast), "bf16 channels_last", all over our
loader (frame cache -> PairDataset -> DataLoader with --workers, pinned memory, persistent workers), and "peer"
(PIL decode of every frame each step, fp32, NCHW, kornia SSIM window 11; see benchmarks.training.loops) for reference.
Per mode: --warmup-steps untimed steps, then windows of --window-steps steps until --seconds-per-mode have passed
(images/s per window, synchronised; the median is reported), then --compute-steps steps on one batch kept on
the GPU (compute-only images/s: does the loader keep up?) and the peak GPU memory. Default budget ~8 min of
device time for the five modes plus start-up. Without CUDA it refuses unless --allow-cpu.

Writes benchmarks/results/gpu_training_speed.{json,md} (gpu_training_speed_quick.* with --quick).
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from benchmarks.common import command_line, default_root, git_commit, machine, run, write_results
from benchmarks.training import loops
from photoloc.errors import ConfigError

MODES: dict[str, loops.Variant] = {
    "fp32": loops.Variant(cache=True, channels_last=False, bf16=False, our_ssim=True),
    "fp32 channels_last": loops.Variant(cache=True, channels_last=True, bf16=False, our_ssim=True),
    "bf16": loops.Variant(cache=True, channels_last=False, bf16=True, our_ssim=True),
    "bf16 channels_last": loops.Variant(cache=True, channels_last=True, bf16=True, our_ssim=True),
    "peer": loops.VARIANTS["peer"],
}


def pick_device(allow_cpu: bool) -> torch.device:
    """cuda:0, or the CPU with --allow-cpu; else a ConfigError that says what to do."""
    if torch.cuda.is_available():
        return torch.device("cuda", 0)
    if allow_cpu:
        print("no CUDA device: running on the CPU because of --allow-cpu (numbers are not GPU numbers)", flush=True)
        return torch.device("cpu")
    raise ConfigError("no CUDA device is available (torch.cuda.is_available() is False); this script measures the "
                      "GPU. Pass --allow-cpu to run it on the CPU anyway (to check it).")


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def run_mode(name: str, variant: loops.Variant, cfg, data: loops.PresetData, args, device: torch.device) -> dict:
    B = cfg.optim.batch_pairs
    spe = len(data.ours) // B
    if spe == 0:
        raise ConfigError(f"{len(data.ours)} pairs make no batch of {B} pairs: lower optim.batch_pairs")
    # enough seeded samples for the time budget at up to 1/ms steps
    n_steps = args.warmup_steps + int(args.seconds_per_mode * 1000) + args.window_steps
    order = loops.sample_order(len(data.ours), n_steps * B, cfg.runtime.seed)
    shared = loops.SharedModel(cfg, variant.channels_last, device, spe, data.store.positions())
    runner = loops.Runner(variant, cfg, data, shared, order, args.workers, device)
    loader = DataLoader(data.dataset(variant), batch_size=B, sampler=order, drop_last=True, num_workers=args.workers,
                        pin_memory=device.type == "cuda", persistent_workers=args.workers > 0,
                        prefetch_factor=4 if args.workers > 0 else None)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    images = 2 * B
    windows, steps, window_start, last_batch = [], 0, None, None
    started = time.perf_counter()
    for batch in loader:
        batch = {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}
        runner.train_step(batch)
        steps += 1
        last_batch = batch
        if steps == args.warmup_steps:
            _sync(device)
            window_start = time.perf_counter()
        elif window_start is not None and (steps - args.warmup_steps) % args.window_steps == 0:
            _sync(device)
            now = time.perf_counter()
            windows.append(args.window_steps * images / (now - window_start))
            window_start = now
            if now - started >= args.seconds_per_mode:
                break
    del loader
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(args.compute_steps):
        runner.train_step(last_batch)
    _sync(device)
    compute_ips = args.compute_steps * images / (time.perf_counter() - t0)
    peak = torch.cuda.max_memory_allocated(device) / 2**30 if device.type == "cuda" else None
    row = {"mode": name, "variant": dataclasses.asdict(variant),
           "images_per_s": statistics.median(windows) if windows else float("nan"),
           "windows": windows, "window_steps": args.window_steps, "timed_steps": len(windows) * args.window_steps,
           "warmup_steps": args.warmup_steps, "seconds": time.perf_counter() - started,
           "compute_only_images_per_s": compute_ips, "peak_gpu_memory_gib": peak}
    del runner, shared, last_batch
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()
    return row


def markdown(result: dict) -> str:
    m, s = result["machine"], result["settings"]
    lines = ["# gpu_training_speed: paper preset training throughput on the GPU", "",
             f"- command: `{result['command']}`",
             f"- device: {m.get('gpu', 'CPU (no CUDA: --allow-cpu)')}; CUDA {m.get('cuda')}, cuDNN {m.get('cudnn')}, "
             f"TF32 convolutions {m.get('cudnn_allow_tf32')}, TF32 matmul {m.get('matmul_allow_tf32')}; host "
             f"{m['cpu']}, {m['cores']} cores; torch {m['torch']}",
             f"- data: {s['data']}; {s['backbone']} {s['width']}x{s['height']}, {s['images_per_step']} images per "
             f"step; DataLoader workers {s['workers']}; weights: random init; took {result['seconds'] / 60:.1f} min"
             + ("; QUICK run: numbers mean little" if s["quick"] else ""),
             "",
             "| mode | images/s (median of windows) | windows x steps | compute-only images/s | "
             "peak GPU memory (GiB) |",
             "|---|---:|---|---:|---:|"]
    for r in result["modes"]:
        lines.append(f"| {r['mode']} | {loops.fmt(r['images_per_s'], 1)} | {len(r['windows'])} x {r['window_steps']} | "
                     f"{loops.fmt(r['compute_only_images_per_s'], 1)} | {loops.fmt(r['peak_gpu_memory_gib'], 2)} |")
    by = {r["mode"]: r["images_per_s"] for r in result["modes"]}
    ratios = []
    if "fp32" in by and "bf16 channels_last" in by:
        ratios.append(f"bf16 channels_last / fp32 = {by['bf16 channels_last'] / by['fp32']:.2f}x")
    if "peer" in by and by["peer"] > 0:
        best = max((k for k in by if k != "peer"), key=lambda k: by[k], default=None)
        if best:
            ratios.append(f"best ({best}) / peer = {by[best] / by['peer']:.2f}x")
    if ratios:
        lines += ["", "Ratios (same run): " + "; ".join(ratios) + "."]
    lines += ["", "images/s: images through the network (2 per pair) per second of whole steps, data loading included "
              "(the loader prefetches in its workers); compute-only: the same step on one batch kept on the device."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--modes", default=",".join(MODES), help=f"comma-separated, of: {', '.join(MODES)}")
    p.add_argument("--seconds-per-mode", type=float, default=75.0)
    p.add_argument("--warmup-steps", type=int, default=15)
    p.add_argument("--window-steps", type=int, default=20)
    p.add_argument("--compute-steps", type=int, default=30)
    p.add_argument("--workers", type=int, default=min(8, os.cpu_count() or 1))
    p.add_argument("--root", type=Path, default=default_root())
    p.add_argument("--scene", default="redkitchen")
    p.add_argument("--synthetic", action="store_true", help="render a synthetic scene instead of the sample")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="TrainConfig override (repeatable)")
    p.add_argument("--allow-cpu", action="store_true", help="run on the CPU when CUDA is absent (to check the script)")
    p.add_argument("--quick", action="store_true", help="3 s per mode, 2 warm-up steps, windows of 2 steps")
    p.add_argument("--cache-dir", type=Path, default=None)
    p.add_argument("--out", type=Path, default=loops.RESULTS)
    args = p.parse_args(argv)
    if args.quick:
        args.seconds_per_mode, args.warmup_steps, args.window_steps, args.compute_steps = 3.0, 2, 2, 2
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    bad = [m for m in modes if m not in MODES]
    if bad:
        raise ConfigError(f"--modes: unknown {bad}; choose from {list(MODES)}")
    if min(args.warmup_steps, args.window_steps, args.compute_steps) < 1:
        raise ConfigError("--warmup-steps, --window-steps and --compute-steps must be >= 1")
    device = pick_device(args.allow_cpu)
    started = time.perf_counter()
    command = command_line(__spec__.name, argv)
    info = machine()
    rows = []
    with tempfile.TemporaryDirectory(prefix="gpu_training_speed-") as tmp:
        root, scene, label = loops.find_data(args.root, args.scene, args.synthetic, Path(tmp), loops.SYNTH_LIKE_SAMPLE)
        cfg = loops.preset_config("paper", root, scene, [f"runtime.device={device.type}", *args.set])
        data = loops.preset_data(cfg, args.cache_dir, peer_register=False)
        for name in modes:
            print(f"mode {name} ...", flush=True)
            rows.append(run_mode(name, MODES[name], cfg, data, args, device))
            r = rows[-1]
            print(f"  {r['images_per_s']:.1f} images/s (compute-only {r['compute_only_images_per_s']:.1f})", flush=True)
    result = {"benchmark": "gpu_training_speed", "command": command, "machine": info, "device": str(device),
              "git_commit": git_commit(),
              "seconds": time.perf_counter() - started,
              "settings": {"data": label, "preset": "paper", "backbone": cfg.model.backbone, "width": cfg.data.width,
                           "height": cfg.data.height, "images_per_step": 2 * cfg.optim.batch_pairs,
                           "workers": args.workers, "seconds_per_mode": args.seconds_per_mode,
                           "warmup_steps": args.warmup_steps, "window_steps": args.window_steps,
                           "compute_steps": args.compute_steps, "set": args.set, "quick": args.quick,
                           "pretrained": cfg.model.pretrained, "cache_open_s": data.open_seconds},
              "modes": rows}
    stem = "gpu_training_speed_quick" if args.quick else "gpu_training_speed"
    write_results(args.out, stem, result, markdown(result))
    return 0


if __name__ == "__main__":
    run(main)
