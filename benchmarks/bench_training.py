"""Training throughput (issue 6, "Training"): images/s of one full L_D + L_P + L_S training step (forward, loss,
backward, Adam step, data loading included) for our training loop vs the loop our peers ship, same model, same
data, same run; plus an ablation of each speed-up, loader-only vs step throughput, the share of L_P + L_S, peak
memory, and how the cost grows with the number of frames.

    .venv/bin/python benchmarks/bench_training.py                  # full (~12-15 min on the 2-core machine)
    .venv/bin/python benchmarks/bench_training.py --quick          # checks the script (numbers mean little)
    .venv/bin/python benchmarks/bench_training.py --accuracy       # bf16 on/off: two cpu-preset trainings (long)
    .venv/bin/python benchmarks/bench_training.py --ssim-accuracy  # kornia window 7 vs avgpool3 (long)

Throughput variants (photoloc.train.TrainStep + make_optimizer + PolynomialLR, the step `train()` runs):
- "peer": what peers ship: every sample decodes the 640x480 colour image and the 16-bit depth PNG with PIL and
  resizes them (no cache; depth NOT registered to the colour camera, as in the usual public loaders; with
  --peer-register it is, using photoloc.data.depth.register_depth), fp32, NCHW, kornia.metrics.ssim window 11
  called on NCHW tensors as usual; the same torch DataLoader settings (--workers) as ours.
- "ours": the frame cache (photoloc.data.cache.FrameStore, memory-mapped uint8/uint16) through
  photoloc.data.pairs.PairDataset, channels_last, the loss's default SSIM (kornia window 7, which
  photoloc.losses.ssim_kornia runs channels-last), and bf16 autocast as the preset says: the cpu preset runs fp32
  (bf16 is slower for EfficientNet-Lite0, shown as "ours + bf16"), the paper preset is measured with
  runtime.bf16=true (its default is fp32, as in the paper).
- cumulative steps peer -> +cache -> +channels_last (-> +bf16) -> +our SSIM (= ours), and leave-one-out variants
  (ours without each factor), and "ours, L_D only" (L_P = L_S = 0) for the share of the geometry-aware terms.
Presets: "paper" (ResNet-50, 320x240, 6 pairs = 12 images) and "cpu" (photoloc.train.PRESETS["cpu"]: its
backbone, resolution and batch). Weights: random init (model.pretrained=none; speed does not depend on them).

Timing: after a warm-up round, every round runs one block of steps of each variant, interleaved (so slow drifts
of the shared machine's load hit all variants alike); a block starts a fresh DataLoader iterator over the next
batches of one fixed, seeded sample order that every variant follows (same data), and its wall time includes
that start. Reported: medians over the timed steps; ratios of medians from the same run.

Writes benchmarks/results/training.{json,md} (training_quick.* with --quick), and with --accuracy /
--ssim-accuracy training_bf16_accuracy.* / training_ssim_accuracy.*. Data: the real 7-Scenes sample
($PHOTOLOC_7SCENES_SAMPLE or ../shared/data/7scenes-sample, scene redkitchen), else a synthetic scene rendered
with photoloc.data.synth.write_scene (said so in the output).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import kornia
import numpy as np
import torch
import torchvision
from PIL import Image
from scipy.spatial.transform import Rotation
from torch.utils.data import DataLoader, Dataset

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import default_root, git_commit, load_average, machine, read_log, run, write_results  # noqa: E402

import photoloc.losses as losses_module  # noqa: E402
from photoloc.data.cache import FrameStore  # noqa: E402
from photoloc.data.camera import Calibration, load_calibration  # noqa: E402
from photoloc.data.depth import register_depth  # noqa: E402
from photoloc.data.pairs import PairDataset  # noqa: E402
from photoloc.data.sevenscenes import FrameRecord, FrameSettings, list_frames, registers_depth  # noqa: E402
from photoloc.data.synth import SynthConfig, write_scene  # noqa: E402
from photoloc.errors import ConfigError  # noqa: E402
from photoloc.losses import GeometryAwareLoss  # noqa: E402
from photoloc.models import PoseRegressor  # noqa: E402
from photoloc.train import TrainConfig, TrainStep, make_optimizer, resolve_config, train  # noqa: E402

RESULTS = REPO / "benchmarks" / "results"
#: the synthetic stand-in for the real sample where it is absent (GPU scripts): 640x480, 600 train / 200 test frames
SYNTH_LIKE_SAMPLE = SynthConfig(width=640, height=480, sequences=4, frames=200)


# --- machine and data --------------------------------------------------------------------------------------
def find_data(root: Path, scene: str, synthetic: bool, tmp: Path, synth: SynthConfig | None = None,
              quiet: bool = False) -> tuple[Path, str, str]:
    """(root, scene, label): the 7-Scenes-layout scene ROOT/scene when present (and not `synthetic`), else a
    synthetic scene written into `tmp` with `synth` (default: 640x480, 3 sequences x 60 frames, 2 train)."""
    if not synthetic and (root / scene / "TrainSplit.txt").is_file():
        kind = "synthetic (photoloc synth)" if (root / scene / "synth.json").is_file() else "real"
        return root, scene, f"{kind} 7-Scenes-layout scene {scene} ({(root / scene).absolute()})"
    synth = synth or SynthConfig(sequences=3, frames=60)
    if not quiet:
        why = "--synthetic" if synthetic else f"no {root / scene / 'TrainSplit.txt'}"
        print(f"{why}: rendering a synthetic scene {synth.width}x{synth.height}, {synth.sequences} x {synth.frames} "
              "frames", flush=True)
    write_scene(tmp, "synthroom", synth, seed=0, overwrite=True)
    return tmp, "synthroom", (f"synthetic scene (photoloc.data.synth.write_scene, {synth.width}x{synth.height}, "
                              f"{synth.sequences} sequences x {synth.frames} frames, seed 0)")


# --- the peers' loader ---------------------------------------------------------------------------------------
class PeerPairs(Dataset):
    """The (t-1, t) pairs of a PairDataset, loaded the way public pose-regression training loops do it: every
    sample opens the full-size colour image and 16-bit depth PNG with PIL, resizes them (colour bilinear, depth
    nearest), reads the pose text file and converts with numpy/scipy; nothing is cached.

    Same sample dict as photoloc.data.pairs.PairDataset (docs/architecture.md). `register=False` (default) uses
    the depth and the pose as stored with the colour intrinsics, the naive pipeline most peers ship (depth
    misaligned by 10-20 px on 7-Scenes); `register=True` re-projects the depth into the colour camera first with
    photoloc.data.depth.register_depth and uses the colour camera's pose.
    """

    def __init__(self, records: list[FrameRecord], pairs: list[tuple[int, int]], calibration: Calibration,
                 width: int, height: int, register: bool = False):
        self.records, self.pairs, self.calibration = records, list(pairs), calibration
        self.width, self.height = width, height
        self.register = registers_depth(calibration, FrameSettings(width, height, register_depth=register))
        self.K = torch.from_numpy(calibration.color.scaled(width, height).matrix().astype(np.float32))

    def __len__(self) -> int:
        return len(self.pairs)

    def _frame(self, i: int, with_depth: bool) -> dict[str, torch.Tensor]:
        rec = self.records[i]
        size = (self.width, self.height)
        with Image.open(rec.color_path) as im:
            image = torchvision.transforms.functional.to_tensor(im.convert("RGB").resize(size, Image.BILINEAR))
        pose = np.loadtxt(rec.pose_path)
        out = {"image": image}
        if with_depth:
            with Image.open(rec.depth_path) as im:
                depth = np.asarray(im, dtype=np.float32) / 1000.0
            depth[depth >= 65.535] = 0.0
            if self.register:
                depth = register_depth(depth, self.calibration)
            out["depth"] = torch.from_numpy(np.array(Image.fromarray(depth).resize(size, Image.NEAREST)))[None]
        if self.register:
            pose = pose @ np.linalg.inv(self.calibration.depth_to_color)
        quaternion = Rotation.from_matrix(pose[:3, :3]).as_quat(canonical=True, scalar_first=True)
        out.update(pose=torch.from_numpy(pose.astype(np.float32)),
                   position=torch.from_numpy(pose[:3, 3].astype(np.float32)),
                   quaternion=torch.from_numpy(quaternion.astype(np.float32)), index=torch.tensor(i))
        return out

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        i_prev, i_cur = self.pairs[k]
        prev, cur = self._frame(i_prev, True), self._frame(i_cur, False)
        sample = {f"{key}_prev": value for key, value in prev.items()}
        sample.update({f"{key}_cur": value for key, value in cur.items()})
        sample["K"] = self.K
        return sample


@contextlib.contextmanager
def peer_ssim():
    """Route photoloc.losses' SSIM through kornia.metrics.ssim called on the tensors as they come (NCHW), as peers
    call it, instead of photoloc.losses.ssim_kornia's channels-last call; the rest of the loss is unchanged."""
    original = losses_module.ssim_kornia
    losses_module.ssim_kornia = lambda x, y, window=7: kornia.metrics.ssim(x, y, window, max_val=1.0)
    try:
        yield
    finally:
        losses_module.ssim_kornia = original


