"""The photoloc checkpoint: one typed object, read once, written atomically, with an integrity digest.

On disk a checkpoint is a dict saved with torch.save and read with ``torch.load(weights_only=True)``:

    format           "photoloc-checkpoint-v2" (v1: the same without digests; no tag: a model-only file)
    model_config     PoseRegressor.config()
    model            the network's state_dict (the position prior is its position_mean/position_scale buffers)
    config           the run's TrainConfig as a plain dict (config_to_dict)
    config_digest    photoloc.config.config_digest of it (the result-shaping settings)
    loss, optimizer, scheduler, rng     the state a bit-identical resume needs
    epoch, step_in_epoch, global_step   where the run stands (the next step to run)
    history          the validation rows so far
    finished         True once the run completed
    digest           sha256 over all of the above (see `payload_digest`): flipped bytes are detected on read

A model-only file (``{"model_config": ..., "model": ...}``, e.g. written by hand) reads too, without training
state or digest. Every reader (training resume, eval, export, localize) goes through `Checkpoint.read`.
"""

from __future__ import annotations

import errno
import hashlib
import io
import os
import shutil
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping

import torch

from photoloc.config import DataConfig, TrainConfig, config_digest, config_from_dict, config_to_dict
from photoloc.data.frames import FrameSettings
from photoloc.errors import ConfigError, DataError
from photoloc.models import PoseRegressor, is_state_dict, load_strict

__all__ = ["CHECKPOINT_FORMAT", "Checkpoint", "build_pretrained_regressor", "payload_digest", "write_atomic"]

CHECKPOINT_FORMAT = "photoloc-checkpoint-v2"
_FORMATS = ("photoloc-checkpoint-v1", CHECKPOINT_FORMAT)  # v1: written before digests existed


def payload_digest(payload: Mapping[str, Any]) -> str:
    """sha256 over a checkpoint dict without its "digest" entry: keys, plain values (repr) and every tensor's
    dtype, shape and bytes, in order. Computed on the objects (not the file) so that it survives torch.save's
    container and detects any changed value after torch.load."""
    h = hashlib.sha256()

    def walk(obj: Any) -> None:
        if isinstance(obj, torch.Tensor):
            t = obj.detach().cpu().contiguous()
            h.update(f"T{t.dtype}{tuple(t.shape)}:".encode())
            h.update(t.reshape(-1).view(torch.uint8).numpy().data)
        elif isinstance(obj, Mapping):
            h.update(f"D{len(obj)}:".encode())
            for key, value in obj.items():
                walk(key)
                walk(value)
        elif isinstance(obj, (list, tuple)):
            h.update(f"L{len(obj)}:".encode())
            for value in obj:
                walk(value)
        else:
            h.update(f"S{obj!r}\0".encode())

    walk({k: v for k, v in payload.items() if k != "digest"})
    return h.hexdigest()


