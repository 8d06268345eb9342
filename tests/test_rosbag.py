"""ROS 1 and ROS 2 bags written here with `rosbags` (photoloc.data.rosbag.write_bag) and read back through
`--dataset rosbag`: every frame's pose (1e-6 m / 1e-4 deg), intrinsics and depth equal what was written, for
Image and CompressedImage colour, 16UC1 / 32FC1 / compressedDepth depth, PoseStamped, Odometry, a /tf chain and
a TUM file beside the bag; bad input is a DataError naming the bag (or a counted skip); the cache is keyed by
the bag and the topics."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from photoloc.config import DataConfig
from photoloc.data.formats import open_dataset
from photoloc.data.rosbag import decode_color
from photoloc.data.tum import write_trajectory
from photoloc.errors import ConfigError, DataError
from photoloc.geometry import rotation_error_deg, translation_error
from photoloc.poses import quaternion_from_rotation
from photoloc.testing import write_bag

W, H, N = 160, 120, 8
K = np.array([[150.0, 0, 79.5], [0, 152.0, 59.5], [0, 0, 1]])
STAMPS = 1.7e9 + np.arange(N) / 30.0


def _scene(seed: int = 0):
    """N smooth colour images (JPEG-friendly), depths in whole mm with a hole, random camera-to-world poses."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:H, 0:W]
    images = [np.stack([(x * 1.5 + 9 * i) % 256, (y * 2 + 5 * i) % 256, (x + y + 17 * i) % 256], -1).astype(np.uint8)
              for i in range(N)]
    depths = []
    for _ in range(N):
        d = rng.integers(800, 3000, (H, W)) / 1000.0
        d[:6, :6] = 0.0
        depths.append(d)
    poses = np.tile(np.eye(4), (N, 1, 1))
    poses[:, :3, :3] = Rotation.random(N, random_state=seed).as_matrix()
    poses[:, :3, 3] = rng.uniform(-2, 2, (N, 3))
    return images, depths, poses


def _open(bag, tmp_path=None, **recording):
    cfg = DataConfig(root=str(bag), dataset="rosbag", width=W, height=H, use_cache=tmp_path is not None,
                     cache_dir=str(tmp_path / "cache") if tmp_path is not None else None, recording=recording)
    return open_dataset(cfg, "all", progress=False)


def _check(store, poses, depths, images=None, atol_image=0):
    """Every frame as written: pose within 1e-6 m / 1e-4 deg (photoloc.geometry's errors), K, depth, colour."""
    assert len(store) == len(poses)
    want_q = torch.as_tensor(quaternion_from_rotation(poses[:, :3, :3]).reshape(-1, 4))
    assert translation_error(torch.as_tensor(store.positions()), torch.as_tensor(poses[:, :3, 3])).max() < 1e-6
    assert rotation_error_deg(torch.as_tensor(store.quaternions()), want_q).max() < 1e-4
    for i, frame in enumerate(store.frame(i) for i in range(len(store))):
        assert np.allclose(frame.K, K) and np.allclose(frame.depth, depths[i], atol=1e-6)
        if images is not None:
            assert np.abs(frame.image.astype(int) - images[i]).mean() <= atol_image


def test_ros1_image_16uc1_posestamped_cached(tmp_path):
    images, depths, poses = _scene()
    bag = write_bag(tmp_path / "rec.bag", images, depths, poses, K, STAMPS)
    store = _open(bag, tmp_path)
    assert store.cache_path is not None
    _check(store, poses, depths, images)
    rec = store.recordings["rec"]
    assert rec.format == "rosbag" and np.allclose(rec.timestamps, STAMPS) and rec.distortion is None
    assert sum(rec.skipped.values()) == 0
    again = _open(bag, tmp_path)  # the same bag and topics: the same cache entry
    assert again.cache_path == store.cache_path
    uncached = _open(bag)
    for i in (5, 1, 7, 0):  # backwards: the cursor restarts at the message's time
        assert np.array_equal(uncached.frame(i).image, images[i])
    assert np.array_equal(pickle.loads(pickle.dumps(uncached)).frame(3).image, images[3])


def test_ros2_sqlite_bgr8_32fc1_odometry(tmp_path):
    images, depths, poses = _scene(1)
    bag = write_bag(tmp_path / "rec2", images, depths, poses, K, STAMPS, ros2=True, color="bgr8", depth="32FC1",
                    poses_as="odometry")
    store = _open(bag)
    _check(store, poses, depths, images)
    assert store.recordings["rec2"].depth_scale == 1.0