# --- variants -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Variant:
    """One training loop: cache (ours) or PIL decode every step (peers'), channels_last, bf16 autocast, our SSIM
    (the loss config's: kornia window 7, channels-last) or the peers' (kornia window 11 on NCHW), and whether
    L_P + L_S are on."""

    cache: bool
    channels_last: bool
    bf16: bool
    our_ssim: bool
    geometry: bool = True


VARIANTS: dict[str, Variant] = {
    "peer": Variant(cache=False, channels_last=False, bf16=False, our_ssim=False),
    "peer + cache": Variant(cache=True, channels_last=False, bf16=False, our_ssim=False),
    "peer + cache + channels_last": Variant(cache=True, channels_last=True, bf16=False, our_ssim=False),
    "peer + cache + channels_last + bf16": Variant(cache=True, channels_last=True, bf16=True, our_ssim=False),
    "ours": Variant(cache=True, channels_last=True, bf16=True, our_ssim=True),
    "ours - cache": Variant(cache=False, channels_last=True, bf16=True, our_ssim=True),
    "ours - channels_last": Variant(cache=True, channels_last=False, bf16=True, our_ssim=True),
    "ours - bf16": Variant(cache=True, channels_last=True, bf16=False, our_ssim=True),
    "ours, L_D only": Variant(cache=True, channels_last=True, bf16=True, our_ssim=True, geometry=False),
}
#: (factor added, variant after adding it), from "peer" to "ours"
CUMULATIVE = [("frame cache", "peer + cache"), ("channels_last", "peer + cache + channels_last"),
              ("bf16 autocast", "peer + cache + channels_last + bf16"),
              ("our SSIM (kornia window 7, channels-last) vs kornia window 11 NCHW", "ours")]
