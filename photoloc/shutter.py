"""The colour camera's rolling shutter (issue 26): its rows are exposed one after another over `readout_s` (top row
first), so a camera that turns or moves sees the scene skewed (TUM fr1/rpy turns at up to ~50 deg/s: 20 ms of
readout skew the top and bottom rows by ~1 deg against each other). The bundle adjustment moves every observation
to the instant of the frame's middle row, with the camera's velocity over the frame from the trajectory (first
order: constant velocity within a frame). No library models it for GTSAM's Python factors or pycolmap's BA of
RGB-D points: the first-order correction here is a few lines of numpy.

    velocities(times, poses)     per frame (omega, v): the camera's angular (rad/s) and linear (m/s) velocity in its
                                 own frame, central differences over the neighbouring frames with a pose
    to_mid_row(uv, z, K, motion, readout_s, height)
                                 pixels (and their depth) of one frame -> where the middle row's camera sees them
    choose_readout(rms, grid)    the readout whose bundle adjustment leaves the least reprojection RMS (the
                                 residual is the criterion: no ground truth), the grid's best refined by a parabola
    reprojection_rms, refine_pose
                                 a pose's RMS reprojection error; OpenCV's LM step of a pose on 2D-3D points
    unroll(uv, xyz, K, c2w, motion, readout_s, height)
                                 one frame's pose re-solved on its observations moved to the middle row, kept only
                                 where that model reprojects them better than the global-shutter one (the tracker)

Conventions: camera-to-world 4x4 poses (metres), pixels (u, v) with row v, seconds; a row v is exposed
readout_s * (v - (H - 1) / 2) / H after the middle row.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import cv2
import numpy as np

__all__ = ["READOUT_GRID_S", "READOUT_MAX_S", "choose_readout", "frame_times", "refine_pose", "reprojection_rms",
           "to_mid_row", "unroll", "valid_readout", "velocities"]

READOUT_GRID_S = (0.0, 0.01, 0.02, 0.03, 0.04)  # a global shutter to a slow 30 Hz sensor (Kinect v1 ~20 ms)
READOUT_MAX_S = 0.1  # the longest readout a setting may give (a 10 Hz sensor's whole frame)


def valid_readout(value) -> bool:
    """Whether `value` is a readout a setting may hold: seconds in [0, READOUT_MAX_S] (not a bool, not NaN)."""
    return not isinstance(value, bool) and isinstance(value, (int, float)) and 0.0 <= float(value) <= READOUT_MAX_S


def velocities(times: np.ndarray, poses: np.ndarray, breaks: np.ndarray | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
    """times N s, poses Nx4x4 camera-to-world (NaN: no pose), breaks N bool (frame i does not follow frame i - 1:
    a relocalization, another sequence) -> (omega Nx3 rad/s, v Nx3 m/s), each in the frame's own camera frame: the
    mean of the motions from the frame before and to the frame after (with a pose, no break between), the slower
    alone where one turns over 3 times as fast as the other (a jump on one side: a cut, dropped frames); zero with
    neither."""
    times, poses = np.asarray(times, np.float64), np.asarray(poses, np.float64)
    n = len(poses)
    ok = np.all(np.isfinite(poses.reshape(n, -1)), axis=1)
    cut = np.zeros(n + 1, bool) if breaks is None else np.r_[np.asarray(breaks, bool), False]
    omega, v = np.zeros((n, 3)), np.zeros((n, 3))

    # each neighbouring pair's motion once (scipy's Rotation, batched): rotation vector / dt in the earlier frame's
    # camera frame, translation / dt in the world's
    from scipy.spatial.transform import Rotation  # here: 0.35-0.6 s to import, not on the tracker's start-up

    pair = ok[:-1] & ok[1:] & ~cut[1:n] & (np.diff(times) > 0) if n > 1 else np.zeros(0, bool)
    rot, lin = np.zeros((max(n - 1, 0), 3)), np.zeros((max(n - 1, 0), 3))
    if pair.any():
        j = np.flatnonzero(pair)
        dt = (times[j + 1] - times[j])[:, None]
        rel = np.einsum("nji,njk->nik", poses[j, :3, :3], poses[j + 1, :3, :3])
        rot[j] = Rotation.from_matrix(rel).as_rotvec() / dt
        lin[j] = (poses[j + 1, :3, 3] - poses[j, :3, 3]) / dt
    zero, no = np.zeros((1, 3)), np.zeros(1, bool)
    back, ahead = np.r_[no, pair], np.r_[pair, no]  # frame i's motion from i - 1 / to i + 1
    rot_b, rot_a, lin_b, lin_a = np.r_[zero, rot], np.r_[rot, zero], np.r_[zero, lin], np.r_[lin, zero]
    wb, wa = np.linalg.norm(rot_b, axis=1), np.linalg.norm(rot_a, axis=1)
    jump = back & ahead & (np.maximum(wb, wa) > 3 * np.minimum(wb, wa) + 0.1)  # rad/s: a jump (a cut, a dropped
    back, ahead = back & ~(jump & (wa < wb)), ahead & ~(jump & (wb <= wa))  # frame) shows on one side: the slower
    count = np.maximum(back.astype(int) + ahead, 1)[:, None]
    omega = (rot_b * back[:, None] + rot_a * ahead[:, None]) / count
    world = (lin_b * back[:, None] + lin_a * ahead[:, None]) / count
    keep = ok & (back | ahead)
    omega[~keep] = 0.0
    v[keep] = np.einsum("nji,nj->ni", poses[keep, :3, :3], world[keep])  # into each frame's camera frame
    return omega, v


def frame_times(records) -> tuple[np.ndarray, np.ndarray]:
    """Each frame record's time (s) and whether it starts a run (the first, another sequence, a gap in the frame
    numbers or a time not after the one before: no velocity across it) -> (N float64, N bool): the recording's
    colour timestamps (`record.timestamp`) when every frame has one, else the frame number / 30 (7-Scenes: 30 Hz)."""
    stamps = [getattr(r, "timestamp", None) for r in records]
    recorded = all(t is not None for t in stamps)
    times = np.array([t if recorded else r.frame / 30.0 for t, r in zip(stamps, records)], np.float64)
    starts = np.ones(len(records), bool)
    for i in range(1, len(records)):
        same = records[i].sequence == records[i - 1].sequence and times[i] > times[i - 1]
        starts[i] = not same or (not recorded and records[i].frame != records[i - 1].frame + 1)
    return times, starts


def to_mid_row(uv: np.ndarray, z: np.ndarray | None, K: np.ndarray, motion: tuple[np.ndarray, np.ndarray],
               readout_s: float, height: int) -> tuple[np.ndarray, np.ndarray | None]:
    """uv Nx2 px of one frame, z N m their depth (0 where none: that point's bearing by the rotation alone; None:
    bearings only), K 3x3, motion the frame's (omega, v) -> (uv' Nx2 px, xyz' Nx3 m (zero rows where z is 0) or
    None): where the camera at the middle row's instant sees them."""
    uv = np.asarray(uv, np.float64)
    omega, v = (np.asarray(x, np.float64) for x in motion)
    rays = np.c_[(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1], np.ones(len(uv))]
    depth = None if z is None else np.asarray(z, np.float64)
    if readout_s == 0 or not len(uv) or not (omega.any() or v.any()):
        return uv.copy(), (None if depth is None else rays * depth[:, None])
    from scipy.spatial.transform import Rotation

    dt = readout_s * (uv[:, 1] - (height - 1) / 2) / height
    turned = Rotation.from_rotvec(omega[None] * dt[:, None]).apply(rays)
    known = np.zeros(len(uv), bool) if depth is None else depth > 0
    p = turned.copy()
    if known.any():
        p[known] = turned[known] * depth[known, None] + v[None] * dt[known, None]
    out = np.c_[K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]]
    return out, (None if depth is None else np.where(known[:, None], p, 0.0))


