"""Synthetic recordings in the ScanNet-export and nerfstudio layouts, written here and read back through
photoloc.data.formats: every frame's pose (1e-6 m / 1e-4 deg), intrinsics and depth equal what was written;
bad input is a clear error or a counted skip; `photoloc import` gives a 7-Scenes-layout copy that reads the same."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image
from scipy.spatial.transform import Rotation

from photoloc.config import DataConfig
from photoloc.data.formats import open_dataset
from photoloc.errors import DataError

W, H = 64, 48


def _poses(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    p = np.tile(np.eye(4), (n, 1, 1))
    p[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    p[:, :3, 3] = rng.uniform(-2, 2, (n, 3))
    return p


def _depth_mm(i: int) -> np.ndarray:
    rng = np.random.default_rng(100 + i)
    d = rng.integers(800, 3000, (H, W)).astype(np.uint16)
    d[:5, :5] = 0  # a hole
    return d


def _image(i: int, w: int = W, h: int = H) -> np.ndarray:
    return np.random.default_rng(i).integers(0, 255, (h, w, 3), dtype=np.uint8)


def _check(store, poses, K, depths_m):
    got = store.poses()
    assert np.abs(got[:, :3, 3] - poses[:, :3, 3]).max() < 1e-6
    ang = Rotation.from_matrix(np.swapaxes(got[:, :3, :3], 1, 2) @ poses[:, :3, :3]).magnitude()
    assert np.degrees(ang).max() < 1e-4
    for i in range(len(store)):
        frame = store.frame(i)
        assert np.allclose(frame.K, K)
        assert np.allclose(frame.depth, depths_m[i], atol=1e-6)


def _scannet(folder, n=5, bad=(2,)):
    for sub in ("color", "depth", "pose", "intrinsic"):
        (folder / sub).mkdir(parents=True)
    K = np.array([[58.0, 0, 31.5, 0], [0, 57.0, 23.5, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.savetxt(folder / "intrinsic" / "intrinsic_depth.txt", K)
    poses = _poses(n)
    for i in range(n):
        Image.fromarray(_image(i, 80, 60)).save(folder / "color" / f"{i}.jpg", quality=95)
        Image.fromarray(_depth_mm(i)).save(folder / "depth" / f"{i}.png")
        p = np.full((4, 4), -np.inf) if i in bad else poses[i]
        np.savetxt(folder / "pose" / f"{i}.txt", p)
    keep = [i for i in range(n) if i not in bad]
    return poses[keep], K[:3, :3], [_depth_mm(i) / 1000.0 for i in keep]


def test_scannet_export(tmp_path):
    poses, K, depths = _scannet(tmp_path / "scene0000_00")
    store = open_dataset(DataConfig(root=str(tmp_path), dataset="scannet", width=W, height=H, use_cache=False),
                         "all", progress=False)
    assert len(store) == 4
    rec = store.recordings["scene0000_00"]
    assert rec.skipped["invalid pose (-inf / NaN)"] == 1
    assert [r.frame for r in store.records] == [0, 1, 2, 3] and store.records[2].timestamp == pytest.approx(3 / 30)
    _check(store, poses, K, depths)
    assert store.frame(0).image.shape == (H, W, 3)  # colour resized to the depth size


def test_scannet_bad_pose_named(tmp_path):
    _scannet(tmp_path / "s")
    np.savetxt(tmp_path / "s" / "pose" / "1.txt", 2 * np.eye(4))
    with pytest.raises(DataError, match="1.txt"):
        open_dataset(DataConfig(root=str(tmp_path / "s"), dataset="scannet", use_cache=False), "all",
                     progress=False)


def _nerfstudio(folder, n=4, distortion=None, extra=None, frame_extra=None):
    (folder / "images").mkdir(parents=True)
    (folder / "depth").mkdir()
    poses = _poses(n, seed=5)
    frames = []
    for i in range(n):
        Image.fromarray(_image(i)).save(folder / "images" / f"frame_{i:05d}.png")
        Image.fromarray(_depth_mm(i)).save(folder / "depth" / f"frame_{i:05d}.png")
        gl = poses[i] @ np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV -> OpenGL (the matrix is its own inverse)
        frames.append({"file_path": f"images/frame_{i:05d}.png", "depth_file_path": f"depth/frame_{i:05d}.png",
                       "transform_matrix": gl.tolist(), **(frame_extra or {})})
    data = {"fl_x": 60.0, "fl_y": 61.0, "cx": 32.0, "cy": 24.0, "w": W, "h": H, "camera_model": "OPENCV",
            "depth_unit_scale_factor": 0.001, "frames": frames, **(extra or {})}
    if distortion:
        data.update(distortion)
    (folder / "transforms.json").write_text(json.dumps(data))
    K = np.array([[60.0, 0, 32.0], [0, 61.0, 24.0], [0, 0, 1]])
    return poses, K, [_depth_mm(i) / 1000.0 for i in range(n)]


def test_nerfstudio_transforms(tmp_path):
    poses, K, depths = _nerfstudio(tmp_path / "cap")
    cfg = DataConfig(root=str(tmp_path / "cap"), dataset="nerfstudio", width=W, height=H, use_cache=False)
    store = open_dataset(cfg, "all", progress=False)
    _check(store, poses, K, depths)
    assert np.array_equal(store.frame(1).image, _image(1))


def test_nerfstudio_distortion_and_refusals(tmp_path):
    _nerfstudio(tmp_path / "d", distortion={"k1": 0.05, "k2": -0.01})
    store = open_dataset(DataConfig(root=str(tmp_path / "d"), dataset="nerfstudio", width=W, height=H,
                                    use_cache=False), "all", progress=False)
    assert store.recordings["d"].distortion == (0.05, -0.01, 0.0, 0.0, 0.0)
    assert not np.array_equal(store.frame(0).image, _image(0))  # undistorted
    _nerfstudio(tmp_path / "f", extra={"camera_model": "OPENCV_FISHEYE"})
    with pytest.raises(DataError, match="OPENCV_FISHEYE"):
        open_dataset(DataConfig(root=str(tmp_path / "f"), dataset="nerfstudio"), "all", progress=False)
    _nerfstudio(tmp_path / "n")
    data = json.loads((tmp_path / "n" / "transforms.json").read_text())
    del data["fl_x"]
    (tmp_path / "n" / "transforms.json").write_text(json.dumps(data))
    with pytest.raises(DataError, match=r"frames\[0\]: no intrinsics \['fl_x'\]"):
        open_dataset(DataConfig(root=str(tmp_path / "n"), dataset="nerfstudio"), "all", progress=False)
    _nerfstudio(tmp_path / "m", frame_extra={"transform_matrix": np.full((4, 4), np.nan).tolist()})
    with pytest.raises(DataError, match="no usable frame"):
        open_dataset(DataConfig(root=str(tmp_path / "m"), dataset="nerfstudio"), "all", progress=False)


def test_import_to_sevenscenes_layout(tmp_path):
    from photoloc.data.cache import FrameStore
    from photoloc.data.frames import FrameSettings
    from photoloc.data.inspect import import_recordings

    poses, K, depths = _nerfstudio(tmp_path / "cap", n=8)
    cfg = DataConfig(root=str(tmp_path / "cap"), dataset="nerfstudio", use_cache=False,
                     recording={"block_s": 8 / 30, "test_share": 0.25})
    out = import_recordings(cfg, tmp_path / "scenes" / "cap")
    train = FrameStore.open(tmp_path / "scenes", "cap", "train", FrameSettings(W, H), use_cache=False)
    test = FrameStore.open(tmp_path / "scenes", "cap", "test", FrameSettings(W, H), use_cache=False)
    assert (len(train), len(test)) == (6, 2)
    both = np.concatenate([train.poses(), test.poses()])
    assert np.abs(both - poses).max() < 1e-6
    assert np.allclose(train.frame(0).K, K) and np.allclose(test.frame(1).depth, depths[7], atol=1e-6)
    with pytest.raises(DataError, match="already exists"):
        import_recordings(cfg, out)
    (tmp_path / "mine").mkdir()
    with pytest.raises(DataError, match="not written by photoloc import"):
        import_recordings(cfg, tmp_path / "mine", overwrite=True)
