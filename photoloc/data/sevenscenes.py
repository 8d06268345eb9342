"""The 7-Scenes reader: frame listing, validated file readers and `load_frame` (decode -> register -> resize).

Layout: ROOT/<scene>/{TrainSplit.txt, TestSplit.txt} with lines `sequenceN` (-> folder seq-0N), and
ROOT/<scene>/seq-XX/frame-XXXXXX.{color.png | color.jpg, depth.png, pose.txt}; optional
ROOT/<scene>/camera.json (photoloc.data.camera). Poses on disk are camera-to-world 4x4 (metres) of the
DEPTH camera. `load_frame` with registration on (the default) returns the depth re-projected into the
colour camera and the colour camera's pose, pose_color = pose_depth @ inv(depth_to_color), with the colour
intrinsics (docs/architecture.md). With registration off, depth and pose are used as stored.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path
from typing import Literal

import numpy as np

from photoloc.data.camera import Calibration, load_calibration, validate_rigid
from photoloc.data.depth import depth_m_to_mm, depth_mm_to_m, register_depth, resize_depth
from photoloc.data.frames import Frame, FrameRecord, FrameSettings, resize_image  # noqa: F401  (re-exported)
from photoloc.data.images import fast_png, open_image, read_color, read_depth_png  # noqa: F401  (read_color: re-exported)
from photoloc.errors import ConfigError, DataError

Split = Literal["train", "test", "all"]
SPLIT_FILES = {"train": "TrainSplit.txt", "test": "TestSplit.txt"}
_FRAME_FILE = re.compile(r"^frame-(\d+)\.(color\.png|color\.jpg|depth\.png|pose\.txt)$")
_SPLIT_LINE = re.compile(r"^sequence(\d+)$")


# --- listing --------------------------------------------------------------------------------------------


def _split_sequences(split_file: Path) -> list[str]:
    """Sequence folder names listed in a TrainSplit/TestSplit file (blank lines ignored)."""
    try:
        lines = split_file.read_text(encoding="utf-8-sig").splitlines()  # a BOM (Windows editors) is fine
    except FileNotFoundError:
        raise DataError("split file not found", split_file) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DataError(f"cannot read split file ({exc})", split_file) from None
    sequences = []
    for lineno, line in enumerate(lines, 1):
        line = line.strip()
        if not line:
            continue
        match = _SPLIT_LINE.match(line)
        if match is None:
            raise DataError(f"line {lineno}: expected 'sequenceN', got {line!r}", split_file)
        sequences.append(f"seq-{int(match.group(1)):02d}")
    return sequences


def _sequence_frames(scene: str, seq_dir: Path) -> list[FrameRecord]:
    """All complete frames of one sequence folder, by frame number. A frame missing a file -> DataError."""
    if not seq_dir.is_dir():
        raise DataError("sequence folder not found (listed in the split file)", seq_dir)
    files: dict[int, dict[str, str]] = {}
    for entry in os.listdir(seq_dir):
        match = _FRAME_FILE.match(entry)
        if match:
            kind = match.group(2).split(".")[0]
            slot = files.setdefault(int(match.group(1)), {})
            # Both colour formats present: the PNG (the original dataset's format) wins.
            if kind == "color" and "color" in slot and slot["color"].endswith(".png"):
                continue
            slot[kind] = entry
    records = []
    for number in sorted(files):
        slot = files[number]
        for kind, example in (("color", "color.png or .color.jpg"), ("depth", "depth.png"), ("pose", "pose.txt")):
            if kind not in slot:
                raise DataError(f"missing {kind} file (frame-{number:06d}.{example})",
                                seq_dir / f"frame-{number:06d}.{example.split(' ')[0]}")
        records.append(FrameRecord(scene, seq_dir.name, number, seq_dir / slot["color"],
                                   seq_dir / slot["depth"], seq_dir / slot["pose"]))
    return records


def list_frames(root: str | os.PathLike, scene: str, split: Split = "train") -> list[FrameRecord]:
    """The frames of `split` ("train", "test" or "all" = both) of ROOT/scene, by sequence then frame.

    Sequences come from TrainSplit.txt / TestSplit.txt (`sequenceN` -> seq-0N), in numeric order.
    A missing scene/split/sequence, a listed sequence folder without frames or a frame lacking a file ->
    DataError naming the path; a split without frames -> DataError naming the split file. Split files may
    start with a UTF-8 byte-order mark.
    """
    if split not in ("train", "test", "all"):
        raise ConfigError(f"split must be 'train', 'test' or 'all', got {split!r}")
    scene_dir = Path(root).absolute() / scene  # absolute: records (and cache keys) do not depend on the cwd
    if not scene_dir.is_dir():
        raise DataError("scene folder not found", scene_dir)
    names = ("train", "test") if split == "all" else (split,)
    split_files = [scene_dir / SPLIT_FILES[n] for n in names]
    sequences = sorted({s for f in split_files for s in _split_sequences(f)}, key=lambda s: int(s[4:]))
    records, empty = [], []
    for seq in sequences:
        frames = _sequence_frames(scene, scene_dir / seq)
        records.extend(frames)
        if not frames:
            empty.append(seq)
    if records and empty:  # not silently training on the other sequences
        raise DataError(f"sequence folder listed in {' and '.join(f.name for f in split_files)} holds no frames "
                        "(frame-XXXXXX.color.png/.depth.png/.pose.txt)"
                        + (f"; also empty: {', '.join(empty[1:])}" if len(empty) > 1 else ""), scene_dir / empty[0])
    if not records:
        what = f"sequences {sequences}" if sequences else "no sequences"
        raise DataError(f"empty split '{split}': {what}, no frames",
                        split_files[0] if len(split_files) == 1 else scene_dir)
    return records


# --- file readers ------------------------------------------------------------------------------------
def read_pose(path: str | os.PathLike) -> np.ndarray:
    """A 4x4 float64 camera-to-world pose from a text file (4 rows of 4 numbers), validated rigid.

    Missing, malformed, non-finite, non-rigid (|R^T R - I| > 1e-2, det R != +1) or last row != 0 0 0 1
    -> DataError naming the file.
    """
    path = Path(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "input contained no data": reported below
            values = np.loadtxt(path, dtype=np.float64, ndmin=2, encoding="utf-8-sig")
    except FileNotFoundError:
        raise DataError("pose file not found", path) from None
    except (OSError, ValueError) as exc:
        raise DataError(f"cannot parse pose ({exc})", path) from None
    try:
        return validate_rigid(values, "pose")
    except DataError as exc:
        raise DataError(str(exc), path) from None


def read_depth_mm(path: str | os.PathLike) -> np.ndarray:
    """An HxW uint16 depth image in millimetres, as stored (0 and 65535 mean invalid).

    Must be a single-channel 16-bit PNG; missing, corrupt or 8-bit/colour files -> DataError naming it.
    """
    return read_depth_png(path)


# --- frames --------------------------------------------------------------------------------------------


def _check_size(array: np.ndarray, width: int, height: int, what: str, path: Path) -> None:
    if array.shape[:2] != (height, width):
        raise DataError(f"{what} is {array.shape[1]}x{array.shape[0]}, expected {width}x{height} "
                        f"(camera calibration)", path)


def registers_depth(calibration: Calibration, settings: FrameSettings) -> bool:
    """Whether frames prepared with `settings` are re-projected into the colour camera (and take its pose)."""
    return settings.register_depth and not calibration.depth_registered


def frame_pose(record: FrameRecord, calibration: Calibration, settings: FrameSettings = FrameSettings()) -> np.ndarray:
    """The 4x4 float64 camera-to-world pose `load_frame` gives this frame, from its pose file alone.

    Registered (the default): the colour camera's, pose_depth @ inv(depth_to_color); else the file's pose.
    """
    pose = read_pose(record.pose_path)
    if registers_depth(calibration, settings):
        pose = pose @ np.linalg.inv(calibration.depth_to_color)
    return pose


def load_image(record: FrameRecord, calibration: Calibration, settings: FrameSettings = FrameSettings()) -> np.ndarray:
    """The HxWx3 uint8 RGB image `load_frame` gives this frame (decoded and resized; no depth is read).

    The colour file must be calibration.color's size, else DataError naming it.
    """
    image = read_color(record.color_path)
    _check_size(image, *calibration.color.size, "colour image", record.color_path)
    return np.ascontiguousarray(resize_image(image, settings.width, settings.height))


def load_frame(record: FrameRecord, calibration: Calibration | None = None,
               settings: FrameSettings = FrameSettings()) -> Frame:
    """Decode one frame, register its depth into the colour camera (if asked), resize to settings' size.

    calibration=None reads the scene's (camera.json or 7-Scenes). Colour must be calibration.color's size
    and depth calibration.depth's, else DataError naming the file. The depth is quantised to whole mm
    (as the cache stores it), so cached and uncached frames are identical.
    """
    if calibration is None:
        calibration = load_calibration(record.color_path.parent.parent)
    image = load_image(record, calibration, settings)
    depth_mm = read_depth_mm(record.depth_path)
    _check_size(depth_mm, *calibration.depth.size, "depth image", record.depth_path)
    pose = frame_pose(record, calibration, settings)
    depth = depth_mm_to_m(depth_mm)
    if registers_depth(calibration, settings):
        depth = register_depth(depth, calibration)
    w, h = settings.width, settings.height
    depth = resize_depth(depth, w, h)
    if settings.max_depth_m is not None:
        depth[depth > settings.max_depth_m] = 0.0
    depth = depth_mm_to_m(depth_m_to_mm(depth))
    K = calibration.color.scaled(w, h).matrix()
    return Frame(image=image, depth=depth, pose=pose, K=K)
