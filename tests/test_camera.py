"""photoloc.data.camera: intrinsics scaling, calibration, camera.json schema and its errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from photoloc.data.camera import (
    SEVEN_SCENES_CALIBRATION,
    Calibration,
    Intrinsics,
    load_calibration,
    read_calibration_json,
    save_calibration,
    validate_rigid,
)
from photoloc.errors import DataError


def test_matrix():
    K = Intrinsics(500.0, 510.0, 320.0, 240.0, 640, 480).matrix()
    assert K.dtype == np.float64
    np.testing.assert_array_equal(K, [[500, 0, 320], [0, 510, 240], [0, 0, 1]])


def test_scaled_follows_pixel_centre_convention():
    intr = Intrinsics(525.0, 525.0, 320.0, 240.0, 640, 480)
    half = intr.scaled(320, 240)
    assert (half.fx, half.fy, half.cx, half.cy) == (262.5, 262.5, 159.75, 119.75)
    # A 3D point projects to the same place in the resized image: u' = (u + 0.5) s - 0.5.
    X = np.array([0.3, -0.2, 1.7])
    for w, h in [(320, 240), (160, 120), (1280, 960), (224, 200)]:
        sx, sy = w / 640, h / 480
        p = intr.matrix() @ X
        q = intr.scaled(w, h).matrix() @ X
        u, v = p[:2] / p[2]
        np.testing.assert_allclose(q[:2] / q[2], [(u + 0.5) * sx - 0.5, (v + 0.5) * sy - 0.5], atol=1e-9)
    # Scaling back returns the original.
    back = half.scaled(640, 480)
    np.testing.assert_allclose(back.matrix(), intr.matrix(), atol=1e-12)


@pytest.mark.parametrize("kwargs", [dict(fx=-1.0), dict(width=0), dict(cx=float("nan")), dict(height=2.5)])
def test_intrinsics_reject_bad_values(kwargs):
    base = dict(fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480)
    base.update(kwargs)
    with pytest.raises(DataError):
        Intrinsics(**base)


def test_seven_scenes_calibration_from_readme():
    cal = SEVEN_SCENES_CALIBRATION
    assert cal.color.fx == 525.0 and cal.depth.fx == 585.0
    assert (cal.color.cx, cal.color.cy, cal.depth.cx, cal.depth.cy) == (320.0, 240.0, 320.0, 240.0)
    assert not cal.depth_registered
    T = cal.depth_to_color
    assert T.shape == (4, 4) and T.dtype == np.float64 and not T.flags.writeable
    assert T[0, 3] == pytest.approx(-0.025558943178152542)
    validate_rigid(T)


def test_validate_rigid_rejects():
    good = np.eye(4)
    validate_rigid(good)
    bad = {
        "not rigid": np.diag([1.1, 1.0, 1.0, 1.0]),
        "NaN": np.where(np.eye(4) == 1, np.nan, 0.0),
        "last row": np.vstack([np.eye(4)[:3], [0, 0, 1, 1]]),
        "not a rotation": np.diag([-1.0, 1.0, 1.0, 1.0]),
        "4x4": np.eye(3),
    }
    for word, matrix in bad.items():
        with pytest.raises(DataError, match=word):
            validate_rigid(matrix, "pose")


def test_save_load_round_trip(tmp_path):
    path = save_calibration(SEVEN_SCENES_CALIBRATION, tmp_path)
    assert path == tmp_path / "camera.json"
    loaded = load_calibration(tmp_path)
    assert loaded == SEVEN_SCENES_CALIBRATION
    np.testing.assert_array_equal(loaded.depth_to_color, SEVEN_SCENES_CALIBRATION.depth_to_color)
    assert not list(tmp_path.glob("*.tmp"))  # the temporary file was renamed away


def test_registered_calibration_defaults(tmp_path):
    color = Intrinsics(400.0, 400.0, 159.5, 119.5, 320, 240)
    (tmp_path / "camera.json").write_text(json.dumps({"color": color.to_dict(), "depth_registered": True}))
    cal = load_calibration(tmp_path)
    assert cal.depth_registered and cal.depth == color
    np.testing.assert_array_equal(cal.depth_to_color, np.eye(4))
    assert cal == Calibration.registered(color)
    save_calibration(cal, tmp_path / "other.json")
    assert read_calibration_json(tmp_path / "other.json") == cal


def test_missing_camera_json_falls_back_to_seven_scenes(tmp_path):
    assert load_calibration(tmp_path) is SEVEN_SCENES_CALIBRATION


_GOOD = SEVEN_SCENES_CALIBRATION.to_dict()


@pytest.mark.parametrize(
    "content, word",
    [
        ("{not json", "not valid JSON"),
        ("[1, 2]", "JSON object"),
        (json.dumps({**_GOOD, "colour": {}}), "unknown keys"),
        (json.dumps({k: v for k, v in _GOOD.items() if k != "depth_to_color"}), "depth_to_color"),
        (json.dumps({**_GOOD, "color": {**_GOOD["color"], "fx": "525"}}), "fx"),
        (json.dumps({**_GOOD, "color": {k: v for k, v in _GOOD["color"].items() if k != "cy"}}), "lacks cy"),
        (json.dumps({**_GOOD, "depth_to_color": np.diag([2.0, 1, 1, 1]).tolist()}), "not rigid"),
        (json.dumps({**_GOOD, "depth_to_color": [[1, 0, 0], [0, 1, 0]]}), "4x4"),
        (json.dumps({**_GOOD, "depth_registered": True}), "depth_registered is true"),
        (json.dumps({**_GOOD, "depth_registered": "yes"}), "true or false"),
        (json.dumps({**_GOOD, "version": 2}), "version"),
    ],
)
def test_bad_camera_json_names_file(tmp_path, content, word):
    path = tmp_path / "camera.json"
    path.write_text(content)
    with pytest.raises(DataError, match=word) as info:
        load_calibration(tmp_path)
    assert str(path) in str(info.value)
    assert info.value.path == path