def write_atomic(path: str | os.PathLike, data: bytes, what: str = "file") -> Path:
    """Write `data` to `path` through a temporary file in the same folder, fsync, rename: a reader sees the old
    file or the new one, never a part. A full disk is a DataError naming the path and the space needed; the
    temporary file is removed and the previous file stays as it was."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    old = path.stat().st_size if path.exists() else 0

    def full(free: int) -> DataError:
        return DataError(f"cannot write the {what}: no space left on the device ({len(data) / 1e6:.1f} MB needed "
                         f"next to the existing {old / 1e6:.1f} MB, {free / 1e6:.1f} MB free); free some space and "
                         f"retry (the previous {path.name}, if any, is unchanged)", path)

    free = shutil.disk_usage(path.parent).free
    if free < len(data):
        raise full(free)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            raise full(shutil.disk_usage(path.parent).free) from None
        raise DataError(f"cannot write the {what}: {exc.strerror or exc}", path) from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    try:  # make the rename itself durable
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass
    return path


@dataclass
class Checkpoint:
    """A photoloc checkpoint (see the module docstring). Build one from a training state and `save` it, or
    `Checkpoint.read(path)`; `build_model()` gives the PoseRegressor, `data` the frame settings of the run."""

    model_config: dict
    model_state: dict
    config: TrainConfig | None = None
    loss_state: dict | None = None
    optimizer_state: dict | None = None
    scheduler_state: dict | None = None
    rng: dict | None = None
    epoch: int = 0
    step_in_epoch: int = 0
    global_step: int = 0
    history: list = field(default_factory=list)
    finished: bool = False
    config_digest: str | None = None
    format: str = CHECKPOINT_FORMAT
    path: Path | None = None  #: the file it was read from (not saved)

    # --- reading ---
    @classmethod
    def read(cls, path: str | os.PathLike) -> "Checkpoint":
        """Read and check a checkpoint file once (torch.load(weights_only=True), CPU). ConfigError naming the
        file for a missing, empty, truncated, corrupt, foreign or damaged (digest mismatch) file."""
        path = Path(path)
        if not path.exists():
            raise ConfigError(f"{path}: no such checkpoint file")
        if path.is_dir():
            raise ConfigError(f"{path}: is a directory, not a checkpoint file")
        if path.stat().st_size == 0:
            raise ConfigError(f"{path}: empty checkpoint file (0 bytes; a write that never finished?)")
        try:
            obj = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch raises many types for truncated/corrupt/foreign files
            raise ConfigError(f"{path}: not a readable checkpoint file, truncated or corrupt "
                              f"(torch.load(weights_only=True): {type(exc).__name__}: "
                              f"{str(exc).splitlines()[0][:160] if str(exc) else ''})") from None
        return cls.from_dict(obj, path)

    @classmethod
    def from_dict(cls, obj: Any, source: object = "checkpoint") -> "Checkpoint":
        """Check a loaded checkpoint dict (format, digest, entries) and type it; ConfigError naming `source`."""
        if not isinstance(obj, Mapping) or "model_config" not in obj or "model" not in obj:
            keys = sorted(map(str, obj))[:10] if isinstance(obj, Mapping) else type(obj).__name__
            raise ConfigError(f"{source}: not a photoloc checkpoint (needs 'model_config' and 'model' entries; "
                              f"found {keys})")
        fmt = obj.get("format")
        if fmt is not None and fmt not in _FORMATS:
            raise ConfigError(f"{source}: unknown checkpoint format {fmt!r} (this photoloc reads {_FORMATS})")
        if fmt == CHECKPOINT_FORMAT or "digest" in obj:
            if obj.get("digest") != payload_digest(obj):
                raise ConfigError(f"{source}: damaged checkpoint: its content does not match the sha256 digest "
                                  f"stored with it (changed bytes or a partial copy); use another checkpoint")
        if not is_state_dict(obj["model"]):
            raise ConfigError(f"{source}: 'model' is not a state_dict")
        if not isinstance(obj["model_config"], Mapping):
            raise ConfigError(f"{source}: 'model_config' is not a dict")
        config = config_from_dict(dict(obj["config"]), source) if obj.get("config") is not None else None
        return cls(
            model_config=dict(obj["model_config"]), model_state=dict(obj["model"]), config=config,
            loss_state=obj.get("loss"), optimizer_state=obj.get("optimizer"), scheduler_state=obj.get("scheduler"),
            rng=obj.get("rng"), epoch=int(obj.get("epoch", 0)), step_in_epoch=int(obj.get("step_in_epoch", 0)),
            global_step=int(obj.get("global_step", 0)), history=list(obj.get("history", [])),
            finished=bool(obj.get("finished", False)), config_digest=obj.get("config_digest"),
            format=fmt or "model-only", path=Path(source) if isinstance(source, (str, os.PathLike)) else None)

    # --- writing ---
    def to_dict(self) -> dict:
        """The on-disk dict (keys of the module docstring), digest included."""
        payload = {
            "format": CHECKPOINT_FORMAT, "finished": self.finished, "model_config": self.model_config,
            "model": self.model_state, "loss": self.loss_state, "optimizer": self.optimizer_state,
            "scheduler": self.scheduler_state, "epoch": self.epoch, "step_in_epoch": self.step_in_epoch,
            "global_step": self.global_step, "rng": self.rng,
            "config": None if self.config is None else config_to_dict(self.config),
            "config_digest": None if self.config is None else config_digest(self.config),
            "history": list(self.history),
        }
        payload["digest"] = payload_digest(payload)
        return payload

    def save(self, path: str | os.PathLike) -> Path:
        """Atomic write (see write_atomic): the old file stays whole on any failure, a full disk included."""
        buffer = io.BytesIO()
        torch.save(self.to_dict(), buffer)
        return write_atomic(path, buffer.getbuffer(), what="checkpoint")

    # --- what readers need ---
    @property
    def resumable(self) -> bool:
        """Whether it holds the training state that `photoloc train --resume` needs."""
        return self.config is not None and None not in (self.loss_state, self.optimizer_state,
                                                         self.scheduler_state, self.rng)

    @property
    def data(self) -> DataConfig:
        """The run's data settings; a model-only checkpoint gets DataConfig's defaults at the model's input size."""
        if self.config is not None:
            return self.config.data
        size = self.model_config.get("input_size")
        return DataConfig(height=int(size[0]), width=int(size[1])) if size else DataConfig()

    def frame_settings(self) -> FrameSettings:
        """How the run prepared its frames (resolution, depth registration)."""
        return self.data.frame_settings()

    @property
    def position_prior(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean 3, scale 3) of the position output, metres (identity (0, 1) unless model.center_positions)."""
        return self.model_state["position_mean"], self.model_state["position_scale"]

    def build_model(self) -> PoseRegressor:
        """The PoseRegressor with the checkpoint's weights, eval mode, CPU. Its input_size is the model_config's,
        else the run's image size. ConfigError naming the file for a config or weights mismatch."""
        source = self.path or "checkpoint"
        config = dict(self.model_config)
        if config.get("input_size") is None and self.config is not None:
            config["input_size"] = [self.config.data.height, self.config.data.width]
        try:
            model = PoseRegressor.from_config(config, load_pretrained=False)
        except ConfigError as exc:
            raise ConfigError(f"{source}: {exc}") from None
        except TypeError as exc:
            raise ConfigError(f"{source}: bad model_config: {exc}") from None
        load_strict(model, self.model_state, source, f"a PoseRegressor({config})")
        return model.eval()

    def with_changes(self, **changes: Any) -> "Checkpoint":
        """A copy with some fields replaced (dataclasses.replace)."""
        return replace(self, **changes)


