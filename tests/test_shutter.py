"""photoloc.shutter: a camera's velocity from its trajectory, observations of a rolling shutter moved to the
middle row's instant (against points projected row by row with a known motion), and the readout's choice."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from photoloc.shutter import choose_readout, to_mid_row, unroll, velocities

K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
H = 480


def _pose(t: float, omega: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Camera-to-world at time t: turning at omega (rad/s, the camera's frame), moving at v (m/s, the world's),
    the identity at t = 0."""
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(omega * t)[0]
    T[:3, 3] = v * t
    return T


def test_velocities_of_a_constant_twist():
    omega, v = np.array([0.3, -0.8, 0.1]), np.array([0.2, 0.0, -0.1])
    times = np.arange(10) / 30.0
    poses = np.stack([_pose(t, omega, v) for t in times])
    w, u = velocities(times, poses)
    np.testing.assert_allclose(w[1:-1], np.tile(omega, (8, 1)), atol=1e-6)
    np.testing.assert_allclose(u[1:-1], [p[:3, :3].T @ v for p in poses[1:-1]], atol=1e-3)  # in each camera's frame
    poses[4] = np.nan  # a frame without a pose has no velocity; its neighbours use one side
    w, _ = velocities(times, poses)
    assert not w[4].any() and np.allclose(w[3], omega, atol=1e-6) and np.allclose(w[5], omega, atol=1e-6)
    poses[4] = _pose(times[4], omega, v)
    poses[6:] = _pose(1.0, np.array([0.0, 2.0, 0.0]), np.ones(3)) @ poses[6:]  # a jump: another place from frame 6
    for breaks in (None, np.arange(10) == 6):  # the jump shows on one side only (or is told): not a velocity
        w, _ = velocities(times, poses, breaks)
        np.testing.assert_allclose(w, np.tile(omega, (10, 1)), atol=1e-6)


def _rolling(X: np.ndarray, omega: np.ndarray, v: np.ndarray, readout: float) -> tuple[np.ndarray, np.ndarray]:
    """World points X Nx3 seen by the camera _pose(dt, omega, v) whose row v is exposed readout * (v - (H-1)/2) / H
    after the middle row (at dt = 0) -> (pixels Nx2, depths N)."""
    seen, z = [], []
    for x in X:
        row = 239.5
        for _ in range(20):  # the row that sees the point at the instant it is exposed
            dt = readout * (row - (H - 1) / 2) / H
            w2c = np.linalg.inv(_pose(dt, omega, v))
            p = w2c[:3, :3] @ x + w2c[:3, 3]
            uv = (K @ p)[:2] / p[2]
            row = uv[1]
        seen.append(uv)
        z.append(p[2])
    return np.array(seen), np.array(z)


@pytest.mark.parametrize("readout", [0.02, 0.04])
def test_rolling_shutter_pixels_move_to_the_middle_rows_view(readout):
    """Points seen by a turning, moving camera whose row v is exposed readout * (v - (H-1)/2) / H after the middle
    row: moved back, they are where the middle row's camera projects them (to < 0.05 px; they moved several px)."""
    rng = np.random.default_rng(0)
    omega, v = np.array([0.2, 0.9, -0.1]), np.array([0.3, -0.1, 0.2])  # ~52 deg/s, 0.4 m/s
    X = np.c_[rng.uniform(-1.5, 1.5, 200), rng.uniform(-1.0, 1.0, 200), rng.uniform(1.5, 4.0, 200)]  # mid camera
    seen, z = _rolling(X, omega, v, readout)
    mid = (X @ K.T)[:, :2] / X[:, 2:]
    assert np.median(np.linalg.norm(seen - mid, axis=1)) > 2.0  # the rolling shutter moved them
    moved, xyz = to_mid_row(seen, z, K, (omega, v), readout, H)
    assert np.max(np.linalg.norm(moved - mid, axis=1)) < 0.05
    np.testing.assert_allclose(xyz, X, atol=2e-3)
    bearing, none = to_mid_row(seen, None, K, (omega, np.zeros(3)), readout, H)  # the rotation alone, no depth
    assert none is None  # most of the skew is the turn's: the bearings alone remove most of it
    assert np.median(np.linalg.norm(bearing - mid, axis=1)) < 0.3 * np.median(np.linalg.norm(seen - mid, axis=1))
    partly = np.where(np.arange(len(z)) % 2 == 0, z, 0.0)  # no depth at every other point: its bearing, turned
    mixed, xyz_mixed = to_mid_row(seen, partly, K, (omega, v), readout, H)
    np.testing.assert_allclose(mixed[::2], moved[::2])
    np.testing.assert_allclose(mixed[1::2], to_mid_row(seen[1::2], None, K, (omega, v), readout, H)[0])
    assert not xyz_mixed[1::2].any()
    same, _ = to_mid_row(seen, z, K, (omega, v), 0.0, H)  # a global shutter: unchanged
    np.testing.assert_array_equal(same, seen)