#: (factor removed from ours, variant without it)
LEAVE_ONE_OUT = [("frame cache", "ours - cache"), ("channels_last", "ours - channels_last"),
                 ("bf16 autocast", "ours - bf16"),
                 ("our SSIM (kornia window 7, channels-last) vs kornia window 11 NCHW",
                  "peer + cache + channels_last + bf16")]


#: bf16 autocast in "ours" follows the preset's runtime.bf16; the paper preset (fp32 by default, as trained in the
#: paper) is measured as `--preset paper runtime.bf16=true`, the setting this machine's users should run with.
BENCH_PRESET_SETS = {"paper": ["runtime.bf16=true"]}


def preset_variants(bf16: bool) -> tuple[dict[str, Variant], list[tuple[str, str]], list[tuple[str, str]]]:
    """(variants, cumulative, leave-one-out) for a preset whose "ours" runs with bf16 autocast on or off. Off
    (EfficientNet-Lite0: bf16 is slower there): every "ours" variant is fp32, the bf16 steps of the ablations
    are left out and "ours + bf16" shows what bf16 would give."""
    if bf16:
        return VARIANTS, CUMULATIVE, LEAVE_ONE_OUT
    variants = {name: (dataclasses.replace(v, bf16=False) if name.startswith("ours") else v)
                for name, v in VARIANTS.items()
                if name not in ("peer + cache + channels_last + bf16", "ours - bf16")}
    variants["ours + bf16"] = VARIANTS["ours"]
    cumulative = [(f, n) for f, n in CUMULATIVE if f != "bf16 autocast"]
    leave_one_out = [("frame cache", "ours - cache"), ("channels_last", "ours - channels_last"),
                     (LEAVE_ONE_OUT[-1][0], "peer + cache + channels_last"), ("(adding) bf16 autocast", "ours + bf16")]
    return variants, cumulative, leave_one_out


def loss_config(cfg: TrainConfig, variant: Variant):
    """The variant's LossConfig: the preset's, with kornia window 11 for the peers' SSIM, L_P = L_S = 0 off."""
    loss = cfg.loss
    if not variant.our_ssim:
        loss = dataclasses.replace(loss, ssim="kornia", ssim_window=11)
    if not variant.geometry:
        loss = dataclasses.replace(loss, lambda_p=0.0, lambda_s=0.0)
    return loss


