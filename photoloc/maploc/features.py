"""Local features of the map localizer: keypoints with descriptors, matching, and lifting to 3D through depth.

SIFT (OpenCV, no weights, works offline) with RootSIFT descriptors (Arandjelović & Zisserman 2012: the
Hellinger kernel, better nearest neighbours for the same cost). Keypoints are ``(u, v)`` pixels with the
centre of the top-left pixel at ``(0, 0)`` (OpenCV's convention, the project's); world points are metres in
the map's world frame (camera-to-world poses).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from photoloc.errors import ConfigError, DataError

__all__ = ["FeatureConfig", "LocalFeatures", "extract", "match", "lift"]


@dataclass(frozen=True)
class FeatureConfig:
    """Local features. max_keypoints: SIFT's nfeatures (strongest kept); ratio: Lowe's ratio test bound
    (0.8 as Lowe 2004); mutual: also require the match to be the best in the other direction;
    edge_tolerance: a keypoint is lifted only where its 3x3 depth neighbourhood spans less than this
    fraction of its depth (keypoints on depth edges would take the background's or the foreground's depth)."""

    kind: str = "sift"
    max_keypoints: int = 2000
    ratio: float = 0.8
    mutual: bool = False
    edge_tolerance: float = 0.05

    def __post_init__(self) -> None:
        if self.kind != "sift":
            raise ConfigError(f"features.kind: unknown {self.kind!r}; choose 'sift'")
        if isinstance(self.max_keypoints, bool) or not isinstance(self.max_keypoints, int) or self.max_keypoints < 8:
            raise ConfigError(f"features.max_keypoints: must be an integer >= 8, got {self.max_keypoints!r}")
        if not 0.0 < float(self.ratio) <= 1.0:
            raise ConfigError(f"features.ratio: must be in (0, 1], got {self.ratio!r}")
        if not isinstance(self.mutual, bool):
            raise ConfigError(f"features.mutual: must be a bool, got {self.mutual!r}")
        if not 0.0 < float(self.edge_tolerance) <= 1.0:
            raise ConfigError(f"features.edge_tolerance: must be in (0, 1], got {self.edge_tolerance!r}")


class LocalFeatures(NamedTuple):
    """keypoints: Nx2 float32 (u, v) pixels; descriptors: NxD float32 (RootSIFT: unit L2 norm, D = 128)."""

    keypoints: np.ndarray
    descriptors: np.ndarray


_SIFT: dict[int, cv2.SIFT] = {}


def _sift(max_keypoints: int) -> cv2.SIFT:
    if max_keypoints not in _SIFT:  # creating a detector costs ~1 ms; keep one per setting
        _SIFT[max_keypoints] = cv2.SIFT_create(nfeatures=max_keypoints)
    return _SIFT[max_keypoints]


def extract(image: np.ndarray, cfg: FeatureConfig = FeatureConfig()) -> LocalFeatures:
    """Keypoints and RootSIFT descriptors of an HxWx3 uint8 RGB (or HxW uint8 grey) image.

    An image without texture (all black) gives zero keypoints, not an error."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise DataError(f"image must be HxWx3 (or HxW) uint8, got {image.shape} {image.dtype}")
    grey = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    points, desc = _sift(cfg.max_keypoints).detectAndCompute(np.ascontiguousarray(grey), None)
    if desc is None or not points:
        return LocalFeatures(np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32))
    keypoints = np.array([p.pt for p in points], dtype=np.float32)
    desc = desc.astype(np.float32)
    desc /= np.abs(desc).sum(axis=1, keepdims=True) + 1e-12  # RootSIFT: L1-normalise, then square root
    np.sqrt(desc, out=desc)
    return LocalFeatures(keypoints, desc)


def match(query: np.ndarray, database: np.ndarray, ratio: float = 0.8, mutual: bool = False
          ) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour matches of descriptors query QxD against database NxD that pass Lowe's ratio test
    (and, with `mutual`, are each other's nearest neighbour) -> (query indices, database indices), int64."""
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(query) == 0 or len(database) < 2:
        return empty
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    pairs = matcher.knnMatch(np.ascontiguousarray(query, np.float32), np.ascontiguousarray(database, np.float32), k=2)
    iq = np.array([p[0].queryIdx for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance], np.int64)
    idb = np.array([p[0].trainIdx for p in pairs if len(p) == 2 and p[0].distance < ratio * p[1].distance], np.int64)
    if mutual and len(iq):
        back = matcher.match(np.ascontiguousarray(database[idb], np.float32), np.ascontiguousarray(query, np.float32))
        keep = np.array([b.trainIdx for b in back], np.int64) == iq
        iq, idb = iq[keep], idb[keep]
    return (iq, idb) if len(iq) else empty


def lift(keypoints: np.ndarray, depth: np.ndarray, K: np.ndarray, c2w: np.ndarray,
         edge_tolerance: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """World points of keypoints through a registered depth map.

    keypoints Nx2 (u, v) px; depth HxW metres of z (0 = invalid), registered to the image the keypoints come
    from; K 3x3 at HxW; c2w 4x4 camera-to-world. Each keypoint takes the depth of its nearest pixel, and is
    kept only where the 3x3 neighbourhood is all valid and spans < edge_tolerance * depth + 1 cm.
    -> (keep mask N bool, points Mx3 float32 metres for the kept keypoints)."""
    keypoints = np.asarray(keypoints, np.float64).reshape(-1, 2)
    H, W = depth.shape
    u = np.clip(np.rint(keypoints[:, 0]).astype(np.int64), 0, W - 1)
    v = np.clip(np.rint(keypoints[:, 1]).astype(np.int64), 0, H - 1)
    padded = np.pad(np.asarray(depth, np.float32), 1)
    window = np.stack([padded[v + 1 + dy, u + 1 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)])
    z = window[4].astype(np.float64)
    keep = (window.min(axis=0) > 0) & (np.ptp(window, axis=0) < edge_tolerance * z + 0.01) & np.isfinite(z)
    x = (keypoints[keep, 0] - K[0, 2]) / K[0, 0] * z[keep]
    y = (keypoints[keep, 1] - K[1, 2]) / K[1, 1] * z[keep]
    camera = np.stack([x, y, z[keep]], axis=1)
    world = camera @ np.asarray(c2w, np.float64)[:3, :3].T + np.asarray(c2w, np.float64)[:3, 3]
    return keep, world.astype(np.float32)
