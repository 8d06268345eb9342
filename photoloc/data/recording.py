"""A recording as it is: frames listed by a reader (TUM RGB-D, ScanNet, nerfstudio, ROS bags), served as a FrameStore.

Each reader (photoloc.data.tum, .scannet, .nerfstudio) turns its layout into `Recording`s: per kept frame the
colour file, the depth file, a timestamp (s) and the colour camera's camera-to-world pose (metres), plus the
recording's colour intrinsics, lens distortion, depth unit and what was skipped (and why); a ROS bag's frames are
messages, decoded by the Recording's `frames` object (photoloc.data.rosbag.BagFrames). `open_recordings`
puts recordings into a `RecordingStore`, a photoloc.data.cache.FrameStore: the same cache, PairDataset,
views and map localizer as 7-Scenes. Depth is registered to the colour image in all these layouts (1:1
pixels; a depth image of another size, e.g. ScanNet's, is resized to the colour frame's size).

Preparing one frame: colour decoded by photoloc.data.images.read_color; depth read as stored (16-bit PNG
units, or a .npy of float metres) and multiplied by the recording's `depth_scale` (metres per unit, TUM 1/5000,
ScanNet 1/1000); with distortion coefficients (OpenCV k1 k2 p1 p2 k3) both are undistorted at their native
size with the same map (OpenCV remap: colour bilinear, depth nearest) keeping the intrinsics K; then resized
to the settings' size (colour PIL bilinear, depth photoloc.data.depth.resize_depth) and the depth quantised
to mm as the cache stores it. For the cache, 16-bit depth stays in its units through these steps (nearest and
min-pool pick values; resize_depth_units) and one lookup table turns units into mm: the same values, ~4x faster.

Splits (`select`): "all"; "train" / "test": time blocks of every recording (blocks of `block_s` seconds from
its first frame; the last `test_share` of each block's time is test, the rest train), or with `test_list` the
frames listed there are test and the rest train; anything else: comma-separated recording names, whole.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from photoloc.data.cache import FrameStore, default_cache_dir, file_stat
from photoloc.data.camera import MAX_TRANSLATION_M, Calibration, Intrinsics, check_translation
from photoloc.data.depth import depth_m_to_mm, depth_mm_to_m, resize_depth, resize_depth_units
from photoloc.data.depthunit import DEPTH_MEDIAN_RANGE_M  # re-exported: one definition
from photoloc.data.frames import Frame, FrameRecord, FrameSettings, resize_image
from photoloc.data.images import read_color, read_depth_png
from photoloc.errors import ConfigError, DataError

__all__ = ["RecordingSettings", "Recording", "RecordingFrame", "RecordingStore", "open_recordings", "select",
           "read_text", "find_folders", "apply_pose_file", "listed_file",
           "read_depth_units", "check_depth_scale", "depth_coverage", "DEPTH_MEDIAN_RANGE_M"]



@dataclass
class RecordingSettings:
    """`data.recording.*`: how a recording (TUM / ScanNet / nerfstudio layout) is read and split."""

    calibration: str = "auto"  #: tum: auto | ros | fr1 | fr2 | fr3 | "fx fy cx cy [k1 k2 p1 p2 k3]" | FILE (.json/.txt)
    depth_factor: float = 0.0  #: depth units per metre (0: the format's: TUM 5000, ScanNet 1000)
    #: colour-depth association limit (s); None: the format's (0.02 s as the TUM benchmark's associate.py; a
    #: RealSense SDK bag: one frame period of its slower stream, whose depth and colour run on their own clocks)
    max_diff_s: Optional[float] = None
    offset_s: float = 0.0  #: tum: time offset added to the depth timestamps before associating
    gt_max_diff_s: float = 0.02  #: tum: ground truth needed within this of the colour time on both sides
    block_s: float = 10.0  #: train/test split: time blocks of this length (seconds)
    test_share: float = 0.25  #: ... the last share of each block is test
    test_list: Optional[str] = None  #: a file listing the test frames (colour file names or timestamps)
    check_depth: bool = True  #: refuse a wrong depth unit (photoloc.data.depthunit: the warp, else the range)
    undistort: bool = True  #: undistort with the calibration's coefficients (False: refuse distorted cameras)
    # rosbag (photoloc.data.rosbag): which topics hold what; None = found by message type (exactly one candidate)
    color_topic: Optional[str] = None  #: rosbag: colour sensor_msgs/Image or CompressedImage topic
    depth_topic: Optional[str] = None  #: rosbag: depth Image topic (16UC1 mm, 32FC1 m) or compressedDepth
    info_topic: Optional[str] = None  #: rosbag: CameraInfo topic (None: the colour topic's namespace, or the only one)
    pose_topic: Optional[str] = None  #: rosbag: PoseStamped / PoseWithCovarianceStamped / Odometry / TransformStamped
    tf_parent: Optional[str] = None  #: rosbag: poses from /tf (+ /tf_static): the world frame ...
    tf_child: Optional[str] = None  #: rosbag: ... and the camera frame (None: the colour images' frame_id)
    pose_file: Optional[str] = None  #: rosbag: a TUM trajectory file (relative to the bag's folder) for the poses
    #: any format: the poses from this TUM trajectory file (e.g. MAP/trajectory.txt of `photoloc map build --poses
    #: estimate`), interpolated at each frame's timestamp, instead of the recording's own (photoloc.data.formats)
    poses: Optional[str] = None
    allow_outside: bool = False  #: list files (rgb.txt, file_path) may name files outside the recording's folder

    def validate(self) -> None:
        for name in ("max_diff_s", "gt_max_diff_s", "block_s"):
            value = getattr(self, name)
            if name == "max_diff_s" and value is None:
                continue
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value > 0):
                raise ConfigError(f"data.recording.{name}={value!r}: must be a positive number (seconds)")
        if not (isinstance(self.depth_factor, (int, float)) and np.isfinite(self.depth_factor)
                and self.depth_factor >= 0):
            raise ConfigError(f"data.recording.depth_factor={self.depth_factor!r}: must be >= 0 (0 = the format's)")
        if not (isinstance(self.test_share, (int, float)) and 0 < self.test_share < 1):
            raise ConfigError(f"data.recording.test_share={self.test_share!r}: must be in (0, 1)")
        if not (isinstance(self.offset_s, (int, float)) and np.isfinite(self.offset_s)):
            raise ConfigError(f"data.recording.offset_s={self.offset_s!r}: must be a finite number (seconds)")
        given = [k for k in ("pose_topic", "tf_parent", "pose_file", "poses") if getattr(self, k)]
        if len(given) > 1:
            raise ConfigError(f"data.recording: {' and '.join(given)} both set; the poses come from one of "
                              "pose_topic, tf_parent (/tf), pose_file, poses")
        if self.tf_child and not self.tf_parent:
            raise ConfigError("data.recording.tf_child needs data.recording.tf_parent (the world frame of /tf)")

    def __post_init__(self) -> None:
        self.validate()

    def association_s(self, default: float = 0.02) -> float:
        """The colour-depth association limit (s): max_diff_s, or the format's `default` when it is None."""
        return float(default if self.max_diff_s is None else self.max_diff_s)


