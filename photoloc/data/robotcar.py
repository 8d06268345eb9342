"""Oxford RobotCar, read as downloaded: centre-camera images, INS (or VO) poses and LIDAR turned into sparse depth.

    store = open_robotcar("data/robotcar", ["2014-05-14-13-59-05"], FrameSettings(320, 240))
    pairs = PairDataset(store, gap=1)                   # the same FrameStore / PairDataset path as 7-Scenes

Layout (as the dataset's tar files extract, plus the SDK's `models/` and `extrinsics/` folders; docs/robotcar.md):

    ROOT/<traversal>/stereo/centre/<t>.png     8-bit single-channel raw Bayer (GBRG), t = UNIX time in microseconds
    ROOT/<traversal>/stereo.timestamps         lines "t chunk" (optional: else the folder's file names)
    ROOT/<traversal>/gps/ins.csv               timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,
                                               utm_zone,velocity_north,velocity_east,velocity_down,roll,pitch,yaw
    ROOT/<traversal>/vo/vo.csv                 optional: source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw
    ROOT/<traversal>/lms_front/<t>.bin         2D push-broom scans: float64 (x, y, reflectance) triples, metres
    ROOT/<traversal>/ldmrs/<t>.bin             optional 3D scans: float64 (x, y, z) triples
    ROOT/models/stereo_narrow_left.txt         "fx fy cx cy" then G_camera_image (4x4): the centre camera
    ROOT/models/stereo_narrow_left_distortion_lut.bin   float64 [2, H*W]: distorted (u; v) of each undistorted pixel
    ROOT/extrinsics/{stereo,ins,lms_front,ldmrs}.txt    "x y z roll pitch yaw" of the sensor in the vehicle frame

Conventions (those of the SDK): a transform from "x y z roll pitch yaw" is [Rz(yaw) Ry(pitch) Rx(roll) | xyz];
extrinsics map sensor points into the vehicle frame (x forward, y right, z down; `stereo.txt` is the identity,
so the vehicle frame is the camera's); G_camera_image maps optical points (x right, y down, z forward) into the
camera frame; an INS row is the INS's pose in (northing, easting, down). World frame: north-east-down metres
with its origin at `origin` (default: the first INS position of the first training traversal), so every
traversal of a run shares one frame and positions stay small (float32 tensors). Poses are the optical camera's,
camera-to-world, interpolated at each image's timestamp (linear position, scipy Slerp rotation).

Per image: demosaiced with OpenCV (GBRG, the SDK's pattern for the stereo cameras), shrunk to the training size
(INTER_AREA) and undistorted there with the LUT resampled to that size (one remap: 16x less work than
undistorting 1280x960 first; at the native size it is exactly the SDK's bilinear LUT lookup). Depth: the scans
taken while the vehicle was between `behind_m` behind and `ahead_m` ahead of the image position (and within
`window_s` seconds) are placed in the world with the pose source at their own timestamps, transformed into the
camera and z-buffered (photoloc.data.depth.project_points_to_depth), kept below `max_range_m` (paper: 20 m).
Skipped, with counts in `RobotCarStore.summary`: images outside the INS time range or listed but absent,
scans outside the pose source's range or corrupt (size not a multiple of 3 float64). Errors (DataError naming
the file): no ins.csv, missing models or extrinsics, an image that is not 8-bit raw Bayer, a LUT of the wrong
size.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import sys
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

import cv2
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from photoloc.data.cache import FrameStore, _stat, default_cache_dir
from photoloc.data.camera import Calibration, Intrinsics
from photoloc.data.depth import depth_m_to_mm, depth_mm_to_m, project_points_to_depth
from photoloc.data.sevenscenes import Frame, FrameRecord, FrameSettings
from photoloc.errors import ConfigError, DataError

CAMERA_FOLDER = "stereo/centre"
CAMERA_MODEL = "stereo_narrow_left"  #: the SDK's model of the centre camera (the narrow pair's left)
BAYER_TO_RGB = getattr(cv2, "COLOR_BayerGBRG2RGB", cv2.COLOR_BayerGR2RGB)  #: stereo cameras: GBRG (SDK image.py)
LIDARS = {"lms_front": False, "ldmrs": True}  #: lidar -> whether its triples are 3D (else x, y, reflectance)
SCENE = "robotcar"


# --- transforms -----------------------------------------------------------------------------------------
def se3_from_xyzrpy(xyzrpy: np.ndarray) -> np.ndarray:
    """(..., 6) x y z roll pitch yaw (metres, radians) -> (..., 4, 4) [Rz(yaw) Ry(pitch) Rx(roll) | xyz]."""
    v = np.asarray(xyzrpy, np.float64)
    flat = v.reshape(-1, 6)
    T = np.zeros((len(flat), 4, 4))
    T[:, :3, :3] = Rotation.from_euler("ZYX", flat[:, [5, 4, 3]]).as_matrix()
    T[:, :3, 3] = flat[:, :3]
    T[:, 3, 3] = 1.0
    return T.reshape(v.shape[:-1] + (4, 4))


def xyzrpy_from_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of se3_from_xyzrpy: (..., 4, 4) -> (..., 6)."""
    T = np.asarray(T, np.float64)
    flat = T.reshape(-1, 4, 4)
    ypr = Rotation.from_matrix(flat[:, :3, :3]).as_euler("ZYX")
    return np.concatenate([flat[:, :3, 3], ypr[:, ::-1]], axis=1).reshape(T.shape[:-2] + (6,))


