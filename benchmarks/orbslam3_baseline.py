"""ORB-SLAM3 (RGB-D mode) as a measured baseline beside photoloc's Mapper, on the same frames.

Optional and for benchmarks only: pyorbslam3 (ORB-SLAM3 + its OpenCV in a wheel) is GPL-3.0, so the photoloc
package (MIT) never imports it; `make bench-orbslam3` installs it and the Debian libraries it links to.

ORB-SLAM3 needs an ORB vocabulary (DBoW2). The published ORBvoc.txt is a 139 MB download that this machine cannot
make, so a vocabulary is trained here from the benchmark's own images and written in ORB-SLAM's text format
(`train_vocabulary`; no Python package trains one: hierarchical k-majority as DBoW2 does, by hand). It is weaker
at place recognition (loops, relocalization) than the published one: the benchmark says so beside each figure.

    poses, info = run_orbslam3(frames, times, vocabulary_for(images, cache))   # SLAM over [(rgb, depth m, K)]
    final, live, ms = localize_orbslam3(map_frames, map_times, stream, stream_times, vocabulary)
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

__all__ = ["available", "train_vocabulary", "vocabulary_for", "run_orbslam3", "localize_orbslam3"]

_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], np.uint8)
STEREO_BASELINE_M = 0.07732  #: ORB-SLAM3's TUM1.yaml virtual baseline (close points: < 40 baselines)


def available() -> str | None:
    """None when pyorbslam3 imports, else why not (the benchmark skips its rows with that reason)."""
    try:
        import pyorbslam3  # noqa: F401
    except Exception as exc:  # ImportError, or a missing Debian library (OSError)
        return f"pyorbslam3 not usable ({type(exc).__name__}: {exc}); `make bench-orbslam3` installs it"
    return None


def _orb(images: list[np.ndarray], per_image: int) -> list[np.ndarray]:
    """ORB descriptors (Mx32 uint8) of each RGB image, ORB-SLAM's extractor settings (8 levels, scale 1.2)."""
    orb = cv2.ORB_create(nfeatures=per_image, scaleFactor=1.2, nlevels=8, fastThreshold=20)
    out = []
    for rgb in images:
        _, d = orb.detectAndCompute(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY), None)
        out.append(np.zeros((0, 32), np.uint8) if d is None else d)
    return out


