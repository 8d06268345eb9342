"""Trajectory evaluation: evo's APE / RPE on rotations orthonormal only to ~1e-6 (photoloc.evaluate.project_to_so3)
and `photoloc eval --trajectory EST --reference GT` (photoloc.trajeval)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from photoloc.errors import DataError
from photoloc.evaluate import project_to_so3, trajectory_metrics


def _poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.3, (n, 3))).as_matrix()
    poses[:, :3, 3] = np.cumsum(rng.normal(0, 0.05, (n, 3)), axis=0)
    return poses


def _nearly_orthonormal(poses: np.ndarray, size: float = 4e-6, seed: int = 1) -> np.ndarray:
    """Rotations off SO(3) by ~size, as 7-Scenes' KinectFusion pose files store them."""
    out = poses.copy()
    out[:, :3, :3] += np.random.default_rng(seed).uniform(-size, size, (len(poses), 3, 3))
    return out


def test_project_to_so3_is_a_rotation_and_the_nearest():
    R = _nearly_orthonormal(_poses(20))[:, :3, :3]
    P = project_to_so3(R)
    assert np.abs(np.swapaxes(P, 1, 2) @ P - np.eye(3)).max() < 1e-14
    assert np.allclose(np.linalg.det(P), 1.0, atol=1e-14)
    assert np.abs(P - R).max() < 1e-5  # moved by the perturbation's size, no more
    exact = _poses(5)[:, :3, :3]
    assert np.abs(project_to_so3(exact) - exact).max() < 1e-14
    # a reflection is turned into the nearest proper rotation (det +1), not kept
    assert np.linalg.det(project_to_so3(np.diag([1.0, 1.0, -1.0]))) == pytest.approx(1.0)


def test_trajectory_metrics_accepts_rotations_orthonormal_to_1e6():
    """evo itself refuses such a pose (LieAlgebraException, the 7-Scenes `eval --map --track` traceback)."""
    from evo.core.lie_algebra import LieAlgebraException
    from evo.core.metrics import APE, PoseRelation
    from evo.core.trajectory import PoseTrajectory3D

    ref = _nearly_orthonormal(_poses(30))
    times = np.arange(30) / 30.0
    traj = PoseTrajectory3D(poses_se3=list(ref), timestamps=times)
    with pytest.raises(LieAlgebraException):
        APE(PoseRelation.rotation_angle_deg).process_data((traj, traj))
    est = ref.copy()
    est[:, :3, 3] += [0.0, 0.03, 0.0]
    m = trajectory_metrics(times, est, times, ref)
    assert m["pairs"] == 30
    assert m["ape_translation_m"]["rmse"] == pytest.approx(0.03, abs=1e-9)
    assert m["ape_rotation_deg"]["max"] < 1e-3
    m = trajectory_metrics(times, _nearly_orthonormal(ref, seed=5), times, ref, align=True)
    assert m["ape_translation_m"]["rmse"] < 1e-5


def test_trajectory_metrics_refuses_what_is_no_rotation():
    ref = _poses(5)
    bad = ref.copy()
    bad[2, :3, :3] *= 2.0
    with pytest.raises(DataError, match="estimated pose 2 has no rotation"):
        trajectory_metrics(np.arange(5.0), bad, np.arange(5.0), ref)
    bad = ref.copy()
    bad[1, 0, 3] = np.nan
    with pytest.raises(DataError, match="reference pose 1 holds NaN"):
        trajectory_metrics(np.arange(5.0), ref, np.arange(5.0), bad)