def preset_config(preset: str, root: Path, scene: str, sets: list[str], pretrained: str = "none") -> TrainConfig:
    """resolve_config(preset) on ROOT/scene with random init (speed does not depend on the weights) <- --set."""
    return resolve_config(preset, overrides=[f"data.root={root}", f"data.scene={scene}",
                                             f"model.pretrained={pretrained}", *BENCH_PRESET_SETS.get(preset, []),
                                             *sets])


@dataclass
class PresetData:
    """One preset's training data: the cached store, our PairDataset and the peers' loader over the same pairs."""

    store: FrameStore
    ours: PairDataset
    peer: PeerPairs
    open_seconds: float  #: FrameStore.open with the cache (includes building it if absent)

    def dataset(self, variant: Variant) -> Dataset:
        return self.ours if variant.cache else self.peer


def preset_data(cfg: TrainConfig, cache_dir: Path | None, peer_register: bool) -> PresetData:
    t0 = time.perf_counter()
    settings = FrameSettings(cfg.data.width, cfg.data.height, register_depth=cfg.data.register_depth)
    store = FrameStore.open(cfg.data.root, cfg.data.scene, cfg.data.train_split, settings, cache_dir=cache_dir,
                            use_cache=True, progress=False)
    opened = time.perf_counter() - t0
    ours = PairDataset(store, gap=cfg.data.gap, depth_fraction=cfg.data.depth_fraction,
                       both_depths=cfg.loss.bidirectional, seed=cfg.runtime.seed)
    peer = PeerPairs(store.records, ours.pairs, store.calibration, cfg.data.width, cfg.data.height, peer_register)
    return PresetData(store, ours, peer, opened)


def sample_order(n_pairs: int, n_needed: int, seed: int) -> list[int]:
    """Concatenated seeded shuffles of range(n_pairs) ("epochs"), at least n_needed long."""
    rng = np.random.default_rng(seed)
    order: list[int] = []
    while len(order) < n_needed:
        order.extend(rng.permutation(n_pairs).tolist())
    return order


class SharedModel:
    """A PoseRegressor of the preset (seeded init), its Adam (make_optimizer) and poly-decay schedule; shared by the
    variants that use the same memory format (speed does not depend on the weights' values)."""

    def __init__(self, cfg: TrainConfig, channels_last: bool, device: torch.device, steps_per_epoch: int,
                 positions: np.ndarray | None = None):
        torch.manual_seed(cfg.runtime.seed)
        self.model = PoseRegressor(backbone=cfg.model.backbone, pretrained=cfg.model.pretrained)
        if cfg.model.center_positions and positions is not None:
            self.model.set_position_prior(positions)
        self.model.to(device)
        if channels_last:
            self.model.to(memory_format=torch.channels_last)
        self.optimizer = make_optimizer(self.model, GeometryAwareLoss(cfg.loss), cfg.optim)
        self.scheduler = torch.optim.lr_scheduler.PolynomialLR(
            self.optimizer, total_iters=max(1, steps_per_epoch * cfg.optim.epochs), power=cfg.optim.poly_power)


