"""torch Datasets over a FrameStore: single frames and (t - gap, t) training pairs.

Sample dict keys, shapes and meanings are those of docs/architecture.md ("prev" = t - gap, "cur" = t):
images 3xHxW float32 RGB in [0, 1], depths 1xHxW float32 metres (0 = invalid), poses 4x4 float32
camera-to-world, positions 3 float32 metres, quaternions 4 float32 w-first with w >= 0, K 3x3 float32 at
HxW, indices int64 (positions in the store's frame list).

Depth sparsification (paper Table 3) is seeded PER FRAME from (seed, CRC32 of "<scene>/<seq>/<frame>"),
so a frame keeps the same pixels in every epoch, in every pair it belongs to, in both datasets and in
whatever split it is listed; a different `seed` draws different pixels.
"""

from __future__ import annotations

import zlib

import numpy as np
import torch
from torch.utils.data import Dataset

from photoloc.data.cache import FrameStore
from photoloc.data.depth import check_fraction, sparsify_depth
from photoloc.data.frames import Frame, FrameRecord
from photoloc.errors import ConfigError, DataError
from photoloc.poses import quaternion_from_rotation


def frame_seed(record: FrameRecord, seed: int) -> tuple[int, int]:
    """The sparsification seed of one frame: (seed, CRC32 of "scene/seq-XX/frame-XXXXXX")."""
    return (int(seed), zlib.crc32(f"{record.scene}/{record.name}".encode()))


def _check_store(store: FrameStore) -> None:
    if len(store) == 0:
        raise DataError(f"no frames in split {store.split!r}", store.scene_dir)


class _FrameTensors:
    """Shared conversion Frame -> tensors, with the per-frame seeded sparsification."""

    def __init__(self, store: FrameStore, depth_fraction: float, seed: int):
        self.store = store
        self.depth_fraction = check_fraction(depth_fraction)
        self.seed = int(seed)

    def frame(self, i: int, sparsify: bool = True) -> tuple[Frame, np.ndarray]:
        frame = self.store.frame(i)
        depth = frame.depth
        if sparsify and self.depth_fraction < 1.0:
            depth = sparsify_depth(depth, self.depth_fraction, frame_seed(self.store.records[i], self.seed))
        return frame, depth

    @staticmethod
    def tensors(frame: Frame, depth: np.ndarray, index: int) -> dict[str, torch.Tensor]:
        # numpy, single-threaded: torch's intra-op threads only add contention for a 230 kB image
        image = torch.from_numpy(np.ascontiguousarray(frame.image.transpose(2, 0, 1), dtype=np.float32)
                                 / np.float32(255.0))
        return {
            "image": image,
            "depth": torch.from_numpy(np.ascontiguousarray(depth, dtype=np.float32))[None],
            "pose": torch.from_numpy(frame.pose.astype(np.float32)),
            "position": torch.from_numpy(frame.pose[:3, 3].astype(np.float32)),
            "quaternion": torch.from_numpy(quaternion_from_rotation(frame.pose[:3, :3]).astype(np.float32)),
            "K": torch.from_numpy(frame.K.astype(np.float32)),
            "index": torch.tensor(index, dtype=torch.int64),
        }


class FrameDataset(Dataset):
    """Single frames: keys image, depth, pose, position, quaternion, K, index (docs/architecture.md).

    depth_fraction < 1 keeps that fraction of the valid depth pixels, seeded per frame (module docstring).
    """

    def __init__(self, store: FrameStore, depth_fraction: float = 1.0, seed: int = 0):
        _check_store(store)
        self.store = store
        self._conv = _FrameTensors(store, depth_fraction, seed)

    def __len__(self) -> int:
        return len(self.store)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not 0 <= i < len(self):
            raise IndexError(f"frame index {i} out of range for {len(self)} frames")
        frame, depth = self._conv.frame(i)
        return self._conv.tensors(frame, depth, i)


def _same_image(store: FrameStore, i: int, j: int) -> bool:
    """Whether frames i and j of the store have byte-identical colour images (after preparation)."""
    arrays = store.arrays
    if arrays is not None:
        return bool(np.array_equal(arrays["images"][i], arrays["images"][j]))
    return bool(np.array_equal(store.image(i), store.image(j)))


class PairDataset(Dataset):
    """Training pairs (t - gap, t) of the SAME sequence whose frame numbers differ by exactly `gap`.

    Each sample: image_prev/cur, depth_prev (and depth_cur with both_depths=True), pose_*, position_*,
    quaternion_*, K, index_prev/cur (docs/architecture.md). `pairs[k]` = (index_prev, index_cur) into the
    store, ordered by index_cur. depth_fraction < 1 sparsifies each depth with its frame's seed.
    An empty store or no pair at this gap -> DataError naming the scene folder.

    skip_repeated: drop pairs whose two colour images are identical. The real 7-Scenes sample has such
    frames (67 of its 650 training frames): the colour stream repeated its previous image while the pose
    moved on by up to ~1 cm, so no relative pose explains the pair. `repeated` lists the dropped pairs.
    """

    def __init__(self, store: FrameStore, gap: int = 1, depth_fraction: float = 1.0,
                 both_depths: bool = False, seed: int = 0, skip_repeated: bool = True):
        if isinstance(gap, bool) or not isinstance(gap, int) or gap < 1:
            raise ConfigError(f"pair gap must be a positive integer, got {gap!r}")
        _check_store(store)
        self.store = store
        self.gap = gap
        self.both_depths = bool(both_depths)
        self._conv = _FrameTensors(store, depth_fraction, seed)
        where = {(r.sequence, r.frame): i for i, r in enumerate(store.records)}
        self.pairs: list[tuple[int, int]] = [
            (where[(r.sequence, r.frame - gap)], i)
            for i, r in enumerate(store.records)
            if (r.sequence, r.frame - gap) in where
        ]
        self.repeated: list[tuple[int, int]] = []
        if skip_repeated:
            self.repeated = [p for p in self.pairs if _same_image(store, *p)]
            dropped = set(self.repeated)
            self.pairs = [p for p in self.pairs if p not in dropped]
        if not self.pairs:
            raise DataError(f"no frame pairs with gap {gap} in split {store.split!r} "
                            f"({len(store)} frames; pairs need frames t - {gap} and t of one sequence)",
                            store.scene_dir)

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        if not 0 <= k < len(self):
            raise IndexError(f"pair index {k} out of range for {len(self)} pairs")
        i_prev, i_cur = self.pairs[k]
        prev = self._conv.tensors(*self._conv.frame(i_prev), i_prev)
        cur = self._conv.tensors(*self._conv.frame(i_cur, sparsify=self.both_depths), i_cur)
        sample = {f"{key}_prev": value for key, value in prev.items() if key != "K"}
        sample.update({f"{key}_cur": value for key, value in cur.items() if key not in ("K", "depth")})
        if self.both_depths:
            sample["depth_cur"] = cur["depth"]
        sample["K"] = prev["K"]
        return sample