def _read_numbers(path: Path, what: str) -> list[list[float]]:
    try:
        lines = [ln.split() for ln in path.read_text().splitlines() if ln.strip()]
    except FileNotFoundError:
        raise DataError(f"{what} not found", path) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read {what} ({exc})", path) from None
    try:
        rows = [[float(x) for x in ln] for ln in lines]
    except ValueError as exc:
        raise DataError(f"{what}: not numbers ({exc})", path) from None
    if not rows or not all(np.isfinite(r).all() for r in rows):
        raise DataError(f"{what}: empty or not finite", path)
    return rows


def read_extrinsics(path: str | os.PathLike) -> np.ndarray:
    """A sensor's 4x4 sensor-to-vehicle transform from an SDK extrinsics file (one line "x y z roll pitch yaw")."""
    path = Path(path)
    rows = _read_numbers(path, "extrinsics file (the SDK's extrinsics/ folder)")
    if len(rows[0]) != 6:
        raise DataError(f"extrinsics must be one line of 6 numbers (x y z roll pitch yaw), got {len(rows[0])}", path)
    return se3_from_xyzrpy(rows[0])


# --- the camera --------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class CameraModel:
    """The centre camera: pinhole intrinsics of the undistorted image (full size), G_camera_image (optical ->
    camera frame, 4x4) and the undistortion LUT (lut_u, lut_v: HxW float32 distorted coordinates of each
    undistorted pixel). `maps(w, h)` gives cv2.remap maps for an image already shrunk to w x h."""

    intrinsics: Intrinsics
    G_camera_image: np.ndarray
    lut_u: np.ndarray
    lut_v: np.ndarray

    def maps(self, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
        cache = self.__dict__.setdefault("_maps", {})
        if (width, height) not in cache:
            W, H = self.intrinsics.width, self.intrinsics.height
            sx, sy = W / width, H / height
            if (width, height) == (W, H):
                mu, mv = self.lut_u, self.lut_v
            else:  # the LUT at this size's pixel centres (u_full = (u + 0.5) s - 0.5), in shrunk coordinates
                gu = ((np.arange(width, dtype=np.float32) + 0.5) * sx - 0.5)[None].repeat(height, 0)
                gv = ((np.arange(height, dtype=np.float32) + 0.5) * sy - 0.5)[:, None].repeat(width, 1)
                mu = cv2.remap(self.lut_u, gu, gv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                mv = cv2.remap(self.lut_v, gu, gv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
                mu, mv = (mu + 0.5) / sx - 0.5, (mv + 0.5) / sy - 0.5
            cache[(width, height)] = cv2.convertMaps(mu.astype(np.float32), mv.astype(np.float32), cv2.CV_16SC2)
        return cache[(width, height)]

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k != "_maps"}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)


def read_camera_model(models_dir: str | os.PathLike, width: int, height: int, name: str = CAMERA_MODEL) -> CameraModel:
    """Read models/<name>.txt and models/<name>_distortion_lut.bin for images of width x height."""
    models_dir = Path(models_dir)
    path = models_dir / f"{name}.txt"
    rows = _read_numbers(path, "camera model (the SDK's models/ folder)")
    if len(rows[0]) != 4 or len(rows) != 5 or any(len(r) != 4 for r in rows[1:]):
        raise DataError("camera model must be a line 'fx fy cx cy' and 4 lines of G_camera_image", path)
    fx, fy, cx, cy = rows[0]
    try:
        intrinsics = Intrinsics(fx, fy, cx, cy, width, height)
    except DataError as exc:
        raise DataError(str(exc), path) from None
    G = np.array(rows[1:], np.float64)
    lut_path = models_dir / f"{name}_distortion_lut.bin"
    try:
        lut = np.fromfile(lut_path, dtype="<f8")
    except FileNotFoundError:
        raise DataError("undistortion LUT not found (the SDK's models/ folder)", lut_path) from None
    except OSError as exc:
        raise DataError(f"cannot read the undistortion LUT ({exc})", lut_path) from None
    if lut.size != 2 * width * height:
        raise DataError(f"undistortion LUT has {lut.size} values, expected 2 x {width} x {height} for the "
                        f"{width}x{height} images", lut_path)
    if not np.isfinite(lut).all():
        raise DataError("undistortion LUT holds NaN or infinite values", lut_path)
    lut = lut.reshape(2, height, width).astype(np.float32)
    return CameraModel(intrinsics, G, np.ascontiguousarray(lut[0]), np.ascontiguousarray(lut[1]))


def read_bayer(path: str | os.PathLike) -> np.ndarray:
    """An HxW uint8 raw Bayer image; anything else (colour, 16-bit, corrupt, missing) -> DataError naming it."""
    path = Path(path)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        what = "image not found" if not path.exists() else "corrupt or unreadable image"
        raise DataError(what, path)
    if raw.ndim != 2 or raw.dtype != np.uint8:
        shape = f"{raw.shape[2]} channels" if raw.ndim == 3 else f"dtype {raw.dtype}"
        raise DataError(f"not a raw Bayer image ({shape}; stereo/centre holds the 8-bit single-channel GBRG "
                        "mosaic as downloaded, not demosaiced images)", path)
    return raw


def prepare_image(raw: np.ndarray, model: CameraModel, width: int, height: int) -> np.ndarray:
    """Raw GBRG mosaic (model size) -> demosaiced, shrunk (INTER_AREA), undistorted HxWx3 uint8 RGB."""
    rgb = cv2.cvtColor(raw, BAYER_TO_RGB)
    if rgb.shape[:2] != (height, width):
        rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
    m1, m2 = model.maps(width, height)
    return cv2.remap(rgb, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


# --- poses ----------------------------------------------------------------------------------------------------
class PoseTrack:
    """Timestamped poses (times: (N,) int64 microseconds, increasing; poses (N, 4, 4)), interpolated in SE(3):
    positions linearly, rotations with scipy's Slerp. `arc` is the distance travelled (m) at each sample."""

    def __init__(self, times: np.ndarray, poses: np.ndarray, path: Path):
        self.times = np.asarray(times, np.int64)
        self.poses = np.asarray(poses, np.float64)
        self.path = path
        if len(self.times) < 2:
            raise DataError("fewer than 2 poses", path)
        if np.any(np.diff(self.times) <= 0):
            k = int(np.flatnonzero(np.diff(self.times) <= 0)[0])
            raise DataError(f"timestamps not increasing (row {k + 2}: {self.times[k + 1]} after {self.times[k]})", path)
        self._slerp = Slerp(self._t(self.times), Rotation.from_matrix(self.poses[:, :3, :3]))
        self.status: dict[str, int] = {}
        self.arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.poses[:, :3, 3], axis=0), axis=1))])

    def _t(self, t: np.ndarray) -> np.ndarray:
        return (np.asarray(t, np.int64) - self.times[0]).astype(np.float64) * 1e-6

    def covers(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, np.int64)
        return (t >= self.times[0]) & (t <= self.times[-1])

    def at(self, t: np.ndarray) -> np.ndarray:
        """(M, 4, 4) poses at times t (M,) within the track (else DataError naming the file)."""
        t = np.atleast_1d(np.asarray(t, np.int64))
        if not self.covers(t).all():
            bad = int(t[~self.covers(t)][0])
            raise DataError(f"timestamp {bad} outside the pose range {self.times[0]}..{self.times[-1]}", self.path)
        s = self._t(t)
        T = np.zeros((len(t), 4, 4))
        T[:, :3, :3] = self._slerp(s).as_matrix()
        st = self._t(self.times)
        T[:, :3, 3] = np.stack([np.interp(s, st, self.poses[:, i, 3]) for i in range(3)], axis=1)
        T[:, 3, 3] = 1.0
        return T

    def arc_at(self, t: np.ndarray) -> np.ndarray:
        return np.interp(self._t(t), self._t(self.times), self.arc)


