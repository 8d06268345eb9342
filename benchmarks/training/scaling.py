"""How the cost grows with the number of training frames: one synthetic scene, for its first 200 / 800 / 3200
frames (whole sequences): cache build time and size, a loader-only epoch, and a training epoch of "ours"."""

from __future__ import annotations

import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

from benchmarks.common import load_average
from benchmarks.training.loops import (
    PeerPairs,
    PresetData,
    Runner,
    SharedModel,
    median,
    preset_variants,
    sample_order,
)
from photoloc.data.cache import FrameStore
from photoloc.data.camera import load_calibration
from photoloc.data.frames import FrameSettings
from photoloc.data.pairs import PairDataset
from photoloc.data.sevenscenes import list_frames
from photoloc.data.synth import SynthConfig, write_scene
from photoloc.errors import ConfigError
from photoloc.train import TrainConfig


def scaling_study(args, cfg: TrainConfig, tmp: Path, device: torch.device) -> dict:
    """Render one synthetic scene with max(sizes) training frames; for the first n frames (whole sequences) of
    each size: cache build time and size, a full loader-only epoch, and the training time of an epoch (measured
    over min(--epoch-steps, steps per epoch) steps of the "ours" variant, scaled to the epoch when capped)."""
    sizes = sorted(args.scaling_frames)
    per_seq = sizes[0]
    if any(n % per_seq for n in sizes):
        raise ConfigError(f"--scaling-frames {sizes}: each size must be a multiple of the smallest")
    n_seq = sizes[-1] // per_seq
    rw, rh = args.scaling_render
    synth = SynthConfig(width=rw, height=rh, sequences=n_seq + 1, frames=per_seq, test_sequences=(n_seq + 1,))
    t0 = time.perf_counter()
    write_scene(tmp, "scaling", synth, seed=cfg.runtime.seed, overwrite=True)
    render_s = time.perf_counter() - t0
    records = list_frames(tmp, "scaling", "train")
    calibration = load_calibration(tmp / "scaling")
    settings = FrameSettings(cfg.data.width, cfg.data.height, register_depth=cfg.data.register_depth)
    B = cfg.optim.batch_pairs
    shared = None
    rows = []
    for n in sizes:
        t0 = time.perf_counter()
        store = FrameStore.from_records(records[:n], calibration, settings, cache_dir=tmp / "cache", progress=False,
                                        split=f"first{n}")
        build_s = time.perf_counter() - t0
        cache_bytes = sum(f.stat().st_size for f in store.cache_path.iterdir())
        pairs = PairDataset(store, gap=cfg.data.gap)
        spe = len(pairs) // B
        order = sample_order(len(pairs), len(pairs) + (spe + 1) * B, cfg.runtime.seed)
        t0 = time.perf_counter()
        loader_epoch = DataLoader(pairs, batch_size=B, sampler=order[: spe * B], drop_last=True,
                                  num_workers=args.workers)
        for _ in loader_epoch:
            pass
        loader_epoch_s = time.perf_counter() - t0
        if shared is None:
            shared = SharedModel(cfg, True, device, spe)
        data = PresetData(store, pairs, PeerPairs(store.records, pairs.pairs, calibration, cfg.data.width,
                                                  cfg.data.height), build_s)
        runner = Runner(preset_variants(cfg.runtime.bf16)[0]["ours"], cfg, data, shared, order, args.workers,
                        device)
        runner.block(1)  # warm-up (first size: new model; later: new data)
        measured = spe if args.epoch_steps <= 0 else min(spe, args.epoch_steps)
        res = runner.block(measured)
        measured_s = sum(res["wall_s"])
        rows.append({"frames": n, "pairs": len(pairs), "steps_per_epoch": spe, "cache_build_s": build_s,
                     "cache_mb": cache_bytes / 1e6, "cache_bytes_per_frame": cache_bytes / n,
                     "loader_epoch_s": loader_epoch_s, "measured_steps": measured, "measured_s": measured_s,
                     "epoch_s": measured_s / measured * spe, "epoch_extrapolated": measured < spe,
                     "median_step_s": median(res["wall_s"])})
        print(f"  scaling: {n} frames done, load {load_average()}", flush=True)
    return {"render": f"{rw}x{rh}", "render_s": render_s, "frames_per_sequence": per_seq,
            "train_sequences": n_seq, "resolution": f"{cfg.data.width}x{cfg.data.height}",
            "backbone": cfg.model.backbone, "batch_pairs": B, "rows": rows}


def markdown(sc: dict) -> list[str]:
    """The Markdown section of a scaling_study result."""
    lines: list[str] = []
    lines += ["", f"## how cost grows with the number of frames (synthetic, rendered at {sc['render']}, cached at "
              f"{sc['resolution']}; ours, {sc['backbone']}, {2 * sc['batch_pairs']} images per step)", "",
              f"Render: {sc['render_s']:.0f} s for {sc['train_sequences']} training sequences of "
              f"{sc['frames_per_sequence']} frames (+1 test sequence).", "",
              "| frames | cache build (s) | cache (MB) | loader-only epoch (s) | training epoch (s) | "
              "measured steps / epoch steps |",
              "|---:|---:|---:|---:|---:|---|"]
    for r in sc["rows"]:
        lines.append(f"| {r['frames']} | {r['cache_build_s']:.1f} | {r['cache_mb']:.1f} | "
                     f"{r['loader_epoch_s']:.1f} | "
                     f"{r['epoch_s']:.1f}{' (extrapolated)' if r['epoch_extrapolated'] else ''} | "
                     f"{r['measured_steps']} / {r['steps_per_epoch']} |")
    return lines
