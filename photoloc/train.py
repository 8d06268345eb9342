"""Training (the paper's section IV-B): presets, the resolved config, the loop, atomic checkpoints, exact
resume, and DistributedDataParallel under torchrun.

A run folder holds:
    config.yaml            the resolved config (every setting)
    checkpoints/last.pt    the latest checkpoint (each epoch, and every `runtime.checkpoint_every_steps`)
    checkpoints/final.pt   the finished run
    log.csv                one row per logged step: loss terms, learning rates, images/s
    val.csv                one row per validation: median/mean errors, recall
    tensorboard/           the same scalars for TensorBoard
    eval/                  the final evaluation (metrics.json, predictions.csv, plots)

Mini-batch: the paper's "mini-batch size of 12" is read as 12 IMAGES = 6 (t-1, t) pairs, since the
network predicts the pose of every image and the photometric terms are per pair (`optim.batch_pairs`).
Validation runs on `data.val_split` for logging only; the final model is the last epoch (no selection on
the test split).
"""

from __future__ import annotations

import csv
import os
import random
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np
import torch
import torch.distributed as dist
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from photoloc.data.cache import FrameStore
from photoloc.data.pairs import FrameDataset, PairDataset
from photoloc.data.sevenscenes import FrameSettings
from photoloc.errors import ConfigError
from photoloc.evaluate import Predictions, format_table, pose_metrics, predict, write_report
from photoloc.losses import GeometryAwareLoss, LossConfig
from photoloc.models import PoseRegressor

CHECKPOINT_FORMAT = "photoloc-checkpoint-v1"


# --- configuration -----------------------------------------------------------------------------------
@dataclass
class DataConfig:
    root: str = ""  #: dataset root (ROOT/<scene>/...)
    scene: str = ""
    train_split: str = "train"
    val_split: str = "test"
    width: int = 320
    height: int = 240
    register_depth: bool = True  #: register 7-Scenes depth into the colour camera
    gap: int = 1  #: pair (t - gap, t)
    depth_fraction: float = 1.0  #: fraction of valid depth pixels kept (paper Table 3)
    use_cache: bool = True
    cache_dir: Optional[str] = None
    num_workers: int = 0
    color_jitter: float = 0.0  #: network input only: random brightness/contrast/saturation +- this (0 = off)
    # issue 10 (photoloc.data.augment, photoloc.data.views)
    jitter_hue: float = 0.0  #: network input only: random hue shift +- this fraction of the circle (0 = off)
    crop_scale: float = 1.0  #: random zoom in [1, this] + crop per pair, K adjusted (1 = off)
    views_share: float = 0.0  #: share of each mini-batch's pairs that are rendered novel views (0 = off)
    views_per_pair: int = 1  #: novel view pairs rendered per training pair
    views_max_translation_m: float = 0.2  #: new poses: translation up to this from the training pair
    views_max_rotation_deg: float = 10.0  #: new poses: rotation up to this about a random axis
    views_sources: int = 3  #: nearest training frames each view is rendered from


@dataclass
class ModelConfig:
    backbone: str = "resnet50"  #: resnet18 | resnet34 | resnet50 | googlenet | efficientnet_lite0
    pretrained: str = "imagenet"  #: imagenet | none | path to a weights file
    center_positions: bool = False  #: regress positions centred/scaled on the training set (not in the paper)


@dataclass
class OptimConfig:
    epochs: int = 50
    batch_pairs: int = 6  #: pairs per mini-batch (2 images each)
    lr_backbone: float = 8e-4
    lr_head: float = 2e-4
    adam_beta1: float = 0.9
    adam_beta2: float = 0.99
    eps: float = 1e-10
    weight_decay: float = 0.0
    poly_power: float = 0.9  #: polynomial decay per iteration