def test_ros2_mcap_jpeg_compressed_depth_tf_chain(tmp_path):
    images, depths, poses = _scene(2)
    base_T_camera = np.eye(4)
    base_T_camera[:3, :3] = Rotation.from_euler("xyz", [-90, 0, -90], degrees=True).as_matrix()  # optical frame
    base_T_camera[:3, 3] = [0.1, -0.02, 0.3]
    bag = write_bag(tmp_path / "mc", images, depths, poses, K, STAMPS, ros2=True, storage="mcap", color="jpeg",
                    depth="png", poses_as="tf", base_T_camera=base_T_camera)
    store = _open(bag, tf_parent="map")  # tf_child: the images' frame_id, two edges away (base_link, static)
    _check(store, poses, depths, images, atol_image=3)
    assert store.recordings["mc"].skipped == {"colour messages with a repeated stamp": 0,
                                              "without depth within 0.02 s": 0, "without ground truth within 0.02 s": 0}
    with pytest.raises(DataError, match=r"/tf has no frame 'odom'.*\['base_link', 'camera_color_optical_frame', 'map'"):
        _open(bag, tf_parent="odom")


def test_tum_file_beside_the_bag_and_plumb_bob(tmp_path):
    images, depths, poses = _scene(3)
    dist = (0.05, -0.01, 0.001, 0.0, 0.0)
    bag = write_bag(tmp_path / "fr1.bag", images, depths, poses, K, STAMPS, color="rgba8", poses_as=None,
                    distortion=dist)
    with pytest.raises(DataError, match="no poses"):
        _open(bag)
    # as TUM distributes its bags; samples 1 ms either side of each stamp (the file's 6 decimals are not the
    # header stamp's nanoseconds), so each frame's pose is interpolated between two equal samples
    around = np.concatenate([STAMPS - 1e-3, STAMPS + 1e-3]).reshape(2, -1).T.reshape(-1)
    write_trajectory(tmp_path / "fr1-groundtruth.txt", around, np.repeat(poses, 2, axis=0))
    store = _open(bag, check_depth=False)
    rec = store.recordings["fr1"]
    assert rec.distortion == dist and rec.pose_path == tmp_path / "fr1-groundtruth.txt"
    assert np.abs(store.poses() - poses).max() < 1e-6
    assert not np.array_equal(store.frame(0).image, images[0])  # undistorted
    store = _open(bag, pose_file=str(tmp_path / "fr1-groundtruth.txt"), calibration="150 152 79.5 59.5")
    assert np.abs(store.poses() - poses).max() < 1e-6  # an absolute pose_file; the calibration given, not CameraInfo's
    assert store.recordings["fr1"].distortion is None and np.array_equal(store.frame(0).image, images[0])
    write_trajectory(tmp_path / "late.txt", around + 100, np.repeat(poses, 2, axis=0))
    with pytest.raises(DataError, match=r"fr1.bag: no pose from .*late.txt within 0.02 s of any of the 8 colour"):
        _open(bag, pose_file="late.txt")


def test_topics_chosen_found_and_the_cache_key(tmp_path):
    images, depths, poses = _scene(4)
    bag = write_bag(tmp_path / "two.bag", images, depths, poses, K, STAMPS, extra_mono=True)
    with pytest.raises(ConfigError, match=r"several colour image topics \['/camera/color/image_mono', "
                                          r"'/camera/color/image_raw'\].*color_topic"):
        _open(bag)
    rgb = _open(bag, tmp_path, color_topic="/camera/color/image_raw")
    mono = _open(bag, tmp_path, color_topic="/camera/color/image_mono", info_topic="/camera/color/camera_info")
    assert rgb.cache_path != mono.cache_path and rgb.cache_path.exists()
    assert np.array_equal(rgb.frame(2).image, images[2])
    grey = mono.frame(2).image
    assert np.array_equal(grey[..., 0], grey[..., 2]) and not np.array_equal(grey, images[2])
    with pytest.raises(DataError, match=r"two.bag: no depth image topic '/nope' .*its topics: .*/camera/depth/"
                                        r"image_raw \(sensor_msgs/msg/Image, 8 messages\)"):
        _open(bag, color_topic="/camera/color/image_raw", depth_topic="/nope")
    # another bag at the same path: not the stale entry
    bag.unlink()
    images2, _, _ = _scene(5)
    write_bag(bag, images2, depths, poses, K, STAMPS)
    fresh = _open(bag, tmp_path, color_topic="/camera/color/image_raw")
    assert fresh.cache_path != rgb.cache_path and np.array_equal(fresh.frame(2).image, images2[2])


