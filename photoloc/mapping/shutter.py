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

Conventions: camera-to-world 4x4 poses (metres), pixels (u, v) with row v, seconds; a row v is exposed
readout_s * (v - (H - 1) / 2) / H after the middle row.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["READOUT_GRID_S", "choose_readout", "to_mid_row", "velocities"]

READOUT_GRID_S = (0.0, 0.01, 0.02, 0.03, 0.04)  # a global shutter to a slow 30 Hz sensor (Kinect v1 ~20 ms)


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

    def twist(a: int, b: int) -> tuple[np.ndarray, np.ndarray]:
        dt = times[b] - times[a]
        rotvec = Rotation.from_matrix(poses[a][:3, :3].T @ poses[b][:3, :3]).as_rotvec()
        return rotvec / dt, (poses[b][:3, 3] - poses[a][:3, 3]) / dt  # the translation in the world's frame

    for i in np.flatnonzero(ok):
        back = twist(i - 1, i) if i > 0 and ok[i - 1] and not cut[i] and times[i] > times[i - 1] else None
        ahead = twist(i, i + 1) if i + 1 < n and ok[i + 1] and not cut[i + 1] and times[i + 1] > times[i] else None
        sides = [x for x in (back, ahead) if x is not None]
        if len(sides) == 2:  # a jump (a cut, a dropped frame) shows on one side only: keep the slower one
            w0, w1 = (np.linalg.norm(x[0]) for x in sides)
            if max(w0, w1) > 3 * min(w0, w1) + 0.1:  # rad/s
                sides = [sides[0] if w0 < w1 else sides[1]]
        if sides:
            omega[i] = np.mean([x[0] for x in sides], axis=0)
            v[i] = poses[i][:3, :3].T @ np.mean([x[1] for x in sides], axis=0)
    return omega, v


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
    dt = readout_s * (uv[:, 1] - (height - 1) / 2) / height
    turned = Rotation.from_rotvec(omega[None] * dt[:, None]).apply(rays)
    known = np.zeros(len(uv), bool) if depth is None else depth > 0
    p = turned.copy()
    if known.any():
        p[known] = turned[known] * depth[known, None] + v[None] * dt[known, None]
    out = np.c_[K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]]
    return out, (None if depth is None else np.where(known[:, None], p, 0.0))


def choose_readout(rms: Callable[[float], float], grid: Sequence[float] = READOUT_GRID_S
                   ) -> tuple[float, dict[float, float]]:
    """The readout (s) whose rms(readout) is least: the grid's best, refined to the vertex of the parabola through it
    and its two neighbours (a grid end stays itself) -> (readout, {readout: rms} of the grid)."""
    grid = sorted(float(r) for r in grid)
    tried = {r: float(rms(r)) for r in grid}
    j = min(range(len(grid)), key=lambda k: tried[grid[k]])
    if 0 < j < len(grid) - 1:
        (x0, x1, x2), (y0, y1, y2) = grid[j - 1:j + 2], (tried[r] for r in grid[j - 1:j + 2])
        den = (x0 - x1) * (x0 - x2) * (x1 - x2)
        a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den
        b = (x2 * x2 * (y0 - y1) + x1 * x1 * (y2 - y0) + x0 * x0 * (y1 - y2)) / den
        if a > 0:
            return float(min(max(-b / (2 * a), x0), x2)), tried
    return grid[j], tried