@dataclass
class RuntimeConfig:
    seed: int = 0
    device: str = "auto"  #: auto | cpu | cuda
    bf16: bool = False  #: bf16 autocast for the network (the losses stay fp32)
    channels_last: bool = False
    threads: int = 0  #: torch intra-op threads (0 = torch's default)
    val_every: int = 1  #: validate every N epochs (0 = only at the end)
    checkpoint_every_steps: int = 0  #: also checkpoint every N steps inside an epoch (0 = off)
    checkpoint_every_minutes: float = 10.0  #: also checkpoint when this long has passed since the last one
    log_every_steps: int = 10
    progress: bool = True
    stop_after_steps: int = 0  #: end this session after N optimiser steps with a checkpoint (0 = off)
    stop_after_minutes: float = 0.0  #: end this session after N minutes of training with a checkpoint


@dataclass
class TrainConfig:
    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)


#: Presets: overrides of the TrainConfig defaults. `paper` is section IV-B; `cpu` trains to a useful result
#: on a 2-core CPU within ~15 minutes (see README for the measurements behind it).
PRESETS: dict[str, dict] = {
    "paper": {},
    "cpu": {
        # half of every batch is novel views rendered from the training RGB-D frames, plus colour jitter and
        # zoom-crops (issue 10; the runs that chose them: docs/results.md, "Novel views and augmentations")
        "data": {"width": 160, "height": 120, "views_share": 0.5, "color_jitter": 0.3, "jitter_hue": 0.05,
                 "crop_scale": 1.15},
        "model": {"backbone": "efficientnet_lite0", "pretrained": "imagenet", "center_positions": True},
        "optim": {"epochs": 16, "batch_pairs": 8, "lr_backbone": 5e-4, "lr_head": 5e-4},
        # bf16 autocast makes EfficientNet-Lite0 slower here (depthwise convolutions): 30.8 vs 40.1 images/s at
        # 160x120 (benchmarks/results/training.md); it pays off for ResNet-50 only (2.0x there).
        "runtime": {"bf16": False, "channels_last": True, "val_every": 4},
    },
}


def resolve_config(preset: str = "paper", config_file: str | os.PathLike | None = None,
                   overrides: list[str] | None = None) -> TrainConfig:
    """Defaults <- preset <- YAML config file <- `key=value` overrides (e.g. `loss.lambda_p=0.02`)."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    try:
        cfg = OmegaConf.merge(OmegaConf.structured(TrainConfig), PRESETS[preset])
        if config_file is not None:
            path = Path(config_file)
            if not path.is_file():
                raise ConfigError(f"{path}: config file not found")
            cfg = OmegaConf.merge(cfg, OmegaConf.load(path))
        if overrides:
            bad = [o for o in overrides if "=" not in o]
            if bad:
                raise ConfigError(f"overrides must be key=value, got {bad}")
            cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))
        config: TrainConfig = OmegaConf.to_object(cfg)
    except OmegaConfBaseException as exc:
        raise ConfigError(f"bad setting: {str(exc).splitlines()[0]} ({_full_key(exc)})") from None
    validate_config(config)
    return config


def _full_key(exc: OmegaConfBaseException) -> str:
    return f"key {getattr(exc, 'full_key', '?')}"


def validate_config(cfg: TrainConfig) -> None:
    """Reject settings that cannot work, with the setting's name."""
    checks = [
        (cfg.data.width >= 32 and cfg.data.height >= 32, "data.width/height must be >= 32"),
        (cfg.data.gap >= 1, "data.gap must be >= 1"),
        (0.0 < cfg.data.depth_fraction <= 1.0, "data.depth_fraction must be in (0, 1]"),
        (0.0 <= cfg.data.color_jitter < 1.0, "data.color_jitter must be in [0, 1)"),
        (0.0 <= cfg.data.jitter_hue <= 0.5, "data.jitter_hue must be in [0, 0.5]"),
        (1.0 <= cfg.data.crop_scale <= 4.0, "data.crop_scale must be in [1, 4]"),
        (0.0 <= cfg.data.views_share <= 1.0, "data.views_share must be in [0, 1]"),
        (cfg.data.views_per_pair >= 1, "data.views_per_pair must be >= 1"),
        (cfg.data.views_max_translation_m >= 0, "data.views_max_translation_m must be >= 0"),
        (0.0 <= cfg.data.views_max_rotation_deg <= 90.0, "data.views_max_rotation_deg must be in [0, 90]"),
        (cfg.data.views_sources >= 1, "data.views_sources must be >= 1"),
        (cfg.optim.epochs >= 1, "optim.epochs must be >= 1"),
        (cfg.optim.batch_pairs >= 1, "optim.batch_pairs must be >= 1"),
        (cfg.optim.lr_backbone >= 0 and cfg.optim.lr_head > 0, "learning rates must be positive"),
        (cfg.runtime.device in ("auto", "cpu", "cuda"), "runtime.device must be auto, cpu or cuda"),
    ]
    for ok, message in checks:
        if not ok:
            raise ConfigError(message)


