"""Trajectory evaluation: evo's APE / RPE on rotations orthonormal only to ~1e-6 (photoloc.poses.project_to_so3 in
photoloc.evaluate.trajectory_metrics) and `photoloc eval --trajectory EST --reference GT` (photoloc.trajeval)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from photoloc.errors import DataError
from photoloc.evaluate import Predictions, trajectory_metrics
from photoloc.poses import project_to_so3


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


def _eval_files(tmp_path):
    """A reference random walk, and its estimate in another world frame (a rigid transform) with a known error:
    +-1 cm along the reference's z, alternating, 5 ms after each reference time."""
    from photoloc.data.tum import write_trajectory

    n = 60
    ref = _poses(n, seed=2)
    ref[:, :3, 3] *= 10  # a walk over metres: the alignment is fit to 1 cm noise on a wide base
    times = 50.0 + np.arange(n) / 30.0
    world = np.eye(4)
    world[:3, :3] = Rotation.from_rotvec([0.2, -0.4, 1.0]).as_matrix()
    world[:3, 3] = [3.0, -1.0, 0.5]
    noisy = ref.copy()
    noisy[:, 2, 3] += 0.01 * np.where(np.arange(n) % 2, 1.0, -1.0)
    est = world @ noisy
    write_trajectory(tmp_path / "gt.txt", times, ref)
    write_trajectory(tmp_path / "est.txt", times + 0.005, est)
    return tmp_path / "est.txt", tmp_path / "gt.txt", world


def test_eval_trajectory_files_aligned_metrics_and_plot(tmp_path):
    import json

    from PIL import Image

    from photoloc.trajeval import evaluate_trajectory_files

    est, gt, world = _eval_files(tmp_path)
    m = evaluate_trajectory_files(est, gt, tmp_path / "out")
    assert m["pairs"] == 60 and m["aligned"] and m["alignment_kind"] == "SE(3) Umeyama, no scale"
    assert m["ape_translation_m"]["rmse"] == pytest.approx(0.01, abs=5e-4)  # the +-1 cm, the frame change removed
    assert m["ape_rotation_deg"]["max"] < 0.05
    assert np.allclose(np.asarray(m["alignment"]), np.linalg.inv(world), atol=2e-3)
    assert m["rpe_translation_m"]["rmse"] == pytest.approx(0.02, abs=1e-3)  # consecutive frames: 2 cm apart
    saved = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert saved["ape_translation_m"] == m["ape_translation_m"] and saved["estimate"].endswith("est.txt")
    with Image.open(tmp_path / "out" / "trajectory.png") as img:
        assert img.format == "PNG" and img.size[0] > 600
    raw = evaluate_trajectory_files(est, gt, None, align=False)  # another world frame: no alignment, metres off
    assert raw["ape_translation_m"]["rmse"] > 1.0 and "alignment" not in raw


def test_eval_trajectory_bad_files_name_the_file_and_line(tmp_path):
    from photoloc.trajeval import evaluate_trajectory_files

    est, gt, _ = _eval_files(tmp_path)
    bad = tmp_path / "bad.txt"
    bad.write_text("# header\n1.0 0 0 0 0 0 0 1\n2.0 0 0 0 0 0 1\n")
    with pytest.raises(DataError, match=r"bad.txt: line 3: expected 'timestamp tx ty tz qx qy qz qw'"):
        evaluate_trajectory_files(bad, gt)
    with pytest.raises(DataError, match=r"absent.txt: trajectory file not found"):
        evaluate_trajectory_files(est, tmp_path / "absent.txt")
    late = tmp_path / "late.txt"
    late.write_text("".join(f"{500 + i} 0 0 0 0 0 0 1\n" for i in range(5)))
    with pytest.raises(DataError, match=r"late.txt against .*gt.txt: no estimated pose within 0.02 s.*estimate "
                                        r"500.000-504.000 s, 5 poses; reference 50.000-51.967 s, 60 poses"):
        evaluate_trajectory_files(late, gt)
    two = tmp_path / "two.txt"
    two.write_text("50.0 0 0 0 0 0 0 1\n50.0333333 0 0 0 0 0 0 1\n")
    with pytest.raises(DataError, match="2 matched poses: an SE.3. alignment needs 3"):
        evaluate_trajectory_files(two, gt)


