"""The TUM RGB-D formats: trajectory files (`timestamp tx ty tz qx qy qz qw`) and the TUM RGB-D recording layout
(also ETH3D SLAM and Bonn RGB-D Dynamic) as a dataset, `--dataset tum` (docs/data.md).

A TUM trajectory file (the benchmark's "File Formats" page; also what ORB-SLAM, evo and most SLAM code read and
write) holds one pose per line, `timestamp tx ty tz qx qy qz qw`: the timestamp in seconds (float), the camera's
optical centre in the world (metres) and its orientation as a unit quaternion, SCALAR LAST (x, y, z, w), camera-to-
world. Lines starting with `#` and blank lines are comments. photoloc's own quaternions are w-first; this module
converts at the file boundary only.

    times, poses = read_trajectory("groundtruth.txt")      # N float64 s, Nx4x4 float64 camera-to-world
    write_trajectory("estimate.txt", times, poses)        # atomic (photoloc.data.files)

Parsed by hand (a dozen lines) rather than with evo.tools.file_interface so that a bad line is a DataError
naming the file and the line number.

A recording folder: `rgb.txt` / `depth.txt` (`timestamp filename`), `groundtruth.txt` (a trajectory file: the
colour camera's optical centre in the mocap world), `rgb/*.png`, `depth/*.png` (16-bit, 5000 units per metre,
registered to colour). read_tum_recording pairs colour and depth by associate() (the benchmark's associate.py
rule), interpolates the ground truth at each colour time (interpolate_poses: linear + Slerp) and gives a
photoloc.data.recording.Recording; open_tum a FrameStore of a split. Without groundtruth.txt (a raw recording)
the frames are read without poses (Recording.has_poses False; data.recording.poses=FILE gives them).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from photoloc.data.camera import Intrinsics, check_translation
from photoloc.data.files import write_files_atomic
from photoloc.data.frames import FrameSettings
from photoloc.data.recording import (
    Recording,
    RecordingSettings,
    RecordingStore,
    find_folders,
    listed_file,
    open_recordings,
    read_text,
)
from photoloc.errors import ConfigError, DataError
from photoloc.poses import interpolate_poses as _interpolate

__all__ = ["read_trajectory", "write_trajectory", "trajectory_text", "poses_from_tum", "tum_from_poses",
           "QUATERNION_NORM_TOL", "TUM_CALIBRATIONS", "TUM_DEPTH_FACTOR", "read_file_list", "associate",
           "interpolate_poses", "parse_calibration", "read_tum_recording", "find_recordings", "recordings",
           "open_tum"]

#: a quaternion in a file whose norm is off 1 by more than this is refused (rounding to 4 decimals gives ~1e-4)
QUATERNION_NORM_TOL = 1e-2


def poses_from_tum(rows: np.ndarray) -> np.ndarray:
    """Nx7 `tx ty tz qx qy qz qw` rows -> Nx4x4 float64 camera-to-world poses (quaternions normalised)."""
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    if len(rows):
        poses[:, :3, :3] = Rotation.from_quat(rows[:, 3:7]).as_matrix()  # scipy: scalar last, normalises
    poses[:, :3, 3] = rows[:, :3]
    return poses


def tum_from_poses(poses: np.ndarray) -> np.ndarray:
    """Nx4x4 camera-to-world poses -> Nx7 `tx ty tz qx qy qz qw` rows (qw >= 0)."""
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 4, 4)
    q = Rotation.from_matrix(poses[:, :3, :3]).as_quat() if len(poses) else np.zeros((0, 4))
    q = np.where(q[:, 3:4] < 0, -q, q)
    return np.concatenate([poses[:, :3, 3], q], axis=1)


def read_trajectory(path: str | os.PathLike, strictly_increasing: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """A TUM trajectory file -> (timestamps N float64 seconds, poses Nx4x4 float64 camera-to-world).

    DataError naming the file and line: not 8 numbers, a NaN/inf value, a quaternion of norm off 1 by more
    than QUATERNION_NORM_TOL, a timestamp not greater than the one before (with `strictly_increasing`), no pose
    at all. A missing or unreadable file -> DataError naming it.
    """
    path = Path(path)
    text = read_text(path, "trajectory file")
    times, rows = [], []
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.replace(",", " ").split()
        try:
            values = [float(f) for f in fields]
        except ValueError:
            values = []
        if len(values) != 8:
            raise DataError(f"line {lineno}: expected 'timestamp tx ty tz qx qy qz qw' (8 numbers), got {line!r}",
                            path)
        if not all(np.isfinite(values)):
            raise DataError(f"line {lineno}: NaN or infinite value in {line!r}", path)
        norm = float(np.linalg.norm(values[4:8]))
        if abs(norm - 1.0) > QUATERNION_NORM_TOL:
            raise DataError(f"line {lineno}: quaternion norm {norm:.4f} is not 1 (expected qx qy qz qw, unit)", path)
        check_translation(values[1:4], f"line {lineno}: pose", path)
        if strictly_increasing and times and values[0] <= times[-1]:
            raise DataError(f"line {lineno}: timestamp {fields[0]} is not greater than the previous one "
                            f"({times[-1]:.6f}); timestamps must increase", path)
        times.append(values[0])
        rows.append(values[1:])
    if not rows:
        raise DataError("no pose in the trajectory file (only comments or blank lines)", path)
    return np.asarray(times, dtype=np.float64), poses_from_tum(np.asarray(rows))


def trajectory_text(timestamps: np.ndarray, poses: np.ndarray, comment: str = "") -> str:
    """The TUM trajectory file text of N timestamps (s) and Nx4x4 camera-to-world poses: a `#` header (with
    `comment`), then `timestamp tx ty tz qx qy qz qw` per line (6 decimals for the time, 7 for the rest)."""
    timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    rows = tum_from_poses(poses)
    if len(rows) != len(timestamps):
        raise ValueError(f"{len(timestamps)} timestamps for {len(rows)} poses")
    if not (np.all(np.isfinite(timestamps)) and np.all(np.isfinite(rows))):
        raise ValueError("NaN or infinite timestamp or pose: not written as a trajectory")
    head = "".join(f"# {c}\n" for c in comment.splitlines() if c.strip())
    lines = [f"{t:.6f} " + " ".join(f"{v:.7f}" for v in row) for t, row in zip(timestamps, rows)]
    return head + "# timestamp tx ty tz qx qy qz qw\n" + "".join(line + "\n" for line in lines)


def write_trajectory(path: str | os.PathLike, timestamps: np.ndarray, poses: np.ndarray, comment: str = "") -> Path:
    """Write N timestamps (s) and Nx4x4 camera-to-world poses as a TUM trajectory file, atomically (temporary
    file + rename: never a half-file; a full disk is a DataError naming the path). Returns the path."""
    path = Path(path)
    return write_files_atomic({path: trajectory_text(timestamps, poses, comment).encode()},
                              f"the trajectory {path.name}")[0]


# --- the TUM RGB-D layout as a dataset (also ETH3D SLAM, Bonn RGB-D Dynamic) --------------------------------
#: The benchmark's calibrations (its "Intrinsic Camera Calibration" page), 640x480: "ros" is the ROS default it
#: recommends for the registered RGB-D frames (no undistortion); fr1/fr2/fr3 its own colour-camera calibration
#: per Kinect, with OpenCV distortion (k1 k2 p1 p2 k3) (fr3's images are already undistorted).
TUM_CALIBRATIONS: dict[str, tuple[tuple[float, float, float, float], tuple[float, ...] | None]] = {
    "ros": ((525.0, 525.0, 319.5, 239.5), None),
    "fr1": ((517.3, 516.5, 318.6, 255.3), (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": ((520.9, 521.0, 325.1, 249.7), (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": ((535.4, 539.2, 320.1, 247.6), None),
}
TUM_DEPTH_FACTOR = 5000.0  #: depth PNG units per metre (TUM, ETH3D SLAM, Bonn)
TUM_SIZE = (640, 480)


def read_file_list(path: str | os.PathLike) -> tuple[np.ndarray, list[str]]:
    """rgb.txt / depth.txt: lines `timestamp filename` -> (timestamps N float64 s, file names as listed).

    DataError naming the file and line: a line that is not `timestamp filename` (an extra field too), a
    non-finite timestamp, a timestamp not greater than the previous one; a missing or empty list."""
    path = Path(path)
    text = read_text(path, "list file")
    times: list[float] = []
    names: list[str] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        try:
            t = float(fields[0])
        except ValueError:
            t = float("nan")
        if len(fields) != 2 or not np.isfinite(t):
            extra = f" ({len(fields)} fields)" if len(fields) > 2 else ""
            raise DataError(f"line {lineno}: expected 'timestamp filename'{extra}, got {line!r}", path)
        if times and t <= times[-1]:
            raise DataError(f"line {lineno}: timestamp {fields[0]} is not greater than the previous one "
                            f"({times[-1]:.6f}); timestamps must increase", path)
        times.append(t)
        names.append(fields[1])
    if not names:
        raise DataError("the list is empty (no 'timestamp filename' line)", path)
    return np.asarray(times, dtype=np.float64), names


def associate(first: np.ndarray, second: np.ndarray, offset: float = 0.0, max_difference: float = 0.02
              ) -> list[tuple[int, int]]:
    """Pairs (i, j) of timestamps first[i], second[j] + offset, the rule of the benchmark's associate.py: all
    candidate pairs with |first - (second + offset)| < max_difference, taken greedily by increasing difference,
    each timestamp used once; sorted by i. (Candidates come from a sorted window, not all N*M pairs.)"""
    first = np.asarray(first, np.float64)
    second = np.asarray(second, np.float64) + offset
    order = np.argsort(second, kind="stable")
    s_sorted = second[order]
    lo = np.searchsorted(s_sorted, first - max_difference, side="left")
    hi = np.searchsorted(s_sorted, first + max_difference, side="right")
    candidates = []
    for i in range(len(first)):
        for k in range(lo[i], hi[i]):
            diff = abs(first[i] - s_sorted[k])
            if diff < max_difference:
                candidates.append((diff, first[i], s_sorted[k], i, int(order[k])))
    candidates.sort()  # as associate.py: by difference, then by the timestamps
    used_i, used_j, pairs = set(), set(), []
    for _, _, _, i, j in candidates:
        if i not in used_i and j not in used_j:
            used_i.add(i)
            used_j.add(j)
            pairs.append((i, j))
    return sorted(pairs)


def interpolate_poses(times: np.ndarray, poses: np.ndarray, query: np.ndarray, max_diff_s: float = 0.02
                      ) -> tuple[np.ndarray, np.ndarray]:
    """photoloc.poses.interpolate_poses with the TUM association's 20 ms default for `max_diff_s`."""
    return _interpolate(times, poses, query, max_diff_s)


