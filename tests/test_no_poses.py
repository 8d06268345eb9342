"""Recordings without poses and poses from a trajectory file (photoloc.data.formats, data.recording.poses): a TUM
folder without groundtruth.txt and a bag without a pose source are read (has_poses False), described by `photoloc
info`, refused with the way to estimate the poses by what needs them (training, import, a map from given poses), and
take the poses of a TUM trajectory interpolated at each frame (frames outside it counted; a bad file named)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from photoloc.config import DataConfig
from photoloc.data.camera import Calibration, Intrinsics
from photoloc.data.formats import find, open_dataset
from photoloc.data.tum import write_trajectory
from photoloc.errors import DataError

W, H, N = 64, 48, 6
TIMES = 100.0 + np.arange(N) / 30.0


def _poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = np.tile(np.eye(4), (n, 1, 1))
    p[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    p[:, :3, 3] = rng.uniform(-1, 1, (n, 3))
    return p


def _tum(folder, groundtruth: bool = False):
    """A small TUM-layout recording (64x48, camera.json beside it), optionally with groundtruth.txt."""
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    rgb, dep = [], []
    for i, t in enumerate(TIMES):
        Image.fromarray(np.full((H, W, 3), 30 * i, np.uint8)).save(folder / f"rgb/{t:.6f}.png")
        Image.fromarray(np.full((H, W), 7500 + 10 * i, np.uint16)).save(folder / f"depth/{t:.6f}.png")
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep.append(f"{t + 0.004:.6f} depth/{t:.6f}.png")
    (folder / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (folder / "depth.txt").write_text("\n".join(dep) + "\n")
    (folder / "camera.json").write_text(json.dumps(Calibration.registered(Intrinsics(60, 60, 31.5, 23.5, W, H))
                                                   .to_dict()))
    if groundtruth:
        write_trajectory(folder / "groundtruth.txt", TIMES, _poses(N, seed=9))
    return folder


def _cfg(root, **recording) -> DataConfig:
    return DataConfig(root=str(root), dataset="tum", width=W, height=H, use_cache=False,
                      recording={"block_s": 0.1, "test_share": 0.34, **recording})


def test_tum_without_groundtruth_is_read_and_refused_where_poses_are_needed(tmp_path):
    from photoloc.data.inspect import describe, format_description, import_recordings

    rec_dir = _tum(tmp_path / "raw")
    [rec] = find(_cfg(rec_dir))
    assert not rec.has_poses and len(rec.timestamps) == N and np.array_equal(rec.poses, np.tile(np.eye(4), (N, 1, 1)))
    text = format_description(describe(_cfg(rec_dir)))
    assert "raw: 6 frames kept" in text and "no poses" in text and "median 1.50 m" in text
    for open_store in (lambda: open_dataset(_cfg(rec_dir), "all", progress=False),
                       lambda: _cfg(rec_dir).open_store("train", progress=False),  # what `photoloc train` calls
                       lambda: import_recordings(_cfg(rec_dir), tmp_path / "out")):
        with pytest.raises(DataError, match=r"raw has no poses.*: build them with `photoloc map build --data .*raw "
                                            r"--dataset tum --poses estimate --out MAP`.*data.recording.poses="):
            open_store()
    assert not (tmp_path / "out").exists()
    store = open_dataset(_cfg(rec_dir), "all", progress=False, require_poses=False)  # the mapper's frames
    assert not store.has_poses and len(store) == N and store.frame(2).depth[0, 0] == pytest.approx(1.504)


def test_poses_from_a_trajectory_file(tmp_path):
    rec_dir = _tum(tmp_path / "raw", groundtruth=True)
    poses = _poses(N, seed=3)
    traj = tmp_path / "trajectory.txt"
    write_trajectory(traj, TIMES[1:5], poses[1:5])  # frames 0 and 5 lie outside its span
    [rec] = find(_cfg(rec_dir, poses=str(traj)))  # the file wins over groundtruth.txt
    assert rec.has_poses and rec.pose_path == traj and len(rec.timestamps) == 4
    assert np.abs(rec.poses - poses[1:5]).max() < 1e-6
    assert rec.skipped["outside the poses' time span (trajectory.txt)"] == 2
    store = open_dataset(_cfg(rec_dir, poses=str(traj)), "all", progress=False)
    assert store.has_poses and np.abs(store.poses() - poses[1:5]).max() < 1e-6
    assert store.frame(0).depth[0, 0] == pytest.approx(1.502)  # frame 1's depth: the frames follow the poses
    # between two samples: interpolated (linear + Slerp) when both are within gt_max_diff_s
    write_trajectory(traj, TIMES[[0, 2]], poses[[0, 2]])
    [rec] = find(_cfg(rec_dir, poses=str(traj), gt_max_diff_s=0.04))
    assert len(rec.timestamps) == 3
    mid = poses[[0, 2], :3, 3].mean(axis=0)
    assert np.abs(rec.poses[1, :3, 3] - mid).max() < 1e-4  # (the file has 6-decimal times)
    # bad files: named with the line; another recording's trajectory; a file absent
    traj.write_text("# t x y z qx qy qz qw\n100.0 0 0 0 0 0 0 1\n100.1 0 0 zero 0 0 0 1\n")
    with pytest.raises(DataError, match=r"trajectory.txt: line 3: expected 'timestamp tx ty tz qx qy qz qw'"):
        find(_cfg(rec_dir, poses=str(traj)))
    write_trajectory(traj, TIMES + 500, poses)
    with pytest.raises(DataError, match=r"trajectory.txt: no frame of raw lies within its poses' time span"):
        find(_cfg(rec_dir, poses=str(traj)))
    with pytest.raises(DataError, match="absent.txt: trajectory file not found"):
        find(_cfg(rec_dir, poses=str(tmp_path / "absent.txt")))


def test_a_bag_without_poses_and_with_a_trajectory(tmp_path):
    from photoloc.testing import write_bag

    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(N)]
    depths = [np.full((H, W), 1.2) for _ in range(N)]
    K = np.array([[60.0, 0, 31.5], [0, 60, 23.5], [0, 0, 1]])
    poses = _poses(N, seed=4)
    bag = write_bag(tmp_path / "raw.bag", images, depths, poses, K, TIMES, poses_as=None)
    cfg = DataConfig(root=str(bag), dataset="rosbag", width=W, height=H, use_cache=False)
    [rec] = find(cfg)
    assert not rec.has_poses and len(rec.timestamps) == N
    with pytest.raises(DataError, match="raw has no poses"):
        open_dataset(cfg, "all", progress=False)
    write_trajectory(tmp_path / "t.txt", TIMES, poses)  # 6 decimals against the bag's nanosecond stamps, 30 Hz
    cfg.recording.poses = str(tmp_path / "t.txt")
    store = open_dataset(cfg, "all", progress=False)
    assert np.abs(store.poses() - poses).max() < 1e-6
    assert np.array_equal(store.frame(3).image, images[3])


def test_cli_info_import_and_train_without_poses(tmp_path, capsys):
    from photoloc.cli import main
    from photoloc.data.cache import FrameStore
    from photoloc.data.frames import FrameSettings

    rec_dir = _tum(tmp_path / "raw")
    assert main(["info", "--data", str(rec_dir), "--dataset", "tum"]) == 0
    assert "no poses" in capsys.readouterr().out
    assert main(["import", "tum", str(rec_dir), str(tmp_path / "scenes" / "a")]) == 2
    assert "raw has no poses" in capsys.readouterr().err
    poses = _poses(N, seed=5)
    write_trajectory(tmp_path / "trajectory.txt", TIMES, poses)
    split = ["data.recording.block_s=0.1", "data.recording.test_share=0.34"]
    assert main(["import", "tum", str(rec_dir), str(tmp_path / "scenes" / "a"), "--poses",
                 str(tmp_path / "trajectory.txt"), *split]) == 0
    capsys.readouterr()
    stores = [FrameStore.open(tmp_path / "scenes", "a", s, FrameSettings(W, H), use_cache=False)
              for s in ("train", "test")]
    assert sum(len(s) for s in stores) == N
    got = np.concatenate([s.poses() for s in stores])
    assert all(np.abs(got - p).max(axis=(1, 2)).min() < 1e-6 for p in poses)  # every pose, in the split's order
    assert main(["train", "--data", str(rec_dir), "--dataset", "tum", "--out", str(tmp_path / "run")]) == 2
    assert "raw has no poses" in capsys.readouterr().err and not (tmp_path / "run" / "checkpoints").exists()


def test_train_config_takes_the_poses_setting(tmp_path):
    """`photoloc train --data REC --dataset tum data.recording.poses=FILE`: the resolved config opens the split with
    the file's poses (the same DataConfig.open_store the training loop calls)."""
    from photoloc.train import resolve_config

    rec_dir = _tum(tmp_path / "raw")
    poses = _poses(N, seed=6)
    write_trajectory(tmp_path / "trajectory.txt", TIMES, poses)
    cfg = resolve_config("cpu", None, [f"data.root={rec_dir}", "data.dataset=tum", f"data.width={W}",
                                       f"data.height={H}", "data.use_cache=false", "data.recording.block_s=0.1",
                                       "data.recording.test_share=0.34",
                                       f"data.recording.poses={tmp_path / 'trajectory.txt'}"])
    assert cfg.data.recording.max_diff_s is None  # the format's (0.02 s for TUM)
    train = cfg.data.open_store("train", progress=False)
    assert train.has_poses and 0 < len(train) < N
    assert all(np.abs(poses - p).max(axis=(1, 2)).min() < 1e-6 for p in train.poses())
