"""TUM RGB-D formats (photoloc.data.tum) and the evo trajectory metrics (photoloc.evaluate.trajectory_metrics)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from photoloc.data.tum import read_trajectory, write_trajectory
from photoloc.errors import DataError
from photoloc.evaluate import trajectory_metrics


def _random_poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.uniform(-3, 3, (n, 3))
    return poses


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(Rotation.from_matrix(np.swapaxes(a[:, :3, :3], 1, 2) @ b[:, :3, :3]).magnitude())


def test_trajectory_round_trip(tmp_path):
    poses = _random_poses(50)
    times = 1305031229.5 + 0.033 * np.arange(50)
    path = write_trajectory(tmp_path / "traj.txt", times, poses, comment="estimate of photoloc")
    text = path.read_text()
    assert text.startswith("# estimate of photoloc\n# timestamp tx ty tz qx qy qz qw\n")
    t, p = read_trajectory(path)
    assert np.allclose(t, times, atol=1e-6)
    assert np.abs(p[:, :3, 3] - poses[:, :3, 3]).max() < 1e-6
    assert _angle_deg(p, poses).max() < 1e-4
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary file left


def test_trajectory_reads_the_tum_sample(tum_sample):
    t, p = read_trajectory(tum_sample / "groundtruth.txt")
    first = np.array([1.3357, 0.6698, 1.6180])  # the first line, as distributed
    assert np.allclose(p[0, :3, 3], first)
    q = Rotation.from_matrix(p[0, :3, :3]).as_quat()  # x y z w
    expected = np.array([0.6504, 0.6012, -0.3056, -0.3496])
    expected /= np.linalg.norm(expected)
    assert min(np.abs(q - expected).max(), np.abs(q + expected).max()) < 1e-9
    assert t[0] == pytest.approx(1305031225.9334) and np.all(np.diff(t) > 0)


@pytest.mark.parametrize("line, problem", [
    ("1.0 1 2 3 0 0 0", "8 numbers"),
    ("1.0 1 2 3 0 0 0 x", "8 numbers"),
    ("1.0 1 nan 3 0 0 0 1", "NaN"),
    ("1.0 1 2 3 0 0 0 2", "norm"),
    ("0.5 1 2 3 0 0 0 1", "not greater"),
])
def test_trajectory_bad_lines_name_file_and_line(tmp_path, line, problem):
    path = tmp_path / "gt.txt"
    path.write_text("# comment\n1.0 0 0 0 0 0 0 1\n" + line + "\n")
    with pytest.raises(DataError, match=problem) as err:
        read_trajectory(path)
    assert "line 3" in str(err.value) and "gt.txt" in str(err.value)


def test_trajectory_empty_or_missing(tmp_path):
    (tmp_path / "empty.txt").write_text("# nothing\n\n")
    with pytest.raises(DataError, match="no pose"):
        read_trajectory(tmp_path / "empty.txt")
    with pytest.raises(DataError, match="not found"):
        read_trajectory(tmp_path / "absent.txt")


def test_trajectory_metrics_known_errors():
    n = 40
    ref = _random_poses(n, seed=1)
    times = 10.0 + 0.1 * np.arange(n)
    est = ref.copy()
    est[:, :3, 3] += np.array([0.03, 0.0, 0.04])  # a constant 5 cm offset in the world
    m = trajectory_metrics(times + 0.005, est, times, ref)  # 5 ms apart: associated within 20 ms
    assert m["pairs"] == n
    assert m["ape_translation_m"]["rmse"] == pytest.approx(0.05, abs=1e-9)
    assert m["ape_rotation_deg"]["max"] < 1e-5
    # a constant world offset changes no relative pose... except through the rotation of each frame: RPE is the
    # difference of the relative motions, which a pure world translation leaves unchanged
    assert m["rpe_translation_m"]["rmse"] < 1e-9
    rot = Rotation.from_rotvec([0, 0, np.radians(2.0)]).as_matrix()
    est2 = ref.copy()
    est2[:, :3, :3] = ref[:, :3, :3] @ rot  # 2 deg about each camera's own z
    m2 = trajectory_metrics(times, est2, times, ref)
    assert m2["ape_rotation_deg"]["median"] == pytest.approx(2.0, abs=1e-6)
    # Umeyama alignment removes a rigid transform of the whole estimate
    world = np.eye(4)
    world[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    world[:3, 3] = [1.0, 2.0, -0.5]
    m3 = trajectory_metrics(times, world @ ref, times, ref, align=True)
    assert m3["ape_translation_m"]["rmse"] < 1e-6 and m3["aligned"]
    assert trajectory_metrics(times, world @ ref, times, ref)["ape_translation_m"]["rmse"] > 0.5


def test_trajectory_metrics_no_overlap():
    ref = _random_poses(5)
    with pytest.raises(DataError, match="no estimated pose"):
        trajectory_metrics(100.0 + np.arange(5), ref, np.arange(5.0), ref)


# --- the TUM layout as a dataset ------------------------------------------------------------------------------
from photoloc.data.frames import FrameSettings  # noqa: E402
from photoloc.data.recording import RecordingSettings  # noqa: E402
from photoloc.data.tum import (  # noqa: E402
    associate,
    interpolate_poses,
    open_tum,
    parse_calibration,
    read_file_list,
    read_tum_recording,
)


def _associate_py(first: dict, second: dict, offset: float, max_difference: float) -> list:
    """The rule of the TUM benchmark's associate.py, written out over all N*M pairs (the reference)."""
    first_keys, second_keys = list(first), list(second)
    potential = sorted((abs(a - (b + offset)), a, b) for a in first_keys for b in second_keys
                       if abs(a - (b + offset)) < max_difference)
    matches = []
    for _, a, b in potential:
        if a in first_keys and b in second_keys:
            first_keys.remove(a)
            second_keys.remove(b)
            matches.append((a, b))
    return sorted(matches)