def config_to_dict(cfg: TrainConfig) -> dict:
    return OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True)


# --- distributed -------------------------------------------------------------------------------------
@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def _setup_distributed(device: torch.device) -> _Dist:
    """Join the process group torchrun describes in the environment (gloo on CPU, NCCL on GPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return _Dist(rank=dist.get_rank(), world=dist.get_world_size(), local_rank=int(os.environ.get("LOCAL_RANK", 0)))


def _pick_device(cfg: TrainConfig) -> torch.device:
    if cfg.runtime.device == "cuda" or (cfg.runtime.device == "auto" and torch.cuda.is_available()):
        if not torch.cuda.is_available():
            raise ConfigError("runtime.device=cuda but no CUDA device is available")
        local = int(os.environ.get("LOCAL_RANK", 0))
        return torch.device("cuda", local)
    return torch.device("cpu")


# --- the model and its loss, as one module so that DDP syncs every trained parameter ------------------
def color_jitter(strength: float, hue: float = 0.0) -> torch.nn.Module:
    """kornia's per-image random brightness, contrast and saturation in [1 - strength, 1 + strength] and
    hue shift in [-hue, hue] (no geometric change: pose-safe). Bx3xHxW RGB in [0, 1] -> same."""
    from photoloc.data.augment import photometric_jitter

    return photometric_jitter(strength, hue)


class TrainStep(torch.nn.Module):
    """Network + loss: forward(pair batch of docs/architecture.md) -> dict of loss terms (fp32 scalars).

    The images of both frames go through the network as one batch (channels_last if asked, under bf16
    autocast if asked); the loss always computes in fp32. `train` runs exactly this module per step.
    With `jitter` > 0 the network sees colour-jittered images (color_jitter) while the photometric terms
    compare the original ones.
    """

    def __init__(self, model: PoseRegressor, loss: GeometryAwareLoss, bf16: bool, channels_last: bool,
                 jitter: float = 0.0, hue: float = 0.0, crop_scale: float = 1.0):
        super().__init__()
        self.model, self.loss, self.bf16, self.channels_last = model, loss, bf16, channels_last
        self.jitter = color_jitter(jitter, hue) if jitter > 0 or hue > 0 else None
        from photoloc.data.augment import RandomZoomCrop

        self.crop = RandomZoomCrop(crop_scale) if crop_scale > 1 else None

    def forward(self, batch: dict) -> dict:
        if self.crop is not None and self.training:
            batch = self.crop(batch)
        b = batch["image_prev"].shape[0]
        images = torch.cat([batch["image_prev"], batch["image_cur"]])
        if self.jitter is not None and self.training:
            images = self.jitter(images)
        if self.channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        with torch.autocast(images.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            position, quaternion = self.model(images)
        position, quaternion = position.float(), quaternion.float()
        return self.loss(position[:b], quaternion[:b], position[b:], quaternion[b:], batch)


def _param_groups(model: PoseRegressor, loss: GeometryAwareLoss, cfg: OptimConfig) -> list[dict]:
    """Layer-wise learning rates: the backbone (the paper's 'five residual blocks') vs the rest."""
    groups = model.parameter_groups()
    rest = groups["head"] + list(loss.parameters())
    return [{"params": groups["backbone"], "lr": cfg.lr_backbone, "name": "backbone"},
            {"params": rest, "lr": cfg.lr_head, "name": "head"}]


def make_optimizer(model: PoseRegressor, loss: GeometryAwareLoss, cfg: OptimConfig) -> torch.optim.Adam:
    """The Adam optimiser `train` uses: layer-wise learning rates, the paper's betas and eps."""
    return torch.optim.Adam(_param_groups(model, loss, cfg), betas=(cfg.adam_beta1, cfg.adam_beta2), eps=cfg.eps,
                            weight_decay=cfg.weight_decay)


# --- checkpoints --------------------------------------------------------------------------------------
def _rng_state() -> dict:
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {"keys": torch.from_numpy(np_state[1].astype(np.int64)), "pos": int(np_state[2]),
                  "has_gauss": int(np_state[3]), "cached": float(np_state[4])},
        "python": random.getstate(),
    }


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["cached"]))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))