class Runner:
    """One variant of one preset: its loader and TrainStep over the shared model; `block(n)` runs n steps."""

    def __init__(self, variant: Variant, cfg: TrainConfig, data: PresetData, shared: SharedModel, order: list[int],
                 workers: int, device: torch.device):
        self.variant, self.cfg, self.shared, self.order = variant, cfg, shared, order
        self.dataset = data.dataset(variant)
        self.loss = GeometryAwareLoss(loss_config(cfg, variant)).to(device)
        self.step = TrainStep(shared.model, self.loss, variant.bf16, variant.channels_last)
        self.workers, self.device, self.cursor = workers, device, 0
        self.B = cfg.optim.batch_pairs

    def context(self):
        """Where the variant's steps must run: inside peer_ssim() for the peers' SSIM."""
        return contextlib.nullcontext() if self.variant.our_ssim else peer_ssim()

    def train_step(self, batch: dict) -> torch.Tensor:
        """One optimiser step on a batch already on the device, as photoloc.train.train does it (inside
        `context()`); returns the total loss (detached)."""
        terms = self.step(batch)
        total = terms["total"]
        if not torch.isfinite(total):
            raise FloatingPointError(f"non-finite loss: {float(total)}")
        opt = self.shared.optimizer
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        self.shared.scheduler.step()
        return total.detach()

    def block(self, n_steps: int) -> dict:
        """n steps from a fresh DataLoader iterator: per-step data / compute / wall seconds, block CPU seconds."""
        B = self.B
        if self.cursor + n_steps * B > len(self.order):
            raise ConfigError("sample order exhausted (internal: too few samples drawn)")
        indices = self.order[self.cursor: self.cursor + n_steps * B]
        self.cursor += n_steps * B
        loader = DataLoader(self.dataset, batch_size=B, sampler=indices, drop_last=True, num_workers=self.workers,
                            pin_memory=self.device.type == "cuda")
        data_s, compute_s, wall_s = [], [], []
        cpu0 = time.process_time()
        with self.context():
            t_prev = time.perf_counter()
            iterator = iter(loader)
            for _ in range(n_steps):
                batch = next(iterator)
                batch = {k: (v.to(self.device, non_blocking=True) if torch.is_tensor(v) else v)
                         for k, v in batch.items()}
                t_data = time.perf_counter()
                self.train_step(batch)
                if self.device.type == "cuda":
                    torch.cuda.synchronize()
                t_end = time.perf_counter()
                data_s.append(t_data - t_prev)
                compute_s.append(t_end - t_data)
                wall_s.append(t_end - t_prev)
                t_prev = t_end
            del iterator
        return {"data_s": data_s, "compute_s": compute_s, "wall_s": wall_s, "cpu_s": time.process_time() - cpu0}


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
        ctx = contextlib.nullcontext() if variant.our_ssim else peer_ssim()
        with ctx, torch.autocast(device.type, dtype=torch.bfloat16, enabled=variant.bf16):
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


# --- the throughput benchmark ----------------------------------------------------------------------------------
def median(values: list[float]) -> float:
    return float(statistics.median(values)) if values else float("nan")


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


# --- peak memory (RSS) of a step, in a fresh process ---------------------------------------------------------
def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return -1


