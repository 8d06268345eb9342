"""The fast paths of the frame cache build (issue 20's reading speed) give the values of the plain ones: OpenCV's PNG
decoding (images.fast_png) = Pillow's pixels, depth kept in uint16 units (depth.resize_depth_units + one mm table) =
the float-metre path, and depth_m_to_mm's edge values."""

from __future__ import annotations

import io

import cv2
import numpy as np
import pytest
from PIL import Image

from photoloc.data.depth import MAX_DEPTH_MM, depth_m_to_mm, resize_depth, resize_depth_units
from photoloc.data.frames import FrameSettings
from photoloc.data.images import decode_color, fast_png, read_color
from photoloc.data.recording import RecordingSettings, read_depth_units
from photoloc.data.sevenscenes import read_depth_mm
from photoloc.data.tum import TUM_CALIBRATIONS, open_tum
from photoloc.errors import DataError


def test_fast_png_pixels_are_pillows(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    depth = rng.integers(0, 65536, (37, 53), dtype=np.uint16)
    depth[:2, :3] = [[0, 1, 65535], [65534, 0, 5000]]
    for level in (0, 9):
        Image.fromarray(rgb).save(tmp_path / f"c{level}.png", compress_level=level)
        Image.fromarray(depth).save(tmp_path / f"d{level}.png", compress_level=level)
        got = fast_png(tmp_path / f"c{level}.png")
        assert got.dtype == np.uint8 and np.array_equal(got, rgb)
        assert np.array_equal(read_color(tmp_path / f"c{level}.png"), rgb)
        want = np.array(Image.open(tmp_path / f"d{level}.png"), dtype=np.uint16)
        assert np.array_equal(want, depth)
        for reader in (fast_png, read_depth_units, read_depth_mm):
            got = reader(tmp_path / f"d{level}.png")
            assert got.dtype == np.uint16 and np.array_equal(got, depth), reader
    # one PNG rule from disk and from bytes (images.png_pixels): any 8-bit colour-mode PNG (palette, alpha, a
    # transparency key) is decoded by OpenCV with Pillow's convert("RGB") pixels; everything else goes through
    # Pillow (None here), with Pillow's results and errors
    Image.fromarray(rgb).convert("P").save(tmp_path / "p.png")
    Image.fromarray(np.dstack([rgb, rgb[..., :1]])).save(tmp_path / "rgba.png")
    Image.fromarray(rgb).save(tmp_path / "trns.png", transparency=(1, 2, 3))
    Image.fromarray(rgb).save(tmp_path / "c.jpg")
    exif = Image.Exif()
    exif[0x0112] = 6
    Image.fromarray(rgb).save(tmp_path / "exif.png", exif=exif)
    for name in ("p.png", "rgba.png", "trns.png"):
        want = np.array(Image.open(tmp_path / name).convert("RGB"))
        assert np.array_equal(fast_png(tmp_path / name), want), name
        assert np.array_equal(decode_color((tmp_path / name).read_bytes()), want), name
    for name in ("c.jpg", "exif.png", "absent.png"):
        assert fast_png(tmp_path / name) is None, name
    assert np.array_equal(read_color(tmp_path / "trns.png"), rgb)
    assert np.array_equal(read_color(tmp_path / "rgba.png"), rgb)
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="PNG", compress_level=0)
    (tmp_path / "cut.png").write_bytes(buf.getvalue()[: len(buf.getvalue()) // 2])
    assert fast_png(tmp_path / "cut.png") is None
    with pytest.raises(DataError, match="cut.png"):
        read_color(tmp_path / "cut.png")
    with pytest.raises(DataError, match="16-bit"):
        read_color(tmp_path / "d0.png")  # a depth map is not a colour image, fast path or not


def test_depth_m_to_mm_edge_values():
    d = np.array([np.nan, np.inf, -np.inf, -0.3, 0.0, 0.0004, 0.0005, 0.0015, 1.2344, 65.5344, 65.5346, 70.0])
    assert depth_m_to_mm(d).tolist() == [0, 0, 0, 0, 0, 0, 0, 2, 1234, MAX_DEPTH_MM, 0, 0]
    assert depth_m_to_mm(d.astype(np.float32)).dtype == np.uint16


@pytest.mark.parametrize("size", [(320, 240), (213, 160), (17, 13), (700, 500)])
def test_resize_depth_units_commutes_with_the_unit(size):
    rng = np.random.default_rng(size[0])
    units = rng.integers(0, 65536, (480, 640), dtype=np.uint16)
    units[rng.random(units.shape) < 0.3] = 0
    units[rng.random(units.shape) < 0.01] = 1  # 0.2 mm at 1/5000: rounds to 0 mm after the minimum, as in metres
    units[rng.random(units.shape) < 0.01] = 65535  # a valid unit value, not a hole
    w, h = size
    for scale in (np.float32(1 / 5000), np.float32(1 / 1000)):
        metres = resize_depth(units.astype(np.float32) * scale, w, h)
        got = resize_depth_units(units, w, h)
        assert got.dtype == np.uint16 and got.shape == (h, w)
        assert np.array_equal(got.astype(np.float32) * scale, metres)
        assert np.array_equal(depth_m_to_mm(got.astype(np.float32) * scale), depth_m_to_mm(metres))


def _reference_frame(color_path, depth_path, size, max_depth_m):
    """The cache's values computed the plain way: Pillow decoding, float metres, OpenCV undistortion, PIL resize."""
    from photoloc.data.camera import Intrinsics

    (fx, fy, cx, cy), dist = TUM_CALIBRATIONS["fr1"]
    K = Intrinsics(fx, fy, cx, cy, 640, 480).matrix()
    mx, my = cv2.initUndistortRectifyMap(K, np.asarray(dist), None, K, (640, 480), cv2.CV_32FC1)
    image = cv2.remap(np.array(Image.open(color_path).convert("RGB")), mx, my, cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_CONSTANT)
    image = np.array(Image.fromarray(image).resize(size, Image.Resampling.BILINEAR))
    depth = np.array(Image.open(depth_path), dtype=np.uint16).astype(np.float32) * np.float32(1 / 5000)
    depth = resize_depth(cv2.remap(depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT), *size)
    depth[depth > max_depth_m] = 0.0
    return image, depth_m_to_mm(depth)


def test_cached_tum_frames_equal_the_plain_path(tmp_path):
    """A TUM recording with fr1's distortion and a depth limit: the cache holds exactly the plain path's values."""
    rng = np.random.default_rng(1)
    (tmp_path / "rgb").mkdir()
    (tmp_path / "depth").mkdir()
    rgb, dep = [], []
    for i in range(3):
        t = 100.0 + i / 30
        image = cv2.GaussianBlur(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8), (5, 5), 0)
        Image.fromarray(image).save(tmp_path / f"rgb/{t:.6f}.png", compress_level=1)
        depth = rng.integers(2000, 12000, (480, 640)).astype(np.uint16)  # 0.4-2.4 m
        depth[rng.random(depth.shape) < 0.2] = 0
        depth[0, :2] = [1, 2]  # sub-mm values
        Image.fromarray(depth).save(tmp_path / f"depth/{t:.6f}.png", compress_level=1)
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep.append(f"{t + 0.004:.6f} depth/{t:.6f}.png")
    (tmp_path / "rgb.txt").write_text("\n".join(rgb) + "\n")
    (tmp_path / "depth.txt").write_text("\n".join(dep) + "\n")
    (tmp_path / "groundtruth.txt").write_text("".join(f"{99.95 + 0.01 * k:.4f} {0.01 * k:.4f} 0 0 0 0 0 1\n"
                                                      for k in range(20)))
    for size in ((160, 120), (640, 480)):
        store = open_tum(tmp_path, "all", FrameSettings(*size, max_depth_m=1.5), RecordingSettings(calibration="fr1"),
                         cache_dir=tmp_path / "cache", progress=False)
        assert len(store) == 3
        for i in range(3):
            image, depth_mm = _reference_frame(tmp_path / rgb[i].split()[1], tmp_path / dep[i].split()[1], size, 1.5)
            assert np.array_equal(store.arrays["images"][i], image)
            assert np.array_equal(store.arrays["depth_mm"][i], depth_mm)
            assert depth_mm.max() <= 1500 and (depth_mm > 0).mean() > 0.3