def test_cli_eval_trajectory(tmp_path, capsys):
    from photoloc.cli import main

    est, gt, _ = _eval_files(tmp_path)
    assert main(["eval", "--trajectory", str(est), "--reference", str(gt)]) == 0
    out = capsys.readouterr().out
    assert "evo APE rmse 1.00 cm" in out and "SE(3)-aligned" in out and "60 poses" in out
    assert (tmp_path / "est-eval" / "metrics.json").is_file() and (tmp_path / "est-eval" / "trajectory.png").is_file()
    assert main(["eval", "--trajectory", str(est)]) == 2
    assert "give both" in capsys.readouterr().err
    assert main(["eval", "--trajectory", str(est), "--reference", str(tmp_path / "nope.txt")]) == 2
    assert "nope.txt: trajectory file not found" in capsys.readouterr().err


def test_real_7scenes_pose_files_go_through_evo(sample_root):
    """RedKitchen's KinectFusion pose files are orthonormal only to ~1e-4 (every one of seq-02's 100 is off by more
    than evo's 1e-6): evo alone raises on them, trajectory_metrics scores them."""
    from evo.core.lie_algebra import LieAlgebraException
    from evo.core.metrics import APE, PoseRelation
    from evo.core.trajectory import PoseTrajectory3D

    files = sorted((sample_root / "redkitchen" / "seq-02").glob("frame-*.pose.txt"))
    ref = np.stack([np.loadtxt(f) for f in files])
    times = np.arange(len(ref)) / 30.0
    traj = PoseTrajectory3D(poses_se3=list(ref), timestamps=times)
    with pytest.raises(LieAlgebraException):
        APE(PoseRelation.rotation_angle_deg).process_data((traj, traj))
    est = ref.copy()
    est[:, :3, 3] += [0.01, 0.0, 0.0]
    m = trajectory_metrics(times, est, times, ref)
    assert m["pairs"] == len(ref) and m["ape_translation_m"]["rmse"] == pytest.approx(0.01, abs=1e-9)
    assert m["ape_rotation_deg"]["max"] < 1e-5  # both projected the same way: no rotation error appears


def test_predictions_from_poses_give_each_frames_errors():
    """Predictions.from_poses: positions and w-first quaternions from 4x4 camera-to-world poses; errors() per frame."""
    gt = np.tile(np.eye(4), (3, 1, 1))
    gt[:, :3, 3] = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]]
    est = gt.copy()
    est[1, :3, 3] += [0.0, 0.03, 0.04]  # 5 cm off
    est[2, :3, :3] = Rotation.from_euler("z", 10, degrees=True).as_matrix()  # 10 deg off
    pred = Predictions.from_poses(est, gt, ["a", "a", "b"], [0, 1, 0], seconds=1.5)
    t, r = pred.errors()
    assert np.allclose(t, [0.0, 0.05, 0.0]) and np.allclose(r, [0.0, 0.0, 10.0], atol=1e-4)
    assert pred.quaternions.shape == (3, 4) and pred.quaternions[0, 0] == pytest.approx(1.0)
    assert pred.sequences == ["a", "a", "b"] and pred.seconds == 1.5


def test_rotation_ape_with_the_orientations_aligned_too():
    """A camera turning on the spot (positions within 1 mm, a 1 cm error on them): the positions' Umeyama leaves the
    rotation undetermined and evo's rotation APE holds that offset; with the orientations aligned too it is the
    estimate's own 0.5 deg. A trajectory that travels: both the same."""
    rng = np.random.default_rng(3)
    n, times = 60, np.arange(60) / 30.0
    ref = np.tile(np.eye(4), (n, 1, 1))
    turns = np.c_[0.4 * np.sin(times * 3), 0.3 * np.cos(times * 2), 0.2 * times]
    ref[:, :3, :3] = Rotation.from_rotvec(turns).as_matrix()
    ref[:, :3, 3] = rng.normal(0, 0.001, (n, 3))
    est = ref.copy()
    noise = Rotation.from_rotvec(rng.normal(0, np.radians(0.5) / np.sqrt(3), (n, 3))).as_matrix()
    est[:, :3, :3] = noise @ ref[:, :3, :3]
    est[:, :3, 3] += rng.normal(0, 0.01, (n, 3))
    m = trajectory_metrics(times, est, times, ref, align=True)
    assert m["ape_rotation_deg_orientation_aligned"]["rmse"] < 0.8
    assert m["orientation_offset_deg"] > 5 and m["ape_rotation_deg"]["rmse"] > 5  # the positions fit noise
    travels = _poses(60)
    noisy = travels.copy()
    noisy[:, :3, 3] += rng.normal(0, 0.005, (60, 3))
    m = trajectory_metrics(times, noisy, times, travels, align=True)
    assert m["orientation_offset_deg"] < 1.0
    assert abs(m["ape_rotation_deg_orientation_aligned"]["rmse"] - m["ape_rotation_deg"]["rmse"]) < 1.0
