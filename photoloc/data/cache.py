"""Preprocessing cache: decode, register and resize every frame ONCE into memory-mapped arrays.

`FrameStore.open(root, scene, split, settings)` returns the frames of a split; with `use_cache=True` (the
default) they come from a cache entry, built on first use (tqdm progress bar) and rebuilt whenever its key
changes. Training code sees the same `Frame`s either way (the uncached path quantises depth to mm too).

Cache dir: `cache_dir`, else $PHOTOLOC_CACHE, else ~/.cache/photoloc. One entry is a folder
`<scene>-<split>-<family>-<key>/` holding

    images.npy    N x H x W x 3 uint8 RGB
    depth_mm.npy  N x H x W uint16 millimetres, 0 = invalid (registered/resized as load_frame does)
    poses.npy     N x 4 x 4 float64 camera-to-world (colour camera when registered)
    K.npy         N x 3 x 3 float64 intrinsics at H x W
    manifest.json format version, key, settings, calibration, frame names, the SHA-256 of each array; written
                  last

`family` hashes the scene folder's absolute path, the split and the FrameSettings; `key` hashes the format
version, the calibration, and every source file's path, size and mtime (ns). An entry is built in a
temporary folder and renamed into place only when complete, so a killed build never leaves an entry that
looks valid; a valid entry is one whose manifest matches its key and whose arrays have the right shapes.
After a build (or before it when the disk lacks the space), entries of the same family with another key
(stale sources) are deleted; temporary folders
of dead builds (their host's process is gone: SIGKILL, Bus error) are deleted before and after each build.
The build's threads decode while the main thread writes the arrays and flushes them every 16 frames (the disk
write overlaps the decoding). The free space is checked before a build (the entry's exact size) and the files
are allocated up front, so a full disk is a DataError naming the cache dir and the bytes needed, never a Bus
error; a failed build removes its temporary folder. An entry whose poses or intrinsics hold NaN/inf is
rebuilt, and so is one whose arrays do not match the SHA-256 its manifest records (edited or damaged since the
build: a same-size edit of poses.npy would move a map built from it; a warning says so). Deleting the cache dir is
always safe.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import socket
import uuid
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from photoloc.data.camera import Calibration, load_calibration
from photoloc.data.depth import depth_m_to_mm, depth_mm_to_m
from photoloc.data.files import (
    file_sha256,
    is_disk_full,
    open_memmap_allocated,
    owner_alive,
    read_json,
    require_free,
    space_error,
    verified_sha256,
)
from photoloc.data.frames import Frame, FrameRecord, FrameSettings
from photoloc.data.sevenscenes import Split, frame_pose, list_frames, load_frame, load_image
from photoloc.errors import DataError
from photoloc.poses import quaternion_from_rotation

CACHE_FORMAT_VERSION = 2  #: 2: the manifest records each array's SHA-256
_ARRAYS = ("images", "depth_mm", "poses", "K")
_FLUSH_EVERY = 16  #: frames between the build's flushes (msync of what was written; the last one waits for the rest)


def default_cache_dir() -> Path:
    """$PHOTOLOC_CACHE if set, else ~/.cache/photoloc."""
    env = os.environ.get("PHOTOLOC_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "photoloc"


def _digest(obj: object) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


def file_stat(path: Path) -> list:
    """[path, size bytes, mtime ns] of a source file (what cache keys hash); DataError naming it when missing."""
    try:
        st = path.stat()
    except OSError as exc:
        raise DataError(f"cannot stat source file ({exc.strerror or exc})", path) from None
    return [str(path), st.st_size, st.st_mtime_ns]


def _expected_shapes(n: int, settings: FrameSettings) -> dict[str, tuple[int, ...]]:
    h, w = settings.height, settings.width
    return {"images": (n, h, w, 3), "depth_mm": (n, h, w), "poses": (n, 4, 4), "K": (n, 3, 3)}


_DTYPES = {"images": np.uint8, "depth_mm": np.uint16, "poses": np.float64, "K": np.float64}


class FrameStore:
    """The prepared frames of one split, cached (memory-mapped arrays) or decoded on every access.

    `records[i]` is the source of `frame(i)`; `settings` and `calibration` say how frames were prepared;
    `cache_path` is the cache entry in use (None when uncached). Picklable (DataLoader workers reopen
    the memory maps lazily instead of copying them). `poses()`, `positions()`, `quaternions()` give all
    frames' ground truth at once and `image(i)` one image, without decoding anything else. `has_poses` is False
    for a recording without poses (photoloc.data.recording.RecordingStore: the poses are identity placeholders).
    """

    has_poses: bool = True

    def __init__(self, records: list[FrameRecord], calibration: Calibration, settings: FrameSettings,
                 cache_path: Path | None = None, scene_dir: Path | None = None, split: str | None = None):
        self.records = list(records)
        self.calibration = calibration
        self.settings = settings
        self.cache_path = cache_path
        self.scene_dir = scene_dir
        self.split = split
        self._arrays: dict[str, np.ndarray] | None = None
        self._poses: np.ndarray | None = None  # uncached poses(), read once

    # --- construction -------------------------------------------------------------------------------
    @classmethod
    def open(cls, root: str | os.PathLike, scene: str, split: Split = "train",
             settings: FrameSettings = FrameSettings(), cache_dir: str | os.PathLike | None = None,
             use_cache: bool = True, progress: bool = True, workers: int | None = None) -> "FrameStore":
        """The frames of ROOT/scene's `split` prepared with `settings`, from (or into) the cache.

        use_cache=False decodes, registers and resizes on every `frame(i)` (same results). `workers`
        threads build the cache (default: min(4, CPU count)). Errors in the data -> DataError naming the
        file; an unwritable cache dir -> DataError naming it.
        """
        scene_dir = Path(root).absolute() / scene
        records = list_frames(root, scene, split)
        return cls.from_records(records, load_calibration(scene_dir), settings, cache_dir=cache_dir,
                                use_cache=use_cache, progress=progress, workers=workers,
                                scene_dir=scene_dir, split=split)

    @classmethod
    def from_records(cls, records: list[FrameRecord], calibration: Calibration,
                     settings: FrameSettings = FrameSettings(), cache_dir: str | os.PathLike | None = None,
                     use_cache: bool = True, progress: bool = True, workers: int | None = None,
                     scene_dir: Path | None = None, split: str = "custom") -> "FrameStore":
        """A store over any list of records of ONE scene (e.g. a subset); `split` names its cache entry.

        scene_dir defaults to the records' scene folder (the parent of their sequence folders).
        """
        if not records:
            raise DataError(f"no frames in split {split!r}", scene_dir)
        scene_dir = Path(scene_dir) if scene_dir is not None else records[0].color_path.parent.parent.absolute()
        store = cls(records, calibration, settings, None, scene_dir, split)
        if use_cache:
            base = Path(cache_dir) if cache_dir is not None else default_cache_dir()
            store.cache_path = store._ensure_cache(base, records[0].scene, split, progress, workers)
        return store

    def _keys(self, scene: str, split: str) -> tuple[str, str, str]:
        family = _digest({"scene_dir": str(self.scene_dir), "split": split,
                          "settings": dataclasses.asdict(self.settings)})[:12]
        key = _digest({"version": CACHE_FORMAT_VERSION, "calibration": self.calibration.to_dict(),
                       "sources": self._source_key()})
        return f"{scene}-{split}-{family}", key[:16], key

    # --- how one frame is prepared: the 7-Scenes reader (photoloc.data.robotcar.RobotCarStore overrides these)
    def _source_key(self) -> list:
        """What the cache key hashes besides the format version and calibration: each source file's path, size
        and mtime."""
        return [[r.name] + file_stat(r.color_path) + file_stat(r.depth_path) + file_stat(r.pose_path)
                for r in self.records]

    def _load_frame(self, record: FrameRecord) -> Frame:
        return load_frame(record, self.calibration, self.settings)

    def _load_image(self, record: FrameRecord) -> np.ndarray:
        return load_image(record, self.calibration, self.settings)

    def _frame_pose(self, record: FrameRecord) -> np.ndarray:
        return frame_pose(record, self.calibration, self.settings)

    def _load_cached(self, record: FrameRecord) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The frame as the cache stores it: image HxWx3 uint8, depth HxW uint16 mm, pose 4x4, K 3x3 (a reader
        that has the mm directly overrides this and skips the metre round trip)."""
        frame = self._load_frame(record)
        return frame.image, depth_m_to_mm(frame.depth), frame.pose, frame.K

    def _ensure_cache(self, base: Path, scene: str, split: str, progress: bool, workers: int | None) -> Path:
        prefix, short, key = self._keys(scene, split)
        final = base / f"{prefix}-{short}"
        if self._valid_entry(final, key):
            return final
        try:
            base.mkdir(parents=True, exist_ok=True)
            self._prune_dead_builds(base)  # a killed build's folder (SIGKILL, Bus error) holds space
            if final.exists():  # a broken entry (e.g. a truncated array): replace it
                shutil.rmtree(final)
            try:
                require_free(base, self._entry_bytes(), f"the frame cache entry {final.name}")
            except DataError:  # stale entries of this family (older sources) would go after the build anyway
                self._prune(base, prefix, final)
                require_free(base, self._entry_bytes(), f"the frame cache entry {final.name}")
            tmp = base / f".{prefix}-{short}.tmp-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
            tmp.mkdir()
        except OSError as exc:
            if is_disk_full(exc):
                raise space_error(base, self._entry_bytes(), "the frame cache") from None
            raise DataError(f"cannot write the frame cache ({exc.strerror or exc}); set PHOTOLOC_CACHE, "
                            "pass cache_dir, or use_cache=False", base) from None
        try:
            self._build(tmp, key, progress, workers)
            try:
                os.rename(tmp, final)
            except OSError:
                if not self._valid_entry(final, key):  # not a concurrent build that won the race
                    raise
        except OSError as exc:
            if is_disk_full(exc):
                raise space_error(base, self._entry_bytes(), f"the frame cache entry {final.name}") from None
            raise DataError(f"cannot write the frame cache ({exc.strerror or exc}); set PHOTOLOC_CACHE, "
                            "pass cache_dir, or use_cache=False", Path(exc.filename or tmp)) from None
        finally:
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        self._prune(base, prefix, final)
        return final

    def _entry_bytes(self) -> int:
        """Bytes a cache entry of these records takes on disk: the arrays, their .npy headers, the manifest."""
        n = len(self.records)
        arrays = sum(int(np.prod(shape)) * np.dtype(_DTYPES[name]).itemsize
                     for name, shape in _expected_shapes(n, self.settings).items())
        return arrays + 4 * 4096 + 4096 + sum(len(r.name) + 4 for r in self.records)

    def _build(self, tmp: Path, key: str, progress: bool, workers: int | None) -> None:
        n = len(self.records)
        # allocated up front: a sparse memory-mapped file on a full disk dies with SIGBUS when written
        arrays = {name: open_memmap_allocated(tmp / f"{name}.npy", _DTYPES[name], shape)
                  for name, shape in _expected_shapes(n, self.settings).items()}
        workers = workers or min(4, os.cpu_count() or 1)
        desc = f"caching {self.records[0].scene}/{self.split} {self.settings.width}x{self.settings.height}"
        pool = ThreadPoolExecutor(max_workers=workers)  # OpenCV / PIL decoding and numpy release the GIL
        try:
            from tqdm import tqdm  # here: ~0.1 s to import, only a build shows a bar

            with tqdm(total=n, desc=desc, unit="frame", disable=not progress) as bar:
                frames = pool.map(self._load_cached, self.records)
                for i, (image, depth_mm, pose, K) in enumerate(frames):
                    arrays["images"][i] = image
                    arrays["depth_mm"][i] = depth_mm
                    arrays["poses"][i] = pose
                    arrays["K"][i] = K
                    if (i + 1) % _FLUSH_EVERY == 0:  # write to disk while the threads decode, not all at the end
                        for array in arrays.values():
                            array.flush()
                    bar.update()
        finally:
            pool.shutdown(wait=True, cancel_futures=True)  # on an error, do not decode the rest first
        for array in arrays.values():
            array.flush()
        del arrays
        manifest = {
            "format_version": CACHE_FORMAT_VERSION,
            "key": key,
            "settings": dataclasses.asdict(self.settings),
            "calibration": self.calibration.to_dict(),
            "scene_dir": str(self.scene_dir),
            "split": self.split,
            "frames": [r.name for r in self.records],
            "sha256": {name: file_sha256(tmp / f"{name}.npy") for name in _ARRAYS},
        }
        with open(tmp / "manifest.json", "w", encoding="utf-8") as fh:
            json.dump(manifest, fh)
            fh.flush()
            os.fsync(fh.fileno())

    def _valid_entry(self, path: Path, key: str) -> bool:
        """Whether the entry at `path` holds this key's frames: its manifest's key and version, the arrays' shapes
        and dtypes, finite poses and intrinsics, and every array's SHA-256 as recorded at the build (a damaged
        entry is reported by a warning and rebuilt)."""
        try:
            if not (path / "manifest.json").is_file():
                return False
            manifest = read_json(path / "manifest.json", "frame cache manifest")
            if (not isinstance(manifest, dict) or manifest.get("key") != key
                    or manifest.get("format_version") != CACHE_FORMAT_VERSION):
                return False
            digests = manifest.get("sha256") if isinstance(manifest.get("sha256"), dict) else {}
            for name, shape in _expected_shapes(len(self.records), self.settings).items():
                arr = np.load(path / f"{name}.npy", mmap_mode="r")
                if arr.shape != shape or arr.dtype != _DTYPES[name]:
                    return False
                if name in ("poses", "K") and not np.all(np.isfinite(arr)):
                    return False  # damaged (NaN/inf written into it): rebuilt from the source files
            for name in _ARRAYS:
                if not verified_sha256(path / f"{name}.npy", digests.get(name)):
                    warnings.warn(f"{path / (name + '.npy')}: frame cache array does not match its SHA-256 (edited or "
                                  "damaged since it was built); rebuilding the entry from the source files",
                                  stacklevel=3)
                    return False
        except (OSError, ValueError):  # DataError is a ValueError
            return False
        return True

    @staticmethod
    def _prune(base: Path, prefix: str, keep: Path) -> None:
        """Delete stale entries of this family and temporary folders of dead builds on this host."""
        for entry in base.iterdir():
            if entry.name.startswith(prefix + "-") and entry != keep:
                shutil.rmtree(entry, ignore_errors=True)
        FrameStore._prune_dead_builds(base)

    @staticmethod
    def _prune_dead_builds(base: Path) -> None:
        """Delete the temporary folders (`.<entry>.tmp-HOST-PID-XXXX`) of builds whose process is gone."""
        for entry in base.iterdir():
            name = entry.name
            if name.startswith(".") and ".tmp-" in name:
                parts = name.rsplit(".tmp-", 1)[1].rsplit("-", 2)
                if len(parts) == 3 and parts[1].isdigit() and not owner_alive(parts[0], int(parts[1])):
                    shutil.rmtree(entry, ignore_errors=True)

    # --- access -------------------------------------------------------------------------------------
    @property
    def arrays(self) -> dict[str, np.ndarray] | None:
        """The read-only memory-mapped cache arrays (None when uncached)."""
        if self.cache_path is None:
            return None
        if self._arrays is None:
            self._arrays = {name: np.load(self.cache_path / f"{name}.npy", mmap_mode="r") for name in _ARRAYS}
        return self._arrays

    def __len__(self) -> int:
        return len(self.records)

    def frame(self, i: int) -> Frame:
        """Frame i: image HxWx3 uint8, depth HxW float32 m (0 invalid), pose 4x4 c2w float64, K 3x3."""
        self._check_index(i)
        arrays = self.arrays
        if arrays is None:
            return self._load_frame(self.records[i])
        return Frame(image=np.array(arrays["images"][i]), depth=depth_mm_to_m(arrays["depth_mm"][i]),
                     pose=np.array(arrays["poses"][i]), K=np.array(arrays["K"][i]))

    def image(self, i: int) -> np.ndarray:
        """Frame i's HxWx3 uint8 RGB image (== frame(i).image); uncached, only the colour file is decoded."""
        self._check_index(i)
        arrays = self.arrays
        if arrays is None:
            return self._load_image(self.records[i])
        return np.array(arrays["images"][i])

    def poses(self) -> np.ndarray:
        """Nx4x4 float64 camera-to-world poses of all frames (== frame(i).pose: the colour camera's when
        registered). From the cache arrays, else from the pose files alone (no image is decoded); the
        uncached result is read once and kept. Returns a fresh writable copy."""
        if self.arrays is not None:
            return np.array(self.arrays["poses"], dtype=np.float64)
        if self._poses is None:
            poses = np.stack([self._frame_pose(r) for r in self.records])
            poses.setflags(write=False)
            self._poses = poses
        return self._poses.copy()

    def positions(self) -> np.ndarray:
        """Nx3 float64 camera centres in the world (metres), the translations of `poses()`."""
        return np.ascontiguousarray(self.poses()[:, :3, 3])

    def quaternions(self) -> np.ndarray:
        """Nx4 float64 unit quaternions (w, x, y, z), w >= 0, of the rotations of `poses()` (== frame(i).quaternion)."""
        return quaternion_from_rotation(self.poses()[:, :3, :3]).reshape(len(self), 4)

    def _check_index(self, i: int) -> None:
        n = len(self.records)
        if not -n <= i < n:
            raise IndexError(f"frame index {i} out of range for {n} frames")

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_arrays"] = None
        return state

    def __repr__(self) -> str:
        where = self.cache_path if self.cache_path is not None else "uncached"
        return (f"FrameStore({self.scene_dir}, split={self.split!r}, {len(self)} frames, "
                f"{self.settings.width}x{self.settings.height}, {where})")
