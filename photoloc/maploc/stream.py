"""Camera streams for `photoloc track` and `photoloc eval --map --track`: frames in order from a folder of
images (sorted by name; by number when the names are timestamps), a video file (OpenCV VideoCapture) or a split
of a 7-Scenes-layout scene (each sequence in order, with its ground truth), and the loop that feeds a Tracker
and scores it.

A Frame's timestamp is seconds: a folder's file names when every name is a decimal number (TUM's
``1305031102.175304.png``), a video's position (CAP_PROP_POS_MSEC), else index / fps. An unreadable frame is
a StreamFrame with `error` set (the caller reports it, naming the file, and goes on).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from photoloc.errors import ConfigError, DataError

__all__ = ["IMAGE_SUFFIXES", "StreamFrame", "check_fps", "folder_frames", "video_frames", "store_sequences",
           "open_source", "evaluate_tracker", "track_store", "track_summary"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")


@dataclass
class StreamFrame:
    """One frame of a stream: name (file or "video#N"), timestamp s, image HxWx3 uint8 RGB (None with
    `error`), K 3x3 (None: the map's camera), gt: 4x4 camera-to-world ground truth where known."""

    name: str
    timestamp: float
    image: np.ndarray | None
    K: np.ndarray | None = None
    gt: np.ndarray | None = None
    error: str = ""


def _numeric(stem: str) -> float | None:
    """A TUM-style timestamp name ("1305031102.175304"); a plain counter ("0001") is none."""
    if "." not in stem:
        return None
    try:
        value = float(stem)
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def folder_frames(folder: str | os.PathLike, fps: float = 30.0, K: np.ndarray | None = None,
                  skipped: Callable[[Path], None] | None = None) -> Iterator[StreamFrame]:
    """The images of `folder` sorted by name, or by number when every name is a decimal timestamp (files with
    IMAGE_SUFFIXES; others are passed to `skipped`). A
    7-Scenes sequence folder (`frame-000000.color.png` beside `.depth.png` and `.pose.txt`) gives its colour
    images only. DataError: not a folder, or no image in it."""
    from photoloc.data.images import read_color

    folder = Path(folder)
    if not folder.is_dir():
        raise DataError("not a folder of images", folder)
    files = sorted(p for p in folder.iterdir() if not p.name.startswith("."))
    images = [p for p in files if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    if any(p.name.endswith(f".color{p.suffix}") for p in images):  # 7-Scenes layout: depth maps are not frames
        images = [p for p in images if p.name.endswith(f".color{p.suffix}")]
    for p in files:
        if p not in images and skipped is not None:
            skipped(p)
    if not images:
        raise DataError(f"no image files ({', '.join(IMAGE_SUFFIXES)}) in the folder", folder)
    stamps = [_numeric(p.stem) for p in images]
    numeric = all(s is not None for s in stamps)
    if numeric:  # timestamps as names: in time order, not string order (95.0.png before 100.8.png)
        order = sorted(range(len(images)), key=lambda i: (stamps[i], images[i].name))
        images, stamps = [images[i] for i in order], [stamps[i] for i in order]
    for i, path in enumerate(images):
        timestamp = stamps[i] if numeric else i / fps
        try:
            yield StreamFrame(str(path), timestamp, read_color(path), K)
        except DataError as exc:
            yield StreamFrame(str(path), timestamp, None, K, error=str(exc))


def video_frames(path: str | os.PathLike, fps: float | None = None, K: np.ndarray | None = None
                 ) -> Iterator[StreamFrame]:
    """The frames of a video file (OpenCV VideoCapture), RGB. DataError naming the file: it does not open or
    holds no decodable frame."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise DataError("video file not found", path)
    capture = cv2.VideoCapture(str(path))
    try:
        if not capture.isOpened():
            raise DataError("cannot open the video (unknown or damaged format)", path)
        rate = fps or capture.get(cv2.CAP_PROP_FPS) or 30.0
        rate = rate if math.isfinite(rate) and rate > 0 else 30.0
        i = 0
        while True:
            ok, bgr = capture.read()
            if not ok or bgr is None:
                if i == 0:
                    raise DataError("no decodable frame in the video", path)
                return
            position = capture.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
            timestamp = position if fps is None and math.isfinite(position) and (position > 0 or i == 0) else i / rate
            yield StreamFrame(f"{path}#{i}", timestamp, np.ascontiguousarray(bgr[:, :, ::-1]), K)
            i += 1
    finally:
        capture.release()


def store_sequences(store, fps: float = 30.0) -> Iterator[tuple[str, Iterator[StreamFrame]]]:
    """(sequence name, its frames in order, with ground truth) for each sequence of a FrameStore."""
    check_fps(fps)
    sequences: dict[str, list[int]] = {}
    for i, record in enumerate(store.records):
        sequences.setdefault(record.sequence, []).append(i)
    for sequence, indices in sequences.items():
        def frames(indices=indices) -> Iterator[StreamFrame]:
            for i in sorted(indices, key=lambda j: store.records[j].frame):
                frame = store.frame(i)
                record = store.records[i]
                yield StreamFrame(f"{record.sequence}/{record.name}", record.frame / fps, frame.image, frame.K,
                                  frame.pose)
        yield sequence, frames()


def check_fps(fps: float | None) -> None:
    """ConfigError unless fps is None or a positive finite number (frames per second)."""
    if fps is not None and not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
        raise ConfigError(f"--fps: must be a positive number of frames per second, got {fps!r}")


def open_source(source: str | os.PathLike, fps: float | None = None, K: np.ndarray | None = None,
                skipped: Callable[[Path], None] | None = None) -> Iterator[StreamFrame]:
    """A folder of images or a video file; ConfigError for an fps that is not a positive number."""
    check_fps(fps)
    source = Path(source)
    if source.is_dir():
        return folder_frames(source, fps or 30.0, K, skipped)
    if not source.exists():
        raise DataError("no such folder or video file", source)
    return video_frames(source, fps, K)


def track_summary(results, starts: Sequence[int] = ()) -> dict:
    """Share of frames in each state, median / p90 / p99 latency (ms) of every stage, frames/s of the tracker;
    given `starts` (the index of each stream's first frame in `results`), also the first frames' latency (the
    first fix: a full localization) and the latency of the frames after them ("after_first_ms")."""
    from photoloc.maploc.tracker import STATES

    n = max(1, len(results))
    names = sorted({k for r in results for k in r.timings_ms})
    latency = {}
    for name in names:
        values = np.array([r.timings_ms[name] for r in results if name in r.timings_ms])
        latency[name] = {"median_ms": float(np.median(values)), "p90_ms": float(np.percentile(values, 90)),
                         "p99_ms": float(np.percentile(values, 99)), "frames": int(len(values))}
    methods: dict[str, int] = {}
    for r in results:
        methods[r.method] = methods.get(r.method, 0) + 1
    out = {"states": {s: sum(r.state == s for r in results) / n for s in STATES},
           "methods": methods, "latency_ms": latency,
           "median_confidence": float(np.median([r.confidence for r in results])) if results else 0.0}
    first = {int(i) for i in starts if 0 <= int(i) < len(results)}
    rest = np.array([r.timings_ms["total"] for i, r in enumerate(results) if i not in first])
    if first and len(rest):
        out["first_frame_ms"] = [results[i].timings_ms["total"] for i in sorted(first)]
        out["after_first_ms"] = {"median_ms": float(np.median(rest)), "p90_ms": float(np.percentile(rest, 90)),
                                 "p99_ms": float(np.percentile(rest, 99)), "frames": int(len(rest))}
    return out


def stream_starts(trajectories: dict) -> list[int]:
    """The index of each stream's first frame in track_store's results, from its trajectories."""
    lengths = [len(times) for times, _, _ in trajectories.values()]
    return [int(x) for x in np.cumsum([0, *lengths[:-1]])] if lengths else []


def track_store(tracker, store, fps: float = 30.0, progress: bool = False):
    """Track each sequence of `store` in order (the tracker reset between sequences) -> (Predictions against the
    store's ground truth, the TrackResults, {sequence: (timestamps N, poses Nx4x4, ground truth Nx4x4)})."""
    from photoloc.evaluate import Predictions

    results, sequences, frames_idx, gts, trajectories = [], [], [], [], {}
    started = time.perf_counter()
    for sequence, frames in store_sequences(store, fps):
        tracker.reset()
        times, poses, refs = [], [], []
        for frame in frames:
            result = tracker.track(frame.image, frame.timestamp, frame.K)
            results.append(result)
            sequences.append(sequence)
            frames_idx.append(int(round(frame.timestamp * fps)))
            gts.append(frame.gt)
            times.append(frame.timestamp)
            poses.append(result.pose)
            refs.append(frame.gt)
            if progress:
                print(f"\r{sequence}: {len(times)} frames", end="", flush=True)
        trajectories[sequence] = (np.array(times), np.stack(poses), np.stack(refs))
    if progress:
        print()
    poses, gt = np.stack([r.pose for r in results]), np.stack(gts)
    pred = Predictions.from_poses(poses, gt, sequences, frames_idx, seconds=time.perf_counter() - started)
    return pred, results, trajectories


def evaluate_tracker(tracker, store, out_dir: str | Path, progress: bool = True, fps: float = 30.0) -> dict:
    """track_store, then the regressor's report into out_dir (metrics.json, predictions.csv, plots) plus the
    share of frames per state, the per-stage latency, a TUM trajectory file and evo's APE / RPE per sequence
    (photoloc.evaluate.trajectory_metrics)."""
    from photoloc.data.tum import write_trajectory
    from photoloc.evaluate import trajectory_metrics, write_report

    out_dir = Path(out_dir)
    pred, results, trajectories = track_store(tracker, store, fps, progress)
    trajectory = {}
    out_dir.mkdir(parents=True, exist_ok=True)
    for sequence, (times, est, ref) in trajectories.items():
        trajectory[sequence] = trajectory_metrics(times, est, times, ref, rpe_delta=1.0, rpe_unit="frames")
        write_trajectory(out_dir / f"trajectory_{sequence}.txt", times, est, f"photoloc track, {sequence}")
    scene = store.records[0].scene
    extra = {"map": str(tracker.map.path), "split": store.split, "scene": scene, "tracker": vars(tracker.cfg),
             "readout_s": tracker.readout_s,  # the rolling-shutter readout the poses were unrolled with (0: none)
             "frames_per_second": len(results) / max(pred.seconds, 1e-9), "trajectory_metrics": trajectory,
             **track_summary(results, stream_starts(trajectories))}
    return write_report(pred, out_dir, title=f"{scene} {store.split} (tracker)", extra=extra)
