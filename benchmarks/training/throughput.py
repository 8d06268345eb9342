"""Training throughput (issue 6, "Training"): images/s of one full L_D + L_P + L_S training step (data loading,
forward, loss, backward, Adam step) for every variant of benchmarks.training.loops, same model, same data, same
run; the ablations (cumulative, leave-one-out), loader-only vs step throughput, and the share of L_P + L_S.

Timing: after a warm-up round, every round runs one block of steps of each variant, interleaved (so slow drifts
of the shared machine's load hit all variants alike); a block starts a fresh DataLoader iterator over the next
batches of one fixed, seeded sample order that every variant follows (same data), and its wall time includes
that start. Reported: medians over the timed steps; ratios of medians from the same run.
"""

from __future__ import annotations

import dataclasses
import math
import time

import torch
from torch.utils.data import DataLoader, Dataset

from benchmarks.common import load_average
from benchmarks.training.loops import (
    PresetData,
    Runner,
    SharedModel,
    Variant,
    fmt,
    loss_config,
    median,
    preset_variants,
    sample_order,
)
from photoloc.errors import ConfigError
from photoloc.losses import GeometryAwareLoss
from photoloc.train import TrainConfig


def loss_only_runner(cfg: TrainConfig, variant: Variant, batch: dict, device: torch.device):
    """Forward+backward of L_P + L_S alone (L_D off) as the variant computes them, on one batch, with predictions
    a few mm / tenths of a degree off the truth (as late in training); under the variant's autocast."""
    config = dataclasses.replace(loss_config(cfg, variant), lambda_d=0.0)
    loss = GeometryAwareLoss(config).to(device)
    batch = {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in batch.items()}
    gen = torch.Generator().manual_seed(1)
    preds0 = [(batch[k].cpu() + s * torch.randn(batch[k].shape, generator=gen)).to(device)
              for k, s in (("position_prev", 0.003), ("quaternion_prev", 0.002), ("position_cur", 0.003),
                           ("quaternion_cur", 0.002))]

    def run() -> float:
        t0 = time.perf_counter()
        preds = [p.clone().requires_grad_(True) for p in preds0]
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=variant.bf16):
            out = loss(*preds, batch)
        out["total"].backward()
        if device.type == "cuda":
            torch.cuda.synchronize()
        return time.perf_counter() - t0

    return run


def loader_only(dataset: Dataset, order: list[int], batch_size: int, batches: int, workers: int) -> float:
    """Frames/s of iterating `batches` batches (2 frames per pair) through a fresh DataLoader, start included."""
    loader = DataLoader(dataset, batch_size=batch_size, sampler=order[: batches * batch_size], drop_last=True,
                        num_workers=workers)
    t0 = time.perf_counter()
    frames = 0
    for batch in loader:
        frames += 2 * batch["image_prev"].shape[0]
    return frames / (time.perf_counter() - t0)