def save_checkpoint(path: Path, state: dict) -> None:
    """Atomic: write to a temporary file in the same folder, then rename over the old checkpoint."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | os.PathLike) -> dict:
    """Load a training checkpoint with torch.load(weights_only=True); clear errors for bad files."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for truncated/corrupt/foreign files
        raise ConfigError(f"{path}: not a readable photoloc checkpoint ({type(exc).__name__}: "
                          f"{str(exc).splitlines()[0][:200]})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ConfigError(f"{path}: not a photoloc checkpoint (missing format tag {CHECKPOINT_FORMAT!r})")
    return ckpt


# --- logging --------------------------------------------------------------------------------------------
class _Logs:
    """CSV + TensorBoard writers (rank 0 only)."""

    def __init__(self, out: Path, enabled: bool):
        self.enabled = enabled
        self.out = out
        self.tb = None
        if enabled:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(out / "tensorboard"))

    def _append(self, name: str, row: dict) -> None:
        path = self.out / name
        new = not path.exists()
        with open(path, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(row))
            if new:
                w.writeheader()
            w.writerow(row)

    def step(self, row: dict) -> None:
        if not self.enabled:
            return
        self._append("log.csv", row)
        for k, v in row.items():
            if k not in ("epoch", "step"):
                self.tb.add_scalar(f"train/{k}", v, row["step"])

    def val(self, row: dict) -> None:
        if not self.enabled:
            return
        self._append("val.csv", row)
        for k, v in row.items():
            if k not in ("epoch", "step"):
                self.tb.add_scalar(f"val/{k}", v, row["step"])
        self.tb.flush()

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()


# --- data ---------------------------------------------------------------------------------------------
def _frame_settings(cfg: TrainConfig) -> FrameSettings:
    return FrameSettings(width=cfg.data.width, height=cfg.data.height, register_depth=cfg.data.register_depth)


def open_store(cfg: TrainConfig, split: str, progress: bool = True) -> FrameStore:
    """The frames of `split` with the config's settings and cache (a progress bar while the cache builds)."""
    if not cfg.data.root or not cfg.data.scene:
        raise ConfigError("data.root and data.scene must be set (--data ROOT --scene NAME)")
    return FrameStore.open(cfg.data.root, cfg.data.scene, split, _frame_settings(cfg),
                           cache_dir=cfg.data.cache_dir, use_cache=cfg.data.use_cache, progress=progress)


def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


@torch.no_grad()
def predict_store(model: PoseRegressor, store: FrameStore, device: torch.device, bf16: bool = False,
                  batch_size: int = 16) -> Predictions:
    """Predict the pose of every frame of a FrameStore with the model in eval mode."""
    was_training = model.training
    model.eval()

    def localize(images: torch.Tensor):
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            return model.predict(images.to(device))

    records = store.records
    pred = predict(lambda im: tuple(t.float().cpu() for t in localize(im)), FrameDataset(store),
                   [r.sequence for r in records], [r.frame for r in records], batch_size=batch_size)
    model.train(was_training)
    return pred


