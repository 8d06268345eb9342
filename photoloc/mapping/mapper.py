"""Mapping without poses: an RGB-D frame sequence -> every frame's camera-to-world pose, as a short composition:

    front end      each frame tracked against the current keyframe (KLT flow + PnP through the keyframe's depth,
                   photoloc.mapping.frontend; started again from the constant-velocity prediction where its pose
                   strays from it, the one with more inliers kept); a new keyframe when the view moved
                   (translation / rotation) or the followed points thin out; its edge to the keyframe it came
                   from re-solved with SIFT matches and the flow together, plus "local" edges to the few
                   keyframes before; when the flow fails, the direct step: the paper's L_P + L_S against the
                   last keyframe through its depth (photoloc.maploc.refine), kept where the frame's own depth and
                   grey levels agree with the keyframe's (a bare wall); then a relocalization against the keyframes
                   so far (the last ones and those the global descriptor retrieves); when that fails too, a new
                   segment (joined to the others only by a verified loop)
    photometric    (photometric=True) the paper's L_P + L_S (photoloc.maploc.refine) refining each
                   keyframe-to-keyframe edge through the older keyframe's depth
    loops          retrieval of older keyframes by the global descriptor (DescriptorModel.imagenet, as the map),
                   verified by PnP through their depth (enough distinct inliers, the coverage check of
                   pnp_evidence, a pose within loop_max_jump of the current estimate when in the same segment)
    pose graph     GTSAM over the keyframes with Huber-robust edges (photoloc.mapping.graph); the loop and
                   relocalization edges it then contradicts are dropped and the graph optimised again (a look-alike
                   place's matches would drag the bundle adjustment)
    bundle adj.    GTSAM over keyframe poses and points, the depth as a stereo-like prior; a rolling shutter's
                   readout (estimated: the one whose BA leaves the least reprojection RMS) moves each observation
                   to its frame's middle row's instant (photoloc.shutter); the given intrinsics checked the same way
                   (photoloc.mapping.intrinsics: reported, not applied)
    every frame    keyframes from the optimisation, the other frames through their pose relative to their keyframe
                   (re-solved from their tracked points moved to the middle row's instant under a rolling shutter)

Output poses are camera-to-world 4x4 float64 metres, the first frame of the largest segment at the origin; a frame
that was never tracked (black, no texture, no keyframe to relocalize against) has none (NaN, tracked False).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from typing import Any

import cv2
import numpy as np

from photoloc.errors import ConfigError, DataError
from photoloc.maploc.features import FeatureConfig, extract, project
from photoloc.maploc.localizer import PnPEvidence, valid_refine_px
from photoloc.mapping.frontend import (
    Edge,
    Keyframe,
    Relative,
    agreement,
    align,
    depth_at,
    make_keyframe,
    relative_pose,
    track_flow,
)
from photoloc.poses import pose_error, rotation_angle_deg
from photoloc.shutter import (
    READOUT_MAX_S,
    choose_readout,
    refine_pose,
    reprojection_rms,
    to_mid_row,
    valid_readout,
    velocities,
)

__all__ = ["MapperConfig", "MappingResult", "Mapper", "estimate_readout", "frame_timestamps"]


@dataclass(frozen=True)
class MapperConfig:
    """Settings of the Mapper (defaults tuned on synthetic rooms and the 7-Scenes sample's training sequences:
    benchmarks/bench_mapping.py).

    features: SIFT of keyframes and relocalization (min_keypoints 150: a low-contrast view detected again at a lower
    threshold, FeatureConfig; on synthetic rooms whose loops went unverified, seeds 2-5, ATE 3.6-7.1 -> 1.7-6.0 mm;
    300 gained 0.1-0.4 mm more there but the TUM sample mapped at 8.0-9.1 instead of 11.4-11.6 frames/s);
    corners: KLT corners per keyframe; flow_window / flow_levels: KLT's window (px) and pyramid levels;
    pnp_threshold_px: PnP's inlier threshold; pnp_refine_px: every PnP's pose refined once more on its inliers with
    a Cauchy loss of this scale (px; solve_pnp; None: PoseLib's own alone, its scale set by the threshold): on the
    ten synthetic rooms ATE median 1.65 -> 1.45 mm, mean 1.99 -> 1.63 (seed 3, a wall 2 m away where a few
    corners' depth is wrong: 6.0 -> 4.2), the six 7-Scenes training sequences unchanged to 0.1 mm (1.0: mean 1.84;
    0.25: 1.53, not taken: under half a real sensor's keypoint noise the loss weighs by luck); min_inliers:
    tracking and edges need this many distinct PnP inliers;
    depth_range: (near, far) m of plausible points;
    keyframe_translation_m / keyframe_rotation_deg: a frame this far from its keyframe becomes one;
    keyframe_min_tracked: ... or when fewer than this share of the keyframe's corners are still followed;
    edge_max_jump_m / edge_max_jump_deg: a keyframe's edge to its parent re-solved with SIFT, and its local edges,
    must agree with the front end's chain this well, else they are dropped (the parent's keeps the flow's pose): a
    wrong PnP among repeated texture would otherwise pull the whole graph (a 1.3 m local edge did, on a synthetic
    room);
    min_depth_fraction: a keyframe needs this share of valid depth pixels; local_window: edges to this many
    keyframes before the parent; photometric: refine keyframe edges with L_P + L_S; loops: look for loop
    closures; loop_candidates / loop_min_similarity: retrieval's top-k and its cosine floor; loop_min_gap:
    keyframes closer in creation order than this are not loop candidates; loop_min_inliers / loop_min_coverage:
    a loop's PnP support; loop_max_jump_m / loop_max_jump_deg: a loop inside a segment may move the estimate
    at most this much; reloc_recent: keyframes tried first when relocalizing; pose_graph / bundle_adjustment:
    the global optimisation steps; rot_sigma_deg / trans_sigma_m: the pose graph's edge noise;
    depth_sigma_at_1m: the BA's depth noise at 1 m (m, grows with z^2); descriptor_size: the global
    descriptor's input (width, height); readout_s: the colour camera's rolling-shutter readout, top row to bottom
    (s; 0: a global shutter; None: estimated, the one of photoloc.shutter.READOUT_GRID_S, refined, whose
    bundle adjustment leaves the least reprojection RMS: 22-23 ms on the TUM fr1 sample, 12-30 ms on the 7-Scenes
    sample's sequences (both Kinect v1), 0 on the synthetic rooms: benchmarks/results/mapping.md);
    direct: where the flow fails (or a frame was lost), align the frame to the last keyframe by L_P + L_S before
    relocalizing (Mapper._direct; on the synthetic room seed 4, a turn past a nearly bare wall: 104 -> 120 of 120
    frames in one segment, ATE 3.4 -> 3.1 mm; never triggered on the TUM and 7-Scenes samples, whose flow holds);
    direct_max_depth_error: the median relative error of the frame's depth against the keyframe's moved through
    the pose (0.2 % where right on the rooms); direct_min_overlap: the share of the keyframe's depth pixels that
    must land on the frame's valid depth; direct_min_ncc: the grey levels' zero-mean correlation there (0.98-1.0
    where right, 0 for a black frame, negative for an inverted one; not tuned on a real bare wall: none is here);
    direct_max_gap: the frames back the direct step may start from (after lost frames; its jump bounds are the
    edge bounds times the frames since); check_intrinsics: after the pose graph (15 keyframes or more), the pinhole
    intrinsics whose bundle adjustment fits best about the given ones, reported as suspect where they fit clearly
    better (photoloc.mapping.intrinsics; no pose changes: the TUM sample given the ROS default fits best near fr1's
    own calibration, 18 px lower in y, and maps at 12.4 instead of 17.6 mm with it; ten synthetic rooms given their
    exact K within 3.4 px, never suspect; 0.3-1.2 s a recording: benchmarks/results/mapping_intrinsics.md)."""

    features: FeatureConfig = field(default_factory=lambda: FeatureConfig(max_keypoints=1500, min_keypoints=150))
    corners: int = 500
    flow_window: int = 21
    flow_levels: int = 3
    pnp_threshold_px: float = 3.0
    pnp_refine_px: float | None = 0.5
    min_inliers: int = 30
    depth_range: tuple[float, float] = (0.1, 10.0)
    keyframe_translation_m: float = 0.10
    keyframe_rotation_deg: float = 10.0
    keyframe_min_tracked: float = 0.5
    edge_max_jump_m: float = 0.05
    edge_max_jump_deg: float = 3.0
    min_depth_fraction: float = 0.2
    local_window: int = 3
    photometric: bool = False
    loops: bool = True
    loop_candidates: int = 3
    loop_min_similarity: float = 0.5
    loop_min_gap: int = 8
    loop_min_inliers: int = 40
    loop_min_coverage: float = 0.25
    loop_max_jump_m: float = 1.0
    loop_max_jump_deg: float = 30.0
    reloc_recent: int = 5
    pose_graph: bool = True
    bundle_adjustment: bool = True
    rot_sigma_deg: float = 0.5
    trans_sigma_m: float = 0.01
    depth_sigma_at_1m: float = 0.01
    descriptor_size: tuple[int, int] = (320, 240)
    readout_s: float | None = None
    direct: bool = True
    direct_max_depth_error: float = 0.02
    direct_min_overlap: float = 0.5
    direct_min_ncc: float = 0.5
    direct_max_gap: int = 3
    check_intrinsics: bool = True

    def __post_init__(self) -> None:
        if isinstance(self.features, dict):
            object.__setattr__(self, "features", FeatureConfig(**self.features))
        if not isinstance(self.features, FeatureConfig):
            raise ConfigError(f"mapper.features: must be a FeatureConfig, got {type(self.features).__name__}")
        ints = {"corners": 8, "flow_window": 5, "flow_levels": 0, "min_inliers": 6, "local_window": 0,
                "loop_candidates": 1, "loop_min_gap": 1, "loop_min_inliers": 6, "reloc_recent": 1, "direct_max_gap": 1}
        for name, low in ints.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ConfigError(f"mapper.{name}: must be an integer >= {low}, got {v!r}")
        positive = ("pnp_threshold_px", "keyframe_translation_m", "keyframe_rotation_deg", "loop_max_jump_m",
                    "edge_max_jump_m", "edge_max_jump_deg", "loop_max_jump_deg", "rot_sigma_deg", "trans_sigma_m",
                    "depth_sigma_at_1m", "direct_max_depth_error")
        if not valid_refine_px(self.pnp_refine_px):
            raise ConfigError(f"mapper.pnp_refine_px: must be None or a positive number, got {self.pnp_refine_px!r}")
        for name in positive:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ConfigError(f"mapper.{name}: must be a positive number, got {v!r}")
        for name in ("keyframe_min_tracked", "min_depth_fraction", "loop_min_similarity", "loop_min_coverage",
                     "direct_min_overlap", "direct_min_ncc"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
                raise ConfigError(f"mapper.{name}: must be in [0, 1], got {v!r}")
        for name in ("photometric", "loops", "pose_graph", "bundle_adjustment", "direct"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"mapper.{name}: must be a bool, got {getattr(self, name)!r}")
        near, far = (float(v) for v in self.depth_range)
        if not 0 <= near < far:
            raise ConfigError(f"mapper.depth_range: must be (near, far) with 0 <= near < far, got {self.depth_range!r}")
        object.__setattr__(self, "depth_range", (near, far))
        size = tuple(self.descriptor_size)
        if len(size) != 2 or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 32 for s in size):
            raise ConfigError(f"mapper.descriptor_size: must be (width, height) >= 32, got {self.descriptor_size!r}")
        object.__setattr__(self, "descriptor_size", size)
        if self.readout_s is not None and not valid_readout(self.readout_s):
            raise ConfigError(f"mapper.readout_s: must be None (estimated) or seconds in [0, {READOUT_MAX_S}], got "
                              f"{self.readout_s!r}")


@dataclass
class MappingResult:
    """What the Mapper found. poses: Nx4x4 float64 camera-to-world of every frame in the main (largest)
    segment's frame, its first frame at the identity; NaN where tracked is False (lost frames and frames of
    segments never joined to the main one). segment: N int, each frame's segment (-1: lost); main_segment: the
    one `poses` is in; segment_poses: {segment: Nx4x4 (NaN outside it)} for the others, each in its own frame;
    keyframes: the frame index of each keyframe; keyframe_poses: Kx4x4 (main frame, NaN outside it); edges:
    (a, b, kind) keyframe ids; report: the JSON-able report (mapping.json)."""

    poses: np.ndarray
    tracked: np.ndarray
    segment: np.ndarray
    main_segment: int
    segment_poses: dict[int, np.ndarray]
    keyframes: list[int]
    keyframe_poses: np.ndarray
    edges: list[tuple[int, int, str]]
    report: dict[str, Any]

    def frames_in_main(self) -> np.ndarray:
        """Indices of the frames with a pose in `poses`."""
        return np.flatnonzero(self.tracked)


def estimate_readout(source, progress: bool = False) -> float:
    """The colour camera's rolling-shutter readout (s) as the Mapper estimates it from `source`'s frames alone (a
    FrameStore's poses unused: the trajectory is mapped, the readout the one its bundle adjustment's residual
    chose; 0: a global shutter, or too little motion to tell)."""
    result = Mapper(MapperConfig(check_intrinsics=False)).run(source, progress=progress)  # the readout only
    return float((result.report.get("rolling_shutter") or {}).get("readout_s") or 0.0)


def frame_timestamps(store) -> tuple[np.ndarray, bool]:
    """Each frame's timestamp (s): the recording's colour times, else frame index / 30 (7-Scenes is 30 Hz)
    -> (N float64, whether they are the recording's)."""
    ts = [getattr(r, "timestamp", None) for r in store.records]
    if all(t is not None for t in ts) and len(set(ts)) == len(ts):
        return np.asarray(ts, np.float64), True
    return np.arange(len(store), dtype=np.float64) / 30.0, False


def _frames_of(source) -> tuple[int, Iterable[tuple[np.ndarray, np.ndarray, np.ndarray]]]:
    """(count, iterator of (rgb, depth m, K)) of a FrameStore (its poses ignored) or a sequence of triples."""
    if hasattr(source, "frame") and hasattr(source, "records"):
        def frames():
            for i in range(len(source)):
                f = source.frame(i)
                yield f.image, f.depth, f.K
        return len(source), frames()
    items = list(source)
    return len(items), iter(items)


class Mapper:
    """RGB-D frames -> their camera-to-world poses, without any pose given (see the module docstring).

        result = Mapper(MapperConfig()).run(store)          # a FrameStore: images, depth, K; poses ignored
        result = Mapper().run([(rgb, depth_m, K), ...])      # rgb HxWx3 uint8, depth HxW float32 m, K 3x3
    """

    def __init__(self, cfg: MapperConfig = MapperConfig(), descriptor=None):
        if not isinstance(cfg, MapperConfig):
            raise ConfigError(f"Mapper: cfg must be a MapperConfig, got {type(cfg).__name__}")
        self.cfg = cfg
        self._descriptor = descriptor

    # --- the composition --------------------------------------------------------------------------------------
    def run(self, source, progress: bool = False, times: np.ndarray | None = None) -> MappingResult:
        """Map `source` (a FrameStore or a sequence of (rgb, depth, K)); times: each frame's timestamp (s; a
        FrameStore's own by default, else 30 Hz), for the rolling shutter's velocities. DataError on frames that
        cannot be mapped (no depth anywhere, mismatched sizes, non-finite values)."""
        started = time.perf_counter()
        n, frames = _frames_of(source)
        if n == 0:
            raise DataError("no frames to map")
        if times is None:
            times = frame_timestamps(source)[0] if hasattr(source, "records") else np.arange(n) / 30.0
        times = np.asarray(times, np.float64)
        if times.shape != (n,) or not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
            raise DataError(f"times: must be {n} finite, increasing timestamps (s), got shape {times.shape}")
        self._reset(n)
        self.times = times
        from tqdm import tqdm

        for i, (rgb, depth, K) in enumerate(tqdm(frames, total=n, desc="mapping", unit="frame", disable=not progress)):
            self._frame(i, *self._check(i, rgb, depth, K))
        if not self.cfg.photometric and self.recent is not None:  # the direct step is over: nothing reads it now
            self.recent.image = None
        if not self.keyframes:
            raise DataError(f"no frame of {n} could become a keyframe (a keyframe needs valid depth on at least "
                            f"{self.cfg.min_depth_fraction:.0%} of its pixels and {self.cfg.min_inliers} SIFT "
                            "keypoints with depth): no depth (all zero), or images without texture")
        self.seconds["front_end"] = time.perf_counter() - started
        poses = self._optimise()
        t = time.perf_counter()
        result = self._every_frame(poses)
        self.seconds["every_frame"] = time.perf_counter() - t
        self.seconds["total"] = time.perf_counter() - started
        result.report = self._report(result)
        return result

    # --- state -------------------------------------------------------------------------------------------------
    def _reset(self, n: int) -> None:
        self.n = n
        self.keyframes: dict[int, Keyframe] = {}
        self.edges: list[Edge] = []
        self.init: dict[int, np.ndarray] = {}  # keyframe id -> c2w in its segment's (component's) frame
        self.parent: dict[int, int] = {}  # segment union-find
        self.rel: list[tuple[int, np.ndarray] | None] = [None] * n  # frame -> (keyframe id, T_key_frame)
        self.obs: list[tuple[np.ndarray, np.ndarray, np.ndarray] | None] = [None] * n  # its PnP inliers: frame
        # px, keyframe camera m, keyframe px (re-solved under a rolling shutter)
        self.breaks = np.zeros(n, bool)  # frame i was not tracked from frame i - 1 (a relocalization, a new segment)
        self.method: list[str] = ["lost"] * n
        self.residual_px: list[float] = []
        self.active: Keyframe | None = None
        self.recent: Keyframe | None = None  # the last keyframe made: it keeps its colour image for the direct step
        self.track_idx = np.zeros(0, np.int64)
        self.track_uv = np.zeros((0, 2), np.float32)
        self.size: tuple[int, int] | None = None
        self.counts = {"relocalized": 0, "segments_started": 0, "loop_candidates": 0, "loop_verified": 0,
                       "loop_accepted": 0, "loop_rejected_jump": 0, "local_edges": 0, "depth_frames_zero": 0,
                       "edges_rejected_jump": 0, "frames_resolved_readout": 0, "flow_retried": 0, "direct": 0}
        self.photometric: list[dict] = []
        self.seconds = {"flow": 0.0, "direct": 0.0, "keyframes": 0.0, "relocalization": 0.0, "loops": 0.0,
                        "photometric": 0.0, "descriptor": 0.0}
        self.stats: dict[str, Any] = {}

    def _root(self, s: int) -> int:
        while self.parent[s] != s:
            s = self.parent[s]
        return s

    def _check(self, i: int, rgb, depth, K) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if depth is None:
            raise DataError(f"frame {i}: no depth; the mapper needs registered depth (metres) with every frame")
        rgb, depth, K = np.asarray(rgb), np.asarray(depth, np.float32), np.asarray(K, np.float64)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise DataError(f"frame {i}: image must be HxWx3 uint8, got {rgb.shape} {rgb.dtype}")
        if depth.shape != rgb.shape[:2]:
            raise DataError(f"frame {i}: depth {depth.shape} does not match the image {rgb.shape[:2]} "
                            "(depth must be registered to the colour image)")
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise DataError(f"frame {i}: intrinsics must be a finite 3x3 with positive focal lengths, got {K.tolist()}")
        size = (rgb.shape[1], rgb.shape[0])
        if self.size is None:
            self.size = size
        elif size != self.size:
            raise DataError(f"frame {i}: size {size[0]}x{size[1]} differs from the first frame's "
                            f"{self.size[0]}x{self.size[1]}")
        if not np.all(np.isfinite(depth)):
            depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
        if not (depth > 0).any():
            self.counts["depth_frames_zero"] += 1
        return rgb, depth, K

    # --- front end ---------------------------------------------------------------------------------------------
    def _frame(self, i: int, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray) -> None:
        cfg = self.cfg
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        key = self.active
        if key is not None and len(self.track_idx) >= cfg.min_inliers:
            t = time.perf_counter()
            rel, idx, uv = track_flow(key, grey, self.track_idx, self.track_uv, K, self.size, cfg.flow_window,
                                      cfg.flow_levels, cfg.pnp_threshold_px, cfg.min_inliers, cfg.depth_range,
                                      cfg.pnp_refine_px)
            # far from the constant-velocity prediction: KLT again from the corners' predicted positions, the one
            # with more PnP inliers kept (a fast camera over repeated texture lets KLT lock onto the next brick
            # everywhere at once: a synthetic loop at ~8 cm / 6 deg a frame had two 21 cm edges, 7 cm ATE)
            predicted = self._predicted(i, key)
            if predicted is not None and (rel.T is None or not self._agrees(rel.T, predicted)):
                retry = track_flow(key, grey, self.track_idx, self._project(key, predicted, K), K, self.size,
                                   cfg.flow_window, cfg.flow_levels, cfg.pnp_threshold_px, cfg.min_inliers,
                                   cfg.depth_range, cfg.pnp_refine_px)
                if retry[0].T is not None and (rel.T is None or retry[0].evidence.inliers > rel.evidence.inliers):
                    rel, idx, uv = retry
                    self.counts["flow_retried"] += 1
            self.seconds["flow"] += time.perf_counter() - t
            if rel.T is not None:
                self.track_idx, self.track_uv = idx, uv
                self.rel[i], self.method[i] = (key.id, rel.T), "flow"
                self.obs[i] = (rel.uv, rel.xyz, rel.uv_key)
                self.residual_px.append(rel.evidence.residual * cfg.pnp_threshold_px)
                moved = (np.linalg.norm(rel.T[:3, 3]) > cfg.keyframe_translation_m
                         or float(rotation_angle_deg(rel.T[:3, :3], np.eye(3))) > cfg.keyframe_rotation_deg
                         or len(idx) < cfg.keyframe_min_tracked * len(key.corners))
                if moved and self._has_depth(depth):
                    self._new_keyframe(i, rgb, depth, K, grey, key, rel)
                return
        if cfg.direct and self._direct(i, rgb, depth, K, grey):
            return
        self._relocalize(i, rgb, depth, K, grey)

    def _last_tracked(self, i: int, key: Keyframe) -> tuple[np.ndarray, int] | None:
        """The pose in `key`'s camera frame of the last frame before i with one in key's segment, at most
        direct_max_gap frames back, and how many frames back it is; else None."""
        for j in range(i - 1, max(-1, i - 1 - self.cfg.direct_max_gap), -1):
            if self.rel[j] is not None:
                k, T = self.rel[j]
                if self._root(self.keyframes[k].segment) != self._root(key.segment):
                    return None
                return np.linalg.inv(self.init[key.id]) @ self.init[k] @ T, i - j
        return None

    def _direct(self, i: int, rgb, depth, K, grey) -> bool:
        """The flow failed (or frame i was lost): frame i aligned to the last keyframe by the paper's L_P + L_S
        through the keyframe's depth (photoloc.maploc.refine, half resolution), from the constant-velocity
        prediction (else the pose of the last frame tracked, at most direct_max_gap frames back); kept where it
        agrees with the keyframe (_direct_agrees) and lies within the edge bounds (times the frames since) of its
        start. A stretch too plain for KLT and SIFT (a bare wall) stays in its segment instead of starting new ones."""
        cfg, key = self.cfg, self.active if self.active is not None else self.recent
        if key is None or key.image is None or not self._has_depth(depth):
            return False
        start, gap = self._predicted(i, key), 1
        if start is None:
            last = self._last_tracked(i, key)
            if last is None:
                return False
            start, gap = last
        t = time.perf_counter()
        res = align(key, rgb, start)
        T = np.asarray(res.c2w, np.float64)
        ok = (res.valid_fraction >= cfg.direct_min_overlap and bool(np.all(np.isfinite(T)))
              and self._agrees(T, start, gap * cfg.edge_max_jump_m, gap * cfg.edge_max_jump_deg)
              and self._direct_agrees(key, grey, depth, K, T))
        self.seconds["direct"] += time.perf_counter() - t
        if not ok:
            return False
        self.counts["direct"] += 1
        self.rel[i], self.method[i] = (key.id, T), "direct"
        self.active = key
        uv, front = project(key.corner_xyz, T, K)
        self.track_idx, self.track_uv = np.flatnonzero(front), uv[front].astype(np.float32)
        moved = (np.linalg.norm(T[:3, 3]) > cfg.keyframe_translation_m
                 or float(rotation_angle_deg(T[:3, :3], np.eye(3))) > cfg.keyframe_rotation_deg)
        if moved:
            empty = np.zeros((0, 2), np.float32)
            self._new_keyframe(i, rgb, depth, K, grey, key, Relative(T, PnPEvidence(0, 0.0, 1.0), empty,
                                                                      np.zeros((0, 3), np.float32), empty))
        return True

    def _direct_agrees(self, key: Keyframe, grey: np.ndarray, depth: np.ndarray, K: np.ndarray, T: np.ndarray
                       ) -> bool:
        """frontend.agreement within the direct_* bounds (the overlap, the depth's error, the grey levels' NCC)."""
        cfg = self.cfg
        check = agreement(key, grey, depth, K, T, cfg.features.edge_tolerance)
        self.stats.setdefault("direct_checks", []).append({"overlap": round(check.overlap, 3),
                                                           "depth_error": round(check.depth_error, 5),
                                                           "ncc": round(check.ncc, 3)})
        return (check.overlap >= cfg.direct_min_overlap and check.depth_error <= cfg.direct_max_depth_error
                and check.ncc >= cfg.direct_min_ncc)

    def _predicted(self, i: int, key: Keyframe) -> np.ndarray | None:
        """Frame i's pose in `key`'s camera frame by constant velocity from frames i-2 and i-1 (tracked in this
        segment, evenly spaced in time), else None."""
        if (i < 2 or self.breaks[i - 1] or self.rel[i - 1] is None or self.rel[i - 2] is None
                or not 0.8 <= (self.times[i] - self.times[i - 1]) / (self.times[i - 1] - self.times[i - 2]) <= 1.25):
            return None
        before, last = (self.init[self.rel[j][0]] @ self.rel[j][1] for j in (i - 2, i - 1))  # segment frame
        return np.linalg.inv(self.init[key.id]) @ last @ np.linalg.inv(before) @ last

    def _project(self, key: Keyframe, T: np.ndarray, K: np.ndarray) -> np.ndarray:
        """The followed corners' projections into a frame at pose T (key's camera frame), else their last positions."""
        uv, front = project(key.corner_xyz[self.track_idx], T, K)
        return np.where(front[:, None], uv, self.track_uv).astype(np.float32)

    def _has_depth(self, depth: np.ndarray) -> bool:
        return float((depth > 0).mean()) >= self.cfg.min_depth_fraction

    def _new_keyframe(self, i: int, rgb, depth, K, grey, parent: Keyframe | None, flow: Relative | None,
                      reloc: Relative | None = None) -> Keyframe | None:
        """Frame i becomes a keyframe: from `parent` through the flow's (or relocalization's) pose, or (parent
        None) the first keyframe of a new segment."""
        cfg = self.cfg
        t = time.perf_counter()
        segment = parent.segment if parent is not None else len(self.parent)
        new = make_keyframe(len(self.keyframes), i, segment, rgb, depth, K, cfg.features, cfg.corners,
                            cfg.flow_window, cfg.flow_levels, grey)
        if parent is None and len(new.kp) < cfg.min_inliers:
            self.seconds["keyframes"] += time.perf_counter() - t
            return None
        if parent is not None:
            extra = (flow.uv, flow.xyz, flow.uv_key) if flow is not None else None
            rel = relative_pose(parent, new.kp, new.desc, K, self.size, cfg.features.ratio, cfg.pnp_threshold_px,
                                cfg.min_inliers, cfg.depth_range, extra, cfg.pnp_refine_px)
            base = flow if flow is not None else reloc
            if rel.T is not None and base is not None and base.T is not None and not self._agrees(rel.T, base.T):
                self.counts["edges_rejected_jump"] += 1
                rel = base
            if rel.T is None:
                rel = base
            T = rel.T
            if cfg.photometric:
                T = self._photometric_edge(parent, new, T)
            kind = "reloc" if reloc is not None else ("track" if len(rel.uv) else "direct")  # direct: no matches
            self.edges.append(Edge(parent.id, new.id, T, kind, rel.evidence.inliers, rel.evidence.coverage,
                                   rel.uv_key, rel.xyz, rel.uv))
            self.init[new.id] = self.init[parent.id] @ T
        else:
            self.parent[segment] = segment
            self.init[new.id] = np.eye(4)
            self.counts["segments_started"] += 1
        self.keyframes[new.id] = new
        self.rel[i], self.method[i] = (new.id, np.eye(4)), "keyframe" if parent is not None else "segment"
        self.obs[i] = None  # the frame is its own keyframe now (its flow inliers were against the parent)
        self.seconds["keyframes"] += time.perf_counter() - t
        if parent is not None:
            self._local_edges(new, parent)
        t = time.perf_counter()
        new.global_desc = self._describe(rgb)
        self.seconds["descriptor"] += time.perf_counter() - t
        if not cfg.photometric and self.recent is not None:  # only the photometric edges and the direct step (the
            self.recent.image = None  # last keyframe's) read it again: ~0.9 MB a keyframe kept for nothing
        self.recent = new
        self._loops(new)
        self.active = new
        self.track_idx = np.arange(len(new.corners))
        self.track_uv = new.corners.copy()
        return new

    def _local_edges(self, new: Keyframe, parent: Keyframe) -> None:
        cfg = self.cfg
        t = time.perf_counter()
        recent = [k for k in sorted(self.keyframes, reverse=True) if k not in (new.id, parent.id)
                  and self._root(self.keyframes[k].segment) == self._root(new.segment)][:cfg.local_window]
        for k in recent:
            key = self.keyframes[k]
            rel = relative_pose(key, new.kp, new.desc, new.K, self.size, cfg.features.ratio, cfg.pnp_threshold_px,
                                cfg.min_inliers, cfg.depth_range, refine_px=cfg.pnp_refine_px)
            if rel.T is not None and rel.evidence.coverage >= cfg.loop_min_coverage:
                if not self._agrees(self.init[k] @ rel.T, self.init[new.id]):
                    self.counts["edges_rejected_jump"] += 1
                    continue
                self.edges.append(Edge(k, new.id, rel.T, "local", rel.evidence.inliers, rel.evidence.coverage,
                                       rel.uv_key, rel.xyz, rel.uv))
                self.counts["local_edges"] += 1
        self.seconds["keyframes"] += time.perf_counter() - t

    def _agrees(self, T: np.ndarray, reference: np.ndarray, max_m: float | None = None,
                max_deg: float | None = None) -> bool:
        """Whether pose T lies within max_m / max_deg (default: edge_max_jump_m / _deg) of `reference` (4x4)."""
        jump_m, jump_deg = pose_error(T, reference)
        return (jump_m <= (self.cfg.edge_max_jump_m if max_m is None else max_m)
                and jump_deg <= (self.cfg.edge_max_jump_deg if max_deg is None else max_deg))

    def _describe(self, rgb: np.ndarray) -> np.ndarray:
        if self._descriptor is None:
            from photoloc.maploc.map import DescriptorModel

            self._descriptor = DescriptorModel.imagenet(self.cfg.descriptor_size)
        return self._descriptor(rgb[None])[0]

    def _relocalize(self, i: int, rgb, depth, K, grey) -> None:
        """Tracking failed (or nothing to track): PnP against the last keyframes and those the global descriptor
        retrieves; a new keyframe from the best (with depth), else a new segment (with depth), else lost."""
        cfg = self.cfg
        self.breaks[i] = True  # no motion to carry across (the rolling shutter's velocities)
        t = time.perf_counter()
        best: tuple[Keyframe, Relative] | None = None
        if self.keyframes:
            feats = extract(rgb, cfg.features)
            if len(feats.keypoints) >= cfg.min_inliers:
                order = sorted(self.keyframes, reverse=True)[:cfg.reloc_recent]
                g = self._describe(rgb)
                sims = sorted(((float(kf.global_desc @ g), k) for k, kf in self.keyframes.items()
                               if kf.global_desc is not None and k not in order), reverse=True)
                order += [k for _, k in sims[:cfg.loop_candidates]]
                for k in order:
                    rel = relative_pose(self.keyframes[k], feats.keypoints, feats.descriptors, K, self.size,
                                        cfg.features.ratio, cfg.pnp_threshold_px, cfg.min_inliers, cfg.depth_range,
                                        refine_px=cfg.pnp_refine_px)
                    if rel.T is not None and rel.evidence.coverage >= cfg.loop_min_coverage and (
                            best is None or rel.evidence.inliers > best[1].evidence.inliers):
                        best = (self.keyframes[k], rel)
        self.seconds["relocalization"] += time.perf_counter() - t
        if best is not None:
            key, rel = best
            self.counts["relocalized"] += 1
            self.residual_px.append(rel.evidence.residual * cfg.pnp_threshold_px)
            if self._has_depth(depth):
                self._new_keyframe(i, rgb, depth, K, grey, key, None, rel)
            else:
                self.rel[i], self.method[i] = (key.id, rel.T), "relocalized"
                self.obs[i] = (rel.uv, rel.xyz, rel.uv_key)
                self.active = key
                uv, front = project(key.corner_xyz, rel.T, K)
                self.track_idx, self.track_uv = np.flatnonzero(front), uv[front].astype(np.float32)
            return
        if self._has_depth(depth) and self._new_keyframe(i, rgb, depth, K, grey, None, None) is not None:
            return
        self.active, self.track_idx = None, np.zeros(0, np.int64)  # lost: the next frame relocalizes

    # --- photometric edges -------------------------------------------------------------------------------------
    def _photometric_edge(self, a: Keyframe, b: Keyframe, T: np.ndarray) -> np.ndarray:
        """T_ab refined by L_P + L_S: b's image against a's through a's depth (frontend.align)."""
        t = time.perf_counter()
        res = align(a, b.image, T)
        shift_m, shift_deg = pose_error(res.c2w, T)
        self.photometric.append({"cost_before": res.cost_init, "cost_after": res.cost,
                                 "shift_m": float(shift_m), "shift_deg": float(shift_deg)})
        self.seconds["photometric"] += time.perf_counter() - t
        return res.c2w

    # --- loops -------------------------------------------------------------------------------------------------
    def _loops(self, new: Keyframe) -> None:
        cfg = self.cfg
        if not cfg.loops or new.global_desc is None:
            return
        t = time.perf_counter()
        linked = {e.a for e in self.edges if e.b == new.id} | {e.b for e in self.edges if e.a == new.id}
        root = self._root(new.segment)
        sims = []
        for k, kf in self.keyframes.items():
            if k == new.id or k in linked or kf.global_desc is None:
                continue
            if self._root(kf.segment) == root and new.id - k < cfg.loop_min_gap:
                continue
            s = float(kf.global_desc @ new.global_desc)
            if s >= cfg.loop_min_similarity:
                sims.append((s, k))
        for _, k in sorted(sims, reverse=True)[:cfg.loop_candidates]:
            key = self.keyframes[k]
            self.counts["loop_candidates"] += 1
            rel = relative_pose(key, new.kp, new.desc, new.K, self.size, cfg.features.ratio, cfg.pnp_threshold_px,
                                cfg.loop_min_inliers, cfg.depth_range, refine_px=cfg.pnp_refine_px)
            if rel.T is None or rel.evidence.coverage < cfg.loop_min_coverage:
                continue
            self.counts["loop_verified"] += 1
            if self._root(key.segment) == self._root(new.segment):
                if not self._agrees(self.init[k] @ rel.T, self.init[new.id], cfg.loop_max_jump_m,
                                    cfg.loop_max_jump_deg):  # the loop vs the chain
                    self.counts["loop_rejected_jump"] += 1
                    continue
            else:  # joins two segments: the new keyframe's component moves into the older one's frame
                self._join(key, new, rel.T)
            self.edges.append(Edge(k, new.id, rel.T, "loop", rel.evidence.inliers, rel.evidence.coverage,
                                   rel.uv_key, rel.xyz, rel.uv))
            self.counts["loop_accepted"] += 1
        self.seconds["loops"] += time.perf_counter() - t

    def _join(self, old: Keyframe, new: Keyframe, T: np.ndarray) -> None:
        ra, rb = self._root(old.segment), self._root(new.segment)
        M = self.init[old.id] @ T @ np.linalg.inv(self.init[new.id])
        for k, kf in self.keyframes.items():
            if self._root(kf.segment) == rb:
                self.init[k] = M @ self.init[k]
        self.parent[rb] = ra

    # --- global optimisation -----------------------------------------------------------------------------------
    def _anchors(self) -> list[int]:
        first: dict[int, int] = {}
        for k in sorted(self.keyframes):
            first.setdefault(self._root(self.keyframes[k].segment), k)
        return list(first.values())

    def _drop_contradicted(self, poses: dict[int, np.ndarray]) -> int:
        """Remove the loop and relocalization edges the optimised pose graph contradicts (T_ab farther than
        edge_max_jump_m / edge_max_jump_deg from the optimised poses' relative pose: the robust kernel outvoted
        them, e.g. a loop between two look-alike places; in the bundle adjustment their hundreds of pixels of
        residual would drag the keyframes: a synthetic room's 450 frames, 6 mm -> 41 cm), where the keyframes stay
        connected without them -> how many (report: edges_rejected_by_pose_graph, by kind). Not the front end's
        edges: checked against the chain as they were made (TUM's fast turns: a local edge 3 deg off is real)."""
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import connected_components

        ids = {k: j for j, k in enumerate(poses)}

        def components(edges: list[Edge]) -> int:
            pairs = np.array([(ids[e.a], ids[e.b]) for e in edges if e.a in ids and e.b in ids],
                             np.int64).reshape(-1, 2)
            graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(len(ids), len(ids)))
            return connected_components(graph, directed=False)[0]

        # loops and relocalizations only: the front end's edges were checked against the chain as they were made
        suspect = {id(e) for e in self.edges if e.kind in ("loop", "reloc") and e.a in poses and e.b in poses
                   and not self._agrees(e.T_ab, np.linalg.inv(poses[e.a]) @ poses[e.b])}
        if not suspect:
            return 0
        kept = [e for e in self.edges if id(e) not in suspect]
        if components(kept) > components(self.edges):  # only they join some keyframes: nothing to check them by
            return 0
        rejected = self.stats.setdefault("edges_rejected_by_pose_graph", {})
        for e in self.edges:
            if id(e) in suspect:
                rejected[e.kind] = rejected.get(e.kind, 0) + 1
        self.edges = kept
        return len(suspect)

    def _optimise(self) -> dict[int, np.ndarray]:
        from photoloc.mapping.graph import bundle_adjust, pose_graph

        cfg = self.cfg
        poses = dict(self.init)
        anchors = self._anchors()
        if cfg.pose_graph and len(poses) > 1:
            t = time.perf_counter()
            poses, self.stats["pose_graph"] = pose_graph(poses, self.edges, anchors, math.radians(cfg.rot_sigma_deg),
                                                         cfg.trans_sigma_m)
            if self._drop_contradicted(poses):  # optimised again without them (the BA must not see them)
                poses, self.stats["pose_graph"] = pose_graph(dict(self.init), self.edges, anchors,
                                                             math.radians(cfg.rot_sigma_deg), cfg.trans_sigma_m)
            self.seconds["pose_graph"] = time.perf_counter() - t
        if cfg.bundle_adjustment and len(poses) > 1:
            t = time.perf_counter()
            readout, motion = cfg.readout_s or 0.0, None
            between = (math.radians(cfg.rot_sigma_deg), cfg.trans_sigma_m)  # the direct edges (no points)
            if cfg.readout_s != 0:
                omega, v = self._velocities(poses)
                motion = {k: (omega[kf.frame], v[kf.frame]) for k, kf in self.keyframes.items()}
                # the readout whose lighter BA (40 points an edge, 6 iterations: the readout chosen within 0.3 ms
                # of 10 iterations' on the TUM sample and 7-Scenes seq-01 / 02 / 05) leaves the least RMS
                if cfg.readout_s is None:
                    readout, tried = choose_readout(
                        lambda r: self._light_rms(poses, anchors, motion, between, r, points=40, iterations=6))
                    self.stats["readout"] = {"readout_s": readout, "rms_px_by_readout_s": tried}
                    self.seconds["readout"] = time.perf_counter() - t
                    t = time.perf_counter()
            if cfg.check_intrinsics:
                self._check_intrinsics(poses, anchors, motion, readout, between)
                t = time.perf_counter()
            poses, self.stats["bundle_adjustment"] = bundle_adjust(poses, self.keyframes, self.edges, anchors,
                                                                   depth_sigma_at_1m=cfg.depth_sigma_at_1m,
                                                                   motion=motion, readout_s=readout,
                                                                   between=between)
            self.stats["bundle_adjustment"]["readout_s"] = readout
            self.seconds["bundle_adjustment"] = time.perf_counter() - t
            if readout:
                self._resolve_frames(omega, v, readout)
        return poses

    def _light_rms(self, poses, anchors, motion, between, readout: float, points: int, iterations: int,
                   K: np.ndarray | None = None) -> float:
        """The reprojection RMS (px) a lighter bundle adjustment (`points` an edge, `iterations`) leaves from the
        pose graph's `poses` with this readout (s) and intrinsics K (None: the keyframes' own): how the readout and
        the intrinsics check choose."""
        from photoloc.mapping.graph import bundle_adjust

        return bundle_adjust(poses, self.keyframes, self.edges, anchors, max_points_per_edge=points,
                             iterations=iterations, depth_sigma_at_1m=self.cfg.depth_sigma_at_1m, motion=motion,
                             readout_s=readout, between=between, K=K)[1].get("reprojection_rms_px_after", 0.0)

    def _check_intrinsics(self, poses, anchors, motion, readout: float, between) -> None:
        """The intrinsics whose lighter bundle adjustment (as the readout's) leaves the least RMS, about the given
        ones (photoloc.mapping.intrinsics) -> stats["intrinsics"] (poses unchanged); unchecked below MIN_KEYFRAMES
        keyframes, skipped when the keyframes' intrinsics differ."""
        from photoloc.mapping import intrinsics as check

        Ks = [kf.K for kf in self.keyframes.values()]
        if any(not np.allclose(k, Ks[0]) for k in Ks[1:]):
            return
        if len(Ks) < check.MIN_KEYFRAMES:  # too little evidence: short clips of the rooms cried wolf
            self.stats["intrinsics"] = check.unchecked(Ks[0], len(Ks))
            return
        t = time.perf_counter()

        best, fit = check.fit_intrinsics(
            lambda K: self._light_rms(poses, anchors, motion, between, readout, points=check.CHECK_POINTS_PER_EDGE,
                                      iterations=check.CHECK_ITERATIONS, K=K), Ks[0])
        if fit["rms_given"] > 0:
            self.stats["intrinsics"] = {**check.intrinsics_verdict(Ks[0], best, fit["rms_given"], fit["rms_best"],
                                                                   self.size), "tried": fit["tried"]}
        self.seconds["intrinsics"] = time.perf_counter() - t

    def _raw_poses(self, kf_poses: dict[int, np.ndarray]) -> np.ndarray:
        """Every frame's c2w in its component's frame (Nx4x4, NaN where it has none)."""
        raw = np.full((self.n, 4, 4), np.nan)
        for i, r in enumerate(self.rel):
            if r is not None and r[0] in kf_poses:
                raw[i] = kf_poses[r[0]] @ r[1]
        return raw

    def _velocities(self, kf_poses: dict[int, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Each frame's (omega Nx3 rad/s, v Nx3 m/s) in its camera frame, from the frames of its own segment."""
        raw = self._raw_poses(kf_poses)
        roots = np.array([self._root(self.keyframes[r[0]].segment) if r is not None else -1 for r in self.rel])
        omega, v = np.zeros((self.n, 3)), np.zeros((self.n, 3))
        for s in set(roots.tolist()) - {-1}:
            mine = np.where((roots == s)[:, None, None], raw, np.nan)
            w, u = velocities(self.times, mine, self.breaks)
            omega[roots == s], v[roots == s] = w[roots == s], u[roots == s]
        return omega, v

    def _resolve_frames(self, omega: np.ndarray, v: np.ndarray, readout: float) -> None:
        """Each tracked frame's pose relative to its keyframe re-solved (LM from the front end's) on its PnP inliers
        moved to the two frames' middle rows' instants; kept where it reprojects them better than the old one (a
        frame of a fast turn is off by several cm uncorrected: no jump bar)."""
        resolved = 0
        for i, (r, o) in enumerate(zip(self.rel, self.obs)):
            if r is None or o is None or len(o[0]) < 6:
                continue
            key, (uv, xyz, uv_key) = self.keyframes[r[0]], o
            H = key.depth.shape[0]
            _, xyz_mid = to_mid_row(uv_key, xyz[:, 2].astype(np.float64), key.K, (omega[key.frame], v[key.frame]),
                                    readout, H)
            w2c = np.linalg.inv(r[1])
            z = xyz.astype(np.float64) @ w2c[:3, :3].T + w2c[:3, 3]
            uv_mid, _ = to_mid_row(uv, z[:, 2], key.K, (omega[i], v[i]), readout, H)
            T = refine_pose(xyz_mid, uv_mid, key.K, w2c)
            if T is not None and reprojection_rms(xyz_mid, uv_mid, key.K, T) < reprojection_rms(xyz_mid, uv_mid, key.K,
                                                                                                 w2c):
                self.rel[i] = (r[0], np.linalg.inv(T))  # the LM step from the front end's pose fits better
                resolved += 1
        self.counts["frames_resolved_readout"] = resolved

    def _every_frame(self, kf_poses: dict[int, np.ndarray]) -> MappingResult:
        n = self.n
        raw = self._raw_poses(kf_poses)
        segment = np.full(n, -1, np.int64)
        for i, r in enumerate(self.rel):
            if r is not None:
                segment[i] = self._root(self.keyframes[r[0]].segment)
        found = [s for s in segment if s >= 0]
        main = max(set(found), key=lambda s: (found.count(s), -s))
        origin: dict[int, np.ndarray] = {}
        for i in range(n):
            if segment[i] >= 0 and segment[i] not in origin:
                origin[segment[i]] = np.linalg.inv(raw[i])
        poses = np.full((n, 4, 4), np.nan)
        segment_poses: dict[int, np.ndarray] = {}
        for s, W in origin.items():
            sel = segment == s
            out = np.full((n, 4, 4), np.nan)
            out[sel] = W @ raw[sel]
            if s == main:
                poses = out
            else:
                segment_poses[int(s)] = out
        kf_ids = sorted(self.keyframes)
        kf_frames = [self.keyframes[k].frame for k in kf_ids]
        return MappingResult(poses=poses, tracked=segment == main, segment=segment, main_segment=int(main),
                             segment_poses=segment_poses, keyframes=kf_frames, keyframe_poses=poses[kf_frames],
                             edges=[(e.a, e.b, e.kind) for e in self.edges], report={})

    # --- report ------------------------------------------------------------------------------------------------
    def _depth_residual(self) -> float | None:
        """Median over the edges' inliers of |z of a's point moved into b - b's depth there| / b's depth: how well
        the poses, the depth and the intrinsics agree (wrong intrinsics bend the geometry: this grows)."""
        errs = []
        for e in self.edges:
            if not len(e.uv_b):
                continue
            inv = np.linalg.inv(e.T_ab)
            z = (e.xyz_a.astype(np.float64) @ inv[:3, :3].T + inv[:3, 3])[:, 2]
            zb = depth_at(self.keyframes[e.b].depth, e.uv_b)
            ok = zb > 0
            errs.append(np.abs(z[ok] - zb[ok]) / zb[ok])
        return float(np.median(np.concatenate(errs))) if errs and sum(map(len, errs)) else None

    def _report(self, result: MappingResult) -> dict[str, Any]:
        n = self.n
        kinds: dict[str, int] = {}
        for e in self.edges:
            kinds[e.kind] = kinds.get(e.kind, 0) + 1
        segments = []
        for s in sorted({int(s) for s in result.segment if s >= 0}):
            frames = np.flatnonzero(result.segment == s)
            segments.append({"segment": s, "main": s == result.main_segment, "frames": int(len(frames)),
                             "first_frame": int(frames[0]), "last_frame": int(frames[-1]),
                             "keyframes": sum(1 for kf in self.keyframes.values() if self._root(kf.segment) == s)})
        methods: dict[str, int] = {}
        for m in self.method:
            methods[m] = methods.get(m, 0) + 1
        photometric = None
        if self.photometric:
            photometric = {"edges": len(self.photometric),
                           "cost_before_mean": float(np.mean([p["cost_before"] for p in self.photometric])),
                           "cost_after_mean": float(np.mean([p["cost_after"] for p in self.photometric])),
                           "shift_m_median": float(np.median([p["shift_m"] for p in self.photometric])),
                           "shift_deg_median": float(np.median([p["shift_deg"] for p in self.photometric]))}
        total = self.seconds.get("total", 0.0)
        return {
            "frames": n, "tracked_in_main": int(result.tracked.sum()), "lost": int((result.segment < 0).sum()),
            "frames_by_method": methods, "keyframes": len(self.keyframes), "edges": kinds,
            "loops": {"candidates": self.counts["loop_candidates"], "verified": self.counts["loop_verified"],
                      "accepted": self.counts["loop_accepted"], "rejected_jump": self.counts["loop_rejected_jump"]},
            "relocalizations": self.counts["relocalized"], "segments": segments,
            "edges_rejected_jump": self.counts["edges_rejected_jump"], "flow_retried": self.counts["flow_retried"],
            "direct": {"frames": self.counts["direct"], "tried": len(self.stats.get("direct_checks", [])),
                       "checks": self.stats.get("direct_checks", [])},
            "edges_rejected_by_pose_graph": self.stats.get("edges_rejected_by_pose_graph", {}),
            "unjoined_segments": [s for s in segments if not s["main"]],
            "frames_without_depth": self.counts["depth_frames_zero"],
            "residuals": {"tracking_pnp_px_median": float(np.median(self.residual_px)) if self.residual_px else None,
                          "edge_depth_relative_median": self._depth_residual(),
                          "pnp_threshold_px": self.cfg.pnp_threshold_px,
                          "pose_graph": self.stats.get("pose_graph"),
                          "bundle_adjustment": self.stats.get("bundle_adjustment")},
            "rolling_shutter": {"readout_s": (self.stats.get("bundle_adjustment") or {}).get("readout_s"),
                                "estimated": self.stats.get("readout"),
                                "frames_resolved": self.counts["frames_resolved_readout"]},
            "intrinsics": self.stats.get("intrinsics"),
            "photometric": photometric,
            "seconds": {k: round(v, 3) for k, v in self.seconds.items()},
            "frames_per_s": round(n / total, 2) if total > 0 else None,
            "config": {**asdict(self.cfg), "depth_range": list(self.cfg.depth_range),
                       "descriptor_size": list(self.cfg.descriptor_size)},
        }