def test_choose_readout_finds_the_least_residual():
    best, tried = choose_readout(lambda r: 1.0 + 400 * (r - 0.023) ** 2)
    assert abs(best - 0.023) < 1e-6 and sorted(tried) == [0.0, 0.01, 0.02, 0.03, 0.04]
    flat = {0.0: 5.2736, 0.01: 5.3302, 0.02: 5.2752, 0.03: 5.2709, 0.04: 15.33}  # a real global-shutter map's BA
    assert choose_readout(flat.get)[0] == 0.0  # 0.05 % lower at 30 ms is no evidence of a rolling shutter
    assert choose_readout(lambda r: 1.0 + 400 * (r - 0.023) ** 2, min_gain=0.5)[0] == 0.0
    assert choose_readout(lambda r: 1.0 + r)[0] == 0.0  # a global shutter: the grid's end


def test_unroll_recovers_the_middle_rows_pose_and_refuses_a_wrong_motion():
    """A global-shutter PnP of a rolling-shutter view (30 ms, ~52 deg/s) is off by 3.3 mm and 0.5 deg; unrolled
    with the camera's motion it is the middle row's pose (0.01 mm, 0.0001 deg when written); with the motion
    reversed or no readout, the pose is kept as it was (None: the global-shutter model fits better)."""
    from photoloc.maploc.localizer import solve_pnp
    from photoloc.poses import pose_error

    rng = np.random.default_rng(1)
    omega, v, readout = np.array([0.2, 0.9, -0.1]), np.array([0.3, -0.1, 0.2]), 0.03
    X = np.c_[rng.uniform(-1.5, 1.5, 300), rng.uniform(-1.0, 1.0, 300), rng.uniform(1.5, 4.0, 300)]
    seen, _ = _rolling(X, omega, v, readout)
    inside = (seen[:, 0] >= 0) & (seen[:, 0] < 640) & (seen[:, 1] >= 0) & (seen[:, 1] < H)
    seen, X = seen[inside], X[inside]
    c2w, inliers = solve_pnp(seen, X, K, (640, H), 8.0, 20)
    assert c2w is not None and inliers.mean() > 0.9
    before = [float(x) for x in pose_error(c2w, np.eye(4))]
    fixed, moved = unroll(seen, X, K, c2w, (omega, v), readout, H)
    mid = (X @ K.T)[:, :2] / X[:, 2:]  # the middle row's camera is the identity
    assert np.max(np.linalg.norm(moved - mid, axis=1)) < 0.1
    after = [float(x) for x in pose_error(fixed, np.eye(4))]
    assert after[0] < 0.1 * before[0] and after[1] < 0.1 * before[1], (before, after)
    assert unroll(seen, X, K, c2w, (-omega, -v), readout, H) is None
    assert unroll(seen, X, K, c2w, (omega, v), 0.0, H) is None


def test_frame_times_from_timestamps_or_frame_numbers_with_their_runs():
    """A recording's own timestamps when every frame has one, else the frame number / 30; a run starts at each new
    sequence, at a gap in the frame numbers and where time does not increase (no velocity across any of them)."""
    from types import SimpleNamespace as Record

    from photoloc.shutter import frame_times

    numbered = [Record(sequence=s, frame=f, timestamp=None) for s, f in
                (("seq-01", 0), ("seq-01", 1), ("seq-01", 2), ("seq-01", 5), ("seq-02", 0), ("seq-02", 1))]
    times, starts = frame_times(numbered)
    np.testing.assert_allclose(times, np.array([0, 1, 2, 5, 0, 1]) / 30.0)
    assert starts.tolist() == [True, False, False, True, True, False]
    stamped = [Record(sequence="rgb", frame=i, timestamp=t) for i, t in enumerate((10.0, 10.04, 10.07, 10.07, 10.2))]
    times, starts = frame_times(stamped)
    np.testing.assert_allclose(times, [10.0, 10.04, 10.07, 10.07, 10.2])
    assert starts.tolist() == [True, False, False, True, False]  # a repeated time: no velocity across it
    mixed = stamped[:2] + [Record(sequence="rgb", frame=2, timestamp=None)]
    np.testing.assert_allclose(frame_times(mixed)[0], np.arange(3) / 30.0)  # not every frame stamped: numbers