def _freiburg(folder: Path) -> int | None:
    """Which TUM Kinect (1, 2, 3) recorded `folder`: "freiburgN" in its name, else in the "# file: '...bag'"
    comment of its rgb.txt (the benchmark writes the bag's name there); None when neither says."""
    texts = [folder.name]
    try:
        with open(folder / "rgb.txt", encoding="utf-8", errors="replace") as f:
            texts += [line for _, line in zip(range(3), f) if line.startswith("#")]
    except OSError:
        pass
    for text in texts:
        found = re.search(r"freiburg([123])", text)
        if found:
            return int(found.group(1))
    return None


def parse_calibration(spec: str, folder: Path) -> tuple[Intrinsics, tuple[float, ...] | None, str]:
    """A TUM-family calibration -> (640x480-or-given intrinsics, distortion or None, where it came from).

    spec: a name of TUM_CALIBRATIONS; "fx fy cx cy [k1 k2 p1 p2 k3]"; a camera.json (photoloc.data.camera) or
    an ETH3D calibration.txt ("fx fy cx cy") path; "auto": FOLDER/calibration.txt (ETH3D SLAM), else
    FOLDER/camera.json, else "fr3" for a freiburg3 recording (its folder name or rgb.txt's "# file:" line: those
    images are undistorted already, with their own intrinsics, as ORB-SLAM's TUM3 settings take them), else "ros".
    Image size: TUM's 640x480 (a camera.json gives its own)."""
    from photoloc.data.camera import read_calibration_json

    spec = (spec or "auto").strip()
    auto = spec == "auto"
    if auto:
        if (folder / "calibration.txt").is_file():
            spec = str(folder / "calibration.txt")
        elif (folder / "camera.json").is_file():
            spec = str(folder / "camera.json")
        else:
            spec = "fr3" if _freiburg(folder) == 3 else "ros"
    if spec in TUM_CALIBRATIONS:
        (fx, fy, cx, cy), dist = TUM_CALIBRATIONS[spec]
        return Intrinsics(fx, fy, cx, cy, *TUM_SIZE), dist, spec + (" (auto)" if auto else "")
    numbers: list[float] | None = None
    try:
        numbers = [float(x) for x in spec.split()]
    except ValueError:
        numbers = None
    source = "given"
    if numbers is None:
        path = Path(spec)
        if path.suffix == ".json":
            return read_calibration_json(path).color, None, str(path)
        try:
            text = [ln for ln in path.read_text(encoding="utf-8-sig").splitlines() if ln.strip()
                    and not ln.lstrip().startswith("#")]
            numbers = [float(x) for x in text[0].split()] if text else []
        except FileNotFoundError:
            raise ConfigError(f"data.recording.calibration={spec!r}: not a name ({', '.join(TUM_CALIBRATIONS)}), "
                              "numbers 'fx fy cx cy' or an existing file") from None
        except (OSError, ValueError) as exc:
            raise DataError(f"cannot read the calibration ('fx fy cx cy' expected): {exc}", path) from None
        source = str(path)
    if len(numbers) not in (4, 8, 9) or not all(np.isfinite(numbers)):
        raise DataError(f"calibration must be 'fx fy cx cy' or with 5 distortion coefficients, got {numbers}",
                        None if source == "given" else Path(source))
    dist = tuple(numbers[4:]) + (0.0,) * (5 - len(numbers[4:])) if len(numbers) > 4 else None
    if dist is not None and not any(dist):
        dist = None
    return Intrinsics(*numbers[:4], *TUM_SIZE), dist, source