def build_pretrained_regressor(backbone: str, pretrained: str | os.PathLike | None, **kwargs: Any) -> PoseRegressor:
    """PoseRegressor(backbone, pretrained, **kwargs) for training's model.pretrained: a FILE that is a photoloc
    checkpoint is read by Checkpoint.read (the one reader: its sha256 digest is checked) and its whole
    regressor's weights loaded; weight files of other projects (state_dicts), "imagenet" and None are
    PoseRegressor's own. ConfigError naming the file for a damaged checkpoint or another backbone."""
    path = None
    if pretrained is not None and str(pretrained).lower() not in ("none", "imagenet"):
        path = Path(pretrained)
    if path is None or not path.is_file():
        return PoseRegressor(backbone=backbone, pretrained=pretrained, **kwargs)
    try:
        checkpoint = Checkpoint.read(path)
    except ConfigError as exc:
        if "not a photoloc checkpoint" not in str(exc):
            raise
        return PoseRegressor(backbone=backbone, pretrained=pretrained, **kwargs)  # another project's weights
    if checkpoint.model_config.get("backbone") not in (None, backbone):
        raise ConfigError(f"{path}: checkpoint is for backbone {checkpoint.model_config.get('backbone')!r}, "
                          f"not {backbone!r}")
    model = PoseRegressor(backbone=backbone, pretrained=None, **kwargs)
    load_strict(model, checkpoint.model_state, path, f"a PoseRegressor({backbone!r})")
    model.pretrained = str(path)
    return model
