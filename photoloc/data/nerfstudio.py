"""nerfstudio's `transforms.json` (what Record3D, Polycam, Stray Scanner, ARKit captures become) as a dataset:
`--dataset nerfstudio`.

    FOLDER/transforms.json   {"fl_x", "fl_y", "cx", "cy", "w", "h", "camera_model", "k1", "k2", "k3", "p1", "p2",
                              "depth_unit_scale_factor", "frames": [{"file_path", "transform_matrix",
                              "depth_file_path", per-frame intrinsics ...}]}

Intrinsics are per frame or shared (a frame's own keys win); all frames of a store must share one camera.
camera_model OPENCV (or PINHOLE / absent) with k1 k2 p1 p2 [k3]: undistorted with OpenCV; OPENCV_FISHEYE and
others are refused. Depth: `depth_file_path` per frame, a 16-bit PNG (units x `depth_unit_scale_factor` =
metres; nerfstudio's default 1e-3, i.e. millimetres) or a .npy of metres; depth of another size than the image
is resized to it (nearest when enlarging). Frames without depth_file_path are refused (photoloc trains on depth).

Poses: nerfstudio's transform_matrix is camera-to-world in the OpenGL / Blender camera convention (x right,
y up, z backwards); photoloc's is OpenCV's (x right, y down, z forwards), so

    pose_opencv = transform_matrix @ diag(1, -1, -1, 1)

(the world frame is kept as the file has it). Frames are in the order listed; timestamps are the list index /
30 s (transforms.json has no times). Skipped and counted: frames whose image or depth file is absent, NaN/inf
poses. DataError naming transforms.json and the frame: no intrinsics, a non-rigid pose, a missing key.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from photoloc.data.camera import Intrinsics, validate_rigid
from photoloc.data.recording import Recording, RecordingSettings, find_folders, listed_file, read_text
from photoloc.errors import ConfigError, DataError

__all__ = ["recordings", "read_transforms", "OPENGL_TO_OPENCV", "NERFSTUDIO_DEPTH_SCALE"]

#: right-multiplied onto an OpenGL camera-to-world pose it gives the OpenCV one (flip the camera's y and z)
OPENGL_TO_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
NERFSTUDIO_DEPTH_SCALE = 1e-3  #: nerfstudio's default depth_unit_scale_factor (millimetre PNGs)
_INTR = ("fl_x", "fl_y", "cx", "cy", "w", "h")
_DIST = ("k1", "k2", "p1", "p2", "k3")


def _camera(entry: dict, base: dict, path: Path, where: str) -> tuple[Intrinsics, tuple[float, ...] | None]:
    merged = {**base, **entry}
    missing = [k for k in _INTR if k not in merged]
    if missing:
        raise DataError(f"{where}: no intrinsics {missing} (shared or per frame)", path)
    model = str(merged.get("camera_model", "OPENCV")).upper()
    if model not in ("OPENCV", "PINHOLE"):
        raise DataError(f"{where}: camera_model {model} is not supported (OPENCV or PINHOLE; fisheye images "
                        "must be undistorted first)", path)
    try:
        intr = Intrinsics(float(merged["fl_x"]), float(merged["fl_y"]), float(merged["cx"]), float(merged["cy"]),
                          int(merged["w"]), int(merged["h"]))
    except (DataError, TypeError, ValueError) as exc:
        raise DataError(f"{where}: bad intrinsics ({exc})", path) from None
    dist = tuple(float(merged.get(k, 0.0)) for k in _DIST)
    if "k4" in merged and float(merged["k4"]) != 0.0:
        raise DataError(f"{where}: k4 is a fisheye coefficient; not supported", path)
    return intr, (dist if any(dist) else None)


def read_transforms(folder: str | os.PathLike, options: RecordingSettings = RecordingSettings()) -> Recording:
    """FOLDER/transforms.json -> its frames (module docstring)."""
    folder = Path(folder).absolute()
    path = folder / "transforms.json"
    try:
        data = json.loads(read_text(path, "transforms.json"))
    except json.JSONDecodeError as exc:
        raise DataError(f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}", path) from None
    except RecursionError:
        raise DataError("nested too deep to read (not a transforms.json)", path) from None
    frames = data.get("frames") if isinstance(data, dict) else None
    if not isinstance(frames, list) or not frames:
        raise DataError("no 'frames' list", path)
    base = {k: v for k, v in data.items() if k != "frames"}
    scale = float(data.get("depth_unit_scale_factor", NERFSTUDIO_DEPTH_SCALE))
    if options.depth_factor:
        scale = 1.0 / options.depth_factor
    camera = None
    skipped = {"image or depth file missing": 0, "NaN/inf pose": 0}
    colors, depths, poses, names = [], [], [], []
    for k, frame in enumerate(frames):
        where = f"frames[{k}]"
        if not isinstance(frame, dict) or "file_path" not in frame or "transform_matrix" not in frame:
            raise DataError(f"{where}: needs file_path and transform_matrix", path)
        if "depth_file_path" not in frame:
            raise DataError(f"{where} ({frame['file_path']}): no depth_file_path (photoloc needs depth)", path)
        cam = _camera({key: frame[key] for key in (*_INTR, *_DIST, "k4", "camera_model") if key in frame}, base,
                      path, where)
        if camera is None:
            camera = cam
        elif cam != camera:
            raise DataError(f"{where}: another camera ({cam[0]}) than frames[0] ({camera[0]}): one store holds one "
                            "camera", path)
        try:
            matrix = np.array(frame["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            raise DataError(f"{where}: transform_matrix is not a 4x4 number matrix", path) from None
        if matrix.shape == (3, 4):
            matrix = np.vstack([matrix, [0, 0, 0, 1]])
        if matrix.shape == (4, 4) and not np.all(np.isfinite(matrix)):
            skipped["NaN/inf pose"] += 1
            continue
        try:
            pose = validate_rigid(matrix, f"{where} transform_matrix") @ OPENGL_TO_OPENCV
        except DataError as exc:
            raise DataError(str(exc), path) from None
        color = listed_file(folder, frame["file_path"], options, f"{where} file_path", path)
        depth = listed_file(folder, frame["depth_file_path"], options, f"{where} depth_file_path", path)
        if not (color.is_file() and depth.is_file()):
            skipped["image or depth file missing"] += 1
            continue
        colors.append(color)
        depths.append(depth)
        poses.append(pose)
        names.append(str(frame["file_path"]))
    if not colors:
        raise DataError(f"no usable frame ({skipped})", path)
    intr, dist = camera
    if dist is not None and not options.undistort:
        raise ConfigError(f"{path}: the camera has distortion {dist} and data.recording.undistort is off")
    return Recording(name=folder.name, folder=folder, color_paths=colors, depth_paths=depths,
                     timestamps=np.arange(len(colors), dtype=np.float64) / 30.0, poses=np.stack(poses),
                     intrinsics=intr, depth_scale=scale, pose_path=path, distortion=dist, skipped=skipped,
                     sources=[path], names=names, format="nerfstudio")


def recordings(root: str | os.PathLike, options: RecordingSettings | None = None) -> list[Recording]:
    """ROOT itself when it holds transforms.json, else its sub-folders that do (each a sequence)."""
    options = options or RecordingSettings()
    options.validate()
    folders = find_folders(root, lambda p: (p / "transforms.json").is_file(), "transforms.json")
    return [read_transforms(f, options) for f in folders]