def test_association_equals_the_benchmark_rule_on_the_sample(tum_sample):
    rgb_t, rgb_n = read_file_list(tum_sample / "rgb.txt")
    depth_t, depth_n = read_file_list(tum_sample / "depth.txt")
    assert (len(rgb_t), len(depth_t)) == (120, 121)
    for offset, limit in ((0.0, 0.02), (0.01, 0.02), (0.0, 0.005)):
        ours = [(rgb_t[i], depth_t[j]) for i, j in associate(rgb_t, depth_t, offset, limit)]
        ref = _associate_py(dict(zip(rgb_t, rgb_n)), dict(zip(depth_t, depth_n)), offset, limit)
        assert ours == ref and len(ours) > 0
    assert len(associate(rgb_t, depth_t)) == 120  # every colour frame has a depth frame within 20 ms


def test_association_equals_the_rule_on_random_streams():
    rng = np.random.default_rng(3)
    a = np.cumsum(rng.uniform(0.01, 0.05, 300))
    b = np.cumsum(rng.uniform(0.01, 0.05, 280))
    ours = [(a[i], b[j]) for i, j in associate(a, b, 0.003, 0.02)]
    assert ours == _associate_py({t: 0 for t in a}, {t: 0 for t in b}, 0.003, 0.02)


def test_interpolation_linear_and_slerp():
    times = np.array([0.0, 0.01, 0.02, 0.1])
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[1, :3, 3] = [1.0, 0, 0]
    poses[1, :3, :3] = Rotation.from_rotvec([0, 0, np.radians(10)]).as_matrix()
    ok, out = interpolate_poses(times, poses, np.array([0.0025, 0.01, -0.001, 0.05, 0.1]), max_diff_s=0.02)
    assert ok.tolist() == [True, True, False, False, True]  # before the start; 0.05 is 0.03 s from a sample
    assert np.allclose(out[0, :3, 3], [0.25, 0, 0])
    assert np.degrees(Rotation.from_matrix(out[0, :3, :3]).magnitude()) == pytest.approx(2.5)
    assert np.allclose(out[1], poses[1]) and np.allclose(out[4], poses[3])