def read_tum_recording(folder: str | os.PathLike, options: RecordingSettings = RecordingSettings(),
                       name: str | None = None) -> Recording:
    """One TUM-layout recording folder (rgb.txt, depth.txt, groundtruth.txt, rgb/, depth/) -> its kept frames.

    Colour frames are paired with depth by associate() (options.max_diff_s, offset_s), and get the ground truth
    interpolated at their timestamp (interpolate_poses, options.gt_max_diff_s). Skipped and counted: colour
    frames without depth within the limit, without ground truth, or listed but absent on disk. Without a
    groundtruth.txt (a raw recording), or with options.poses (the poses come from that file instead,
    photoloc.data.formats), every associated frame is kept with has_poses False. DataError: a missing or empty
    list, a bad line (file and line named), no frame left (e.g. no ground truth overlapping the images), a
    distorted calibration with options.undistort off."""
    folder = Path(folder).absolute()
    if not folder.is_dir():
        raise DataError("recording folder not found", folder)
    rgb_t, rgb_names = read_file_list(folder / "rgb.txt")
    depth_t, depth_names = read_file_list(folder / "depth.txt")
    gt_path = folder / "groundtruth.txt"
    has_poses = gt_path.exists() and not options.poses
    if has_poses:
        gt_t, gt_poses = read_trajectory(gt_path)
    intrinsics, distortion, calibration = parse_calibration(options.calibration, folder)
    if distortion is not None and not options.undistort:
        raise ConfigError(f"calibration {options.calibration!r} has lens distortion {distortion} and "
                          "data.recording.undistort is off")
    max_diff = options.association_s()
    pairs = associate(rgb_t, depth_t, options.offset_s, max_diff)
    skipped = {"without depth within %g s" % max_diff: len(rgb_t) - len(pairs)}
    ci = np.array([i for i, _ in pairs], dtype=np.int64)
    di = np.array([j for _, j in pairs], dtype=np.int64)
    if not len(ci):
        raise DataError(f"no colour frame has a depth frame within {max_diff:g} s (data.recording.max_diff_s / "
                        "offset_s)", folder / "depth.txt")
    if has_poses:
        ok, poses = interpolate_poses(gt_t, gt_poses, rgb_t[ci], options.gt_max_diff_s)
        skipped[f"without ground truth within {options.gt_max_diff_s:g} s"] = int(np.count_nonzero(~ok))
    else:  # no poses (yet): identity placeholders, Recording.has_poses False
        ok, poses = np.ones(len(ci), bool), np.tile(np.eye(4), (len(ci), 1, 1))
    if not np.any(ok):
        raise DataError(f"no ground truth within {options.gt_max_diff_s:g} s of any of the {len(ci)} associated "
                        f"colour frames (images {rgb_t[0]:.3f}-{rgb_t[-1]:.3f} s, ground truth "
                        f"{gt_t[0]:.3f}-{gt_t[-1]:.3f} s)", gt_path)
    ci, di, poses = ci[ok], di[ok], poses[ok]
    color = [listed_file(folder, rgb_names[i], options, "listed file", folder / "rgb.txt") for i in ci]
    depth = [listed_file(folder, depth_names[j], options, "listed file", folder / "depth.txt") for j in di]
    present = np.array([c.is_file() and d.is_file() for c, d in zip(color, depth)], dtype=bool)
    skipped["listed but missing on disk"] = int(np.count_nonzero(~present))
    if not np.any(present):
        raise DataError("none of the listed colour/depth files exists", color[0] if color else folder)
    keep = np.flatnonzero(present)
    factor = options.depth_factor or TUM_DEPTH_FACTOR
    return Recording(name=name or folder.name, folder=folder, color_paths=[color[k] for k in keep],
                     depth_paths=[depth[k] for k in keep], timestamps=rgb_t[ci[keep]], poses=poses[keep],
                     intrinsics=intrinsics, depth_scale=1.0 / factor, pose_path=gt_path if has_poses else folder,
                     distortion=distortion, skipped=skipped,
                     sources=[folder / "rgb.txt", folder / "depth.txt"] + ([gt_path] if has_poses else []),
                     names=[rgb_names[ci[k]] for k in keep], format="tum", has_poses=has_poses,
                     extra={"calibration": calibration})