def choose_readout(rms: Callable[[float], float], grid: Sequence[float] = READOUT_GRID_S, min_gain: float = 0.01
                   ) -> tuple[float, dict[float, float]]:
    """The readout (s) whose rms(readout) is least: the grid's best, refined to the vertex of the parabola through it
    and its two neighbours (a grid end stays itself); 0 (a global shutter) unless that best is at least `min_gain`
    (a fraction) below rms(0): a flat curve says nothing (the 7-Scenes and TUM Kinects gain 1.5-28 %, a synthetic
    global-shutter room's 450-frame map 0.05 %, where the least fell at 25 ms) -> (readout, {readout: rms} of the
    grid)."""
    grid = sorted(float(r) for r in grid)
    tried = {r: float(rms(r)) for r in grid}
    j = min(range(len(grid)), key=lambda k: tried[grid[k]])
    if 0.0 in tried and tried[grid[j]] > (1.0 - min_gain) * tried[0.0]:
        return 0.0, tried
    if 0 < j < len(grid) - 1:
        (x0, x1, x2), (y0, y1, y2) = grid[j - 1:j + 2], (tried[r] for r in grid[j - 1:j + 2])
        den = (x0 - x1) * (x0 - x2) * (x1 - x2)
        a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den
        b = (x2 * x2 * (y0 - y1) + x1 * x1 * (y2 - y0) + x0 * x0 * (y1 - y2)) / den
        if a > 0:
            return float(min(max(-b / (2 * a), x0), x2)), tried
    return grid[j], tried