def memory_child(spec: dict) -> dict:
    """Build one variant of one preset, run `steps` steps, report RSS before the first step and the peak (MB)."""
    if spec.get("threads"):
        torch.set_num_threads(spec["threads"])
    cfg = preset_config(spec["preset"], Path(spec["root"]), spec["scene"], spec["set"])
    variant = preset_variants(cfg.runtime.bf16)[0][spec["variant"]]
    data = preset_data(cfg, Path(spec["cache_dir"]) if spec.get("cache_dir") else None, spec["peer_register"])
    B = cfg.optim.batch_pairs
    order = sample_order(len(data.ours), (spec["steps"] + 1) * B, cfg.runtime.seed)
    shared = SharedModel(cfg, variant.channels_last, torch.device("cpu"), len(data.ours) // B)
    runner = Runner(variant, cfg, data, shared, order, spec["workers"], torch.device("cpu"))
    before = _status_kb("VmRSS")
    res = runner.block(spec["steps"])
    # VmHWM, not getrusage's ru_maxrss: that one survives execve, so it would report the parent's peak
    peak = _status_kb("VmHWM")
    return {"rss_before_first_step_mb": before / 1024, "peak_rss_mb": peak / 1024,
            "step_increase_mb": (peak - before) / 1024, "steps": spec["steps"], "step_s": res["wall_s"]}


def measure_memory(preset: str, variant: str, args, root: Path, scene: str) -> dict:
    spec = {"preset": preset, "variant": variant, "root": str(root), "scene": scene, "set": args.set,
            "workers": args.workers, "threads": args.threads, "peer_register": args.peer_register,
            "cache_dir": str(args.cache_dir) if args.cache_dir else None, "steps": 2}
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--memory-child", json.dumps(spec)],
                          capture_output=True, text=True, timeout=1800)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("MEMORY ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"memory child failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return {"preset": preset, "variant": variant, **json.loads(lines[-1][len("MEMORY "):])}


# --- how cost grows with the number of frames ------------------------------------------------------------------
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


# --- Markdown ----------------------------------------------------------------------------------------------------
def _fmt(x: float, digits: int = 1) -> str:
    return f"{x:.{digits}f}" if isinstance(x, (int, float)) and math.isfinite(x) else "n/a"


def markdown(result: dict) -> str:
    m = result["machine"]
    s = result["settings"]
    lines = [
        "# bench_training: training throughput, ours vs the peers' loop",
        "",
        f"- command: `{result['command']}`",
        f"- machine: {m['cpu']}, {m['cores']} cores, torch {m['torch']} ({m['torch_threads']} threads), "
        f"load average at start {m['load_average_at_start']}, at end {result['load_average_at_end']}",
        f"- data: {s['data']}; DataLoader workers {s['workers']}; peer depth registration: "
        f"{'on' if s['peer_register'] else 'off (as stored, colour intrinsics)'}; weights: random init",
        f"- medians of >= {s['repeats']} interleaved rounds (per preset below) after {s['warmup']} warm-up round(s); "
        f"git {result.get('git_commit')}; took "
        f"{result['seconds'] / 60:.1f} min{'; QUICK run: numbers mean little' if s['quick'] else ''}",
    ]
    for p in result["presets"]:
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
            lines.append(f"| {name} | {_fmt(r['images_per_s'], 2)} | {_fmt(r['step_s'], 3)} | {_fmt(r['data_s'], 3)} | "
                         f"{_fmt(r['compute_images_per_s'], 2)} | {_fmt(r['cpu_s_per_step'], 2)} |")
        lines += ["", "Ablation, cumulative (peer -> ours, one factor at a time):", "",
                  "| + factor | images/s | gain | vs peer |", "|---|---:|---:|---:|",
                  f"| (peer) | {_fmt(rows['peer']['images_per_s'], 2)} | | 1.00x |"]
        for c in p["cumulative"]:
            lines.append(f"| {c['factor']} | {_fmt(c['images_per_s'], 2)} | {c['gain']:.2f}x | {c['vs_peer']:.2f}x |")
        lines += ["", "Ablation, leave-one-out (ours without one factor):", "",
                  "| - factor | images/s without it | ours / without |", "|---|---:|---:|"]
        for c in p["leave_one_out"]:
            lines.append(f"| {c['factor']} | {_fmt(c['images_per_s'], 2)} | {c['ours_over_without']:.2f}x |")
        ld, g = p["loader"], p["geometry_terms"]
        lines += [
            "",
            f"Loader only ({ld['batches']} batches, workers {ld['workers']}): ours {_fmt(ld['ours_frames_per_s'])} "
            f"frames/s, peer {_fmt(ld['peer_frames_per_s'])} frames/s; ours' step computes "
            f"{_fmt(ld['ours_step_compute_images_per_s'], 2)} images/s, so our loader delivers "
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
    if result.get("memory"):
        lines += ["", "## peak memory (RSS) of a step, fresh process per variant", "",
                  "| preset | variant | RSS before the first step (MB) | peak RSS (MB) | step increase (MB) |",
                  "|---|---|---:|---:|---:|"]
        for r in result["memory"]:
            lines.append(f"| {r['preset']} | {r['variant']} | {r['rss_before_first_step_mb']:.0f} | "
                         f"{r['peak_rss_mb']:.0f} | {r['step_increase_mb']:.0f} |")
    sc = result.get("scaling")
    if sc:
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
    lines += ["", "images/s counts the images through the network (2 per pair) per wall-clock second of the whole "
              "step, data loading included. A block's wall time includes starting its DataLoader iterator."]
    return "\n".join(lines) + "\n"


# --- accuracy modes ----------------------------------------------------------------------------------------------
ACCURACY_MODES = {
    "bf16": [("bf16 autocast on", ["runtime.bf16=true"]), ("bf16 autocast off (fp32)", ["runtime.bf16=false"])],
    "ssim": [("kornia SSIM window 7", ["loss.ssim=kornia", "loss.ssim_window=7"]),
             ("3x3 box SSIM (avgpool3)", ["loss.ssim=avgpool3"])],
}


def _val_history(run: Path) -> list[dict]:
    return [{k: float(v) for k, v in row.items()} for row in read_log(run, "val.csv")]


def _median_images_per_s(run: Path) -> float:
    values = [float(row["images_per_s"]) for row in read_log(run, "log.csv")]
    return median(values[1:] or values) if values else float("nan")


def accuracy(args, kind: str, root: Path, scene: str, label: str, runs_dir: Path) -> dict:
    """Train the cpu preset once per setting of `kind` and seed, same seed and everything else; test errors."""
    results = []
    for seed in args.seeds:
        for name, extra in ACCURACY_MODES[kind]:
            cfg = resolve_config("cpu", overrides=[f"data.root={root}", f"data.scene={scene}", f"runtime.seed={seed}",
                                                   "runtime.progress=false", *args.set, *extra])
            if args.threads:
                cfg.runtime.threads = args.threads
            out = runs_dir / f"{kind}-{'-'.join(extra).replace('=', '_').replace('.', '_')}-seed{seed}"
            print(f"training cpu preset, {name}, seed {seed} -> {out}", flush=True)
            t0 = time.perf_counter()
            metrics = train(cfg, out)
            results.append({"setting": name, "overrides": extra, "seed": seed, "seconds": time.perf_counter() - t0,
                            "median_translation_m": metrics["median_translation_m"],
                            "median_rotation_deg": metrics["median_rotation_deg"],
                            "mean_translation_m": metrics["mean_translation_m"],
                            "mean_rotation_deg": metrics["mean_rotation_deg"], "recall": metrics["recall"],
                            "median_images_per_s": _median_images_per_s(out), "val_history": _val_history(out),
                            "config": {"epochs": cfg.optim.epochs, "backbone": cfg.model.backbone,
                                       "pretrained": cfg.model.pretrained, "bf16": cfg.runtime.bf16,
                                       "channels_last": cfg.runtime.channels_last, "ssim": cfg.loss.ssim,
                                       "ssim_window": cfg.loss.ssim_window, "size": [cfg.data.width, cfg.data.height],
                                       "val_split": cfg.data.val_split}})
    names = [n for n, _ in ACCURACY_MODES[kind]]
    diffs = []
    for seed in args.seeds:
        a, b = (next(r for r in results if r["seed"] == seed and r["setting"] == n) for n in names)
        diffs.append({"seed": seed, "delta_median_translation_mm": 1000 * (a["median_translation_m"]
                                                                         - b["median_translation_m"]),
                      "delta_median_rotation_deg": a["median_rotation_deg"] - b["median_rotation_deg"]})
    return {"kind": kind, "data": label, "runs_dir": str(runs_dir), "seeds": args.seeds, "runs": results,
            "differences_of": f"{names[0]} - {names[1]}", "differences": diffs}


def accuracy_markdown(result: dict) -> str:
    a = result["accuracy"]
    title = {"bf16": "bf16 autocast on vs off", "ssim": "SSIM: kornia window 7 vs 3x3 box (avgpool3)"}[a["kind"]]
    lines = [f"# bench_training --{'accuracy' if a['kind'] == 'bf16' else 'ssim-accuracy'}: {title}, cpu preset, "
             "same seed", "",
             f"- command: `{result['command']}`",
             f"- machine: {result['machine']['cpu']}, {result['machine']['cores']} cores, torch "
             f"{result['machine']['torch']}, load average at start {result['machine']['load_average_at_start']}",
             f"- data: {a['data']}; test errors on the val split after the full schedule; took "
             f"{result['seconds'] / 60:.1f} min", "",
             "| setting | seed | median m | median deg | mean m | mean deg | train min | images/s |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in a["runs"]:
        lines.append(f"| {r['setting']} | {r['seed']} | {r['median_translation_m']:.3f} | "
                     f"{r['median_rotation_deg']:.2f} | "
                     f"{r['mean_translation_m']:.3f} | {r['mean_rotation_deg']:.2f} | {r['seconds'] / 60:.1f} | "
                     f"{_fmt(r['median_images_per_s'], 1)} |")
    lines += ["", f"Differences ({a['differences_of']}, same seed):", ""]
    for d in a["differences"]:
        lines.append(f"- seed {d['seed']}: median translation {d['delta_median_translation_mm']:+.1f} mm, median "
                     f"rotation {d['delta_median_rotation_deg']:+.2f} deg")
    if len(a["seeds"]) == 1:
        lines += ["", "One seed: no spread is measured, so a difference here is one draw, not an effect."]
    return "\n".join(lines) + "\n"


# --- main ----------------------------------------------------------------------------------------------------------
def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, got {text!r}") from None
    return w, h


def _ints(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def parse_args(argv: list[str] | None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="1 warm-up + 1 timed round, few batches, tiny scaling sizes")
    p.add_argument("--accuracy", action="store_true", help="train the cpu preset with bf16 on and off (same seed)")
    p.add_argument("--ssim-accuracy", action="store_true", help="train the cpu preset with kornia-7 and avgpool3 SSIM")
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
    p.add_argument("--scaling-frames", type=_ints, default=None, help="training frames (default 200,800,3200; quick "
                   "20,40)")
    p.add_argument("--scaling-render", type=_size, default=(320, 240), help="render size of the scaling scene")
    p.add_argument("--scaling-preset", default="cpu")
    p.add_argument("--epoch-steps", type=int, default=None,
                   help="training steps measured per scaling size, the epoch extrapolated when capped (0 = whole "
                        "epochs; default 20, quick 2)")
    p.add_argument("--seeds", type=_ints, default=[0], help="accuracy modes: seeds (default 0)")
    p.add_argument("--runs-dir", type=Path, default=None, help="accuracy modes: keep the run folders here "
                   "(default: a temporary folder, deleted)")
    p.add_argument("--cache-dir", type=Path, default=None, help="frame cache dir (default photoloc's)")
    p.add_argument("--out", type=Path, default=RESULTS)
    p.add_argument("--memory-child", default=None, help=argparse.SUPPRESS)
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
    if args.memory_child is not None:
        print("MEMORY " + json.dumps(memory_child(json.loads(args.memory_child))), flush=True)
        return 0
    if args.threads:
        torch.set_num_threads(args.threads)
    started = time.perf_counter()
    command = " ".join(shlex.quote(a) for a in [sys.executable, *(sys.argv if argv is None else [__file__, *argv])])
    info = machine()
    device = torch.device("cpu")
    with tempfile.TemporaryDirectory(prefix="bench_training-") as tmp_name:
        tmp = Path(tmp_name)
        root, scene, label = find_data(args.root, args.scene, args.synthetic, tmp,
                                       SynthConfig(sequences=3, frames=20 if args.quick else 60))
        if args.accuracy or args.ssim_accuracy:
            for kind, wanted in (("bf16", args.accuracy), ("ssim", args.ssim_accuracy)):
                if not wanted:
                    continue
                runs_dir = args.runs_dir or tmp / "runs"
                acc = accuracy(args, kind, root, scene, label, runs_dir)
                result = {"benchmark": "bench_training", "mode": f"{kind}_accuracy", "command": command,
                          "machine": info, "load_average_at_end": load_average(), "git_commit": git_commit(),
                          "seconds": time.perf_counter() - started, "accuracy": acc}
                write_results(args.out, f"training_{kind}_accuracy{'_quick' if args.quick else ''}", result,
                       accuracy_markdown(result))
            return 0

        presets = []
        for preset in args.presets:
            cfg = preset_config(preset, root, scene, args.set)
            print(f"preset {preset}: {cfg.model.backbone} {cfg.data.width}x{cfg.data.height}, "
                  f"{2 * cfg.optim.batch_pairs} images per step; data: {label}", flush=True)
            data = preset_data(cfg, args.cache_dir, args.peer_register)
            presets.append(bench_preset(preset, cfg, data, args, device))
        memory = []
        if not args.no_memory and "paper" in args.presets:
            for variant in [v for v in args.memory_variants.split(",") if v]:
                if variant not in VARIANTS:
                    raise ConfigError(f"--memory-variants: unknown variant {variant!r}; one of {sorted(VARIANTS)}")
                print(f"peak memory: paper preset, {variant}", flush=True)
                memory.append(measure_memory("paper", variant, args, root, scene))
        scaling = None
        if not args.no_scaling:
            print(f"scaling: {args.scaling_frames} synthetic frames", flush=True)
            scfg = preset_config(args.scaling_preset, root, scene, args.set)
            scaling = scaling_study(args, scfg, tmp, device)
    result = {
        "benchmark": "bench_training", "command": command, "machine": info, "load_average_at_end": load_average(),
        "seconds": time.perf_counter() - started, "git_commit": git_commit(),
        "settings": {"data": label, "workers": args.workers, "threads": torch.get_num_threads(),
                     "repeats": args.repeats, "warmup": args.warmup, "quick": args.quick, "set": args.set,
                     "peer_register": args.peer_register, "pretrained": "none"},
        "presets": presets, "memory": memory, "scaling": scaling,
    }
    write_results(args.out, "training_quick" if args.quick else "training", result, markdown(result))
    return 0


if __name__ == "__main__":
    run(main)