def find_recordings(root: str | os.PathLike) -> list[Path]:
    """ROOT itself when it holds rgb.txt, else its sub-folders that do (sorted): the recordings = sequences."""
    return find_folders(root, lambda p: (p / "rgb.txt").is_file(),
                        "TUM-layout recording (a folder with rgb.txt, depth.txt and, if it has poses, "
                        "groundtruth.txt)")


def recordings(root: str | os.PathLike, options: RecordingSettings | None = None) -> list[Recording]:
    """Every TUM-layout recording under ROOT (find_recordings), read with `options` (photoloc.data.formats)."""
    options = options or RecordingSettings()
    options.validate()
    return [read_tum_recording(f, options) for f in find_recordings(root)]


def open_tum(root: str | os.PathLike, split: str = "all", settings: FrameSettings = FrameSettings(),
             options: RecordingSettings | None = None, cache_dir: str | os.PathLike | None = None,
             use_cache: bool = True, progress: bool = True, workers: int | None = None) -> RecordingStore:
    """The frames of a TUM-layout recording (or a folder of recordings) as a RecordingStore (FrameStore):
    split "all" | "train" | "test" (time blocks, photoloc.data.recording) | recording names."""
    options = options or RecordingSettings()
    root = Path(root).absolute()
    found = recordings(root, options)
    hint = f", i.e. depth_factor {1.0 / found[0].depth_scale:g} units per metre"
    return open_recordings(found, split, options, settings, scene=root.name, scene_dir=root,
                           cache_dir=cache_dir, use_cache=use_cache, progress=progress, workers=workers,
                           factor_hint=hint)