def reprojection_rms(xyz: np.ndarray, uv: np.ndarray, K: np.ndarray, w2c: np.ndarray) -> float:
    """RMS reprojection error (px) of points xyz Nx3 m through w2c (4x4 world-to-camera) and K against uv Nx2 px."""
    cam = np.asarray(xyz, np.float64) @ w2c[:3, :3].T + w2c[:3, 3]
    z = np.maximum(cam[:, 2:], 1e-6)
    proj = cam[:, :2] / z * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return float(np.sqrt(np.mean(np.sum((proj - uv) ** 2, axis=1))))


def refine_pose(xyz: np.ndarray, uv: np.ndarray, K: np.ndarray, w2c: np.ndarray) -> np.ndarray | None:
    """OpenCV's Levenberg-Marquardt (solvePnPRefineLM) of the 4x4 world-to-camera w2c on xyz Nx3 m <-> uv Nx2 px
    -> the refined w2c (None when it is not finite)."""
    rvec, tvec = cv2.Rodrigues(np.asarray(w2c[:3, :3], np.float64))[0], np.asarray(w2c[:3, 3], np.float64).reshape(3, 1)
    rvec, tvec = cv2.solvePnPRefineLM(np.asarray(xyz, np.float64), np.asarray(uv, np.float64), K, None, rvec,
                                      tvec.copy())
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = cv2.Rodrigues(rvec)[0], tvec.ravel()
    return out if np.all(np.isfinite(out)) else None


def unroll(uv: np.ndarray, xyz: np.ndarray, K: np.ndarray, c2w: np.ndarray, motion: tuple[np.ndarray, np.ndarray],
           readout_s: float, height: int) -> tuple[np.ndarray, np.ndarray] | None:
    """A frame's pose c2w (4x4, from a global-shutter PnP on uv Nx2 px <-> world points xyz Nx3 m) re-solved with
    its observations moved to the middle row's instant (to_mid_row, the depths through c2w; motion its (omega,
    v)) -> (the new c2w, the moved uv Nx2) where it reprojects the moved observations better than c2w reprojects
    the recorded ones (the better model of the camera; a wrong velocity loses), else None."""
    if readout_s == 0 or len(uv) < 6:
        return None
    w2c = np.linalg.inv(c2w)
    xyz = np.asarray(xyz, np.float64)
    z = (xyz @ w2c[:3, :3].T + w2c[:3, 3])[:, 2]
    moved, _ = to_mid_row(uv, z, K, motion, readout_s, height)
    refined = refine_pose(xyz, moved, K, w2c)
    if refined is None or reprojection_rms(xyz, moved, K, refined) >= reprojection_rms(xyz, uv, K, w2c):
        return None
    return np.linalg.inv(refined), moved