def _read_csv(path: Path, names: tuple[str, ...], what: str) -> tuple[np.ndarray, list[str], list[str]]:
    """The named columns (float64, rows x len(names)) of a SDK csv file, its header and its text lines."""
    if not path.is_file():
        raise DataError(f"{what} not found", path)
    try:
        lines = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read {what} ({exc})", path) from None
    header = [h.strip() for h in lines[0].split(",")] if lines else []
    missing = [n for n in names if n not in header]
    if missing:
        raise DataError(f"{what}: the header lacks {missing} (got {header[:16]})", path)
    if len(lines) < 3:
        raise DataError(f"{what}: needs a header line and at least 2 rows", path)
    try:
        data = np.loadtxt(lines[1:], delimiter=",", usecols=[header.index(n) for n in names], dtype=np.float64,
                          ndmin=2)
    except ValueError as exc:
        raise DataError(f"cannot parse {what} ({str(exc).splitlines()[0][:200]})", path) from None
    if not np.isfinite(data).all():
        raise DataError(f"{what}: NaN or infinite values", path)
    return data, header, lines


def read_ins(path: str | os.PathLike) -> PoseTrack:
    """gps/ins.csv -> the INS's poses in absolute (northing, easting, down) metres, columns found by name.
    Rows repeating the previous timestamp are dropped; `track.status` counts the ins_status values."""
    path = Path(path)
    data, header, lines = _read_csv(path, ("timestamp", "northing", "easting", "down", "roll", "pitch", "yaw"),
                                    "INS file (gps/ins.csv)")
    times = data[:, 0].astype(np.int64)
    keep = np.r_[True, np.diff(times) != 0]
    track = PoseTrack(times[keep], se3_from_xyzrpy(data[keep, 1:]), path)
    status: dict[str, int] = {}
    if "ins_status" in header:
        k = header.index("ins_status")
        for ln in lines[1:]:
            parts = ln.split(",")
            value = parts[k].strip() if k < len(parts) else "?"
            status[value] = status.get(value, 0) + 1
    track.status = status
    return track