def test_sample_frames_poses_and_depth(tum_sample):
    rec = read_tum_recording(tum_sample)
    assert len(rec.color_paths) == 120 and sum(rec.skipped.values()) == 0
    t_gt, p_gt = read_trajectory(tum_sample / "groundtruth.txt")
    ok, p = interpolate_poses(t_gt, p_gt, rec.timestamps)
    assert ok.all() and np.abs(p - rec.poses).max() < 1e-12
    # the pose at a colour time lies between its two mocap samples
    j = np.searchsorted(t_gt, rec.timestamps[0])
    a = (rec.timestamps[0] - t_gt[j - 1]) / (t_gt[j] - t_gt[j - 1])
    assert np.allclose(rec.poses[0, :3, 3], (1 - a) * p_gt[j - 1, :3, 3] + a * p_gt[j, :3, 3])
    store = open_tum(tum_sample, "all", FrameSettings(160, 120), use_cache=False, progress=False)
    raw = np.array(__import__("PIL.Image", fromlist=["Image"]).open(rec.depth_paths[0]), dtype=np.float64)
    full = store.depth_m(rec, 0)
    assert np.allclose(full[raw > 0], raw[raw > 0] / 5000.0, atol=1e-6)  # factor 5000
    frame = store.frame(0)
    assert frame.image.shape == (120, 160, 3) and frame.depth.shape == (120, 160)
    assert np.allclose(frame.K, [[131.25, 0, 79.5], [0, 131.25, 59.5], [0, 0, 1]])  # 525 at 1/4 size


def test_time_block_split(tum_sample):
    options = RecordingSettings(block_s=4.0, test_share=0.5)
    train = open_tum(tum_sample, "train", FrameSettings(160, 120), options, use_cache=False, progress=False)
    test = open_tum(tum_sample, "test", FrameSettings(160, 120), options, use_cache=False, progress=False)
    t_train = [r.timestamp for r in train.records]
    t_test = [r.timestamp for r in test.records]
    assert len(t_train) + len(t_test) == 120 and max(t_train) < min(t_test)
    assert min(t_test) - min(t_train) >= 2.0 > max(t_train) - min(t_train)


