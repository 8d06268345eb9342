"""Frames as photoloc prepares them, whatever their layout: where a frame's files are (FrameRecord), how frames are
prepared (FrameSettings), one prepared frame (Frame: image, depth m, camera-to-world pose, K) and image resizing
with the project's pixel-centre convention (docs/architecture.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from photoloc.errors import ConfigError
from photoloc.poses import Posed

__all__ = ["Frame", "FrameRecord", "FrameSettings", "resize_image"]


@dataclass(frozen=True)
class FrameRecord:
    """Where one frame's files are. `sequence` is the folder name (e.g. "seq-01"), `frame` its number."""

    scene: str
    sequence: str
    frame: int
    color_path: Path
    depth_path: Path
    pose_path: Path

    @property
    def name(self) -> str:
        """"seq-01/frame-000000"-style identifier, unique within a scene."""
        return f"{self.sequence}/frame-{self.frame:06d}"


@dataclass(frozen=True)
class FrameSettings:
    """How frames are prepared for training.

    width, height: output size in pixels (paper: 320x240). register_depth: re-project depth into the
    colour camera (ignored when the calibration says depth is already registered). max_depth_m: depths
    beyond this become invalid (None: keep all).
    """

    width: int = 320
    height: int = 240
    register_depth: bool = True
    max_depth_m: float | None = None

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ConfigError(f"FrameSettings.{name} must be a positive integer, got {value!r}")
        if not isinstance(self.register_depth, bool):
            raise ConfigError(f"FrameSettings.register_depth must be a bool, got {self.register_depth!r}")
        if self.max_depth_m is not None and not (math.isfinite(self.max_depth_m) and self.max_depth_m > 0):
            raise ConfigError(f"FrameSettings.max_depth_m must be positive or None, got {self.max_depth_m!r}")


@dataclass(frozen=True, eq=False)
class Frame(Posed):
    """One prepared frame.

    image: HxWx3 uint8 RGB; depth: HxW float32 metres of z, 0 = invalid, whole millimetres; pose: 4x4
    float64 camera-to-world (of the colour camera when depth was registered); K: 3x3 float64 at HxW.
    """

    image: np.ndarray
    depth: np.ndarray
    pose: np.ndarray
    K: np.ndarray


def resize_image(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resize HxWx3 uint8 with PIL's antialiased bilinear filter (pixel centres as Intrinsics.scaled)."""
    if image.shape[:2] == (height, width):
        return image
    return np.array(Image.fromarray(image).resize((width, height), Image.Resampling.BILINEAR))