def read_vo(path: str | os.PathLike) -> PoseTrack:
    """vo/vo.csv -> vehicle poses in the VO frame: each row is the source frame's pose in the destination
    (previous) frame, chained from the identity at the first row's destination timestamp (as the SDK)."""
    path = Path(path)
    data, _, _ = _read_csv(path, ("source_timestamp", "destination_timestamp", "x", "y", "z", "roll", "pitch", "yaw"),
                           "VO file (vo/vo.csv)")
    rel = se3_from_xyzrpy(data[:, 2:])
    poses = np.empty((len(data) + 1, 4, 4))
    poses[0] = np.eye(4)
    for k in range(len(data)):
        poses[k + 1] = poses[k] @ rel[k]
    times = np.concatenate([[int(data[0, 1])], data[:, 0].astype(np.int64)])
    return PoseTrack(times, poses, path)


# --- a traversal -------------------------------------------------------------------------------------------
@dataclass
class RobotCarSettings:
    """How a RobotCar traversal becomes frames (the `data.robotcar.*` settings of photoloc train).

    models_dir, extrinsics_dir: the SDK's folders ("" = ROOT/models, ROOT/extrinsics). lidar: "lms_front",
    "ldmrs" or both, comma-separated. lidar_poses: "ins" or "vo" (the poses that place the scans; VO is
    smoother locally, INS is what the camera poses always come from). behind_m, ahead_m, window_s: the scans
    used for an image (distance travelled from the image position, and time). max_range_m: depth kept below
    this distance from the camera (paper: 20 m). step_m: keep an image only once the camera moved this far
    since the last kept one (0 = all); stride: then every stride-th. origin: world origin (northing, easting,
    down); None = the first INS position of the first training traversal.
    """

    models_dir: str = ""
    extrinsics_dir: str = ""
    lidar: str = "lms_front"
    lidar_poses: str = "ins"
    behind_m: float = 2.0
    ahead_m: float = 20.0
    window_s: float = 20.0
    max_range_m: float = 20.0
    step_m: float = 0.0
    stride: int = 1
    origin: Optional[List[float]] = None

    def lidars(self) -> list[str]:
        names = [n.strip() for n in self.lidar.split(",") if n.strip()]
        bad = [n for n in names if n not in LIDARS]
        if not names or bad:
            raise ConfigError(f"data.robotcar.lidar must be lms_front, ldmrs or both (comma-separated), got {self.lidar!r}")
        return names

    def validate(self) -> None:
        self.lidars()
        if self.lidar_poses not in ("ins", "vo"):
            raise ConfigError(f"data.robotcar.lidar_poses must be ins or vo, got {self.lidar_poses!r}")
        for name in ("behind_m", "ahead_m", "window_s", "max_range_m", "step_m"):
            v = float(getattr(self, name))
            if not np.isfinite(v) or v < 0 or (name in ("max_range_m", "window_s") and v == 0):
                raise ConfigError(f"data.robotcar.{name} must be a non-negative number, got {v!r}")
        if isinstance(self.stride, bool) or int(self.stride) != self.stride or self.stride < 1:
            raise ConfigError(f"data.robotcar.stride must be a positive integer, got {self.stride!r}")
        if self.origin is not None and (len(self.origin) != 3 or not np.isfinite(self.origin).all()):
            raise ConfigError(f"data.robotcar.origin must be 3 numbers (northing, easting, down), got {self.origin!r}")


