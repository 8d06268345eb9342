"""photoloc.data.sevenscenes on the real 7-Scenes sample and on broken copies of a few of its frames."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from photoloc.data.camera import SEVEN_SCENES_CALIBRATION, Calibration, Intrinsics, save_calibration
from photoloc.data.depth import depth_m_to_mm, depth_mm_to_m
from photoloc.data.frames import FrameSettings
from photoloc.data.images import read_color
from photoloc.data.sevenscenes import list_frames, load_frame, read_depth_mm, read_pose
from photoloc.errors import ConfigError, DataError
from photoloc.poses import (
    pose_from_position_quaternion,
    pose_to_position_quaternion,
    quaternion_from_rotation,
    rotation_from_quaternion,
)

pytestmark = pytest.mark.real_data
SCENE = "redkitchen"


def make_scene(sample_root: Path, dest: Path, train=((1, 4),), test=((2, 2),)) -> Path:
    """Copy the first n frames of some real sequences into dest/redkitchen (7-Scenes layout)."""
    scene = dest / SCENE
    for split, seqs in (("TrainSplit.txt", train), ("TestSplit.txt", test)):
        (scene).mkdir(parents=True, exist_ok=True)
        (scene / split).write_text("".join(f"sequence{s}\n" for s, _ in seqs))
        for seq, n in seqs:
            src, dst = sample_root / SCENE / f"seq-{seq:02d}", scene / f"seq-{seq:02d}"
            dst.mkdir()
            for i in range(n):
                for suffix in ("color.jpg", "depth.png", "pose.txt"):
                    shutil.copy(src / f"frame-{i:06d}.{suffix}", dst / f"frame-{i:06d}.{suffix}")
    return dest


@pytest.fixture
def tmp_scene(sample_root, tmp_path) -> Path:
    return make_scene(sample_root, tmp_path)


# --- listing ---------------------------------------------------------------------------------------------
def test_real_splits(sample_root):
    train = list_frames(sample_root, SCENE, "train")
    test = list_frames(sample_root, SCENE, "test")
    every = list_frames(sample_root, SCENE, "all")
    assert (len(train), len(test), len(every)) == (650, 200, 850)
    assert sorted({r.sequence for r in train}) == ["seq-01", "seq-03", "seq-04", "seq-06"]
    assert sorted({r.sequence for r in test}) == ["seq-02", "seq-05"]
    assert {r.name for r in every} == {r.name for r in train} | {r.name for r in test}
    first = train[0]
    assert (first.scene, first.sequence, first.frame) == (SCENE, "seq-01", 0)
    assert first.color_path.name == "frame-000000.color.jpg" and first.depth_path.is_file()
    # Ordered by sequence then frame number.
    keys = [(int(r.sequence[4:]), r.frame) for r in every]
    assert keys == sorted(keys)


def test_png_colour_and_split_format(tmp_scene):
    seq = tmp_scene / SCENE / "seq-01"
    Image.open(seq / "frame-000001.color.jpg").save(seq / "frame-000001.color.png")
    (seq / "frame-000001.color.jpg").unlink()
    (tmp_scene / SCENE / "TrainSplit.txt").write_text("\nsequence1\n\n")  # blank lines are fine
    records = list_frames(tmp_scene, SCENE, "train")
    assert [r.color_path.suffix for r in records] == [".jpg", ".png", ".jpg", ".jpg"]
    assert load_frame(records[1]).image.shape == (240, 320, 3)


# --- reading -----------------------------------------------------------------------------------------------
def test_read_real_frame(sample_root):
    record = list_frames(sample_root, SCENE, "train")[0]
    color = read_color(record.color_path)
    depth = read_depth_mm(record.depth_path)
    assert color.shape == (480, 640, 3) and color.dtype == np.uint8
    assert depth.shape == (480, 640) and depth.dtype == np.uint16
    valid = depth[depth > 0]
    assert 0.5 < valid.size / depth.size < 1.0 and 300 < np.median(valid) < 4000  # a kitchen, in mm
    pose = read_pose(record.pose_path)
    assert pose.dtype == np.float64 and pose.shape == (4, 4)


def test_pose_conventions_on_real_poses(sample_root):
    records = list_frames(sample_root, SCENE, "all")[::25]
    for record in records:
        pose = read_pose(record.pose_path)
        R = pose[:3, :3]
        assert np.abs(R.T @ R - np.eye(3)).max() < 1e-3 and np.linalg.det(R) == pytest.approx(1, abs=1e-3)
        position, q = pose_to_position_quaternion(pose)
        np.testing.assert_array_equal(position, pose[:3, 3])
        assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
        back = pose_from_position_quaternion(position, q)
        np.testing.assert_allclose(back, pose, atol=1e-3)  # KinectFusion R is orthonormal to ~4e-4
        # and exactly for an orthonormal rotation:
        R_exact = rotation_from_quaternion(q)
        np.testing.assert_allclose(rotation_from_quaternion(quaternion_from_rotation(R_exact)), R_exact, atol=1e-12)
    # Consecutive frames move ~7 mm (README): the poses are in metres.
    a, b = (read_pose(r.pose_path)[:3, 3] for r in list_frames(sample_root, SCENE, "train")[:2])
    assert 0.001 < np.linalg.norm(a - b) < 0.05


def test_quaternion_hemisphere_and_known_values():
    # 180 deg about z has w = 0; small rotations of both signs get w > 0 (canonical form).
    for angle in (-3.0, -0.1, 0.1, 3.0):
        c, s = np.cos(angle), np.sin(angle)
        q = quaternion_from_rotation(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]))
        assert q[0] >= 0
        np.testing.assert_allclose(abs(q[3]), abs(np.sin(angle / 2)), atol=1e-12)
    np.testing.assert_allclose(quaternion_from_rotation(np.eye(3)), [1, 0, 0, 0])
    with pytest.raises(DataError):
        rotation_from_quaternion([0, 0, 0, 0])


def test_load_frame_registered_default(sample_root):
    record = list_frames(sample_root, SCENE, "train")[0]
    frame = load_frame(record, SEVEN_SCENES_CALIBRATION, FrameSettings())
    assert frame.image.shape == (240, 320, 3) and frame.image.dtype == np.uint8
    assert frame.depth.shape == (240, 320) and frame.depth.dtype == np.float32
    np.testing.assert_allclose(frame.K, SEVEN_SCENES_CALIBRATION.color.scaled(320, 240).matrix())
    valid = frame.depth[frame.depth > 0]
    assert 0.5 < valid.size / frame.depth.size and 0.3 < valid.min() and valid.max() < 6.0
    np.testing.assert_array_equal(depth_mm_to_m(depth_m_to_mm(frame.depth)), frame.depth)  # whole mm
    # Colour pose = depth pose @ inv(depth_to_color): the colour camera sits |t_d2c| = 2.57 cm from the
    # depth camera, with a 0.6 deg rotation between them.
    depth_pose = read_pose(record.pose_path)
    offset = np.linalg.norm(frame.pose[:3, 3] - depth_pose[:3, 3])
    assert offset == pytest.approx(np.linalg.norm(SEVEN_SCENES_CALIBRATION.depth_to_color[:3, 3]), rel=1e-3)
    np.testing.assert_allclose(np.linalg.inv(depth_pose) @ frame.pose,
                               np.linalg.inv(SEVEN_SCENES_CALIBRATION.depth_to_color), atol=1e-9)
    np.testing.assert_allclose(frame.position, frame.pose[:3, 3])
    assert frame.quaternion[0] >= 0


def test_load_frame_unregistered_and_options(sample_root):
    record = list_frames(sample_root, SCENE, "train")[5]
    raw = load_frame(record, settings=FrameSettings(width=640, height=480, register_depth=False))
    np.testing.assert_array_equal(raw.pose, read_pose(record.pose_path))
    expected = read_depth_mm(record.depth_path).astype(np.float32) / 1000
    np.testing.assert_array_equal(raw.depth, expected)  # as stored
    np.testing.assert_array_equal(raw.image, read_color(record.color_path))
    capped = load_frame(record, settings=FrameSettings(max_depth_m=2.0))
    assert capped.depth.max() <= 2.0 and (capped.depth > 0).sum() > 1000
    full = load_frame(record)
    assert np.all((capped.depth == full.depth) | (capped.depth == 0))
    with pytest.raises(ConfigError):
        FrameSettings(width=0)
    with pytest.raises(ConfigError):
        FrameSettings(max_depth_m=-1.0)


def test_camera_json_overrides_calibration(tmp_scene):
    scene_dir = tmp_scene / SCENE
    record = list_frames(tmp_scene, SCENE, "train")[0]
    default = load_frame(record)
    cal = Calibration(Intrinsics(500.0, 510.0, 300.0, 250.0, 640, 480), SEVEN_SCENES_CALIBRATION.depth,
                      SEVEN_SCENES_CALIBRATION.depth_to_color)
    save_calibration(cal, scene_dir)
    custom = load_frame(record)
    np.testing.assert_allclose(custom.K, cal.color.scaled(320, 240).matrix())
    assert not np.array_equal(custom.depth, default.depth)  # re-projected with the new colour camera
    # depth_registered: depth and pose are taken as stored (no re-projection, no pose change).
    save_calibration(Calibration.registered(Intrinsics(525.0, 525.0, 320.0, 240.0, 640, 480)), scene_dir)
    reg = load_frame(record, settings=FrameSettings(640, 480))
    np.testing.assert_array_equal(reg.pose, read_pose(record.pose_path))
    np.testing.assert_array_equal(reg.depth, read_depth_mm(record.depth_path).astype(np.float32) / 1000)


# --- bad input: each a DataError naming the file -------------------------------------------------------
def _frame0(root: Path, seq: int = 1) -> dict[str, Path]:
    d = root / SCENE / f"seq-{seq:02d}"
    return {k: d / f"frame-000000.{k}" for k in ("color.jpg", "depth.png", "pose.txt")}


def _raises_naming(path: Path, fn, *args, match: str | None = None):
    with pytest.raises(DataError, match=match) as info:
        fn(*args)
    assert str(path) in str(info.value), str(info.value)
    return info.value


@pytest.mark.parametrize("kind", ["color.jpg", "depth.png", "pose.txt"])
def test_missing_file(tmp_scene, kind):
    path = _frame0(tmp_scene)[kind]
    path.unlink()
    expected = path.with_name("frame-000000.color.png") if kind == "color.jpg" else path
    _raises_naming(expected, list_frames, tmp_scene, SCENE, "train", match="missing")


def test_missing_file_after_listing(tmp_scene):
    record = list_frames(tmp_scene, SCENE, "train")[0]
    record.depth_path.unlink()
    _raises_naming(record.depth_path, load_frame, record, match="not found")


def test_corrupt_images(tmp_scene):
    paths = _frame0(tmp_scene)
    record = list_frames(tmp_scene, SCENE, "train")[0]
    data = paths["color.jpg"].read_bytes()
    paths["color.jpg"].write_bytes(data[: len(data) // 3])  # truncated JPEG
    _raises_naming(paths["color.jpg"], load_frame, record, match="corrupt")
    paths["color.jpg"].write_bytes(b"definitely not an image")
    _raises_naming(paths["color.jpg"], read_color, paths["color.jpg"], match="corrupt")
    paths["depth.png"].write_bytes(paths["depth.png"].read_bytes()[:500])
    _raises_naming(paths["depth.png"], read_depth_mm, paths["depth.png"], match="corrupt")


def test_depth_must_be_16_bit(tmp_scene):
    path = _frame0(tmp_scene)["depth.png"]
    Image.fromarray((read_depth_mm(path) // 20).astype(np.uint8)).save(path)
    _raises_naming(path, read_depth_mm, path, match="16-bit")


@pytest.mark.parametrize(
    "text, word",
    [
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", None),
        ("1.2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "not rigid"),
        ("1 0 0 nan\n0 1 0 0\n0 0 1 0\n0 0 0 1\n", "NaN"),
        ("1 0 0 0\n0 1 0 0\n0 0 -1 0\n0 0 0 1\n", "det"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n", "4x4"),
        ("1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n", "last row"),
        ("1 0 0 0\n0 1 zero 0\n0 0 1 0\n0 0 0 1\n", "cannot parse"),
        ("", "4x4"),
    ],
)
def test_bad_pose(tmp_scene, text, word):
    path = _frame0(tmp_scene)["pose.txt"]
    path.write_text(text)
    record = list_frames(tmp_scene, SCENE, "train")[0]
    if word is None:
        np.testing.assert_array_equal(load_frame(record).pose, np.linalg.inv(SEVEN_SCENES_CALIBRATION.depth_to_color))
    else:
        _raises_naming(path, load_frame, record, match=word)


def test_empty_split(tmp_scene):
    split = tmp_scene / SCENE / "TestSplit.txt"
    split.write_text("\n")
    _raises_naming(split, list_frames, tmp_scene, SCENE, "test", match="empty split")
    seq = tmp_scene / SCENE / "seq-02"
    split.write_text("sequence2\n")
    for f in seq.iterdir():
        f.unlink()
    _raises_naming(split, list_frames, tmp_scene, SCENE, "test", match="empty split")


def test_bad_split_and_layout(tmp_scene):
    split = tmp_scene / SCENE / "TrainSplit.txt"
    split.write_text("sequence1\nseq-3\n")
    _raises_naming(split, list_frames, tmp_scene, SCENE, "train", match="line 2")
    split.write_text("sequence9\n")
    _raises_naming(tmp_scene / SCENE / "seq-09", list_frames, tmp_scene, SCENE, "train", match="not found")
    split.unlink()
    _raises_naming(split, list_frames, tmp_scene, SCENE, "train", match="not found")
    _raises_naming(tmp_scene / "kitchen", list_frames, tmp_scene, "kitchen", "train", match="scene folder")
    with pytest.raises(ConfigError):
        list_frames(tmp_scene, SCENE, "val")


def test_size_mismatch(tmp_scene):
    paths = _frame0(tmp_scene)
    record = list_frames(tmp_scene, SCENE, "train")[0]
    color = Image.open(paths["color.jpg"])
    color.resize((320, 240)).save(paths["color.jpg"])
    _raises_naming(paths["color.jpg"], load_frame, record, match="320x240, expected 640x480")
    color.save(paths["color.jpg"])
    load_frame(record)
    depth = read_depth_mm(paths["depth.png"])
    Image.fromarray(depth[:, :600]).save(paths["depth.png"])
    _raises_naming(paths["depth.png"], load_frame, record, match="600x480")
    # A camera.json of another size than the images is a mismatch of the image, too.
    Image.fromarray(depth).save(paths["depth.png"])
    save_calibration(Calibration.registered(Intrinsics(500.0, 500.0, 400.0, 300.0, 800, 600)), tmp_scene / SCENE)
    _raises_naming(paths["color.jpg"], load_frame, record, match="expected 800x600")


def test_bad_camera_json_in_scene(tmp_scene):
    path = tmp_scene / SCENE / "camera.json"
    path.write_text(json.dumps({"color": {"fx": 1}}))
    record = list_frames(tmp_scene, SCENE, "train")[0]
    _raises_naming(path, load_frame, record, match="lacks")
