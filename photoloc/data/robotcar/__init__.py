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

Modules: formats (the SDK's file formats, transforms, image preparation, pose tracks), traversal (one traversal
folder: kept images, poses, scans, depth), here the store and how a training config opens it.
"""

from __future__ import annotations

import dataclasses
import os
import sys
from pathlib import Path

import numpy as np

from photoloc.data.cache import FrameStore, default_cache_dir, file_stat
from photoloc.data.camera import Calibration
from photoloc.data.depth import depth_m_to_mm, depth_mm_to_m
from photoloc.data.frames import Frame, FrameSettings
from photoloc.data.robotcar.formats import (
    BAYER_TO_RGB,
    CAMERA_FOLDER,
    CAMERA_MODEL,
    LIDARS,
    SCENE,
    CameraModel,
    PoseTrack,
    prepare_image,
    read_bayer,
    read_camera_model,
    read_extrinsics,
    read_ins,
    read_vo,
    se3_from_xyzrpy,
    xyzrpy_from_se3,
)
from photoloc.data.robotcar.traversal import RobotCarRecord, RobotCarSettings, Traversal
from photoloc.errors import ConfigError, DataError


# --- the store --------------------------------------------------------------------------------------------
class RobotCarStore(FrameStore):
    """A FrameStore over RobotCar traversals: frames are prepared by the Traversal objects (same cache, same
    Frame, same PairDataset path as 7-Scenes). `summary` lists per traversal what was kept and skipped."""

    traversals: dict[str, Traversal]
    options: RobotCarSettings

    def _source_key(self) -> list:
        files = sorted(
            {
                str(p)
                for tr in self.traversals.values()
                for p in [tr.ins.path, *tr.model_files, *tr.extrinsics_files] + ([tr.track.path])
            }
        )
        return [[r.name, r.timestamp] + file_stat(r.color_path) for r in self.records] + [
            [file_stat(Path(f)) for f in files],
            [tr.scan_stats for tr in self.traversals.values()],
            {
                "robotcar": dataclasses.asdict(self.options),
                "origin": [float(x) for x in next(iter(self.traversals.values())).origin],
            },
        ]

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
        return Frame(
            image=self._load_image(record),
            depth=depth_mm_to_m(depth_m_to_mm(depth)),
            pose=self._frame_pose(record),
            K=K,
        )

    @property
    def summary(self) -> list[dict]:
        return [tr.summary for tr in self.traversals.values()]


def parse_traversals(value: str | list) -> list[str]:
    names = [n.strip() for n in (value.split(",") if isinstance(value, str) else value) if str(n).strip()]
    if not names:
        raise ConfigError(f"no RobotCar traversal named (got {value!r}); e.g. data.train_split=2014-05-14-13-59-05")
    return names


def open_robotcar(
    root: str | os.PathLike,
    traversals: str | list[str],
    settings: FrameSettings = FrameSettings(),
    options: RobotCarSettings | None = None,
    origin_traversal: str | None = None,
    cache_dir: str | os.PathLike | None = None,
    use_cache: bool = True,
    progress: bool = True,
    workers: int | None = None,
    split: str | None = None,
) -> RobotCarStore:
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
            raise DataError(
                f"images are {tr.model.intrinsics.width}x{tr.model.intrinsics.height}, those of "
                f"{names[0]} {first.width}x{first.height}",
                tr.image_dir,
            )
    records = [
        RobotCarRecord(SCENE, n, i, tr.image_dir / f"{t}.png", tr.folder / options.lidars()[0], tr.ins.path, int(t))
        for n, tr in loaded.items()
        for i, t in enumerate(tr.times.tolist())
    ]
    if not records:
        raise DataError(f"no frames kept in {names} (see the subsampling settings)", root)
    split = split or ",".join(names)
    store = RobotCarStore(records, Calibration.registered(first), settings, None, root, split)
    store.traversals, store.options = loaded, options
    if progress:
        for s in store.summary:
            print(
                "robotcar " + ", ".join(f"{k} {v}" for k, v in s.items() if k != "traversal") + f" ({s['traversal']})",
                file=sys.stderr,
            )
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
        raise ConfigError(
            "data.root must be set (--data ROOT: the folder holding the traversals, models/, extrinsics/)"
        )
    train, test = d.get("train_split") or "", d.get("val_split") or ""
    names = {"train": train, "test": test, "all": ",".join(x for x in (train, test) if x)}.get(split, split)
    raw = dict(d.get("robotcar") or {})
    try:
        options = RobotCarSettings(**raw)
    except TypeError as exc:
        raise ConfigError(f"bad data.robotcar settings: {exc}") from None
    settings = FrameSettings(width=int(d.get("width", 320)), height=int(d.get("height", 240)))
    origin_from = parse_traversals(train)[0] if train and train not in ("train", "test") else None
    return open_robotcar(
        root,
        names,
        settings,
        options,
        origin_traversal=origin_from,
        cache_dir=d.get("cache_dir"),
        use_cache=bool(d.get("use_cache", True)),
        progress=progress,
        split=names,
    )


def depth_stats(store: FrameStore) -> dict:
    """Density (fraction of pixels with depth) and range (m) of a store's depth maps."""
    dens, vals = [], []
    for i in range(len(store)):
        d = store.frame(i).depth
        dens.append(float((d > 0).mean()))
        vals.append(d[d > 0])
    v = np.concatenate(vals) if vals else np.zeros(0)
    return {
        "density_mean": float(np.mean(dens)),
        "density_min": float(np.min(dens)),
        "density_max": float(np.max(dens)),
        "depth_m": {
            k: (float(f(v)) if v.size else None)
            for k, f in (
                ("min", np.min),
                ("median", np.median),
                ("p95", lambda a: np.percentile(a, 95)),
                ("max", np.max),
            )
        },
    }


__all__ = [
    "RobotCarSettings",
    "RobotCarStore",
    "RobotCarRecord",
    "Traversal",
    "CameraModel",
    "PoseTrack",
    "open_robotcar",
    "open_from_config",
    "read_ins",
    "read_vo",
    "read_extrinsics",
    "read_camera_model",
    "read_bayer",
    "prepare_image",
    "se3_from_xyzrpy",
    "xyzrpy_from_se3",
    "depth_stats",
    "BAYER_TO_RGB",
    "CAMERA_FOLDER",
    "CAMERA_MODEL",
    "LIDARS",
    "SCENE",
]