@dataclass(frozen=True)
class RobotCarRecord(FrameRecord):
    """A FrameRecord of one RobotCar image: `sequence` is the traversal, `frame` the index among its kept
    images (so pairs at a gap are consecutive kept images), `timestamp` its UNIX time in microseconds.
    color_path is the raw image, depth_path the (first) LIDAR folder, pose_path the INS file."""

    timestamp: int = 0


def _listed(folder: Path, ext: str, timestamps_files: list[Path]) -> tuple[np.ndarray, int]:
    """Timestamps of a sensor's files, from its .timestamps file where there is one (then also how many listed
    files are absent), else from the folder's file names."""
    present = set()
    if folder.is_dir():
        for name in os.listdir(folder):
            stem, dot, e = name.partition(".")
            if dot and e == ext and stem.isdigit():
                present.add(int(stem))
    for tf in timestamps_files:
        if tf.is_file():
            try:
                listed = np.array([int(ln.split()[0]) for ln in tf.read_text().splitlines() if ln.strip()], np.int64)
            except (ValueError, IndexError, OSError) as exc:
                raise DataError(f"cannot parse the timestamps ({exc})", tf) from None
            keep = np.array([t in present for t in listed.tolist()], bool)
            return np.unique(listed[keep]), int((~keep).sum())
    return np.array(sorted(present), np.int64), 0