def bench_preset(preset: str, cfg: TrainConfig, data: PresetData, args, device: torch.device) -> dict:
    """Interleaved rounds of every variant; medians, ratios, ablations, loader-only and L_P + L_S share."""
    B = cfg.optim.batch_pairs
    variants, cumulative_steps, leave_steps = preset_variants(cfg.runtime.bf16)
    steps_per_epoch = len(data.ours) // B
    if steps_per_epoch == 0:
        raise ConfigError(f"{len(data.ours)} pairs make no batch of {B} pairs: lower optim.batch_pairs")
    # the block size follows the warm-up step time; draw enough samples for the longest possible run
    max_block = max(1, math.ceil(args.min_block_seconds / 0.05))
    max_rounds = args.warmup + max(args.repeats, args.max_repeats)
    order = sample_order(len(data.ours), (max_rounds * max_block + 2) * B, cfg.runtime.seed)
    positions = data.store.positions()
    shared = {cl: SharedModel(cfg, cl, device, steps_per_epoch, positions) for cl in (False, True)}
    runners = {name: Runner(v, cfg, data, shared[v.channels_last], list(order), args.workers, device)
               for name, v in variants.items()}
    first_batch = next(iter(DataLoader(data.ours, batch_size=B, sampler=order[:B])))
    loss_only = {"ours": loss_only_runner(cfg, variants["ours"], first_batch, device),
                 "peer": loss_only_runner(cfg, variants["peer"], first_batch, device)}

    steps: dict[str, dict[str, list[float]]] = {n: {"data_s": [], "compute_s": [], "wall_s": [], "cpu_s": []}
                                               for n in variants}
    loss_s: dict[str, list[float]] = {n: [] for n in loss_only}
    warm: dict[str, float] = {}
    block, rounds, r = 1, args.warmup + args.repeats, 0
    while r < rounds:
        timed = r >= args.warmup
        round_start = time.perf_counter()
        for name, runner in runners.items():
            res = runner.block(block if timed else 1)
            if timed:
                for key in ("data_s", "compute_s", "wall_s"):
                    steps[name][key].extend(res[key])
                steps[name]["cpu_s"].append(res["cpu_s"] / len(res["wall_s"]))
            else:
                warm[name] = res["wall_s"][0]
        for name, run_loss in loss_only.items():
            t = run_loss()
            if timed:
                loss_s[name].append(t)
        if r == args.warmup - 1:
            # a few steps per block where steps are short; more rounds (up to --max-repeats) where they are cheap,
            # to fill --timed-seconds: more interleaved rounds average the shared machine's load changes better
            block = min(max_block, max(1, math.ceil(args.min_block_seconds / min(warm.values()))))
            round_s = (time.perf_counter() - round_start) * block
            extra = int(args.timed_seconds // round_s) if round_s > 0 else 0
            rounds = args.warmup + max(args.repeats, min(args.max_repeats, extra))
        print(f"  {preset}: round {r + 1}/{rounds}{' (warm-up)' if not timed else ''} done, load {load_average()}",
              flush=True)
        r += 1

    images = 2 * B
    rows = {}
    for name, t in steps.items():
        wall, comp, dat = median(t["wall_s"]), median(t["compute_s"]), median(t["data_s"])
        rows[name] = {"images_per_s": images / wall, "step_s": wall, "compute_s": comp, "data_s": dat,
                      "data_share": median([d / w for d, w in zip(t["data_s"], t["wall_s"])]),
                      "compute_images_per_s": images / comp, "cpu_s_per_step": median(t["cpu_s"]),
                      "timed_steps": len(t["wall_s"])}
    ips = {n: r["images_per_s"] for n, r in rows.items()}
    cumulative, prev = [], "peer"
    for factor, name in cumulative_steps:
        cumulative.append({"factor": factor, "variant": name, "images_per_s": ips[name],
                           "gain": ips[name] / ips[prev], "vs_peer": ips[name] / ips["peer"]})
        prev = name
    leave_one_out = [{"factor": f, "variant": n, "images_per_s": ips[n], "ours_over_without": ips["ours"] / ips[n]}
                     for f, n in leave_steps]

    lb = args.loader_batches
    loader = {"batches": lb, "workers": args.workers}
    for key, variant in (("ours", variants["ours"]), ("peer", variants["peer"])):
        fps = [loader_only(data.dataset(variant), order, B, lb, args.workers) for _ in range(args.loader_repeats)]
        loader[f"{key}_frames_per_s"] = median(fps)
    loader["ours_step_compute_images_per_s"] = rows["ours"]["compute_images_per_s"]
    loader["ours_loader_over_step"] = loader["ours_frames_per_s"] / rows["ours"]["compute_images_per_s"]
    loader["peer_loader_over_step"] = loader["peer_frames_per_s"] / rows["peer"]["compute_images_per_s"]
    loader["ours_data_share_of_step"] = rows["ours"]["data_share"]
    loader["peer_data_share_of_step"] = rows["peer"]["data_share"]

    ours_s, ld_s = rows["ours"]["step_s"], rows["ours, L_D only"]["step_s"]
    geometry = {"difference_share": (ours_s - ld_s) / ours_s,
                "isolated_loss_s": median(loss_s["ours"]), "isolated_share": median(loss_s["ours"]) / ours_s,
                "peer_isolated_loss_s": median(loss_s["peer"]),
                "peer_isolated_share": median(loss_s["peer"]) / rows["peer"]["step_s"]}
    return {
        "preset": preset,
        "backbone": cfg.model.backbone, "bf16": cfg.runtime.bf16, "width": cfg.data.width, "height": cfg.data.height,
        "batch_pairs": B, "images_per_step": images, "pairs": len(data.ours), "steps_per_epoch": steps_per_epoch,
        "cache_open_s": data.open_seconds, "cache_path": str(data.store.cache_path),
        "block_steps": block, "timed_rounds": rounds - args.warmup, "warmup_step_s": warm,
        "variants": {n: dataclasses.asdict(v) for n, v in variants.items()},
        "rows": rows, "ours_over_peer": ips["ours"] / ips["peer"], "meets_2x": ips["ours"] / ips["peer"] >= 2.0,
        "cumulative": cumulative, "leave_one_out": leave_one_out, "loader": loader,
        "geometry_terms": geometry, "all_seconds": steps, "loss_only_seconds": loss_s,
    }


def markdown(p: dict) -> list[str]:
    """The Markdown section of one preset's result (bench_preset)."""
    lines: list[str] = []
    rows = p["rows"]
    lines += [
        "",
        f"## preset {p['preset']}: {p['backbone']}, {p['width']}x{p['height']}, {p['images_per_step']} images per "
        f"step ({p['pairs']} pairs, {p['steps_per_epoch']} steps per epoch; {p['timed_rounds']} timed rounds of "
        f"{p['block_steps']} step(s) per variant); ours: {'bf16 autocast' if p.get('bf16') else 'fp32'}",
        "",
        f"**ours / peer = {p['ours_over_peer']:.2f}x** (target >= 2x: {'met' if p['meets_2x'] else 'NOT met'})",
        "",
        "| variant | images/s | step (s) | of which data (s) | compute-only images/s | CPU s per step |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for name, r in rows.items():
        lines.append(f"| {name} | {fmt(r['images_per_s'], 2)} | {fmt(r['step_s'], 3)} | {fmt(r['data_s'], 3)} | "
                     f"{fmt(r['compute_images_per_s'], 2)} | {fmt(r['cpu_s_per_step'], 2)} |")
    lines += ["", "Ablation, cumulative (peer -> ours, one factor at a time):", "",
              "| + factor | images/s | gain | vs peer |", "|---|---:|---:|---:|",
              f"| (peer) | {fmt(rows['peer']['images_per_s'], 2)} | | 1.00x |"]
    for c in p["cumulative"]:
        lines.append(f"| {c['factor']} | {fmt(c['images_per_s'], 2)} | {c['gain']:.2f}x | {c['vs_peer']:.2f}x |")
    lines += ["", "Ablation, leave-one-out (ours without one factor):", "",
              "| - factor | images/s without it | ours / without |", "|---|---:|---:|"]
    for c in p["leave_one_out"]:
        lines.append(f"| {c['factor']} | {fmt(c['images_per_s'], 2)} | {c['ours_over_without']:.2f}x |")
    ld, g = p["loader"], p["geometry_terms"]
    lines += [
        "",
        f"Loader only ({ld['batches']} batches, workers {ld['workers']}): ours {fmt(ld['ours_frames_per_s'])} "
        f"frames/s, peer {fmt(ld['peer_frames_per_s'])} frames/s; ours' step computes "
        f"{fmt(ld['ours_step_compute_images_per_s'], 2)} images/s, so our loader delivers "
        f"{ld['ours_loader_over_step']:.1f}x what the step consumes (peer: {ld['peer_loader_over_step']:.1f}x); "
        f"share of the step spent waiting for data: ours {100 * ld['ours_data_share_of_step']:.1f} %, peer "
        f"{100 * ld['peer_data_share_of_step']:.1f} %.",
        "",
        f"L_P + L_S share of ours' step: {100 * g['difference_share']:.1f} % (ours vs ours with L_D only), "
        f"{100 * g['isolated_share']:.1f} % (their forward+backward alone, {1000 * g['isolated_loss_s']:.0f} ms); "
        f"peer's (kornia window 11 NCHW, fp32): {100 * g['peer_isolated_share']:.1f} % "
        f"({1000 * g['peer_isolated_loss_s']:.0f} ms)."
        + (" Target <= 10 %: " + ("met" if max(g["difference_share"], g["isolated_share"]) <= 0.10 else
                                  "NOT met by at least one estimate") if p["preset"] == "paper" else ""),
    ]
    return lines
