"""One RobotCar traversal folder read for frames: kept images, camera poses, and the scans that make each depth map."""

from __future__ import annotations

import hashlib
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import List, Optional

import numpy as np

from photoloc.data.cache import file_stat
from photoloc.data.depth import project_points_to_depth
from photoloc.data.frames import FrameRecord
from photoloc.data.robotcar.formats import (
    CAMERA_FOLDER,
    CAMERA_MODEL,
    LIDARS,
    prepare_image,
    read_bayer,
    read_camera_model,
    read_extrinsics,
    read_ins,
    read_vo,
)
from photoloc.errors import ConfigError, DataError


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
            raise ConfigError(
                f"data.robotcar.lidar must be lms_front, ldmrs or both (comma-separated), got {self.lidar!r}"
            )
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

    def __init__(
        self,
        root: Path,
        name: str,
        options: RobotCarSettings,
        origin: np.ndarray | None,
        models_dir: Path,
        extrinsics_dir: Path,
    ):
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
        times, absent = _listed(
            image_dir, "png", [folder / "stereo.timestamps", folder / "stereo" / "stereo.timestamps"]
        )
        if len(times) == 0:
            raise DataError("no images (<timestamp>.png)", image_dir)
        first = read_bayer(image_dir / f"{times[0]}.png")
        self.model = read_camera_model(models_dir, first.shape[1], first.shape[0])
        self.model_files = [models_dir / f"{CAMERA_MODEL}.txt", models_dir / f"{CAMERA_MODEL}_distortion_lut.bin"]
        self.G_vehicle_optical = G_vehicle_camera @ self.model.G_camera_image
        inside = self.ins.covers(times)
        if not inside.any():
            raise DataError(
                f"no image timestamp within the INS range {self.ins.times[0]}..{self.ins.times[-1]} "
                f"(images {times[0]}..{times[-1]})",
                self.ins.path,
            )
        self.summary["ins_status"] = dict(self.ins.status)
        self.summary.update(
            images_listed=int(len(times) + absent), images_absent=absent, images_outside_ins=int((~inside).sum())
        )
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
            self.scan_stats.append(
                [lidar, hashlib.sha256(np.stack([st, sizes]).tobytes()).hexdigest()[:16], file_stat(ldir)[1:]]
            )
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
            raise DataError(
                f"image is {raw.shape[1]}x{raw.shape[0]}, the traversal's first image "
                f"{self.model.intrinsics.width}x{self.model.intrinsics.height}",
                self.image_dir / f"{self.times[i]}.png",
            )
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
        return cloud, self.source_vehicle(self.times[i : i + 1])[0] @ self.G_vehicle_optical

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