@dataclass(frozen=True)
class RecordingFrame(FrameRecord):
    """A FrameRecord of one recorded frame: `sequence` is the recording, `frame` its index among the recording's
    kept frames (pairs at a gap are consecutive kept frames), `timestamp` its colour time (s); pose_path is the
    file the pose came from."""

    timestamp: float = 0.0


@dataclass
class Recording:
    """One recording's kept frames. poses: Nx4x4 float64 camera-to-world of the colour camera (metres), or, with
    has_poses False (a recording without poses: no groundtruth.txt, a bag without a pose source), identity
    placeholders that nothing may use as poses (photoloc.data.formats.open_dataset refuses such a store unless asked
    for frames only, e.g. by the mapper that estimates them);
    timestamps: N float64 s; intrinsics: the colour camera at its native size; distortion: OpenCV (k1, k2, p1,
    p2, k3) or None; depth_scale: metres per stored depth unit; skipped: {reason: count}; sources: files the
    listing read (for the cache key)."""

    name: str
    folder: Path
    color_paths: list[Path]
    depth_paths: list[Path]
    timestamps: np.ndarray
    poses: np.ndarray
    intrinsics: Intrinsics
    depth_scale: float
    pose_path: Path
    distortion: tuple[float, ...] | None = None
    skipped: dict[str, int] = field(default_factory=dict)
    sources: list[Path] = field(default_factory=list)
    names: list[str] = field(default_factory=list)  #: per frame, the colour file as listed (test_list matches it)
    format: str = ""
    color_resize: bool = False  #: colour files of another size are resized to the intrinsics' size (ScanNet)
    #: frames held as messages, not files (photoloc.data.rosbag.BagFrames): .color(i) HxWx3 uint8 RGB,
    #: .depth_units(i) HxW as stored, .digest(i), .key (for the cache key); None: color_paths / depth_paths
    frames: object | None = None
    has_poses: bool = True
    #: depth in its own camera (a RealSense bag): the depth camera and depth-to-colour transform; the store
    #: registers each depth image into the colour camera (photoloc.data.depth.register_depth, as 7-Scenes). None:
    #: the depth is registered to colour already (1:1 pixels)
    calibration: Calibration | None = None
    extra: dict = field(default_factory=dict)  #: more facts for `photoloc info` (e.g. a RealSense bag's streams)

    def __post_init__(self) -> None:
        n = len(self.color_paths)
        if not (len(self.depth_paths) == len(self.timestamps) == len(self.poses) == n):
            raise ValueError("a recording's lists must have one length")
        if not self.names:
            self.names = [p.name for p in self.color_paths]
        poses = np.asarray(self.poses, dtype=np.float64).reshape(-1, 4, 4)
        far = np.flatnonzero(np.nanmax(np.abs(poses[:, :3, 3]), axis=1, initial=0.0) > MAX_TRANSLATION_M)
        if len(far):  # every reader's poses pass here: one check (photoloc.data.camera.check_translation)
            i = int(far[0])
            check_translation(poses[i, :3, 3], f"{self.name}: frame {i} ({self.names[i]}): pose", self.pose_path)

    def subset(self, keep: np.ndarray) -> "Recording":
        """The recording with only frames `keep` (indices, increasing); a bag's frames follow (BagFrames.subset)."""
        keep = np.asarray(keep, dtype=np.int64)
        return dataclasses.replace(
            self, color_paths=[self.color_paths[k] for k in keep], depth_paths=[self.depth_paths[k] for k in keep],
            timestamps=self.timestamps[keep], poses=self.poses[keep], names=[self.names[k] for k in keep],
            frames=self.frames.subset(keep) if self.frames is not None else None, skipped=dict(self.skipped),
            sources=list(self.sources), extra=dict(self.extra))

    @property
    def summary(self) -> dict:
        """What was kept and skipped, the time span and path length (m; None without poses), for `photoloc info`."""
        steps = np.linalg.norm(np.diff(self.poses[:, :3, 3], axis=0), axis=1) if len(self.poses) > 1 else [0.0]
        span = float(self.timestamps[-1] - self.timestamps[0]) if len(self.timestamps) else 0.0
        return {"recording": self.name, "format": self.format, "frames": len(self.color_paths),
                "skipped": dict(self.skipped), "time_span_s": span,
                "path_length_m": float(np.sum(steps)) if self.has_poses else None,
                "poses": str(self.pose_path) if self.has_poses else None,
                "intrinsics": self.intrinsics.to_dict(), "distortion": list(self.distortion or []),
                "depth_scale_m_per_unit": self.depth_scale, **self.extra}


