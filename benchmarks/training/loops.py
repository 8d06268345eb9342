"""What every training benchmark builds: the data (ours: the frame cache; the peers': decode every sample), the
variants of the training loop, a seeded model + Adam + poly schedule, and a Runner timing blocks of steps.

Every variant runs photoloc.train.TrainStep + make_optimizer + PolynomialLR, the step `train()` runs:
- "peer": what peers ship: every sample decodes the 640x480 colour image and the 16-bit depth PNG and resizes
  them (no cache; depth NOT registered to the colour camera, as in the usual public loaders; with
  `peer_register` it is), fp32, NCHW, kornia.metrics.ssim window 11 called on NCHW tensors (`loss.ssim=kornia_nchw`).
- "ours": the frame cache (photoloc.data.cache.FrameStore, memory-mapped) through photoloc.data.pairs.PairDataset,
  channels_last, the loss's default SSIM (kornia window 7, run channels-last), bf16 autocast as the preset says.
- cumulative steps peer -> ours and leave-one-out variants (ours without each factor), and "ours, L_D only".
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch.utils.data import DataLoader, Dataset

from photoloc.data.cache import FrameStore
from photoloc.data.camera import Calibration
from photoloc.data.depth import depth_mm_to_m, register_depth
from photoloc.data.frames import FrameRecord, FrameSettings, resize_image
from photoloc.data.images import read_color
from photoloc.data.pairs import PairDataset
from photoloc.data.sevenscenes import frame_pose, read_depth_mm, registers_depth
from photoloc.data.synth import SynthConfig, write_scene
from photoloc.errors import ConfigError
from photoloc.losses import GeometryAwareLoss
from photoloc.models import PoseRegressor
from photoloc.poses import quaternion_from_rotation
from photoloc.train import TrainConfig, TrainStep, make_optimizer, open_store, resolve_config


def median(values: list[float]) -> float:
    return float(statistics.median(values)) if values else float("nan")


def fmt(x: float, digits: int = 1) -> str:
    """x with `digits` decimals, "n/a" for None / NaN / inf."""
    return f"{x:.{digits}f}" if isinstance(x, (int, float)) and np.isfinite(x) else "n/a"


# --- data ---------------------------------------------------------------------------------------------------
def find_data(root: Path, scene: str, synthetic: bool, tmp: Path, synth: SynthConfig | None = None
              ) -> tuple[Path, str, str]:
    """(root, scene, label): the 7-Scenes-layout scene ROOT/scene when present (and not `synthetic`), else a
    synthetic scene written into `tmp` with `synth` (default: 640x480, 3 sequences x 60 frames, 2 train)."""
    if not synthetic and (root / scene / "TrainSplit.txt").is_file():
        kind = "synthetic (photoloc synth)" if (root / scene / "synth.json").is_file() else "real"
        return root, scene, f"{kind} 7-Scenes-layout scene {scene} ({(root / scene).absolute()})"
    synth = synth or SynthConfig(sequences=3, frames=60)
    why = "--synthetic" if synthetic else f"no {root / scene / 'TrainSplit.txt'}"
    print(f"{why}: rendering a synthetic scene {synth.width}x{synth.height}, {synth.sequences} x {synth.frames} "
          "frames", flush=True)
    write_scene(tmp, "synthroom", synth, seed=0, overwrite=True)
    return tmp, "synthroom", (f"synthetic scene (photoloc.data.synth.write_scene, {synth.width}x{synth.height}, "
                              f"{synth.sequences} sequences x {synth.frames} frames, seed 0)")


# --- the peers' loader ---------------------------------------------------------------------------------------
class PeerPairs(Dataset):
    """The (t-1, t) pairs of a PairDataset, loaded the way public pose-regression training loops do it: every
    sample decodes the full-size colour images and the t-1 depth PNG (photoloc.data.sevenscenes' readers) and
    resizes them (colour: PIL bilinear as ours; depth: PIL nearest, as peers do), and reads the pose files;
    nothing is cached. Not PairDataset over an uncached FrameStore: that one also decodes t's depth and
    min-pools depth, which peers do not (measured ~1.7x slower per pair here; it would flatter ours).

    Same sample dict as photoloc.data.pairs.PairDataset (docs/architecture.md). `register=False` (default) uses
    the depth and the pose as stored with the colour intrinsics, the naive pipeline most peers ship (depth
    misaligned by 10-20 px on 7-Scenes); `register=True` re-projects the depth into the colour camera first with
    photoloc.data.depth.register_depth and uses the colour camera's pose.
    """

    def __init__(self, records: list[FrameRecord], pairs: list[tuple[int, int]], calibration: Calibration,
                 width: int, height: int, register: bool = False):
        self.records, self.pairs, self.calibration = records, list(pairs), calibration
        self.width, self.height = width, height
        self.settings = FrameSettings(width, height, register_depth=register)
        self.register = registers_depth(calibration, self.settings)
        self.K = torch.from_numpy(calibration.color.scaled(width, height).matrix().astype(np.float32))

    def __len__(self) -> int:
        return len(self.pairs)

    def _frame(self, i: int, with_depth: bool) -> dict[str, torch.Tensor]:
        rec = self.records[i]
        image = resize_image(read_color(rec.color_path), self.width, self.height)
        pose = frame_pose(rec, self.calibration, self.settings)
        out = {"image": torch.from_numpy(image.transpose(2, 0, 1).astype(np.float32) / np.float32(255.0))}
        if with_depth:
            depth = depth_mm_to_m(read_depth_mm(rec.depth_path))
            if self.register:
                depth = register_depth(depth, self.calibration)
            resized = Image.fromarray(depth).resize((self.width, self.height), Image.Resampling.NEAREST)
            out["depth"] = torch.from_numpy(np.array(resized))[None]
        out.update(pose=torch.from_numpy(pose.astype(np.float32)),
                   position=torch.from_numpy(pose[:3, 3].astype(np.float32)),
                   quaternion=torch.from_numpy(quaternion_from_rotation(pose[:3, :3]).astype(np.float32)),
                   index=torch.tensor(i))
        return out

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        i_prev, i_cur = self.pairs[k]
        prev, cur = self._frame(i_prev, True), self._frame(i_cur, False)
        sample = {f"{key}_prev": value for key, value in prev.items()}
        sample.update({f"{key}_cur": value for key, value in cur.items()})
        sample["K"] = self.K
        return sample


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
    """The variant's LossConfig: the preset's; the peers' SSIM is kornia window 11 on NCHW (loss.ssim=kornia_nchw);
    without the geometry terms L_P = L_S = 0."""
    loss = cfg.loss
    if not variant.our_ssim:
        loss = dataclasses.replace(loss, ssim="kornia_nchw", ssim_window=11)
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
    """The training split through photoloc.train.open_store (cached; in `cache_dir` when given), our pairs and
    the peers' loader over the same pairs."""
    data = dataclasses.replace(cfg.data, use_cache=True, cache_dir=str(cache_dir) if cache_dir else cfg.data.cache_dir)
    t0 = time.perf_counter()
    store = open_store(dataclasses.replace(cfg, data=data), cfg.data.train_split, progress=False)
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

    def train_step(self, batch: dict) -> torch.Tensor:
        """One optimiser step on a batch already on the device, as photoloc.train.train does it; returns the total
        loss (detached)."""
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
        t_prev = time.perf_counter()
        iterator = iter(loader)
        for _ in range(n_steps):
            batch = next(iterator)
            batch = {k: (v.to(self.device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}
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