def test_bad_input(tmp_path):
    images, depths, poses = _scene(6)
    with pytest.raises(DataError, match="absent.bag: bag not found"):
        _open(tmp_path / "absent.bag")
    (tmp_path / "junk.bag").write_bytes(b"not a bag at all")
    with pytest.raises(DataError, match="junk.bag: cannot read the bag"):
        _open(tmp_path / "junk.bag")
    bag = write_bag(tmp_path / "nocolour.bag", images, depths, poses, K, STAMPS, color=None)
    with pytest.raises(DataError, match="nocolour.bag: no colour image topic found; its topics: .*/camera/pose"):
        _open(bag)
    bag = write_bag(tmp_path / "rvl.bag", images, depths, poses, K, STAMPS, depth="16UC1; compressedDepth rvl")
    with pytest.raises(DataError, match="rvl.bag /camera/depth/image_raw/compressedDepth message 0: compressed "
                                        "depth of format '16UC1; compressedDepth rvl' is not supported"):
        _open(bag)
    nan = poses.copy()
    nan[2] = np.nan
    bag = write_bag(tmp_path / "nan.bag", images, depths, nan, K, STAMPS)
    store = _open(bag)
    assert len(store) == N - 1 and store.recordings["nan"].skipped["without ground truth within 0.02 s"] == 1
    assert store.recordings["nan"].skipped["pose samples dropped (NaN or not a unit quaternion)"] == 1
    _check(store, np.delete(poses, 2, axis=0), depths[:2] + depths[3:])
    bag = write_bag(tmp_path / "allnan.bag", images, depths, np.full_like(poses, np.nan), K, STAMPS)
    with pytest.raises(DataError, match=r"allnan.bag: topic /camera/pose: no valid pose \(8 with NaN"):
        _open(bag)
    bag = write_bag(tmp_path / "unit.bag", images, depths, poses, K, STAMPS)
    with pytest.raises(DataError, match=r"unit.bag: median depth 1\d\d\d.* m .*the depth unit is likely wrong"):
        _open(bag, depth_factor=1.0)  # millimetres read as metres


def test_decode_color_encodings():
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)

    class Msg:
        height, width, is_bigendian = 2, 3, 0

    for enc, pix in (("rgb8", rgb), ("bgr8", rgb[..., ::-1]), ("bgra8", np.dstack([rgb[..., ::-1], rgb[..., :1]]))):
        m = Msg()
        m.encoding, m.step = enc, 3 * pix.shape[2] + 2  # rows padded by 2 bytes
        m.data = np.pad(pix.reshape(2, -1), ((0, 0), (0, 2))).reshape(-1)
        assert np.array_equal(decode_color(m, "x"), rgb)
    m.encoding = "bayer_rggb8"
    with pytest.raises(DataError, match="colour encoding 'bayer_rggb8' is not supported"):
        decode_color(m, "x")


def test_cli_info_and_import(tmp_path, capsys):
    from photoloc.cli import main
    from photoloc.data.cache import FrameStore
    from photoloc.data.frames import FrameSettings

    images, depths, poses = _scene(7)
    bag = write_bag(tmp_path / "cli", images, depths, poses, K, STAMPS, ros2=True)
    assert main(["info", "--data", str(bag), "--dataset", "rosbag"]) == 0
    out = capsys.readouterr().out
    assert "cli: 8 frames kept" in out and "intrinsics 160x120 fx 150 fy 152" in out and "unit check: ok" in out
    assert "pairs at gap 1: 7 kept, 0 skipped" in out
    split = ["data.recording.block_s=0.2667", "data.recording.test_share=0.25"]
    assert main(["import", "rosbag", str(bag), str(tmp_path / "scenes" / "cli"), *split]) == 0
    train = FrameStore.open(tmp_path / "scenes", "cli", "train", FrameSettings(W, H), use_cache=False)
    test = FrameStore.open(tmp_path / "scenes", "cli", "test", FrameSettings(W, H), use_cache=False)
    assert np.abs(np.concatenate([train.poses(), test.poses()]) - poses).max() < 1e-6
    assert main(["info", "--data", str(bag), "--dataset", "rosbag", "data.recording.pose_topic=/x"]) == 2
    assert "no pose topic '/x'" in capsys.readouterr().err


def test_real_tum_frames_as_a_bag(tmp_path, tum_sample):
    """The real TUM sample's first 12 frames written as a ROS 1 bag read back as the TUM reader gives them."""
    from photoloc.data.frames import FrameSettings
    from photoloc.data.recording import RecordingSettings
    from photoloc.data.tum import open_tum

    full = open_tum(tum_sample, "all", FrameSettings(640, 480), RecordingSettings(calibration="ros"),
                    use_cache=False, progress=False)
    frames = [full.frame(i) for i in range(12)]
    stamps = np.array([full.records[i].timestamp for i in range(12)])
    bag = write_bag(tmp_path / "fr1_rpy.bag", [f.image for f in frames], [f.depth for f in frames],
                    np.stack([f.pose for f in frames]), frames[0].K, stamps, color="bgr8")
    small = open_tum(tum_sample, "all", FrameSettings(W, H), RecordingSettings(calibration="ros"), use_cache=False,
                     progress=False)
    store = _open(bag)
    assert len(store) == 12 and np.allclose(store.recordings["fr1_rpy"].timestamps, stamps)
    assert np.abs(store.poses() - small.poses()[:12]).max() < 1e-9
    for i in range(12):
        a, b = store.frame(i), small.frame(i)
        assert np.array_equal(a.image, b.image) and np.array_equal(a.depth, b.depth) and np.allclose(a.K, b.K)
