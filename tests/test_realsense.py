"""RealSense SDK bags (realsense-viewer / rs-record, photoloc.data.rosbag): found without settings, depth in its own
camera registered to colour, the depth unit and the streams' rates from the bag, frames without poses. A bag written
here in the SDK's layout (write_realsense_bag) has an analytic scene, so the registered depth is checked against a
ray cast in the colour camera; the real D435 example (librealsense unit-tests/resources/single_depth_color_640x480.bag)
is used where present ($PHOTOLOC_REALSENSE_BAG or /tmp/rs.bag)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from photoloc.config import DataConfig
from photoloc.data.formats import find, open_dataset
from photoloc.errors import DataError
from photoloc.testing import write_realsense_bag

W, H = 160, 120  # colour
WD, HD = 128, 96  # depth: a wider camera (fx 70 against 150), as a D4xx's depth against its colour
K_C = np.array([[150.0, 0, 80.3], [0, 151.0, 59.1], [0, 0, 1]])
K_D = np.array([[70.0, 0, 63.2], [0, 70.0, 48.4], [0, 0, 1]])
UNIT = 1e-4  # 0.1 mm per unit (a D405's), not the 1 mm default: the bag's option must be read


def _depth_to_color() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.01, -0.02, 0.015]).as_matrix()
    T[:3, 3] = [0.05, 0.002, -0.003]  # a 5 cm baseline: a plate at 1 m moves 7.5 colour pixels
    return T


def _cast(K: np.ndarray, w: int, h: int, origin: np.ndarray, R: np.ndarray) -> np.ndarray:
    """z (m, in the casting camera) of the scene seen from a camera at `origin` with rotation R (camera -> depth
    frame): a plate z = 1 m over |x| < 0.15, |y| < 0.1 before a wall at z = 2 m (the depth camera's frame)."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    d = rays @ R.T
    s_plate = (1.0 - origin[2]) / d[..., 2]
    p = origin + s_plate[..., None] * d
    on_plate = (np.abs(p[..., 0]) < 0.15) & (np.abs(p[..., 1]) < 0.1)
    s_wall = (2.0 - origin[2]) / d[..., 2]
    return np.where(on_plate, s_plate, s_wall)  # rays have z = 1 in the casting camera: s is its z


def _write(path: Path, n_color: int = 6, n_depth: int = 3, infrared: bool = True) -> Path:
    z_d = _cast(K_D, WD, HD, np.zeros(3), np.eye(3))
    units = np.round(z_d / UNIT).astype(np.uint16)
    y, x = np.mgrid[0:H, 0:W]
    images = [np.stack([(x * 3 + 7 * i) % 256, (y * 2) % 256, (x + y) % 256], -1).astype(np.uint8)
              for i in range(n_color)]
    color_t = 1000.0 + np.arange(n_color) / 30.0  # colour at 30 Hz, depth at 15 Hz, 5 ms apart: own clocks
    depth_t = 1000.005 + np.arange(n_depth) / 15.0
    return write_realsense_bag(path, images, color_t, K_C, [units] * n_depth, depth_t, K_D, _depth_to_color(),
                               depth_unit_m=UNIT, fps=(30, 15), infrared=infrared)


def _cfg(bag: Path, **recording) -> DataConfig:
    return DataConfig(root=str(bag), dataset="rosbag", width=W, height=H, use_cache=False, recording=recording)


def test_realsense_layout_found_registered_and_without_poses(tmp_path):
    bag = _write(tmp_path / "d435.bag")
    [rec] = find(_cfg(bag))  # no topic, no calibration, no pose setting: all from the bag
    assert not rec.has_poses and rec.summary["path_length_m"] is None
    assert rec.frames.color_topic == "/device_0/sensor_1/Color_0/image/data"  # not the Infrared_1 mono8 stream
    assert rec.frames.depth_topic == "/device_0/sensor_0/Depth_0/image/data"
    assert np.allclose(rec.intrinsics.matrix(), K_C) and (rec.intrinsics.width, rec.intrinsics.height) == (W, H)
    assert np.allclose(rec.calibration.depth.matrix(), K_D) and rec.calibration.depth.size == (WD, HD)
    assert np.allclose(rec.calibration.depth_to_color, _depth_to_color(), atol=1e-6)
    assert rec.depth_scale == pytest.approx(UNIT, rel=1e-6)
    # 6 colour frames at 30 Hz, 3 depth frames at 15 Hz: each depth frame pairs once (within 1/15 s), 3 are skipped
    assert len(rec.timestamps) == 3 and rec.skipped["without depth within 0.0666667 s"] == 3
    assert rec.summary["realsense"]["fps"] == {"color": 30.0, "depth": 15.0}
    with pytest.raises(DataError, match=r"d435 has no poses: build them .*--poses estimate"):
        open_dataset(_cfg(bag), "all", progress=False)
    store = open_dataset(_cfg(bag), "all", progress=False, require_poses=False)
    assert not store.has_poses
    # the registered depth against a ray cast of the same scene in the colour camera (X_color = T X_depth)
    T = _depth_to_color()
    want = _cast(K_C, W, H, -T[:3, :3].T @ T[:3, 3], T[:3, :3].T)
    got = store.frame(0).depth
    seen = got > 0
    assert seen.mean() > 0.85  # the wide depth camera's pixels leave no holes (register_depth_filled)
    err = np.abs(got - want)[seen]
    assert np.median(err) < 1e-3 and np.mean(err < 0.01) > 0.97  # 1 mm median; only the plate's edges differ
    inverse = _cast(K_C, W, H, T[:3, 3], T[:3, :3])  # the extrinsics read the other way round: the plate moves
    assert np.mean(np.abs(got - inverse)[seen] < 0.01) < 0.93


def test_realsense_settings_override_and_bad_bags(tmp_path):
    bag = _write(tmp_path / "d435.bag", infrared=False)
    [rec] = find(_cfg(bag, max_diff_s=0.006, calibration="151 152 80 60"))  # the settings win over the bag's
    assert len(rec.timestamps) == 3 and rec.intrinsics.fx == 151 and rec.calibration.color.fx == 151
    with pytest.raises(DataError, match="has a depth message .* within 0.004 s"):  # depth is 5 ms from colour
        find(_cfg(bag, max_diff_s=0.004))
    z = np.ones((HD, WD), np.uint16)
    damaged = write_realsense_bag(tmp_path / "no-tf.bag", [np.zeros((H, W, 3), np.uint8)], np.array([1.0]), K_C,
                                  [z], np.array([1.0]), K_D, np.eye(4), extrinsics=False)
    with pytest.raises(DataError, match=r"no-tf.bag: RealSense bag: 0 extrinsics topics .*Color_0/tf/N"):
        find(_cfg(damaged))


def test_real_d435_bag_if_present(tmp_path, capsys):
    """The librealsense example bag (640x480, one colour frame 0.10 s from a depth frame, 6 Hz, D435): read without
    settings, depth registered (edges of the registered depth on the colour image's edges, nearer than with the
    extrinsics inverted or left out), `photoloc info` describes it, `map build` without --poses estimate refuses."""
    path = Path(os.environ.get("PHOTOLOC_REALSENSE_BAG", "/tmp/rs.bag"))
    if not path.is_file():
        pytest.skip(f"no RealSense example bag at {path} (set $PHOTOLOC_REALSENSE_BAG: librealsense "
                    "unit-tests/resources/single_depth_color_640x480.bag)")
    import cv2

    from photoloc.cli import main
    from photoloc.data.camera import Calibration
    from photoloc.data.depth import register_depth_filled

    cfg = DataConfig(root=str(path), dataset="rosbag", use_cache=False)
    store = open_dataset(cfg, "all", progress=False, native=True, require_poses=False)
    rec = next(iter(store.recordings.values()))
    assert rec.intrinsics.size == (640, 480) and rec.calibration.depth.fx == pytest.approx(390.43, abs=0.01)
    assert rec.depth_scale == pytest.approx(1e-3, rel=1e-6) and len(rec.timestamps) == 1
    frame = store.frame(0)
    assert (frame.depth > 0).mean() > 0.9 and 1.0 < np.median(frame.depth[frame.depth > 0]) < 2.0
    gray = cv2.GaussianBlur(cv2.cvtColor(frame.image, cv2.COLOR_RGB2GRAY), (5, 5), 0)
    far = cv2.distanceTransform((cv2.Canny(gray, 40, 100) == 0).astype(np.uint8), cv2.DIST_L2, 3)
    raw = rec.frames.depth_units(0).astype(np.float32) * np.float32(rec.depth_scale)

    def edge_distance(T: np.ndarray) -> float:
        d = register_depth_filled(raw, Calibration(rec.calibration.color, rec.calibration.depth, T))
        edges = (cv2.Canny((np.clip(d / 3, 0, 1) * 255).astype(np.uint8), 20, 60) > 0) & (d > 0)
        return float(np.median(far[edges]))

    T = rec.calibration.depth_to_color
    flipped = T.copy()
    flipped[:3, :3] = T[:3, :3].T
    assert edge_distance(T) < 0.8 * min(edge_distance(np.eye(4)), edge_distance(np.linalg.inv(T)),
                                        edge_distance(flipped))
    assert main(["info", "--data", str(path), "--dataset", "rosbag"]) == 0
    out = capsys.readouterr().out
    assert "no poses" in out and "RealSense" in out
    assert main(["map", "build", "--data", str(path), "--dataset", "rosbag", "--out", str(tmp_path / "map")]) == 2
    assert "--poses estimate" in capsys.readouterr().err