def _hamming(a: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Nx32 uint8 vs Cx32 uint8 -> NxC Hamming distances."""
    return np.stack([_POPCOUNT[np.bitwise_xor(a, c)].sum(1, dtype=np.int32) for c in centres], axis=1)


def _k_majority(d: np.ndarray, k: int, rng: np.random.Generator, iterations: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """k-means++ seeds + bitwise-majority centres over binary descriptors d (Nx32) -> (centres kx32, labels N)."""
    centres = [d[rng.integers(len(d))]]
    dist = _hamming(d, np.array(centres))[:, 0].astype(np.float64)
    for _ in range(1, k):
        p = dist ** 2
        centres.append(d[rng.choice(len(d), p=p / p.sum()) if p.sum() > 0 else rng.integers(len(d))])
        dist = np.minimum(dist, _hamming(d, np.array(centres[-1:]))[:, 0])
    centres = np.array(centres)
    labels = np.zeros(len(d), np.int64)
    for it in range(iterations):
        new = _hamming(d, centres).argmin(1)
        if it and np.array_equal(new, labels):
            break
        labels = new
        for c in range(k):
            members = d[labels == c]
            if len(members):
                centres[c] = np.packbits(np.unpackbits(members, axis=1).mean(0) >= 0.5)
    return centres, labels


def train_vocabulary(images: list[np.ndarray], path: str | os.PathLike, k: int = 10, levels: int = 5,
                     per_image: int = 1000, seed: int = 0) -> Path:
    """A DBoW2 vocabulary (k-ary tree of depth `levels`, TF-IDF weights, L1 scoring) from the ORB descriptors of
    `images` (HxWx3 uint8), written to `path` in ORB-SLAM's text format: "k L scoring weighting", then one line per
    node in breadth-first order "parent is_leaf d0 .. d31 weight" (ids from 1; leaf weight = ln(N / N_word))."""
    rng = np.random.default_rng(seed)
    per = _orb(images, per_image)
    owner = np.concatenate([np.full(len(d), i) for i, d in enumerate(per)])
    desc = np.concatenate(per)
    nodes: list[tuple[int, np.ndarray, bool]] = []  # (parent id, descriptor, leaf); node id = index + 1
    leaf_of = np.zeros(len(desc), np.int64)
    queue = [(0, np.arange(len(desc)), 0)]  # (node id, its descriptors, its level)
    while queue:
        node, idx, level = queue.pop(0)
        if len(idx) <= k:
            groups = [(d, np.array([i])) for d, i in zip(desc[idx], idx)]
        else:
            centres, labels = _k_majority(desc[idx], k, rng)
            groups = [(centres[c], idx[labels == c]) for c in range(k) if np.any(labels == c)]
        for centre, members in groups:
            leaf = level + 1 >= levels or len(members) <= 1
            nodes.append((node, centre, leaf))
            if leaf:
                leaf_of[members] = len(nodes)
            else:
                queue.append((len(nodes), members, level + 1))
    n_images = len(images)
    seen = {}
    for word, image in set(zip(leaf_of.tolist(), owner.tolist())):
        seen[word] = seen.get(word, 0) + 1
    lines = [f"{k} {levels} 0 0"]
    for i, (parent, centre, leaf) in enumerate(nodes, start=1):
        weight = float(np.log(n_images / seen[i])) if leaf and i in seen else 0.0
        lines.append(f"{parent} {int(leaf)} " + " ".join(str(int(b)) for b in centre) + f" {weight:.6f}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + f".tmp-{os.getpid()}")
    tmp.write_text("\n".join(lines))  # no trailing newline: ORB-SLAM's loader reads a node per line to the end
    os.replace(tmp, path)
    return path


def vocabulary_for(images: list[np.ndarray], cache: Path) -> Path:
    """train_vocabulary's file for these images, cached by their digest under `cache`."""
    h = hashlib.sha256()
    for image in images:
        h.update(np.ascontiguousarray(image[::8, ::8]).tobytes())
    path = cache / f"orbvoc-{h.hexdigest()[:12]}.txt"
    return path if path.is_file() else train_vocabulary(images, path)


def _settings(K: np.ndarray, size: tuple[int, int], distortion=None) -> str:
    d = list(distortion or (0.0,) * 5) + [0.0] * 5
    return "\n".join([
        "%YAML:1.0", 'File.version: "1.0"', 'Camera.type: "PinHole"',
        f"Camera1.fx: {K[0, 0]:.6f}", f"Camera1.fy: {K[1, 1]:.6f}", f"Camera1.cx: {K[0, 2]:.6f}",
        f"Camera1.cy: {K[1, 2]:.6f}", f"Camera1.k1: {d[0]:.6f}", f"Camera1.k2: {d[1]:.6f}",
        f"Camera1.p1: {d[2]:.6f}", f"Camera1.p2: {d[3]:.6f}", f"Camera1.k3: {d[4]:.6f}",
        f"Camera.width: {size[0]}", f"Camera.height: {size[1]}", "Camera.fps: 30", "Camera.RGB: 1",
        "Stereo.ThDepth: 40.0", f"Stereo.b: {STEREO_BASELINE_M}", "RGBD.DepthMapFactor: 1.0",
        "ORBextractor.nFeatures: 1000", "ORBextractor.scaleFactor: 1.2", "ORBextractor.nLevels: 8",
        "ORBextractor.iniThFAST: 20", "ORBextractor.minThFAST: 7",
        "Viewer.KeyFrameSize: 0.05", "Viewer.KeyFrameLineWidth: 1.0", "Viewer.GraphLineWidth: 0.9",
        "Viewer.PointSize: 2.0", "Viewer.CameraSize: 0.08", "Viewer.CameraLineWidth: 3.0",
        "Viewer.ViewpointX: 0.0", "Viewer.ViewpointY: -0.7", "Viewer.ViewpointZ: -1.8", "Viewer.ViewpointF: 500.0",
        ""])


def _paced(slam, frames, times, started: float, offset: float, out: np.ndarray, ms: list) -> None:
    """Feed frames at the pace of `times` (s; frame i due at started + times[i] - offset); out[i] = its pose_wc
    where ORB-SLAM3 says it is valid and tracking is OK, ms[i] = track_rgbd's wall time."""
    from pyorbslam3 import TrackingState

    for i, ((rgb, depth, _), t) in enumerate(zip(frames, times)):
        due = started + float(t - offset)  # at the camera's pace, as ORB-SLAM3's rgbd_tum example feeds it:
        if (wait := due - time.perf_counter()) > 0:  # its local mapping and loop closing run on their own
            time.sleep(wait)  # threads and fall behind a stream fed as fast as tracking goes
        t0 = time.perf_counter()
        r = slam.track_rgbd(np.ascontiguousarray(rgb), np.ascontiguousarray(depth, np.float32), float(t))
        ms.append(1000 * (time.perf_counter() - t0))
        if r.pose_valid and r.state in (TrackingState.OK, TrackingState.OK_KLT):
            out[i] = np.asarray(r.pose_wc, np.float64)


def _slam(tmp: str, frames: list, vocabulary: Path, distortion=None):
    """An RGB-D ORB-SLAM3 system for frames of frames[0]'s size and K, its settings written in `tmp`."""
    from pyorbslam3 import Sensor, Slam

    settings = Path(tmp) / "settings.yaml"
    settings.write_text(_settings(frames[0][2], (frames[0][0].shape[1], frames[0][0].shape[0]), distortion))
    return Slam(vocabulary, settings, Sensor.RGBD, use_viewer=False)


def _saved(slam, tmp: str, times: np.ndarray) -> np.ndarray:
    """Its final trajectory (save_trajectory_tum, after shutdown) at `times` -> Nx4x4, NaN where it has none."""
    from photoloc.data.tum import read_trajectory

    out = Path(tmp) / "trajectory.txt"
    slam.save_trajectory_tum(str(out))
    poses = np.full((len(times), 4, 4), np.nan)
    if out.is_file() and out.stat().st_size:
        for s, pose in zip(*read_trajectory(out)):
            i = int(np.argmin(np.abs(times - s)))
            if abs(times[i] - s) < 1e-3:
                poses[i] = pose
    return poses


def localize_orbslam3(map_frames: list, map_times: np.ndarray, stream: list, stream_times: np.ndarray,
                      vocabulary: Path) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """ORB-SLAM3's localization mode, the baseline of the tracker: SLAM over map_frames (its map), then
    localization mode (no new keyframes or map points) over `stream`, both paced at their timestamps ->
    (map frames' final poses Nx4x4 from its trajectory file, the stream's live poses Mx4x4 (NaN where not OK), ms
    per stream frame). Poses are camera-to-world in ORB-SLAM3's frame (its first frame at the origin)."""
    with tempfile.TemporaryDirectory(prefix="orbslam3-") as tmp:
        slam = _slam(tmp, map_frames, vocabulary)
        _paced(slam, map_frames, map_times, time.perf_counter(), map_times[0], np.full((len(map_frames), 4, 4), np.nan),
               [])
        time.sleep(1.0)  # its local mapping finishes the last keyframes
        slam.activate_localization_mode()
        poses = np.full((len(stream), 4, 4), np.nan)
        ms: list[float] = []
        _paced(slam, stream, stream_times, time.perf_counter(), stream_times[0], poses, ms)
        slam.shutdown()
        final = _saved(slam, tmp, map_times)
    return final, poses, ms


def run_orbslam3(frames: list, times: np.ndarray, vocabulary: Path, distortion=None) -> tuple[np.ndarray, dict]:
    """ORB-SLAM3 RGB-D over frames [(rgb HxWx3 uint8, depth HxW float32 m, K)] at `times` (s) -> (Nx4x4
    camera-to-world, NaN where it gave no pose; {"seconds" (paced: the stream's duration at least),
    "tracking_ms_per_frame", "tracked"}). Fed at the pace of `times`. distortion: OpenCV k1 k2 p1 p2 k3 of the
    images (None: already pinhole)."""
    with tempfile.TemporaryDirectory(prefix="orbslam3-") as tmp:
        slam = _slam(tmp, frames, vocabulary, distortion)
        started = time.perf_counter()
        ms: list[float] = []
        _paced(slam, frames, times, started, times[0], np.full((len(frames), 4, 4), np.nan), ms)
        slam.shutdown()
        seconds = time.perf_counter() - started
        busy = sum(ms) / 1000
        poses = _saved(slam, tmp, times)
    tracked = int(np.isfinite(poses[:, 0, 0]).sum())
    return poses, {"seconds": round(seconds, 2), "tracking_ms_per_frame": round(1000 * busy / len(frames), 1),
                   "tracked": tracked}
