"""Training settings: the config dataclasses (each validates its own settings), the presets, and the one merge
path defaults <- preset <- YAML file <- `key=value` overrides used by `photoloc train` and `--resume`.

Every check of a setting lives in the `__post_init__` of the dataclass that declares it and names the key
(``data.width``, ``optim.epochs``, ...); OmegaConf.to_object runs them when a merged config is built. The loss
settings are photoloc.losses.LossConfig (validated there).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Optional

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from photoloc.choices import BACKBONES, DATASETS, FORMATS
from photoloc.data.frames import FrameSettings
from photoloc.data.recording import RecordingSettings
from photoloc.data.robotcar import RobotCarSettings
from photoloc.errors import ConfigError
from photoloc.losses import LossConfig

__all__ = ["DataConfig", "ModelConfig", "OptimConfig", "RuntimeConfig", "TrainConfig", "PRESETS", "DEVICES",
           "RESUME_ALLOWED", "resolve_config", "load_run_config", "config_to_dict", "config_from_dict",
           "config_digest", "changed_settings"]

DEVICES = ("auto", "cpu", "cuda")


def _require(ok: bool, key: str, value: Any, rule: str) -> None:
    if not ok:
        raise ConfigError(f"{key}={value!r}: {rule}")


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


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
    dataset: str = "7scenes"  #: 7scenes | robotcar (docs/robotcar.md) | tum | scannet | nerfstudio | rosbag (data.md)
    robotcar: RobotCarSettings = field(default_factory=RobotCarSettings)  #: photoloc.data.robotcar settings
    #: tum | scannet | nerfstudio | rosbag (photoloc.data.recording, docs/data.md): how the recording is read and split
    recording: RecordingSettings = field(default_factory=RecordingSettings)

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            _require(_is_int(value) and value >= 32, f"data.{name}", value, "must be an integer >= 32 (pixels)")
        _require(_is_int(self.gap) and self.gap >= 1, "data.gap", self.gap, "must be an integer >= 1")
        # 0 would leave no depth for L_P / L_S; switch those terms off with loss.lambda_p/lambda_s instead
        _require(_is_number(self.depth_fraction) and 0.0 < self.depth_fraction <= 1.0, "data.depth_fraction",
                 self.depth_fraction, "must be in (0, 1]")
        _require(_is_number(self.color_jitter) and 0.0 <= self.color_jitter < 1.0, "data.color_jitter",
                 self.color_jitter, "must be in [0, 1)")
        _require(_is_number(self.jitter_hue) and 0.0 <= self.jitter_hue <= 0.5, "data.jitter_hue", self.jitter_hue,
                 "must be in [0, 0.5]")
        _require(_is_number(self.crop_scale) and 1.0 <= self.crop_scale <= 4.0, "data.crop_scale", self.crop_scale,
                 "must be in [1, 4]")
        _require(_is_number(self.views_share) and 0.0 <= self.views_share <= 1.0, "data.views_share",
                 self.views_share, "must be in [0, 1]")
        for name in ("views_per_pair", "views_sources"):
            value = getattr(self, name)
            _require(_is_int(value) and value >= 1, f"data.{name}", value, "must be an integer >= 1")
        _require(_is_number(self.views_max_translation_m) and self.views_max_translation_m >= 0,
                 "data.views_max_translation_m", self.views_max_translation_m, "must be finite and >= 0 (metres)")
        _require(_is_number(self.views_max_rotation_deg) and 0.0 <= self.views_max_rotation_deg <= 90.0,
                 "data.views_max_rotation_deg", self.views_max_rotation_deg, "must be in [0, 90] (degrees)")
        _require(_is_int(self.num_workers) and self.num_workers >= 0, "data.num_workers", self.num_workers,
                 "must be an integer >= 0")
        _require(bool(self.train_split), "data.train_split", self.train_split, "must name a split")
        _require(self.dataset in DATASETS, "data.dataset", self.dataset, f"must be one of {', '.join(DATASETS)}")
        if isinstance(self.robotcar, RobotCarSettings):
            self.robotcar.validate()
        if isinstance(self.recording, RecordingSettings):
            self.recording.validate()

    def frame_settings(self) -> FrameSettings:
        """How the frames of this config are prepared (resolution, depth registration)."""
        return FrameSettings(width=self.width, height=self.height, register_depth=self.register_depth)

    def open_store(self, split: str, progress: bool = True):
        """The photoloc.data.cache.FrameStore of `split` with these settings and cache (a progress bar while
        the cache builds)."""
        from photoloc.data.cache import FrameStore

        if self.dataset == "robotcar":  # photoloc.data.robotcar: the split names traversals
            from photoloc.data.robotcar import open_from_config

            return open_from_config(self, split, progress=progress)
        if self.dataset in FORMATS:  # photoloc.data.formats: a recording folder (TUM, ScanNet, nerfstudio)
            from photoloc.data.formats import open_dataset

            return open_dataset(self, split, progress=progress)
        if not self.root or not self.scene:
            raise ConfigError("data.root and data.scene must be set (--data ROOT --scene NAME)")
        return FrameStore.open(self.root, self.scene, split, self.frame_settings(), cache_dir=self.cache_dir,
                               use_cache=self.use_cache, progress=progress)


@dataclass
class ModelConfig:
    backbone: str = "resnet50"  #: resnet18 | resnet34 | resnet50 | googlenet | efficientnet_lite0
    pretrained: str = "imagenet"  #: imagenet | none | path to a weights file
    center_positions: bool = False  #: regress positions centred/scaled on the training set (not in the paper)

    def __post_init__(self) -> None:
        _require(self.backbone in BACKBONES, "model.backbone", self.backbone, f"must be one of {', '.join(BACKBONES)}")
        _require(bool(self.pretrained), "model.pretrained", self.pretrained, "must be imagenet, none or a path")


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

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_pairs"):
            value = getattr(self, name)
            _require(_is_int(value) and value >= 1, f"optim.{name}", value, "must be an integer >= 1")
        _require(_is_number(self.lr_backbone) and self.lr_backbone >= 0, "optim.lr_backbone", self.lr_backbone,
                 "learning rates must be finite and >= 0")
        _require(_is_number(self.lr_head) and self.lr_head > 0, "optim.lr_head", self.lr_head,
                 "learning rates must be positive")
        for name in ("adam_beta1", "adam_beta2"):
            value = getattr(self, name)
            _require(_is_number(value) and 0.0 <= value < 1.0, f"optim.{name}", value, "must be in [0, 1)")
        _require(_is_number(self.eps) and self.eps > 0, "optim.eps", self.eps, "must be > 0")
        for name in ("weight_decay", "poly_power"):
            value = getattr(self, name)
            _require(_is_number(value) and value >= 0, f"optim.{name}", value, "must be finite and >= 0")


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

    def __post_init__(self) -> None:
        _require(_is_int(self.seed) and self.seed >= 0, "runtime.seed", self.seed, "must be an integer >= 0")
        _require(self.device in DEVICES, "runtime.device", self.device, f"must be one of {', '.join(DEVICES)}")
        for name in ("threads", "val_every", "checkpoint_every_steps", "stop_after_steps"):
            value = getattr(self, name)
            _require(_is_int(value) and value >= 0, f"runtime.{name}", value, "must be an integer >= 0 (0 = off)")
        _require(_is_int(self.log_every_steps) and self.log_every_steps >= 1, "runtime.log_every_steps",
                 self.log_every_steps, "must be an integer >= 1")
        for name in ("checkpoint_every_minutes", "stop_after_minutes"):
            value = getattr(self, name)
            _require(_is_number(value) and value >= 0, f"runtime.{name}", value, "must be finite and >= 0 (0 = off)")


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
        # half of every batch is novel views rendered from the training RGB-D frames (issue 10, photoloc.data.views:
        # 0.21 vs 0.34-0.36 m over 3 seeds); colour/hue jitter and zoom-crops (photoloc.data.augment) stay off, they
        # made no difference on top of the views (benchmarks/results/views_cells.md)
        "data": {"width": 160, "height": 120, "views_share": 0.5},
        "model": {"backbone": "efficientnet_lite0", "pretrained": "imagenet", "center_positions": True},
        "optim": {"epochs": 16, "batch_pairs": 8, "lr_backbone": 5e-4, "lr_head": 5e-4},
        # no bf16: it slows EfficientNet-Lite0's depthwise convolutions on CPU (benchmarks/results/training.md)
        "runtime": {"bf16": False, "channels_last": True, "val_every": 4},
    },
}

#: Settings `--resume` may change (overrides or an edited config.yaml): they cannot change the trained weights
#: (threads, progress, logging, checkpoint and session intervals) or only say where the same data lives.
RESUME_ALLOWED = frozenset({
    "runtime.threads", "runtime.progress", "runtime.log_every_steps", "runtime.checkpoint_every_steps",
    "runtime.checkpoint_every_minutes", "runtime.stop_after_steps", "runtime.stop_after_minutes",
    "data.root", "data.cache_dir", "data.use_cache", "data.num_workers",
})


# --- the one merge path ---------------------------------------------------------------------------------
def _yaml_layer(path: Path) -> DictConfig:
    """A YAML file as a mapping layer; ConfigError naming the file for a missing, malformed or non-mapping file."""
    import yaml

    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        layer = OmegaConf.load(path)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML ({' '.join(str(exc).split())[:200]})") from None
    except (OSError, UnicodeDecodeError, OmegaConfBaseException) as exc:
        raise ConfigError(f"{path}: cannot read the config ({type(exc).__name__}: {exc})") from None
    if not isinstance(layer, DictConfig):
        raise ConfigError(f"{path}: a config file must be a mapping of sections (data:, model:, ...), "
                          f"got a {type(layer).__name__}")
    return layer


def _override_layer(overrides: Iterable[str]) -> DictConfig:
    overrides = list(overrides)
    bad = [o for o in overrides if "=" not in o or o.startswith("=")]
    if bad:
        raise ConfigError(f"overrides must be key=value, got {bad}")
    sections = set(TrainConfig.__dataclass_fields__)
    whole = [o for o in overrides if o.split("=", 1)[0].strip() in sections]
    if whole:
        raise ConfigError(f"override {whole[0]!r} replaces a whole section; set one key, e.g. "
                          f"{whole[0].split('=', 1)[0]}.<key>=value")
    return OmegaConf.from_dotlist(overrides)


def _merge(layers: list[tuple[str, Any]]) -> TrainConfig:
    """Merge (source, mapping) layers onto the TrainConfig defaults and build (= validate) the dataclasses."""
    cfg = OmegaConf.structured(TrainConfig)
    source = "defaults"
    try:
        for source, layer in layers:
            cfg = OmegaConf.merge(cfg, layer)
        source = "the merged config"
        return OmegaConf.to_object(cfg)
    except OmegaConfBaseException as exc:
        key = getattr(exc, "full_key", None)
        raise ConfigError(f"bad setting{f' {key}' if key else ''} (from {source}): "
                          f"{str(exc).splitlines()[0]}") from None
    except ConfigError as exc:  # a dataclass's own check, run by to_object on the merged result
        raise ConfigError(str(exc) if source == "the merged config" else f"{exc} (from {source})") from None


def resolve_config(preset: str = "paper", config_file: str | os.PathLike | None = None,
                   overrides: list[str] | None = None) -> TrainConfig:
    """Defaults <- preset <- YAML config file <- `key=value` overrides (e.g. `loss.lambda_p=0.02`)."""
    if preset not in PRESETS:
        raise ConfigError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    layers: list[tuple[str, Any]] = [(f"preset {preset!r}", PRESETS[preset])]
    if config_file is not None:
        layers.append((str(config_file), _yaml_layer(Path(config_file))))
    if overrides:
        layers.append(("the overrides", _override_layer(overrides)))
    return _merge(layers)


def load_run_config(config_file: str | os.PathLike, overrides: list[str] | None = None) -> TrainConfig:
    """A run's saved config.yaml (complete: no preset) <- overrides, through the same merge as resolve_config."""
    layers: list[tuple[str, Any]] = [(str(config_file), _yaml_layer(Path(config_file)))]
    if overrides:
        layers.append(("the overrides", _override_layer(overrides)))
    return _merge(layers)