# --- the loop -----------------------------------------------------------------------------------------
def train(cfg: TrainConfig, out_dir: str | os.PathLike, resume: bool = False) -> dict:
    """Train `cfg` into the run folder `out_dir` (resume from its last checkpoint if `resume`).

    Returns the final evaluation metrics on `data.val_split` (see photoloc.evaluate.pose_metrics).
    """
    out = Path(out_dir)
    device = _pick_device(cfg)
    rt = cfg.runtime
    if rt.threads > 0:
        torch.set_num_threads(rt.threads)
    world = _setup_distributed(device)
    ckpt = None
    if resume:
        ckpt = load_checkpoint(out / "checkpoints" / "last.pt")
        if ckpt.get("finished"):
            raise ConfigError(f"{out}: this run has already finished")
    elif world.main:
        if (out / "checkpoints" / "last.pt").exists():
            raise ConfigError(f"{out}: a run already exists here; use --resume or another --out")
        out.mkdir(parents=True, exist_ok=True)
        OmegaConf.save(OmegaConf.structured(cfg), out / "config.yaml")
    _seed_everything(rt.seed)

    # rank 0 builds the frame caches while the other ranks wait, then they open the finished caches
    if world.world > 1 and not world.main:
        dist.barrier()
    train_store = open_store(cfg, cfg.data.train_split)
    val_store = open_store(cfg, cfg.data.val_split) if cfg.data.val_split else None
    if world.world > 1 and world.main:
        dist.barrier()
    pairs = PairDataset(train_store, gap=cfg.data.gap, depth_fraction=cfg.data.depth_fraction,
                        both_depths=cfg.loss.bidirectional, seed=rt.seed)

    n_real, n_views, train_pairs = len(pairs), 0, pairs
    if cfg.data.views_share > 0:  # issue 10: rendered novel views, mixed into every batch by mix_indices below
        from photoloc.data.views import ViewPairs, ViewSettings

        views = ViewPairs(pairs, ViewSettings(per_pair=cfg.data.views_per_pair,
                                              max_translation_m=cfg.data.views_max_translation_m,
                                              max_rotation_deg=cfg.data.views_max_rotation_deg,
                                              sources=cfg.data.views_sources, seed=rt.seed),
                          both_depths=cfg.loss.bidirectional, progress=world.main and rt.progress)
        n_views, train_pairs = len(views), torch.utils.data.ConcatDataset([pairs, views])
        if world.main:
            print(f"novel views: {n_views} pairs, rendered in {views.render_seconds:.1f} s")

    model = PoseRegressor(backbone=cfg.model.backbone, pretrained=cfg.model.pretrained,
                          input_size=(cfg.data.height, cfg.data.width))
    if cfg.model.center_positions:
        model.set_position_prior(train_store.positions())
    loss_fn = GeometryAwareLoss(cfg.loss)
    model.to(device)
    loss_fn.to(device)
    if rt.channels_last:
        model.to(memory_format=torch.channels_last)
    step_module = TrainStep(model, loss_fn, rt.bf16, rt.channels_last, cfg.data.color_jitter, cfg.data.jitter_hue,
                            cfg.data.crop_scale)
    if world.world > 1:
        step_module = torch.nn.parallel.DistributedDataParallel(
            step_module, device_ids=[device.index] if device.type == "cuda" else None)

    B = cfg.optim.batch_pairs
    sampler = torch.utils.data.DistributedSampler(pairs, num_replicas=world.world, rank=world.rank,
                                                  shuffle=True, seed=rt.seed, drop_last=True)
    steps_per_epoch = len(sampler) // B
    if steps_per_epoch == 0:
        raise ConfigError(f"{len(pairs)} training pairs over {world.world} process(es) make no mini-batch of "
                          f"{B} pairs: lower optim.batch_pairs")
    total_steps = steps_per_epoch * cfg.optim.epochs
    optimizer = make_optimizer(model, loss_fn, cfg.optim)
    scheduler = torch.optim.lr_scheduler.PolynomialLR(optimizer, total_iters=total_steps,
                                                      power=cfg.optim.poly_power)
    start_epoch, start_step, global_step, history = 0, 0, 0, []
    if ckpt is not None:
        model.load_state_dict(ckpt["model"])
        loss_fn.load_state_dict(ckpt["loss"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        start_epoch, start_step, global_step = ckpt["epoch"], ckpt["step_in_epoch"], ckpt["global_step"]
        history = list(ckpt.get("history", []))
        _set_rng_state(ckpt["rng"])

    logs = _Logs(out, world.main)

    last_checkpoint = [time.perf_counter()]

    def checkpoint(epoch: int, step_in_epoch: int, name: str = "last.pt", finished: bool = False) -> None:
        last_checkpoint[0] = time.perf_counter()
        if not world.main:
            return
        save_checkpoint(out / "checkpoints" / name, {
            "format": CHECKPOINT_FORMAT, "finished": finished,
            "model_config": model.config(), "model": model.state_dict(), "loss": loss_fn.state_dict(),
            "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
            "epoch": epoch, "step_in_epoch": step_in_epoch, "global_step": global_step,
            "rng": _rng_state(), "config": config_to_dict(cfg), "history": history,
        })

    def validate(epoch: int) -> None:
        if val_store is None or not world.main:
            return
        pred = predict_store(model, val_store, device, bf16=rt.bf16)
        m = pose_metrics(*pred.errors())
        row = {"epoch": epoch, "step": global_step, "median_translation_m": m["median_translation_m"],
               "median_rotation_deg": m["median_rotation_deg"], "mean_translation_m": m["mean_translation_m"],
               "mean_rotation_deg": m["mean_rotation_deg"], **{f"recall_{k}": v for k, v in m["recall"].items()}}
        history.append(row)
        logs.val(row)

    started = time.perf_counter()
    session_steps, stopped = 0, None
    for epoch in range(start_epoch, cfg.optim.epochs):
        sampler.set_epoch(epoch)
        indices = list(sampler)
        if n_views:
            from photoloc.data.views import mix_indices

            indices = mix_indices(indices, B, n_views, n_real, cfg.data.views_share, rt.seed + 1000 * world.rank,
                                  epoch)
        indices = indices[start_step * B: steps_per_epoch * B]
        # its own generator: a loader seeds its iterator from the global RNG, which would shift the stream of
        # dropout and augmentations after a resume (the checkpoint saves the global RNG mid-epoch)
        loader = torch.utils.data.DataLoader(train_pairs, batch_size=B, sampler=indices, drop_last=True,
                                             generator=torch.Generator().manual_seed(rt.seed * 100003 + epoch),
                                             num_workers=cfg.data.num_workers,
                                             persistent_workers=False, pin_memory=device.type == "cuda")
        bar = None
        if world.main and rt.progress:
            from tqdm import tqdm

            bar = tqdm(total=steps_per_epoch, initial=start_step, desc=f"epoch {epoch + 1}/{cfg.optim.epochs}",
                       dynamic_ncols=True, leave=False, mininterval=0.5 if os.isatty(2) else 30)
        t_images, t_last = 0, time.perf_counter()
        for k, batch in enumerate(loader, start=start_step):
            batch = {key: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for key, v in batch.items()}
            terms = step_module(batch)
            total = terms["total"]
            if not torch.isfinite(total):
                raise FloatingPointError(f"non-finite loss at epoch {epoch} step {k}: "
                                         + ", ".join(f"{n}={float(v):.4g}" for n, v in terms.items() if v.numel() == 1))
            optimizer.zero_grad(set_to_none=True)
            total.backward()
            optimizer.step()
            scheduler.step()
            global_step += 1
            t_images += 2 * B * world.world
            if bar is not None:
                bar.update(1)
            if world.main and (global_step % rt.log_every_steps == 0 or k == steps_per_epoch - 1):
                now = time.perf_counter()
                row = {"epoch": epoch, "step": global_step,
                       **{n: float(v.detach()) for n, v in terms.items() if torch.is_tensor(v) and v.numel() == 1},
                       "lr_backbone": optimizer.param_groups[0]["lr"], "lr_head": optimizer.param_groups[1]["lr"],
                       "images_per_s": t_images / max(now - t_last, 1e-9)}
                logs.step(row)
                if bar is not None:
                    bar.set_postfix({n: f"{row[n]:.3g}" for n in ("total", "L_D", "L_P", "L_S") if n in row}
                                    | {"img/s": f"{row['images_per_s']:.1f}"})
                t_images, t_last = 0, now
            if k + 1 < steps_per_epoch and (
                    (rt.checkpoint_every_steps and global_step % rt.checkpoint_every_steps == 0)
                    or (rt.checkpoint_every_minutes and time.perf_counter() - last_checkpoint[0]
                        >= 60 * rt.checkpoint_every_minutes)):
                checkpoint(epoch, k + 1)
            session_steps += 1
            if (rt.stop_after_steps and session_steps >= rt.stop_after_steps) or \
                    (rt.stop_after_minutes and time.perf_counter() - started >= 60 * rt.stop_after_minutes):
                stopped = (epoch, k + 1) if k + 1 < steps_per_epoch else (epoch + 1, 0)
                break
        if stopped is not None:
            if bar is not None:
                bar.close()
            checkpoint(*stopped)
            break
        if bar is not None:
            bar.close()
        start_step = 0
        if rt.val_every and ((epoch + 1) % rt.val_every == 0) and epoch + 1 < cfg.optim.epochs:
            validate(epoch + 1)
        checkpoint(epoch + 1, 0)
    train_seconds = time.perf_counter() - started
    if stopped is not None:
        logs.close()
        if world.main:
            print(f"stopped after {session_steps} steps ({train_seconds / 60:.1f} min) at epoch {stopped[0]} "
                  f"step {stopped[1]}; continue with: photoloc train --resume {out}")
        return {"stopped": True, "epoch": stopped[0], "step_in_epoch": stopped[1], "global_step": global_step,
                "train_seconds": train_seconds}

    metrics: dict = {}
    if world.main:
        if val_store is not None:
            pred = predict_store(model, val_store, device, bf16=rt.bf16)
            m = pose_metrics(*pred.errors())
            history.append({"epoch": cfg.optim.epochs, "step": global_step,
                            "median_translation_m": m["median_translation_m"],
                            "median_rotation_deg": m["median_rotation_deg"],
                            "mean_translation_m": m["mean_translation_m"], "mean_rotation_deg": m["mean_rotation_deg"],
                            **{f"recall_{k}": v for k, v in m["recall"].items()}})
            logs.val(history[-1])
            metrics = write_report(pred, out / "eval", title=f"{cfg.data.scene}",
                                   extra={"split": cfg.data.val_split, "train_seconds": train_seconds})
        checkpoint(cfg.optim.epochs, 0, finished=True)
        checkpoint(cfg.optim.epochs, 0, name="final.pt", finished=True)
    logs.close()
    if world.world > 1:
        dist.barrier()
        dist.destroy_process_group()
    return metrics


def resume_run(run_dir: str | os.PathLike, overrides: list[str] | None = None) -> dict:
    """Continue a killed or stopped run from its last checkpoint with its saved config.

    `overrides` may change `runtime.*` settings only (e.g. runtime.stop_after_steps=0, runtime.threads=2):
    everything that shapes the result stays as saved."""
    run = Path(run_dir)
    if not (run / "config.yaml").is_file():
        raise ConfigError(f"{run}: no config.yaml; not a photoloc run folder")
    bad = [o for o in overrides or [] if not o.startswith("runtime.") or "=" not in o]
    if bad:
        raise ConfigError(f"--resume accepts only runtime.key=value overrides, got {bad}")
    try:
        saved = OmegaConf.to_container(OmegaConf.load(run / "config.yaml"))
        cfg = OmegaConf.merge(OmegaConf.structured(TrainConfig), saved)
        if overrides:
            cfg = OmegaConf.merge(cfg, OmegaConf.from_dotlist(list(overrides)))
        config: TrainConfig = OmegaConf.to_object(cfg)
    except OmegaConfBaseException as exc:
        raise ConfigError(f"{run / 'config.yaml'}: {str(exc).splitlines()[0]}") from None
    return train(config, run, resume=True)


__all__ = ["TrainConfig", "DataConfig", "ModelConfig", "OptimConfig", "RuntimeConfig", "PRESETS",
           "TrainStep", "make_optimizer", "resolve_config", "train", "resume_run", "load_checkpoint",
           "save_checkpoint", "open_store", "predict_store", "format_table"]
