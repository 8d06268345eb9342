"""The mapper's global optimisation through GTSAM 4.3: a pose graph over the keyframes, then a bundle adjustment of
keyframe poses and points with the depth as a prior.

Pose graph: one Pose3 per keyframe (camera-to-world), a BetweenFactorPose3 per edge (T_ab: b's camera in a's
frame) with a Huber-robust diagonal noise (rotation sigma, translation sigma), a PriorFactorPose3 fixing the first
keyframe of each connected component; Levenberg-Marquardt.
Bundle adjustment: every edge's inlier correspondences become points (one per keyframe keypoint) observed in a
through its depth as a virtual stereo measurement (GenericStereoFactor3D, uR = uL - fx * b / z: what ORB-SLAM
does with RGB-D) and in b by projection (GenericProjectionFactorCal3_S2), or stereo where b's depth there is
valid; Huber-robust pixel noise; the anchors' priors as in the pose graph; Levenberg-Marquardt. With a rolling
shutter's readout, each observation first moves to its keyframe's middle row's instant (photoloc.shutter).
GTSAM rather than Open3D's pose graph or pycolmap: it does both the pose graph and the depth-prior BA with robust
kernels in one library (Open3D has no BA; pycolmap's BA has no depth prior).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from photoloc.mapping.frontend import Edge, Keyframe, depth_at
from photoloc.shutter import to_mid_row

__all__ = ["pose_graph", "bundle_adjust"]

_ZERO = np.zeros(3)
_STEREO_BASELINE_M = 0.1  #: the virtual stereo baseline of the depth factors (only its product with sigma matters)


def _noise(sigmas: Sequence[float], huber: float):
    import gtsam

    base = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, np.float64))
    return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber), base)


def _optimise(graph, values, iterations: int):
    import gtsam

    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(iterations)
    params.setRelativeErrorTol(1e-6)
    return gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()


def _posed_graph(poses: dict[int, np.ndarray], anchors: Sequence[int]):
    """(graph, values): every keyframe pose {id: 4x4 c2w} as a Pose3 value X(id), each anchor held by a tight
    prior (the gauge of its connected component)."""
    import gtsam

    X = gtsam.symbol_shorthand.X
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for k, T in poses.items():
        values.insert(X(k), gtsam.Pose3(np.asarray(T, np.float64)))
    prior = gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)
    for k in anchors:
        graph.add(gtsam.PriorFactorPose3(X(k), gtsam.Pose3(np.asarray(poses[k], np.float64)), prior))
    return graph, values


def pose_graph(poses: dict[int, np.ndarray], edges: Sequence[Edge], anchors: Sequence[int], rot_sigma_rad: float,
               trans_sigma_m: float, huber: float = 1.345, iterations: int = 100
               ) -> tuple[dict[int, np.ndarray], dict]:
    """Optimise keyframe poses {id: 4x4 c2w} under edges; anchors: keyframe ids held by a prior (one per
    connected component). -> (optimised poses, {"error_before", "error_after", "edges", "iterations"})."""
    import gtsam

    X = gtsam.symbol_shorthand.X
    graph, values = _posed_graph(poses, anchors)
    noise = _noise([rot_sigma_rad] * 3 + [trans_sigma_m] * 3, huber)
    for e in edges:
        if e.a in poses and e.b in poses:
            graph.add(gtsam.BetweenFactorPose3(X(e.a), X(e.b), gtsam.Pose3(np.asarray(e.T_ab, np.float64)), noise))
    before = graph.error(values)
    result = _optimise(graph, values, iterations)
    out = {k: result.atPose3(X(k)).matrix() for k in poses}
    return out, {"error_before": float(before), "error_after": float(graph.error(result)), "edges": len(edges)}


def bundle_adjust(poses: dict[int, np.ndarray], keyframes: dict[int, Keyframe], edges: Sequence[Edge],
                  anchors: Sequence[int], pixel_sigma: float = 1.0, depth_sigma_at_1m: float = 0.01,
                  huber_px: float = 2.0, max_points_per_edge: int = 150, iterations: int = 20,
                  motion: dict[int, tuple[np.ndarray, np.ndarray]] | None = None, readout_s: float = 0.0,
                  between: tuple[float, float] | None = None, K: np.ndarray | None = None
                  ) -> tuple[dict[int, np.ndarray], dict]:
    """Bundle adjustment of keyframe poses {id: 4x4 c2w} and the edges' points (module docstring).
    depth_sigma_at_1m: the depth's standard deviation at 1 m (m; it grows with z^2, the Kinect's noise);
    motion {id: (omega, v)} and readout_s: each observation moved to its keyframe's middle row's instant
    (photoloc.shutter.to_mid_row; 0: a global shutter); between: (rotation sigma rad, translation sigma m) of the
    pose factor an edge without correspondences (the front end's "direct" edges) adds, as in the pose graph (None:
    such edges are left out); K: 3x3 intrinsics for every keyframe instead of its own, the points lifted through
    them from their depth (photoloc.mapping.intrinsics' check); iterations: Levenberg-Marquardt's cap (20 against
    30: the same ATE to 0.1 mm on the TUM sample, the six 7-Scenes sequences and ten synthetic rooms; the TUM
    sample's BA stage 3.0 -> 2.1 s, benchmarks/results/mapping_ba20.md).
    -> (optimised poses, {"points", "observations", "reprojection_rms_px_before", "..._after", "error_before",
    "error_after"})."""
    import gtsam

    X, L = gtsam.symbol_shorthand.X, gtsam.symbol_shorthand.L
    graph, values = _posed_graph(poses, anchors)
    cal_cache: dict[int, tuple] = {}

    def intrinsics(k: int) -> np.ndarray:
        return keyframes[k].K if K is None else K

    def cal(k: int):
        if k not in cal_cache:
            Kk = intrinsics(k)
            cal_cache[k] = (gtsam.Cal3_S2(Kk[0, 0], Kk[1, 1], 0.0, Kk[0, 2], Kk[1, 2]),
                            gtsam.Cal3_S2Stereo(Kk[0, 0], Kk[1, 1], 0.0, Kk[0, 2], Kk[1, 2], _STEREO_BASELINE_M))
        return cal_cache[k]

    fx = float(intrinsics(next(iter(keyframes)))[0, 0])
    disparity_sigma = fx * _STEREO_BASELINE_M * depth_sigma_at_1m  # sigma_z = s z^2 -> sigma_d = f b s (px)
    stereo_noise = _noise([pixel_sigma, float(np.hypot(pixel_sigma, disparity_sigma)), pixel_sigma], huber_px)
    mono_noise = _noise([pixel_sigma, pixel_sigma], huber_px)
    points: dict[tuple, int] = {}
    seen: list[tuple[int, int, float, float]] = []  # (keyframe, point, u, v) of every observation: the RMS

    def stereo_factor(k: int, uv: np.ndarray, z: float, lkey):
        seen.append((k, lkey, float(uv[0]), float(uv[1])))
        return gtsam.GenericStereoFactor3D(
            gtsam.StereoPoint2(float(uv[0]), float(uv[0] - fx * _STEREO_BASELINE_M / z), float(uv[1])),
            stereo_noise, X(k), lkey, cal(k)[1])

    def moved(k: int, uv: np.ndarray, z: np.ndarray | None):
        if readout_s and motion is not None and k in motion:
            return to_mid_row(uv, z, intrinsics(k), motion[k], readout_s, keyframes[k].depth.shape[0])
        if K is None or z is None:  # as observed (the edge's own points)
            return uv.astype(np.float64), None
        return to_mid_row(uv, z, K, (_ZERO, _ZERO), 0.0, 1)  # no motion: the pixels lifted through K

    between_noise = None if between is None else _noise([between[0]] * 3 + [between[1]] * 3, 1.345)
    for e in edges:
        if e.a in poses and e.b in poses and not len(e.uv_b) and between_noise is not None:
            graph.add(gtsam.BetweenFactorPose3(X(e.a), X(e.b), gtsam.Pose3(np.asarray(e.T_ab, np.float64)),
                                               between_noise))
        if e.a not in poses or e.b not in poses or not len(e.uv_b):
            continue
        sel = np.arange(len(e.uv_b))
        if len(sel) > max_points_per_edge:
            sel = np.linspace(0, len(sel) - 1, max_points_per_edge).round().astype(int)
        z_b = depth_at(keyframes[e.b].depth, e.uv_b[sel])
        uv_a, xyz_a = moved(e.a, e.uv_a[sel], e.xyz_a[sel, 2].astype(np.float64))
        xyz_a = e.xyz_a[sel].astype(np.float64) if xyz_a is None else xyz_a
        uv_b, xyz_b = moved(e.b, e.uv_b[sel], z_b)  # where b has no depth: its bearing, turned
        z_b = z_b if xyz_b is None else xyz_b[:, 2]
        Ta = np.asarray(poses[e.a], np.float64)
        for j, i in enumerate(sel):
            key = (e.a, round(float(e.uv_a[i, 0]), 1), round(float(e.uv_a[i, 1]), 1))
            z_a = float(xyz_a[j, 2])
            if z_a <= 0:
                continue
            if key not in points:
                points[key] = len(points)
                lkey = L(points[key])
                values.insert(lkey, gtsam.Point3(Ta[:3, :3] @ xyz_a[j] + Ta[:3, 3]))
                graph.add(stereo_factor(e.a, uv_a[j], z_a, lkey))
            lkey = L(points[key])
            if z_b[j] > 0:
                graph.add(stereo_factor(e.b, uv_b[j], float(z_b[j]), lkey))
            else:
                seen.append((e.b, lkey, float(uv_b[j, 0]), float(uv_b[j, 1])))
                graph.add(gtsam.GenericProjectionFactorCal3_S2(gtsam.Point2(float(uv_b[j, 0]), float(uv_b[j, 1])),
                                                               mono_noise, X(e.b), lkey, cal(e.b)[0]))
    if not points:
        return dict(poses), {"points": 0, "observations": 0}
    rows = np.array([(k, lk) for k, lk, _, _ in seen], np.int64)
    uv = np.array([(u, v) for _, _, u, v in seen], np.float64)
    before, rms_before = graph.error(values), _reprojection_rms(values, rows, uv, keyframes, K)
    result = _optimise(graph, values, iterations)
    out = {k: result.atPose3(X(k)).matrix() for k in poses}
    return out, {"points": len(points), "observations": len(seen), "error_before": float(before),
                 "error_after": float(graph.error(result)), "reprojection_rms_px_before": rms_before,
                 "reprojection_rms_px_after": _reprojection_rms(result, rows, uv, keyframes, K)}


def _reprojection_rms(values, rows: np.ndarray, uv: np.ndarray, keyframes: dict[int, Keyframe],
                      K: np.ndarray | None = None) -> float:
    """RMS (px) over the observations rows Nx2 (keyframe id, point key) at uv Nx2 px of their left-image pixel error
    under `values` through K (else each keyframe's own) (the projection and stereo factors' first and last
    unwhitened components; numpy, not a Python loop over the factors: ~0.01 s a call on the TUM sample's BA against
    0.06)."""
    import gtsam

    X = gtsam.symbol_shorthand.X
    if not len(rows):
        return 0.0
    ids, point_keys = np.unique(rows[:, 0]), np.unique(rows[:, 1])
    w2c = {int(k): np.linalg.inv(values.atPose3(X(int(k))).matrix()) for k in ids}
    xyz = {int(k): values.atPoint3(int(k)) for k in point_keys}
    err = np.empty(len(rows))
    for k in ids:
        sel = np.flatnonzero(rows[:, 0] == k)
        T, Kk = w2c[int(k)], keyframes[int(k)].K if K is None else K
        P = np.array([xyz[int(lk)] for lk in rows[sel, 1]], np.float64) @ T[:3, :3].T + T[:3, 3]
        proj = P[:, :2] / P[:, 2:] * [Kk[0, 0], Kk[1, 1]] + [Kk[0, 2], Kk[1, 2]]
        err[sel] = np.sum((proj - uv[sel]) ** 2, axis=1)
    return float(np.sqrt(np.mean(err)))