def config_to_dict(cfg: TrainConfig) -> dict:
    """The plain nested dict of a config (what config.yaml and checkpoints hold)."""
    return OmegaConf.to_container(OmegaConf.structured(cfg), resolve=True)


def config_from_dict(values: Any, source: object = "config") -> TrainConfig:
    """A TrainConfig from a saved plain dict (e.g. a checkpoint's), validated; ConfigError naming `source`."""
    if not isinstance(values, dict):
        raise ConfigError(f"{source}: the saved config is not a mapping ({type(values).__name__})")
    try:
        return _merge([(str(source), values)])
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def _flatten(values: dict, prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, dict):
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def config_digest(cfg: TrainConfig) -> str:
    """sha256 of the settings that shape the result (all but RESUME_ALLOWED), as canonical JSON."""
    flat = {k: v for k, v in _flatten(config_to_dict(cfg)).items() if k not in RESUME_ALLOWED}
    return hashlib.sha256(json.dumps(flat, sort_keys=True).encode()).hexdigest()


def changed_settings(saved: TrainConfig, new: TrainConfig) -> dict[str, tuple[Any, Any]]:
    """{key: (saved value, new value)} of the result-shaping settings that differ between two configs."""
    a, b = _flatten(config_to_dict(saved)), _flatten(config_to_dict(new))
    return {k: (a.get(k), b.get(k)) for k in sorted(set(a) | set(b))
            if k not in RESUME_ALLOWED and a.get(k) != b.get(k)}