class Traversal:
    """One traversal folder read for frames: the kept image timestamps and camera poses (world frame of
    `origin`), and the scans that make each image's depth. Picklable (the scan cache is not carried)."""

    def __init__(self, root: Path, name: str, options: RobotCarSettings, origin: np.ndarray | None,
                 models_dir: Path, extrinsics_dir: Path):
        folder = root / name
        if not folder.is_dir():
            raise DataError("traversal folder not found", folder)
        self.name, self.folder, self.options = name, folder, options
        self.summary: dict = {"traversal": name}
        self.ins = read_ins(folder / "gps" / "ins.csv")
        self.origin = np.asarray(origin if origin is not None else self.ins.poses[0, :3, 3], np.float64)
        # transforms (vehicle frame = the camera's, as stereo.txt is the identity in the SDK)
        G_vehicle_camera = read_extrinsics(extrinsics_dir / "stereo.txt")
        self.G_vehicle_ins = read_extrinsics(extrinsics_dir / "ins.txt")
        self.G_vehicle_lidar = {n: read_extrinsics(extrinsics_dir / f"{n}.txt") for n in options.lidars()}
        self.extrinsics_files = [extrinsics_dir / f"{n}.txt" for n in ["stereo", "ins", *options.lidars()]]
        # images
        image_dir = folder / CAMERA_FOLDER
        if not image_dir.is_dir():
            raise DataError("camera folder not found", image_dir)
        times, absent = _listed(image_dir, "png", [folder / "stereo.timestamps", folder / "stereo" / "stereo.timestamps"])
        if len(times) == 0:
            raise DataError("no images (<timestamp>.png)", image_dir)
        first = read_bayer(image_dir / f"{times[0]}.png")
        self.model = read_camera_model(models_dir, first.shape[1], first.shape[0])
        self.model_files = [models_dir / f"{CAMERA_MODEL}.txt", models_dir / f"{CAMERA_MODEL}_distortion_lut.bin"]
        self.G_vehicle_optical = G_vehicle_camera @ self.model.G_camera_image
        inside = self.ins.covers(times)
        if not inside.any():
            raise DataError(f"no image timestamp within the INS range {self.ins.times[0]}..{self.ins.times[-1]} "
                            f"(images {times[0]}..{times[-1]})", self.ins.path)
        self.summary["ins_status"] = dict(self.ins.status)
        self.summary.update(images_listed=int(len(times) + absent), images_absent=absent,
                            images_outside_ins=int((~inside).sum()))
        times = times[inside]
        poses = self.world_vehicle(times) @ self.G_vehicle_optical
        keep = _subsample(poses[:, :3, 3], options.step_m, options.stride)
        self.summary["images_subsampled_away"] = int(len(times) - keep.size)
        self.times, self.poses = times[keep], poses[keep]
        self.summary["frames"] = int(len(self.times))
        self.image_dir = image_dir
        # scans
        self.track = self.ins if options.lidar_poses == "ins" else read_vo(folder / "vo" / "vo.csv")
        self.scans: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # lidar -> (times, arc at those times)
        self.scan_stats: list = []
        for lidar in options.lidars():
            ldir = folder / lidar
            if not ldir.is_dir():
                raise DataError(f"LIDAR folder not found (data.robotcar.lidar={options.lidar})", ldir)
            st, _ = _listed(ldir, "bin", [])
            sizes = np.array([os.stat(ldir / f"{t}.bin").st_size for t in st.tolist()], np.int64)
            self.scan_stats.append([lidar, hashlib.sha256(np.stack([st, sizes]).tobytes()).hexdigest()[:16],
                                    _stat(ldir)[1:]])
            corrupt = (sizes == 0) | (sizes % 24 != 0)
            covered = self.track.covers(st) & self.ins.covers(st)
            ok = ~corrupt & covered
            self.summary[f"{lidar}_scans"] = int(len(st))
            self.summary[f"{lidar}_corrupt"] = int(corrupt.sum())
            self.summary[f"{lidar}_outside_poses"] = int((~covered & ~corrupt).sum())
            st = st[ok]
            self.scans[lidar] = (st, self.ins.arc_at(st))
        self.image_arc = self.ins.arc_at(self.times)
        self._cache: dict = {}
        self._lock = threading.Lock()

    # poses
    def world_vehicle(self, t: np.ndarray) -> np.ndarray:
        """(M, 4, 4) vehicle-to-world (north-east-down, minus the origin) at times t, from the INS."""
        T = self.ins.at(t) @ np.linalg.inv(self.G_vehicle_ins)
        T[:, :3, 3] -= self.origin
        return T

    def source_vehicle(self, t: np.ndarray) -> np.ndarray:
        """Vehicle poses in the frame that places the scans (the world for INS, the VO frame for VO)."""
        return self.world_vehicle(t) if self.track is self.ins else self.track.at(t)

    # data
    def image(self, i: int, width: int, height: int) -> np.ndarray:
        raw = read_bayer(self.image_dir / f"{self.times[i]}.png")
        if raw.shape != (self.model.intrinsics.height, self.model.intrinsics.width):
            raise DataError(f"image is {raw.shape[1]}x{raw.shape[0]}, the traversal's first image "
                            f"{self.model.intrinsics.width}x{self.model.intrinsics.height}", self.image_dir / f"{self.times[i]}.png")
        return prepare_image(raw, self.model, width, height)

    def _scan(self, lidar: str, t: int) -> np.ndarray:
        """One scan's points (n, 3) in the pose source's frame (cached: consecutive images share scans)."""
        key = (lidar, t)
        with self._lock:
            pts = self._cache.get(key)
        if pts is not None:
            return pts
        path = self.folder / lidar / f"{t}.bin"
        try:
            raw = np.fromfile(path, dtype="<f8")
        except OSError as exc:
            raise DataError(f"cannot read the scan ({exc})", path) from None
        if raw.size == 0 or raw.size % 3:
            raise DataError(f"corrupt scan: {raw.size} float64 values, not (x, y, z|reflectance) triples", path)
        xyz = raw.reshape(-1, 3).copy()
        if not LIDARS[lidar]:
            xyz[:, 2] = 0.0  # LMS: (x, y, reflectance) in the scan plane
        xyz = xyz[np.isfinite(xyz).all(axis=1)]
        T = self.source_vehicle(np.array([t]))[0] @ self.G_vehicle_lidar[lidar]
        pts = xyz @ T[:3, :3].T + T[:3, 3]
        with self._lock:
            self._cache[key] = pts
            while len(self._cache) > 6000:  # ~80 MB of LMS scans; images are built in time order
                self._cache.pop(next(iter(self._cache)))
        return pts

    def scan_times(self, i: int) -> dict[str, np.ndarray]:
        """The scans (lidar -> timestamps) that make image i's depth."""
        o, t, s = self.options, self.times[i], self.image_arc[i]
        out = {}
        for lidar, (st, sa) in self.scans.items():
            sel = (np.abs(st - t) <= o.window_s * 1e6) & (sa >= s - o.behind_m) & (sa <= s + o.ahead_m)
            out[lidar] = st[sel]
        return out

    def _cloud(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """The scans around image i in the pose source's frame (N, 3), and the camera's pose in that frame."""
        pts = [self._scan(lidar, int(t)) for lidar, ts in self.scan_times(i).items() for t in ts]
        cloud = np.concatenate(pts) if pts else np.zeros((0, 3))
        return cloud, self.source_vehicle(self.times[i:i + 1])[0] @ self.G_vehicle_optical

    def camera_points(self, i: int) -> np.ndarray:
        """(N, 3) float64: the scans around image i in its optical camera frame (x right, y down, z forward),
        nearer than max_range_m and in front of the camera (what `depth` projects)."""
        cloud, cam = self._cloud(i)
        w2c = np.linalg.inv(cam)
        pts = cloud @ w2c[:3, :3].T + w2c[:3, 3]
        return pts[(pts[:, 2] > 0) & (np.linalg.norm(pts, axis=1) < self.options.max_range_m)]

    def depth(self, i: int, K: np.ndarray, width: int, height: int) -> np.ndarray:
        """HxW float32 z (m, 0 = none) of the scans around image i, seen by the camera with intrinsics K."""
        cloud, cam = self._cloud(i)
        return project_points_to_depth(cloud, cam, K, width, height, max_range_m=self.options.max_range_m)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_cache"], state["_lock"] = {}, None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()


def _subsample(positions: np.ndarray, step_m: float, stride: int) -> np.ndarray:
    """Indices kept: each once the position moved >= step_m from the last kept one, then every stride-th."""
    if step_m > 0:
        keep, last = [0], positions[0]
        for k in range(1, len(positions)):
            if np.linalg.norm(positions[k] - last) >= step_m:
                keep.append(k)
                last = positions[k]
        idx = np.array(keep)
    else:
        idx = np.arange(len(positions))
    return idx[::stride]


# --- the store --------------------------------------------------------------------------------------------
class RobotCarStore(FrameStore):
    """A FrameStore over RobotCar traversals: frames are prepared by the Traversal objects (same cache, same
    Frame, same PairDataset path as 7-Scenes). `summary` lists per traversal what was kept and skipped."""

    traversals: dict[str, Traversal]
    options: RobotCarSettings

    def _source_key(self) -> list:
        files = sorted({str(p) for tr in self.traversals.values() for p in
                        [tr.ins.path, *tr.model_files, *tr.extrinsics_files] + ([tr.track.path])})
        return [[r.name, r.timestamp] + _stat(r.color_path) for r in self.records] + [
            [_stat(Path(f)) for f in files], [tr.scan_stats for tr in self.traversals.values()],
            {"robotcar": dataclasses.asdict(self.options),
             "origin": [float(x) for x in next(iter(self.traversals.values())).origin]}]

    def _where(self, record: RobotCarRecord) -> tuple[Traversal, int]:
        return self.traversals[record.sequence], record.frame

    def _load_image(self, record: RobotCarRecord) -> np.ndarray:
        tr, i = self._where(record)
        return tr.image(i, self.settings.width, self.settings.height)

    def _frame_pose(self, record: RobotCarRecord) -> np.ndarray:
        tr, i = self._where(record)
        return tr.poses[i].copy()

    def _load_frame(self, record: RobotCarRecord) -> Frame:
        tr, i = self._where(record)
        K = self.calibration.color.scaled(self.settings.width, self.settings.height).matrix()
        depth = tr.depth(i, K, self.settings.width, self.settings.height)
        return Frame(image=self._load_image(record), depth=depth_mm_to_m(depth_m_to_mm(depth)),
                     pose=self._frame_pose(record), K=K)

    @property
    def summary(self) -> list[dict]:
        return [tr.summary for tr in self.traversals.values()]


def parse_traversals(value: str | list) -> list[str]:
    names = [n.strip() for n in (value.split(",") if isinstance(value, str) else value) if str(n).strip()]
    if not names:
        raise ConfigError(f"no RobotCar traversal named (got {value!r}); e.g. data.train_split=2014-05-14-13-59-05")
    return names


def open_robotcar(root: str | os.PathLike, traversals: str | list[str], settings: FrameSettings = FrameSettings(),
                  options: RobotCarSettings | None = None, origin_traversal: str | None = None,
                  cache_dir: str | os.PathLike | None = None, use_cache: bool = True, progress: bool = True,
                  workers: int | None = None, split: str | None = None) -> RobotCarStore:
    """The frames of ROOT/<traversal> for each traversal (names or a comma-separated string), in the world
    frame of `options.origin`, else of the first INS position of `origin_traversal` (default: the first one)."""
    options = options or RobotCarSettings()
    options.validate()
    names = parse_traversals(traversals)
    root = Path(root).absolute()
    if not root.is_dir():
        raise DataError("RobotCar root folder not found", root)
    models = Path(options.models_dir) if options.models_dir else root / "models"
    extr = Path(options.extrinsics_dir) if options.extrinsics_dir else root / "extrinsics"
    for n in names + ([origin_traversal] if origin_traversal else []):
        if not (root / n).is_dir():
            raise DataError("traversal folder not found", root / n)
    origin = options.origin
    if origin is None:
        origin = read_ins(root / (origin_traversal or names[0]) / "gps" / "ins.csv").poses[0, :3, 3]
    loaded = {n: Traversal(root, n, options, np.asarray(origin, np.float64), models, extr) for n in names}
    first = loaded[names[0]].model.intrinsics
    for n, tr in loaded.items():
        if tr.model.intrinsics != first:
            raise DataError(f"images are {tr.model.intrinsics.width}x{tr.model.intrinsics.height}, those of "
                            f"{names[0]} {first.width}x{first.height}", tr.image_dir)
    records = [RobotCarRecord(SCENE, n, i, tr.image_dir / f"{t}.png", tr.folder / options.lidars()[0], tr.ins.path,
                              int(t)) for n, tr in loaded.items() for i, t in enumerate(tr.times.tolist())]
    if not records:
        raise DataError(f"no frames kept in {names} (see the subsampling settings)", root)
    split = split or ",".join(names)
    store = RobotCarStore(records, Calibration.registered(first), settings, None, root, split)
    store.traversals, store.options = loaded, options
    if progress:
        for s in store.summary:
            print("robotcar " + ", ".join(f"{k} {v}" for k, v in s.items() if k != "traversal") + f" ({s['traversal']})",
                  file=sys.stderr)
    if use_cache:
        base = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        store.cache_path = store._ensure_cache(base, SCENE, split, progress, workers)
    return store


def open_from_config(data: object, split: str, root: str | None = None, progress: bool = True) -> RobotCarStore:
    """The store of `split` for a training config's data section (a DataConfig or its dict): "train" / "test" /
    "all" are data.train_split / data.val_split / both, anything else a comma-separated list of traversals."""
    d = dataclasses.asdict(data) if dataclasses.is_dataclass(data) else dict(data or {})
    root = root or d.get("root")
    if not root:
        raise ConfigError("data.root must be set (--data ROOT: the folder holding the traversals, models/, extrinsics/)")
    train, test = d.get("train_split") or "", d.get("val_split") or ""
    names = {"train": train, "test": test, "all": ",".join(x for x in (train, test) if x)}.get(split, split)
    raw = dict(d.get("robotcar") or {})
    try:
        options = RobotCarSettings(**raw)
    except TypeError as exc:
        raise ConfigError(f"bad data.robotcar settings: {exc}") from None
    settings = FrameSettings(width=int(d.get("width", 320)), height=int(d.get("height", 240)))
    origin_from = parse_traversals(train)[0] if train and train not in ("train", "test") else None
    return open_robotcar(root, names, settings, options, origin_traversal=origin_from, cache_dir=d.get("cache_dir"),
                         use_cache=bool(d.get("use_cache", True)), progress=progress, split=names)


def depth_stats(store: FrameStore) -> dict:
    """Density (fraction of pixels with depth) and range (m) of a store's depth maps."""
    dens, vals = [], []
    for i in range(len(store)):
        d = store.frame(i).depth
        dens.append(float((d > 0).mean()))
        vals.append(d[d > 0])
    v = np.concatenate(vals) if vals else np.zeros(0)
    return {"density_mean": float(np.mean(dens)), "density_min": float(np.min(dens)),
            "density_max": float(np.max(dens)),
            "depth_m": {k: (float(f(v)) if v.size else None) for k, f in
                        (("min", np.min), ("median", np.median), ("p95", lambda a: np.percentile(a, 95)), ("max", np.max))}}


__all__ = ["RobotCarSettings", "RobotCarStore", "RobotCarRecord", "Traversal", "CameraModel", "PoseTrack",
           "open_robotcar", "open_from_config", "read_ins", "read_vo", "read_extrinsics", "read_camera_model",
           "read_bayer", "prepare_image", "se3_from_xyzrpy", "xyzrpy_from_se3", "depth_stats"]