# --- reading one frame ----------------------------------------------------------------------------------
def read_depth_units(path: str | os.PathLike) -> np.ndarray:
    """A depth image as stored: HxW uint16 units (16-bit single-channel PNG) or HxW float32 (.npy, metres).

    A colour, 8-bit or 32-bit-float image where 16-bit units are expected -> DataError naming the file."""
    path = Path(path)
    if path.suffix == ".npy":
        try:
            arr = np.load(path)
        except FileNotFoundError:
            raise DataError("depth file not found", path) from None
        except (OSError, ValueError) as exc:
            raise DataError(f"cannot read depth array ({exc})", path) from None
        if arr.ndim == 3 and arr.shape[2] == 1:
            arr = arr[..., 0]
        if arr.ndim != 2 or arr.dtype.kind not in "fiu":
            raise DataError(f"depth array must be HxW numbers, got {arr.shape} {arr.dtype}", path)
        return arr
    return read_depth_png(path)


_MAPS: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}


def _undistort_maps(intr: Intrinsics, distortion: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    key = (intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height, tuple(distortion))
    if key not in _MAPS:
        _MAPS[key] = cv2.initUndistortRectifyMap(intr.matrix(), np.asarray(distortion, np.float64), None,
                                                 intr.matrix(), (intr.width, intr.height), cv2.CV_32FC1)
    return _MAPS[key]


@functools.lru_cache(maxsize=8)
def _mm_table(depth_scale: float, max_depth_m: float | None) -> np.ndarray:
    """65536 uint16: stored depth unit -> mm as the float path gives it (float32 unit x scale, 0 beyond max_depth_m,
    rounded to mm by depth_m_to_mm)."""
    metres = np.arange(65536, dtype=np.float32) * np.float32(depth_scale)
    if max_depth_m is not None:
        metres[metres > max_depth_m] = 0.0
    table = depth_m_to_mm(metres)
    table.setflags(write=False)
    return table


class RecordingStore(FrameStore):
    """A FrameStore over Recordings (photoloc.data.tum, .scannet, .nerfstudio). `summary` lists per recording
    what was kept and skipped."""

    recordings: dict[str, Recording]

    @property
    def has_poses(self) -> bool:
        """Whether every recording of the store has poses (False: identity placeholders, Recording.has_poses)."""
        return all(r.has_poses for r in self.recordings.values())

    def _keys(self, scene: str, split: str) -> tuple[str, str, str]:
        """As FrameStore's, with the camera (intrinsics, distortion, depth unit) and a bag's topics in the family:
        stores of one recording read with two calibrations (or topics) are two entries side by side, neither
        pruning the other."""
        prefix, short, key = super()._keys(scene, split)
        camera = [[r.intrinsics.to_dict(), list(r.distortion or []), r.depth_scale]
                  + ([r.frames.topics] if r.frames is not None else [])
                  + ([r.calibration.to_dict()] if r.calibration is not None else []) for r in self.recordings.values()]
        return f"{prefix}{hashlib.sha256(repr(camera).encode()).hexdigest()[:6]}", short, key

    def _source_key(self) -> list:
        per_recording = [[r.name, r.format, r.depth_scale, list(r.distortion or []), [file_stat(p) for p in r.sources],
                          hashlib.sha256(np.ascontiguousarray(r.poses).tobytes()).hexdigest(),
                          r.frames.key if r.frames is not None else None]
                         for r in self.recordings.values()]
        return [[f.name, f.timestamp] + file_stat(f.color_path) + file_stat(f.depth_path) for f in self.records] + [
            per_recording]

    def _where(self, record: RecordingFrame) -> tuple[Recording, int]:
        return self.recordings[record.sequence], record.frame

    def color_native(self, rec: Recording, i: int) -> np.ndarray:
        """Frame i of `rec`: its colour at the camera's native size, HxWx3 uint8 RGB, undistorted."""
        image = rec.frames.color(i) if rec.frames is not None else read_color(rec.color_paths[i])
        intr = rec.intrinsics
        if rec.color_resize:
            image = resize_image(image, intr.width, intr.height)
        if image.shape[:2] != (intr.height, intr.width):
            raise DataError(f"colour image is {image.shape[1]}x{image.shape[0]}, the calibration says "
                            f"{intr.width}x{intr.height}", rec.color_paths[i])
        if rec.distortion is not None:
            import cv2

            mx, my = _undistort_maps(intr, rec.distortion)
            image = cv2.remap(image, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        return image

    def _load_image(self, record: RecordingFrame) -> np.ndarray:
        rec, i = self._where(record)
        return np.ascontiguousarray(resize_image(self.color_native(rec, i), self.settings.width, self.settings.height))

    def _frame_pose(self, record: RecordingFrame) -> np.ndarray:
        rec, i = self._where(record)
        return rec.poses[i].copy()

    def depth_m(self, rec: Recording, i: int) -> np.ndarray:
        """Frame i of `rec`: its depth at the colour camera's native size, float32 metres, 0 = invalid."""
        raw = rec.frames.depth_units(i) if rec.frames is not None else read_depth_units(rec.depth_paths[i])
        if rec.calibration is not None:
            return self._registered_m(rec, raw)
        return self._depth_native(rec, raw) * np.float32(rec.depth_scale)

    @staticmethod
    def _registered_m(rec: Recording, raw: np.ndarray) -> np.ndarray:
        """Depth as stored in its own camera (rec.calibration) -> float32 metres in the colour camera at its native
        size (register_depth_filled: back-projected, moved by depth_to_color, z-buffered, no holes where the depth
        camera is the wider; the pinhole colour K, so it fits the undistorted colour image), 0 = invalid."""
        from photoloc.data.depth import register_depth_filled

        with np.errstate(invalid="ignore"):
            metres = np.where(np.isfinite(raw) & (raw > 0), raw, 0).astype(np.float32) * np.float32(rec.depth_scale)
        d = rec.calibration.depth
        if metres.shape != (d.height, d.width):
            raise DataError(f"depth image is {metres.shape[1]}x{metres.shape[0]}, the depth camera's calibration "
                            f"says {d.width}x{d.height}", rec.depth_paths[0])
        return register_depth_filled(metres, rec.calibration)

    def _depth_mm(self, rec: Recording, i: int) -> np.ndarray:
        """Frame i of `rec` as the cache stores its depth: HxW uint16 mm at the settings' size, 0 = invalid.

        16-bit units stay integers through the native resize, undistortion (nearest) and the min-pool resize, then
        one lookup table gives mm: the same values as converting to metres first (each step picks or takes the
        minimum of values, and units -> float32 m -> rounded mm, with max_depth_m, is monotone), ~4x faster."""
        raw = rec.frames.depth_units(i) if rec.frames is not None else read_depth_units(rec.depth_paths[i])
        w, h = self.settings.width, self.settings.height
        if raw.dtype != np.uint16 or rec.calibration is not None:  # float metres (.npy, 32FC1), or registered here
            depth = resize_depth(self._registered_m(rec, raw) if rec.calibration is not None else
                                 self._depth_native(rec, raw) * np.float32(rec.depth_scale), w, h)
            if self.settings.max_depth_m is not None:
                depth[depth > self.settings.max_depth_m] = 0.0
            return depth_m_to_mm(depth)
        units = resize_depth_units(self._depth_native(rec, raw), w, h)
        return _mm_table(rec.depth_scale, self.settings.max_depth_m)[units]

    def _depth_native(self, rec: Recording, raw: np.ndarray) -> np.ndarray:
        """A depth image as stored (uint16 units, or float m with NaN / <= 0 invalid) at the colour camera's native
        size and undistorted (nearest); uint16 stays uint16 units, float becomes float32 m with 0 invalid."""
        if raw.dtype != np.uint16:
            raw = np.where(np.isfinite(raw) & (raw > 0), raw, 0).astype(np.float32)
        intr = rec.intrinsics
        if raw.shape != (intr.height, intr.width):  # e.g. nerfstudio: ARKit depth 256x192 for a larger image
            raw = (resize_depth_units if raw.dtype == np.uint16 else resize_depth)(raw, intr.width, intr.height)
        if rec.distortion is not None:
            import cv2

            mx, my = _undistort_maps(intr, rec.distortion)
            raw = cv2.remap(raw, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        return raw

    def _load_cached(self, record: RecordingFrame) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        rec, i = self._where(record)
        w, h = self.settings.width, self.settings.height
        return (self._load_image(record), self._depth_mm(rec, i), self._frame_pose(record),
                self.calibration.color.scaled(w, h).matrix())

    def _load_frame(self, record: RecordingFrame) -> Frame:
        image, depth_mm, pose, K = self._load_cached(record)
        return Frame(image=image, depth=depth_mm_to_m(depth_mm), pose=pose, K=K)

    @property
    def summary(self) -> list[dict]:
        return [r.summary for r in self.recordings.values()]


# --- finding recordings ---------------------------------------------------------------------------------
def read_text(path: Path, what: str) -> str:
    """A text file (UTF-8, a byte-order mark allowed); DataError naming it when absent or unreadable."""
    try:
        return Path(path).read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise DataError(f"{what} not found", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read the {what} ({exc})", path) from None


def listed_file(folder: Path, name: object, options: RecordingSettings, where: str, list_path: Path) -> Path:
    """FOLDER/NAME for a file that a list names (TUM rgb.txt / depth.txt, nerfstudio's file_path): DataError naming
    the list and `where` when NAME is not a non-empty string, or when it leads outside FOLDER (an absolute path,
    `..`: judged on the names, so a folder inside it that is a symbolic link still reads) unless
    options.allow_outside (data.recording.allow_outside=true)."""
    if not isinstance(name, str) or not name.strip():
        raise DataError(f"{where}: the file name must be a non-empty string, got {name!r}", list_path)
    root = Path(os.path.normpath(Path(folder).absolute()))
    path = Path(os.path.normpath(root / name))
    if not options.allow_outside and not path.is_relative_to(root):
        raise DataError(f"{where} {name!r} is outside the recording's folder {root}; set "
                        "data.recording.allow_outside=true to read files from elsewhere", list_path)
    return path


def find_folders(root: str | os.PathLike, is_recording, what: str) -> list[Path]:
    """[ROOT] when is_recording(ROOT), else ROOT's sub-folders that are (sorted): the recordings = sequences.
    DataError naming ROOT when it is absent or holds none (`what` describes the layout)."""
    root = Path(root).absolute()
    if is_recording(root):
        return [root]
    if not root.is_dir():
        raise DataError("data folder not found", root)
    found = sorted(p for p in root.iterdir() if is_recording(p))
    if not found:
        raise DataError(f"no {what} here, nor in a sub-folder", root)
    return found


# --- poses from a trajectory file -------------------------------------------------------------------------
#: a trajectory sample this close to a frame's time (s) is the frame's own (TUM files keep 6 decimals)
SAME_TIME_S = 1e-6


def apply_pose_file(rec: Recording, path: str | os.PathLike, max_diff_s: float = 0.02) -> Recording:
    """`rec` with the poses of the TUM trajectory file `path` (photoloc.data.tum.read_trajectory: a bad line is a
    DataError naming the file and line), interpolated at each frame's timestamp (tum.interpolate_poses: linear +
    Slerp, a sample within max_diff_s on both sides; a frame at a sample's time takes it as is). Frames outside the
    file's time span or between samples farther apart are left out and counted in `skipped` (a sample within
    SAME_TIME_S of a frame is its pose as is: the file's 6 decimals); DataError naming the
    file when no frame is covered (e.g. the trajectory of another recording, or other timestamps)."""
    from photoloc.data.tum import interpolate_poses, read_trajectory

    path = Path(path).absolute()
    times, poses = read_trajectory(path)
    t = rec.timestamps
    ok, out = interpolate_poses(times, poses, t, max_diff_s)
    # a sample within the file's 6-decimal rounding of a frame's time is that frame's pose (a bag's nanosecond
    # stamps written by write_trajectory): taken as is, not interpolated with neighbours a frame period away
    j = np.clip(np.searchsorted(times, t), 1, len(times) - 1) if len(times) > 1 else np.zeros(len(t), np.int64)
    nearest = np.where(np.abs(times[j - 1] - t) < np.abs(times[j] - t), j - 1, j) if len(times) > 1 else j
    same = np.abs(times[nearest] - t) <= SAME_TIME_S
    ok, out[same] = ok | same, poses[nearest[same]]
    outside = (t < times[0] - 1e-9) | (t > times[-1] + 1e-9)
    if not np.any(ok):
        raise DataError(f"no frame of {rec.name} lies within its poses' time span with a pose within "
                        f"{max_diff_s:g} s (frames {t.min():.3f}-{t.max():.3f} s, {len(t)} frames; poses "
                        f"{times[0]:.3f}-{times[-1]:.3f} s, {len(times)} poses): not this recording's trajectory?",
                        path)
    keep = np.flatnonzero(ok)
    new = rec.subset(keep) if len(keep) < len(t) else dataclasses.replace(rec, skipped=dict(rec.skipped),
                                                                          sources=list(rec.sources))
    new.poses = out[keep]
    new.has_poses = True
    new.pose_path = path
    new.sources = new.sources + [path]
    new.skipped[f"outside the poses' time span ({path.name})"] = int(np.count_nonzero(outside))
    new.skipped[f"no pose within {max_diff_s:g} s in {path.name}"] = int(np.count_nonzero(~ok & ~outside))
    return new


# --- checks -----------------------------------------------------------------------------------------------
def depth_coverage(depth_m: np.ndarray) -> float:
    """Fraction of pixels with valid (finite, > 0) depth."""
    d = np.asarray(depth_m)
    return float(np.mean(np.isfinite(d) & (d > 0)))


def check_depth_scale(store: RecordingStore, rec: Recording, samples: int = 5, factor_hint: str = "") -> float:
    """The median valid depth (m) of `rec`'s sampled frames once its depth unit passed
    photoloc.data.depthunit.require_depth_unit (the warp where rec has poses, else the range); DataError naming a
    depth file when it fails or when no sampled frame has any depth."""
    from photoloc.data.depthunit import require_depth_unit

    return require_depth_unit(store, rec, factor_hint).median_m


# --- splits ---------------------------------------------------------------------------------------------
def _read_list(path: Path) -> set[str]:
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except OSError as exc:
        raise DataError(f"cannot read the test list ({exc.strerror or exc})", path) from None
    items = {ln.split()[0] for ln in lines if ln.strip() and not ln.lstrip().startswith("#")}
    if not items:
        raise DataError("the test list names no frame", path)
    return items


def select(rec: Recording, split: str, options: RecordingSettings) -> np.ndarray:
    """Indices of `rec`'s frames in split "all", "train" or "test" (module docstring: time blocks or test_list)."""
    n = len(rec.color_paths)
    if split == "all":
        return np.arange(n)
    if options.test_list:
        listed = _read_list(Path(options.test_list))
        is_test = np.array([(name in listed or Path(name).name in listed or f"{t:.6f}" in listed)
                            for name, t in zip(rec.names, rec.timestamps)], dtype=bool)
    else:
        t = rec.timestamps - rec.timestamps[0]
        phase = np.mod(t, options.block_s) / options.block_s
        is_test = phase >= 1.0 - options.test_share
    return np.flatnonzero(is_test if split == "test" else ~is_test)


def _names(value: str) -> list[str]:
    return [n.strip() for n in str(value).split(",") if n.strip()]


def open_recordings(recordings: list[Recording], split: str, options: RecordingSettings,
                    settings: FrameSettings = FrameSettings(), scene: str = "", scene_dir: Path | None = None,
                    cache_dir: str | os.PathLike | None = None, use_cache: bool = True, progress: bool = True,
                    workers: int | None = None, factor_hint: str = "") -> RecordingStore:
    """The RecordingStore of `split` ("all" | "train" | "test" | recording names, comma-separated) over
    `recordings` (all of one camera: their intrinsics must agree). Checks the depth unit (check_depth_scale:
    the warp where there are poses, else the range) unless options.check_depth is off; prints each recording's
    summary when `progress`."""
    if not recordings:
        raise DataError("no recording found", scene_dir)
    by_name = {r.name: r for r in recordings}
    if split in ("all", "train", "test"):
        chosen = {r.name: select(r, split, options) for r in recordings}
    else:
        unknown = [n for n in _names(split) if n not in by_name]
        if unknown or not _names(split):
            raise ConfigError(f"split {split!r}: unknown recording(s) {unknown}; recordings here: {sorted(by_name)} "
                              "(or use train / test / all)")
        chosen = {n: np.arange(len(by_name[n].color_paths)) for n in _names(split)}
    first = by_name[next(iter(chosen))]
    for name in chosen:
        r = by_name[name]
        if r.intrinsics != first.intrinsics or r.distortion != first.distortion:
            raise DataError(f"recording {name} has another camera ({r.intrinsics}) than {first.name} "
                            f"({first.intrinsics}): one store holds one camera", r.folder)
    records = [RecordingFrame(scene or first.name, name, int(i), by_name[name].color_paths[i],
                              by_name[name].depth_paths[i], by_name[name].pose_path,
                              float(by_name[name].timestamps[i]))
               for name, idx in chosen.items() for i in idx]
    if not records:
        raise DataError(f"no frames in split {split!r} (see data.recording.block_s / test_share / test_list)",
                        scene_dir or first.folder)
    store = RecordingStore(records, Calibration.registered(first.intrinsics), settings, None,
                           Path(scene_dir or first.folder), split)
    store.recordings = {n: by_name[n] for n in chosen}
    if options.check_depth:
        for name in chosen:
            check_depth_scale(store, by_name[name], factor_hint=factor_hint)
    if progress:
        for s in store.summary:
            skipped = ", ".join(f"{v} {k}" for k, v in s["skipped"].items() if v) or "none"
            path = f"path {s['path_length_m']:.2f} m" if s["path_length_m"] is not None else "no poses"
            print(f"{s['format']} {s['recording']}: {s['frames']} frames kept, skipped: {skipped}; "
                  f"{s['time_span_s']:.1f} s, {path}", file=sys.stderr)
    if use_cache:
        base = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        store.cache_path = store._ensure_cache(base, records[0].scene, split.replace(",", "+"), progress, workers)
    return store


def settings_from_config(d: dict) -> tuple[RecordingSettings, FrameSettings]:
    """(RecordingSettings, FrameSettings) of a training config's data section (a DataConfig as dict)."""
    raw = d.get("recording") or {}
    if dataclasses.is_dataclass(raw):
        raw = dataclasses.asdict(raw)
    try:
        options = RecordingSettings(**dict(raw))
    except TypeError as exc:
        raise ConfigError(f"bad data.recording settings: {exc}") from None
    return options, FrameSettings(width=int(d.get("width", 320)), height=int(d.get("height", 240)))