def _write_recording(folder, n=6, gt_shift=0.0, depth_mode="I;16", depth_value=5000):
    from PIL import Image

    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    rgb, dep, gt = ["# color"], ["# depth"], ["# gt"]
    for i in range(n):
        t = 100.0 + i / 30
        Image.fromarray(np.full((480, 640, 3), 40 * i % 255, np.uint8)).save(folder / f"rgb/{t:.6f}.png")
        d = np.full((480, 640), depth_value, np.uint16 if depth_mode == "I;16" else np.float32)
        Image.fromarray(d).save(folder / f"depth/{t:.6f}.{'png' if depth_mode == 'I;16' else 'tiff'}")
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep.append(f"{t + 0.004:.6f} depth/{t:.6f}.{'png' if depth_mode == 'I;16' else 'tiff'}")
    for k in range(40):
        t = 99.95 + gt_shift + k * 0.01
        gt.append(f"{t:.4f} {0.01 * k:.4f} 0 0 0 0 0 1")
    (folder / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (folder / "depth.txt").write_text("\n".join(dep) + "\n")
    (folder / "groundtruth.txt").write_text("\n".join(gt) + "\n")


def test_bad_recordings(tmp_path):
    from photoloc.errors import ConfigError

    good = tmp_path / "good"
    _write_recording(good)
    rec = read_tum_recording(good)
    assert len(rec.color_paths) == 6
    assert np.allclose(rec.poses[:, 0, 3], 0.01 * (np.array([100.0 + i / 30 for i in range(6)]) - 99.95) / 0.01)
    # ground truth ends inside the recording: the frames after it are skipped and counted
    short = tmp_path / "short"
    _write_recording(short, n=12)
    rec = read_tum_recording(short)
    assert len(rec.color_paths) == 12 - sum(1 for i in range(12) if 100.0 + i / 30 > 99.95 + 0.39)
    assert rec.skipped["without ground truth within 0.02 s"] > 0
    # no ground truth overlapping the images
    late = tmp_path / "late"
    _write_recording(late, gt_shift=50.0)
    with pytest.raises(DataError, match="no ground truth"):
        read_tum_recording(late)
    # a listed file that is absent: skipped and counted
    (good / f"rgb/{100.0 + 2 / 30:.6f}.png").unlink()
    rec = read_tum_recording(good)
    assert len(rec.color_paths) == 5 and rec.skipped["listed but missing on disk"] == 1
    # timestamps not increasing: file and line
    text = (good / "depth.txt").read_text().splitlines()
    text[2], text[3] = text[3], text[2]
    (good / "depth.txt").write_text("\n".join(text) + "\n")
    with pytest.raises(DataError, match="line 4: timestamp .* not greater") as err:
        read_tum_recording(good)
    assert "depth.txt" in str(err.value)
    (good / "depth.txt").write_text("# nothing here\n")
    with pytest.raises(DataError, match="empty"):
        read_tum_recording(good)
    (good / "depth.txt").unlink()
    with pytest.raises(DataError, match="not found"):
        read_tum_recording(good)
    with pytest.raises(ConfigError, match="calibration"):
        parse_calibration("fr9", good)


def test_depth_of_the_wrong_type_or_scale(tmp_path):
    mm = tmp_path / "mm"
    _write_recording(mm, depth_value=1500)  # 1.5 m written in millimetres, read as 1/5000 m: 0.3 m / 5
    with pytest.raises(DataError, match="depth unit is likely wrong"):
        open_tum(mm, "all", FrameSettings(64, 48), use_cache=False, progress=False)
    ok = open_tum(mm, "all", FrameSettings(64, 48), RecordingSettings(depth_factor=1000), use_cache=False,
                  progress=False)
    assert np.allclose(ok.frame(0).depth, 1.5)
    flt = tmp_path / "float"
    _write_recording(flt, depth_mode="F")
    with pytest.raises(DataError, match="16-bit"):
        open_tum(flt, "all", FrameSettings(64, 48), use_cache=False, progress=False)


def test_calibrations_by_name_and_file(tmp_path):
    intr, dist, _ = parse_calibration("fr1", tmp_path)
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (517.3, 516.5, 318.6, 255.3) and dist[0] == 0.2624
    assert parse_calibration("auto", tmp_path)[0].fx == 525.0  # the ROS default the benchmark recommends
    (tmp_path / "calibration.txt").write_text("726.2 726.2 354.6 186.5\n")  # ETH3D SLAM
    intr, dist, source = parse_calibration("auto", tmp_path)
    assert intr.fx == 726.2 and dist is None and source.endswith("calibration.txt")
    assert parse_calibration("500 501 320 240", tmp_path)[0].fy == 501.0


def test_auto_takes_fr3_for_a_freiburg3_recording_and_ros_for_the_others(tmp_path, tum_sample):
    """freiburg3 images are undistorted already, with their own intrinsics (ORB-SLAM's TUM3 settings): "auto"
    finds the Kinect in the folder's name or in rgb.txt's "# file:" line; fr1 / fr2 keep the ROS default."""
    named = tmp_path / "rgbd_dataset_freiburg3_long_office_household"
    named.mkdir()
    intr, dist, source = parse_calibration("auto", named)
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (535.4, 539.2, 320.1, 247.6) and dist is None
    assert source == "fr3 (auto)"
    renamed = tmp_path / "office"
    renamed.mkdir()
    (renamed / "rgb.txt").write_text("# color images\n# file: 'rgbd_dataset_freiburg3_long_office_household.bag'\n"
                                     "# timestamp filename\n1341847980.722988 rgb/1341847980.722988.png\n")
    assert parse_calibration("auto", renamed)[0].fx == 535.4
    (renamed / "rgb.txt").write_text("# file: 'rgbd_dataset_freiburg2_xyz.bag'\n")
    assert parse_calibration("auto", renamed)[:2] == parse_calibration("ros", renamed)[:2]
    assert parse_calibration("auto", tum_sample)[0].fx == 525.0  # the shared sample is freiburg1: ROS default
    assert parse_calibration("ros", named)[0].fx == 525.0  # a name given is taken as given
    from photoloc.data.tum import read_tum_recording

    assert read_tum_recording(tum_sample).summary["calibration"] == "ros (auto)"  # `photoloc info` prints it


@pytest.mark.slow
def test_map_of_the_first_2s_localizes_the_last_2s(tum_sample, tmp_path):
    """The map localizer on real frames with motion-capture ground truth: a map of the first 2 s (every 3rd
    frame, 320x240), queries from the last 2 s."""
    from photoloc.geometry import rotation_error_deg
    from photoloc.maploc.localizer import LocalizerConfig, MapLocalizer
    from photoloc.maploc.map import MapConfig, build_map

    options = RecordingSettings(block_s=4.0, test_share=0.5)
    train = open_tum(tum_sample, "train", FrameSettings(320, 240), options, use_cache=False, progress=False)
    test = open_tum(tum_sample, "test", FrameSettings(320, 240), options, use_cache=False, progress=False)
    the_map = build_map(train, tmp_path / "map", MapConfig(every=3, image_scale=0.5), progress=False)
    localizer = MapLocalizer(the_map, None, LocalizerConfig(refine="off"))
    t_err, r_err, stages = [], [], []
    for i in range(0, len(test), 10):  # 6 queries spread over the last 2 s
        frame = test.frame(i)
        result = localizer.localize(frame.image, frame.K)
        stages.append(result.stage)
        t_err.append(float(np.linalg.norm(result.pose[:3, 3] - frame.pose[:3, 3])))
        q = [Rotation.from_matrix(m[:3, :3]).as_quat(scalar_first=True) for m in (result.pose, frame.pose)]
        r_err.append(float(rotation_error_deg(*(__import__("torch").tensor(x)[None] for x in q))))
    print("map 2 s -> last 2 s, errors m", np.round(t_err, 3), "deg", np.round(r_err, 2))
    assert stages.count("pnp") >= 5, stages
    assert np.median(t_err) < 0.10 and np.median(r_err) < 5.0, (t_err, r_err)


def test_cli_info_import_and_eval_trajectories(tmp_path, capsys):
    """`photoloc info` / `photoloc import` on a synthetic TUM recording; the eval report's TUM trajectories and
    evo APE agree with the per-frame errors."""
    from photoloc.cli import main
    from photoloc.data.cache import FrameStore
    from photoloc.evaluate import Predictions, trajectory_files

    rec = tmp_path / "rec"
    _write_recording(rec, n=8, depth_value=7500)  # 1.5 m
    split = ["data.recording.block_s=0.2667", "data.recording.test_share=0.3"]
    assert main(["info", "--data", str(rec), "--dataset", "tum", *split]) == 0
    out = capsys.readouterr().out
    assert "8 frames kept (train 6, test 2)" in out and "pairs at gap 1: 7 kept" in out
    assert "median 1.50 m; unit check: ok" in out
    assert main(["import", "tum", str(rec), str(tmp_path / "scenes" / "rec"), *split]) == 0
    store = FrameStore.open(tmp_path / "scenes", "rec", "all", FrameSettings(64, 48), use_cache=False)
    assert len(store) == 8 and np.allclose(store.frame(0).depth, 1.5)
    assert main(["info", "--data", str(rec), "--dataset", "tum", "data.recording.depth_factor=-1"]) == 2
    # the eval report's trajectories
    n = 10
    gt = _random_poses(n, seed=7)
    est = gt.copy()
    est[:, :3, 3] += np.linspace(0, 0.1, n)[:, None] * np.array([1.0, 0, 0])
    q = lambda p: Rotation.from_matrix(p[:, :3, :3]).as_quat(scalar_first=True)  # noqa: E731
    pred = Predictions(est[:, :3, 3].copy(), q(est), gt[:, :3, 3], q(gt), ["s"] * n, list(range(n)),
                       timestamps=50.0 + np.arange(n) / 30)
    pred.positions[3] = np.nan  # a diverged prediction is left out of the estimate, counted
    files, metrics = trajectory_files(pred, tmp_path)
    assert sorted(p.name for p in files) == ["trajectory_s.estimate.txt", "trajectory_s.groundtruth.txt"]
    assert metrics["s"]["pairs"] == n - 1 and metrics["s"]["left_out_nonfinite"] == 1
    t_err = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert metrics["s"]["ape_translation_m"]["max"] == pytest.approx(t_err.max(), abs=1e-6)
    assert metrics["s"]["ape_translation_m"]["median"] == pytest.approx(np.median(np.delete(t_err, 3)), abs=1e-6)


def test_two_calibrations_cache_side_by_side(tum_sample, tmp_path):
    """One recording read with two calibrations: two cache entries, neither prunes the other (a concurrent
    benchmark of both once lost its entry)."""
    a = open_tum(tum_sample, "all", FrameSettings(64, 48), RecordingSettings(calibration="ros"), cache_dir=tmp_path,
                 progress=False)
    b = open_tum(tum_sample, "all", FrameSettings(64, 48), RecordingSettings(calibration="fr1"), cache_dir=tmp_path,
                 progress=False)
    assert a.cache_path != b.cache_path and a.cache_path.is_dir() and b.cache_path.is_dir()
    assert a.frame(0).K[0, 0] == pytest.approx(525 / 10) and b.frame(0).K[0, 0] == pytest.approx(517.3 / 10)
