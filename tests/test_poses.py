"""photoloc.poses: rotation angles between recorded (not quite orthonormal) rotations."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from photoloc.poses import pose_error, rotation_angle_deg


def _recorded(R: np.ndarray, seed: int = 0) -> np.ndarray:
    """R perturbed as 7-Scenes' KinectFusion rotations are: R^T R - I ~ 2e-4."""
    return R @ (np.eye(3) + np.random.default_rng(seed).normal(0.0, 1.5e-4, (3, 3)))


def test_angle_of_a_recorded_rotation_with_itself_is_zero():
    R = _recorded(Rotation.from_euler("xyz", [20, -35, 60], degrees=True).as_matrix())
    assert np.abs(R.T @ R - np.eye(3)).max() > 1e-4  # as orthonormal as the recorded poses, no more
    # the raw trace formula gave ~1.4 deg here
    assert float(rotation_angle_deg(R, R)) < 1e-3


def test_known_angles_batched_nan_and_pose_error():
    rng = np.random.default_rng(1)
    base = Rotation.random(5, random_state=2).as_matrix()
    angles = rng.uniform(0.5, 170.0, 5)
    axes = rng.normal(size=(5, 3))
    turn = Rotation.from_rotvec(axes / np.linalg.norm(axes, axis=1, keepdims=True) * np.radians(angles[:, None]))
    other = base @ turn.as_matrix()
    ref = np.stack([_recorded(R, i) for i, R in enumerate(base)])
    assert np.allclose(rotation_angle_deg(other, ref), angles, atol=0.05)
    assert np.allclose(rotation_angle_deg(other, base), angles, atol=1e-6)
    P = np.tile(np.eye(4), (2, 1, 1))
    P[0, :3, :3], P[1, :3, :3] = ref[0], np.nan
    t, r = pose_error(P, P)
    assert t[0] == 0.0 and r[0] < 1e-3 and np.isnan(r[1])
