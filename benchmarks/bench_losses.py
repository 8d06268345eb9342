"""Cost of the geometry-aware terms: forward+backward of L_P + L_S for 6 pairs at 320x240, as a fraction of a
ResNet-50 training step on 12 images at 320x240 (issue 3 / issue 6 target: <= 10 %).

    .venv/bin/python -m benchmarks.bench_losses            # full: 7 repeats after 2 warm-ups
    .venv/bin/python -m benchmarks.bench_losses --quick    # 2 repeats after 1 warm-up (checks the script)
    .venv/bin/python -m benchmarks.bench_losses --threads 1 # one intra-op thread (steadier on a shared CPU)

Writes benchmarks/results/losses.json and .md (losses_quick.* with --quick). Everything is measured in one run,
interleaved (one of each per repeat), and reported as medians; each ratio is loss median / step median.

The step: torchvision ResNet-50 (random init) with the paper's head (2048-FC, ReLU, 3 + 4 outputs), Adam,
forward + a dummy L2 pose loss + backward + optimiser step on 12 images, for fp32 (NCHW), fp32 channels_last
and bf16 autocast channels_last. The loss: photoloc.losses.GeometryAwareLoss with L_D switched off, the
default mask (self-adaption reading "gt", which also reprojects with the ground-truth pose), gradients to
both predicted poses, for each SSIM variant (kornia window 7 = the default, kornia window 11 = the classic
window, the 3x3 box SSIM), and L_P alone. Under bf16 the loss is timed inside the autocast region (it runs in
float32 there: see GeometryAwareLoss). Pairs: consecutive real 7-Scenes frames when the sample is present
($PHOTOLOC_7SCENES_SAMPLE or ../shared/data/7scenes-sample), else a synthetic textured scene.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import numpy as np
import torch
import torchvision
from torch import nn

from benchmarks.common import REPO, default_root, record, run, write_results
from photoloc import geometry as G
from photoloc.losses import GeometryAwareLoss, LossConfig

LOSS_VARIANTS = {
    "L_P + L_S (kornia SSIM, window 7, default)": LossConfig(lambda_d=0, ssim="kornia", ssim_window=7),
    "L_P + L_S (kornia SSIM, window 11)": LossConfig(lambda_d=0, ssim="kornia", ssim_window=11),
    "L_P + L_S (3x3 box SSIM)": LossConfig(lambda_d=0, ssim="avgpool3"),
    "L_P alone": LossConfig(lambda_d=0, lambda_s=0),
}
STEP_MODES = ("fp32", "fp32 channels_last", "bf16 autocast channels_last")

# --- the pair batch -----------------------------------------------------------------------------------
def real_batch(root: Path, n_pairs: int, width: int, height: int) -> dict[str, torch.Tensor]:
    from photoloc.data.camera import load_calibration
    from photoloc.data.frames import FrameSettings
    from photoloc.data.sevenscenes import list_frames, load_frame

    records = list_frames(root, "redkitchen", "train")
    calibration = load_calibration(root / "redkitchen")
    settings = FrameSettings(width, height)
    step = max(1, (len(records) - 1) // n_pairs)
    items = []
    for i in range(0, len(records) - 1, step):
        a, b = records[i], records[i + 1]
        if a.sequence != b.sequence or a.color_path.read_bytes() == b.color_path.read_bytes():
            continue
        items.append((load_frame(a, calibration, settings), load_frame(b, calibration, settings)))
        if len(items) == n_pairs:
            break
    return to_batch([(p.image, p.depth, p.pose, c.image, c.pose, p.K) for p, c in items])


def synthetic_batch(n_pairs: int, width: int, height: int) -> dict[str, torch.Tensor]:
    """A slanted textured plane 1.5-3 m away; camera t moved ~7 mm and ~1.5 deg (the sample's motion)."""
    rng = np.random.default_rng(0)
    f = 525.0 * width / 640
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    depth = (1.5 + 1.5 * u / width).astype(np.float32)
    items = []
    for _ in range(n_pairs):
        img = (rng.random((height // 8, width // 8, 3)) * 255).astype(np.uint8)
        img = np.kron(img, np.ones((8, 8, 1), dtype=np.uint8))
        pose_cur = np.eye(4)
        pose_cur[:3, 3] = rng.normal(0, 0.004, 3)
        pose_cur[:3, :3] = G.quaternion_to_matrix(torch.tensor([1.0, *rng.normal(0, 0.007, 3)])).numpy()
        items.append((img, depth, np.eye(4), np.roll(img, 3, axis=1), pose_cur, K))
    return to_batch(items)


def to_batch(items) -> dict[str, torch.Tensor]:
    cols: dict[str, list[torch.Tensor]] = {}
    for img_p, depth_p, pose_p, img_c, pose_c, K in items:
        pp, pc = torch.from_numpy(np.array(pose_p)).float(), torch.from_numpy(np.array(pose_c)).float()
        xp, qp = G.matrix_to_pose(pp)
        xc, qc = G.matrix_to_pose(pc)
        item = dict(image_prev=torch.from_numpy(np.array(img_p)).permute(2, 0, 1).float() / 255,
                    image_cur=torch.from_numpy(np.array(img_c)).permute(2, 0, 1).float() / 255,
                    depth_prev=torch.from_numpy(np.array(depth_p, dtype=np.float32))[None],
                    pose_prev=pp, pose_cur=pc, position_prev=xp, position_cur=xc, quaternion_prev=qp,
                    quaternion_cur=qc, K=torch.from_numpy(np.array(K)).float())
        for k, val in item.items():
            cols.setdefault(k, []).append(val)
    return {k: torch.stack(val) for k, val in cols.items()}


# --- timed pieces -------------------------------------------------------------------------------------
class PoseNet(nn.Module):
    """ResNet-50 + the paper's head: global pool, 2048-FC + ReLU, then 3 (position) and 4 (quaternion)."""

    def __init__(self):
        super().__init__()
        self.backbone = torchvision.models.resnet50(weights=None)
        self.backbone.fc = nn.Sequential(nn.Linear(2048, 2048), nn.ReLU(inplace=True))
        self.position = nn.Linear(2048, 3)
        self.quaternion = nn.Linear(2048, 4)

    def forward(self, x):
        h = self.backbone(x)
        return self.position(h), self.quaternion(h)


def make_step(mode: str, n_images: int, width: int, height: int):
    torch.manual_seed(0)
    model = PoseNet()
    channels_last = "channels_last" in mode
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    images = torch.rand(n_images, 3, height, width)
    if channels_last:
        images = images.contiguous(memory_format=torch.channels_last)
    target_x, target_q = torch.randn(n_images, 3), torch.randn(n_images, 4)
    bf16 = mode.startswith("bf16")

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            x, q = model(images)
        loss = (x.float() - target_x).norm(dim=1).mean() + 3 * (q.float() - target_q).norm(dim=1).mean()
        loss.backward()
        opt.step()

    return step


def make_loss(config: LossConfig, batch: dict[str, torch.Tensor], bf16: bool):
    loss = GeometryAwareLoss(config)
    gen = torch.Generator().manual_seed(1)
    # predictions near the truth (a few mm / tenths of a degree off), as late in training
    xp0 = batch["position_prev"] + 0.003 * torch.randn(batch["position_prev"].shape, generator=gen)
    xc0 = batch["position_cur"] + 0.003 * torch.randn(batch["position_cur"].shape, generator=gen)
    qp0 = batch["quaternion_prev"] + 0.002 * torch.randn(batch["quaternion_prev"].shape, generator=gen)
    qc0 = batch["quaternion_cur"] + 0.002 * torch.randn(batch["quaternion_cur"].shape, generator=gen)
    info: dict[str, float] = {}

    def run() -> None:
        preds = [t.clone().requires_grad_(True) for t in (xp0, qp0, xc0, qc0)]
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = loss(*preds, batch)
        out["total"].backward()
        info["mask_fraction"] = out["mask_fraction"].item()

    return run, info


def timed(fn) -> tuple[float, float]:
    """(wall seconds, process CPU seconds) of one call."""
    wall, cpu = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - wall, time.process_time() - cpu


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="2 repeats, 1 warm-up: checks the script")
    parser.add_argument("--repeats", type=int, default=None, help="timed repeats (default 7, quick 2)")
    parser.add_argument("--warmup", type=int, default=None, help="untimed warm-up runs (default 2, quick 1)")
    parser.add_argument("--pairs", type=int, default=6)
    parser.add_argument("--images", type=int, default=12, help="images per training step")
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--root", type=Path, default=default_root())
    parser.add_argument("--synthetic", action="store_true", help="use the synthetic pairs even if the sample exists")
    parser.add_argument("--threads", type=int, default=None,
                        help="torch intra-op threads (default: torch's, = cores); 1 makes the ratio less sensitive "
                             "to other jobs on a shared machine")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = parser.parse_args(argv)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    repeats = args.repeats if args.repeats is not None else (2 if args.quick else 7)
    warmup = args.warmup if args.warmup is not None else (1 if args.quick else 2)

    use_real = not args.synthetic and (args.root / "redkitchen" / "TrainSplit.txt").is_file()
    batch = (real_batch(args.root, args.pairs, args.width, args.height) if use_real
             else synthetic_batch(args.pairs, args.width, args.height))
    data = f"real 7-Scenes redkitchen pairs ({args.root})" if use_real else "synthetic textured plane"
    print(f"{batch['image_prev'].shape[0]} pairs of {data} at {args.width}x{args.height}", flush=True)

    steps = {m: make_step(m, args.images, args.width, args.height) for m in STEP_MODES}
    losses = {(name, bf16): make_loss(cfg, batch, bf16)
              for name, cfg in LOSS_VARIANTS.items() for bf16 in (False, True)}
    times: dict[str, list[float]] = {}
    cpu_times: dict[str, list[float]] = {}
    for r in range(warmup + repeats):
        for m, step in steps.items():
            t, c = timed(step)
            if r >= warmup:
                times.setdefault(f"step/{m}", []).append(t)
                cpu_times.setdefault(f"step/{m}", []).append(c)
        for (name, bf16), (fn, _) in losses.items():
            t, c = timed(fn)
            if r >= warmup:
                key = f"loss/{name}/{'bf16' if bf16 else 'fp32'}"
                times.setdefault(key, []).append(t)
                cpu_times.setdefault(key, []).append(c)
        print(f"repeat {r + 1}/{warmup + repeats}{' (warm-up)' if r < warmup else ''} done", flush=True)

    med = {k: statistics.median(v) for k, v in times.items()}
    med_cpu = {k: statistics.median(v) for k, v in cpu_times.items()}
    rows = []
    for name in LOSS_VARIANTS:
        for mode in STEP_MODES:
            prec = "bf16" if mode.startswith("bf16") else "fp32"
            loss_s, step_s = med[f"loss/{name}/{prec}"], med[f"step/{mode}"]
            cpu_fraction = med_cpu[f"loss/{name}/{prec}"] / med_cpu[f"step/{mode}"]
            rows.append({"loss": name, "step": mode, "loss_ms": 1000 * loss_s, "step_ms": 1000 * step_s,
                         "fraction": loss_s / step_s, "cpu_time_fraction": cpu_fraction,
                         "meets_10_percent": loss_s / step_s <= 0.10})
    result = {
        "benchmark": "bench_losses",
        **record(__spec__.name, argv),
        "settings": {"pairs": int(batch["image_prev"].shape[0]), "images_per_step": args.images,
                     "width": args.width, "height": args.height, "repeats": repeats, "warmup": warmup,
                     "quick": args.quick, "data": data,
                     "mask_fraction": losses[(next(iter(LOSS_VARIANTS)), False)][1].get("mask_fraction")},
        "median_seconds": med,
        "median_cpu_seconds": med_cpu,
        "all_seconds": times,
        "all_cpu_seconds": cpu_times,
        "rows": rows,
    }
    lines = [
        "# bench_losses: L_P + L_S forward+backward (6 pairs) vs a ResNet-50 training step (12 images)",
        "",
        f"- data: {data}, {args.width}x{args.height}; medians of {repeats} interleaved repeats after {warmup} "
        f"warm-up(s){'; QUICK run: numbers mean little' if args.quick else ''}",
        "",
        "| loss | step | loss (ms) | step (ms) | loss / step | <= 10 % | same, CPU time |",
        "|---|---|---:|---:|---:|:---:|---:|",
    ]
    for row in rows:
        lines.append(f"| {row['loss']} | {row['step']} | {row['loss_ms']:.0f} | {row['step_ms']:.0f} | "
                     f"{100 * row['fraction']:.1f} % | {'yes' if row['meets_10_percent'] else 'no'} | "
                     f"{100 * row['cpu_time_fraction']:.1f} % |")
    lines += ["", "Wall-clock medians decide the target; the CPU-time ratio (process CPU seconds, all threads) is "
              "shown because wall time on a shared machine also counts waiting for other jobs."]
    write_results(args.out, "losses_quick" if args.quick else "losses", result, "\n".join(lines))
    return 0


if __name__ == "__main__":
    run(main)
