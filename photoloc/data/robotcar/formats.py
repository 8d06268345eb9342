"""The dataset SDK's file formats (ori-mrg/robotcar-dataset-sdk, read for the conventions; our own code): xyzrpy
transforms, extrinsics, the camera model and its undistortion LUT, raw Bayer images, ins.csv / vo.csv pose tracks."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from photoloc.data.camera import Intrinsics
from photoloc.errors import DataError
from photoloc.poses import interpolate_poses

CAMERA_FOLDER = "stereo/centre"
CAMERA_MODEL = "stereo_narrow_left"  #: the SDK's model of the centre camera (the narrow pair's left)
BAYER_TO_RGB = getattr(cv2, "COLOR_BayerGBRG2RGB", cv2.COLOR_BayerGR2RGB)  #: stereo cameras: GBRG (SDK image.py)
LIDARS = {"lms_front": False, "ldmrs": True}  #: lidar -> whether its triples are 3D (else x, y, reflectance)
SCENE = "robotcar"  #: the FrameRecord.scene of every RobotCar frame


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
        raise DataError(
            f"undistortion LUT has {lut.size} values, expected 2 x {width} x {height} for the {width}x{height} images",
            lut_path,
        )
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
        raise DataError(
            f"not a raw Bayer image ({shape}; stereo/centre holds the 8-bit single-channel GBRG "
            "mosaic as downloaded, not demosaiced images)",
            path,
        )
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
        ok, T = interpolate_poses(self._t(self.times), self.poses, self._t(t))
        assert ok.all()  # covered above
        return T

    def arc_at(self, t: np.ndarray) -> np.ndarray:
        return np.interp(self._t(t), self._t(self.times), self.arc)


def _read_csv(
    path: Path, names: tuple[str, ...], what: str, positions: tuple[int, ...]
) -> tuple[np.ndarray, list[str], list[str]]:
    """The named columns (float64, rows x len(names)) of a SDK csv file, its header and its text lines. A header
    without those names but with at least max(positions) + 1 columns: the SDK's column positions."""
    if not path.is_file():
        raise DataError(f"{what} not found", path)
    try:
        lines = [ln for ln in path.read_text(encoding="utf-8").splitlines() if ln.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read {what} ({exc})", path) from None
    header = [h.strip() for h in lines[0].split(",")] if lines else []
    missing = [n for n in names if n not in header]
    if missing and len(header) <= max(positions):
        raise DataError(f"{what}: the header lacks {missing} (got {header[:16]})", path)
    columns = [p % len(header) for p in positions] if missing else [header.index(n) for n in names]
    if len(lines) < 3:
        raise DataError(f"{what}: needs a header line and at least 2 rows", path)
    try:
        data = np.loadtxt(lines[1:], delimiter=",", usecols=columns, dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise DataError(f"cannot parse {what} ({str(exc).splitlines()[0][:200]})", path) from None
    if not np.isfinite(data).all():
        raise DataError(f"{what}: NaN or infinite values", path)
    return data, header, lines


def read_ins(path: str | os.PathLike) -> PoseTrack:
    """gps/ins.csv -> the INS's poses in absolute (northing, easting, down) metres, columns found by name.
    Rows repeating the previous timestamp are dropped; `track.status` counts the ins_status values."""
    path = Path(path)
    data, header, lines = _read_csv(
        path,
        ("timestamp", "northing", "easting", "down", "roll", "pitch", "yaw"),
        "INS file (gps/ins.csv)",
        (0, 5, 6, 7, -3, -2, -1),
    )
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
    data, _, _ = _read_csv(
        path,
        ("source_timestamp", "destination_timestamp", "x", "y", "z", "roll", "pitch", "yaw"),
        "VO file (vo/vo.csv)",
        (0, 1, 2, 3, 4, 5, 6, 7),
    )
    rel = se3_from_xyzrpy(data[:, 2:])
    poses = np.empty((len(data) + 1, 4, 4))
    poses[0] = np.eye(4)
    for k in range(len(data)):
        poses[k + 1] = poses[k] @ rel[k]
    times = np.concatenate([[int(data[0, 1])], data[:, 0].astype(np.int64)])
    return PoseTrack(times, poses, path)
