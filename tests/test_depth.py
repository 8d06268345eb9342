"""photoloc.data.depth: registration, resizing, sparsification, point-cloud projection, mm conversion."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage
from skimage.color import rgb2gray
from skimage.feature import canny

from photoloc.data.camera import SEVEN_SCENES_CALIBRATION, Calibration, Intrinsics
from photoloc.data.depth import (
    depth_m_to_mm,
    depth_mm_to_m,
    project_points_to_depth,
    register_depth,
    resize_depth,
    sparsify_depth,
    zbuffer,
)
from photoloc.data.images import read_color
from photoloc.data.sevenscenes import list_frames, read_depth_mm
from photoloc.errors import ConfigError, DataError

SMALL = Intrinsics(100.0, 100.0, 49.5, 39.5, 100, 80)


def _translation(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


def _backproject(depth: np.ndarray, intr: Intrinsics) -> np.ndarray:
    v, u = np.nonzero(depth > 0)
    z = depth[v, u].astype(np.float64)
    return np.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], axis=1)


# --- registration -----------------------------------------------------------------------------------------
def test_register_identity_is_exact():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 4.0, (80, 100)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = 0
    cal = Calibration(SMALL, SMALL, np.eye(4))
    np.testing.assert_array_equal(register_depth(depth, cal), depth)


def test_register_focal_change_and_shift():
    # A fronto-parallel plane at 2 m; the colour camera has a shorter focal length and sits 0.1 m to the
    # right of the depth camera (X_color = X_depth - (0.1, 0, 0)).
    depth_intr = Intrinsics(120.0, 120.0, 49.5, 39.5, 100, 80)
    cal = Calibration(SMALL, depth_intr, _translation(x=-0.1))
    out = register_depth(np.full((80, 100), 2.0, np.float32), cal)
    # The plane stays at z = 2 m (pure x translation).
    assert set(np.unique(out)) <= {0.0, 2.0}
    # Depth pixel column u lands at colour column (u - 49.5) * 100/120 + 49.5 - 100 * 0.1 / 2.
    u_left = (0 - 49.5) * 100 / 120 + 49.5 - 5.0
    u_right = (99 - 49.5) * 100 / 120 + 49.5 - 5.0
    cols = np.flatnonzero(out[40] > 0)
    assert cols.min() == int(np.floor(u_left + 0.5)) and cols.max() == int(np.floor(u_right + 0.5))
    # The depth camera's narrower view leaves the colour border empty, but no holes inside.
    assert np.all(out[40, cols.min(): cols.max() + 1] == 2.0)


def test_register_zbuffer_nearest_wins():
    # Background at 3 m, a foreground square at 1 m; moving the camera sideways makes the square cover
    # background pixels in the colour image: those must get 1 m, not 3 m.
    depth = np.full((80, 100), 3.0, np.float32)
    depth[30:50, 40:60] = 1.0
    cal = Calibration(SMALL, SMALL, _translation(x=0.1))
    out = register_depth(depth, cal)
    # Foreground shift = f * 0.1 / 1 = 10 px, background shift = 100 * 0.1 / 3 = 3.3 px.
    assert np.all(out[35:45, 50:70] == 1.0)
    assert out[40, 49] == 0.0  # disoccluded: nothing seen there by the depth camera
    assert out[40, 80] == 3.0
    # Reversing the insertion order cannot change a z-buffer.
    u = np.array([10.2, 10.4, 10.0])
    z = np.array([5.0, 2.0, 7.0])
    for order in ([0, 1, 2], [2, 1, 0], [1, 0, 2]):
        img = zbuffer(u[order], np.full(3, 3.0), z[order], 20, 10)
        assert img[3, 10] == 2.0 and np.count_nonzero(img) == 1


def test_register_matches_point_projection():
    # Registration = back-project with the depth camera, then render the point cloud in the colour camera.
    rng = np.random.default_rng(1)
    depth = ndimage.zoom(rng.uniform(1.0, 3.0, (8, 10)), 10, order=0).astype(np.float32)
    cal = SEVEN_SCENES_CALIBRATION
    cal = Calibration(SMALL, Intrinsics(110.0, 112.0, 50.0, 40.0, 100, 80), cal.depth_to_color)
    pts_depth = _backproject(depth, cal.depth)
    pose_color_in_depth = np.linalg.inv(cal.depth_to_color)
    ref = project_points_to_depth(pts_depth, pose_color_in_depth, cal.color.matrix(), 100, 80)
    out = register_depth(depth, cal)
    agree = np.isclose(out, ref, atol=1e-4)
    assert agree.mean() > 0.995  # float32 vs float64 may round a pixel-boundary point differently


def test_register_rejects_wrong_size():
    with pytest.raises(DataError, match="depth camera is 640x480"):
        register_depth(np.ones((240, 320), np.float32), SEVEN_SCENES_CALIBRATION)


def _depth_edges(depth: np.ndarray, rel: float = 0.1) -> np.ndarray:
    """Occluding contours: the nearer pixel of each 4-neighbour pair whose depths differ by > rel."""
    edges = np.zeros(depth.shape, bool)
    valid = depth > 0
    for axis in (0, 1):
        nxt = np.roll(depth, -1, axis=axis)
        both = valid & np.roll(valid, -1, axis=axis)
        jump = both & (np.abs(depth - nxt) > rel * np.minimum(depth, nxt))
        edges |= jump & (depth < nxt)
        edges |= np.roll(jump & (depth >= nxt), 1, axis=axis)
    edges[0, :] = edges[-1, :] = edges[:, 0] = edges[:, -1] = False
    return edges


def _edge_distance(depth: np.ndarray, image: np.ndarray) -> float:
    """Mean distance (px, capped at 20) from depth-discontinuity pixels to the nearest colour edge."""
    color_edges = canny(rgb2gray(image), sigma=2.0)
    dist = ndimage.distance_transform_edt(~color_edges)
    return float(np.minimum(dist[_depth_edges(depth)], 20.0).mean())


@pytest.mark.real_data
def test_registration_aligns_depth_edges_with_colour_edges(sample_root):
    """On real frames, registered depth edges lie clearly closer to colour edges than raw ones, and the
    inverse transform (a wrong convention) is worse than the right one."""
    records = list_frames(sample_root, "redkitchen", "all")
    cal = SEVEN_SCENES_CALIBRATION
    inverse = Calibration(cal.color, cal.depth, np.linalg.inv(cal.depth_to_color))
    raw, registered, wrong = [], [], []
    for record in records[::120]:
        image = read_color(record.color_path)
        depth = depth_mm_to_m(read_depth_mm(record.depth_path))
        raw.append(_edge_distance(depth, image))
        registered.append(_edge_distance(register_depth(depth, cal), image))
        wrong.append(_edge_distance(register_depth(depth, inverse), image))
    raw_m, reg_m, wrong_m = np.mean(raw), np.mean(registered), np.mean(wrong)
    assert len(raw) >= 7
    assert reg_m < 0.8 * raw_m, (raw, registered)
    assert reg_m < wrong_m, (registered, wrong)
    assert sum(r < q for r, q in zip(registered, raw)) >= len(raw) - 1


# --- resizing ------------------------------------------------------------------------------------------
def test_resize_min_of_valid_per_cell():
    depth = np.array([[0.0, 2.0, 5.0, 5.0], [3.0, 0.0, 5.0, 4.0]], np.float32)
    out = resize_depth(depth, 2, 1)
    np.testing.assert_array_equal(out, [[2.0, 4.0]])
    assert resize_depth(np.zeros((2, 2), np.float32), 1, 1)[0, 0] == 0.0


def test_resize_never_blends_at_holes_or_edges():
    rng = np.random.default_rng(2)
    depth = np.full((480, 640), 3.0, np.float32)
    depth[100:300, 150:400] = 1.25
    depth[rng.random(depth.shape) < 0.3] = 0.0  # Kinect-like holes everywhere
    depth[350:420, 10:600] = 0.0
    for w, h in [(320, 240), (224, 168), (160, 120), (1280, 960)]:
        out = resize_depth(depth, w, h)
        assert out.shape == (h, w) and out.dtype == np.float32
        assert set(np.unique(out)) <= {0.0, 1.25, 3.0}


def test_resize_keeps_sparse_points():
    # One valid pixel per 2x2 block at varying positions: min-pooling keeps every one of them.
    rng = np.random.default_rng(3)
    depth = np.zeros((240, 320), np.float32)
    ii = np.arange(0, 240, 2)[:, None] + rng.integers(0, 2, (120, 160))
    jj = np.arange(0, 320, 2)[None, :] + rng.integers(0, 2, (120, 160))
    depth[ii, jj] = rng.uniform(1, 5, (120, 160))
    out = resize_depth(depth, 160, 120)
    np.testing.assert_array_equal(out, depth[ii, jj])


def test_resize_matches_scaled_intrinsics():
    # A tilted plane rendered at 640x480; after resizing, the depth at each output pixel is the plane's
    # depth along the ray of the SCALED intrinsics, within the depth change across one source pixel.
    intr = Intrinsics(525.0, 525.0, 320.0, 240.0, 640, 480)
    n, d = np.array([0.3, -0.2, 1.0]), 2.0  # plane n . X = d

    def plane_depth(ix: Intrinsics) -> np.ndarray:
        u, v = np.meshgrid(np.arange(ix.width), np.arange(ix.height))
        ray = np.stack([(u - ix.cx) / ix.fx, (v - ix.cy) / ix.fy, np.ones_like(u, float)], -1)
        return (d / (ray @ n)).astype(np.float32)

    full = plane_depth(intr)
    # Source pixels of an output cell lie within cell/2 source pixels of its centre along each axis.
    slope_v, slope_u = np.abs(np.diff(full, axis=0)).max(), np.abs(np.diff(full, axis=1)).max()
    for w, h in [(320, 240), (160, 120), (200, 150)]:
        expected = plane_depth(intr.scaled(w, h))
        err = np.abs(resize_depth(full, w, h) - expected)
        cell = 640 / w
        assert err.max() <= (slope_u + slope_v) * cell / 2 + 1e-5, (w, err.max())


@pytest.mark.parametrize("size", [(320, 240), (200, 150), (224, 168)])
def test_resize_of_sparse_points_equals_projection_with_scaled_intrinsics(size):
    # Isolated depth points at 640x480, resized, land exactly where their 3D points project with the
    # scaled intrinsics (any half-pixel slip in either convention moves some of them to a neighbour).
    w, h = size
    intr = SEVEN_SCENES_CALIBRATION.color
    rng = np.random.default_rng(6)
    depth = np.zeros((480, 640), np.float32)
    idx = rng.choice(depth.size, 3000, replace=False)
    depth.reshape(-1)[idx] = rng.uniform(0.5, 5.0, idx.size)
    points = _backproject(depth, intr)
    expected = project_points_to_depth(points, np.eye(4), intr.scaled(w, h).matrix(), w, h)
    np.testing.assert_allclose(resize_depth(depth, w, h), expected, rtol=1e-6)


def test_resize_upsamples_nearest():
    depth = np.array([[1.0, 0.0], [2.0, 3.0]], np.float32)
    np.testing.assert_array_equal(resize_depth(depth, 4, 4), np.kron(depth, np.ones((2, 2))))


# --- sparsification -------------------------------------------------------------------------------------
@pytest.mark.parametrize("fraction", [0.0, 0.05, 0.2, 0.6, 1.0])
def test_sparsify_fraction_and_validity(fraction):
    rng = np.random.default_rng(4)
    depth = rng.uniform(0.5, 4.0, (240, 320)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.25] = 0.0
    depth[0, :5] = np.nan  # NaN is invalid, never kept
    valid = np.isfinite(depth) & (depth > 0)
    out = sparsify_depth(depth, fraction, seed=7)
    kept = out > 0
    assert kept.sum() == round(fraction * valid.sum())
    assert np.all(valid[kept])  # only valid pixels survive ...
    np.testing.assert_array_equal(out[kept], depth[kept])  # ... with their values
    assert np.all(np.isfinite(out))


def test_sparsify_is_seeded():
    depth = np.random.default_rng(5).uniform(1, 2, (60, 80)).astype(np.float32)
    a = sparsify_depth(depth, 0.2, seed=(0, 17))
    np.testing.assert_array_equal(a, sparsify_depth(depth, 0.2, seed=(0, 17)))
    b = sparsify_depth(depth, 0.2, seed=(0, 18))
    assert not np.array_equal(a > 0, b > 0)
    # Kept pixels are spread over the image, not a block: each quadrant holds 20 % +- 5 %.
    for quad in (a[:30, :40], a[:30, 40:], a[30:, :40], a[30:, 40:]):
        assert abs((quad > 0).mean() - 0.2) < 0.05


def test_sparsify_rejects_bad_fraction():
    with pytest.raises(ConfigError):
        sparsify_depth(np.ones((4, 4), np.float32), 1.5, seed=0)


# --- point clouds -----------------------------------------------------------------------------------------
def _pose(rotvec, t) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def test_project_points_known_pixels():
    K = SMALL.matrix()  # cx, cy = 49.5, 39.5
    pose = _pose([0.1, -0.3, 0.2], [1.0, 2.0, -0.5])
    cam_pts = np.array([[0.0, 0.0, 2.0], [0.2, -0.1, 1.0], [-0.5, 0.25, 2.5]])
    world = cam_pts @ pose[:3, :3].T + pose[:3, 3]
    out = project_points_to_depth(world, pose, K, 100, 80)
    # (49.5 + 0, 39.5 + 0) -> pixel (50, 40) [floor(u + 0.5)], (69.5, 29.5) -> (70, 30), (29.5, 49.5) -> (30, 50)
    assert out[40, 50] == pytest.approx(2.0)
    assert out[30, 70] == pytest.approx(1.0)
    assert out[50, 30] == pytest.approx(2.5)
    assert np.count_nonzero(out) == 3


def test_project_points_zbuffer_behind_range_and_bounds():
    K = SMALL.matrix()
    pts = np.array([
        [0.0, 0.0, 5.0],      # far point on the centre ray ...
        [0.0, 0.0, 2.0],      # ... the nearer one wins
        [0.0, 0.0, 6.0],
        [0.0, 0.0, -2.0],     # behind the camera: dropped (would otherwise also hit pixel (50, 40))
        [0.1, 0.1, -1.0],     # behind, would land on (40, 30) with the sign lost
        [0.0, 0.0, 0.0],      # at the centre
        [3.0, 0.0, 1.0],      # outside the image (u = 349.5)
        [np.nan, 0.0, 1.0],   # non-finite: dropped
        [0.5, 0.0, 19.0],     # 19.0 m away: kept under a 20 m range
        [8.0, 0.0, 18.5],     # z = 18.5 but 20.2 m away: dropped by the (Euclidean) 20 m range
        [0.0, 0.4, 25.0],     # 25 m: dropped
    ])
    out = project_points_to_depth(pts, np.eye(4), K, 100, 80, max_range_m=20.0)
    assert out[40, 50] == 2.0
    assert out[30, 40] == 0.0
    assert out[40, int(np.floor(49.5 + 100 * 0.5 / 19 + 0.5))] == 19.0
    assert np.count_nonzero(out) == 2
    no_range = project_points_to_depth(pts, np.eye(4), K, 100, 80)
    assert np.count_nonzero(no_range) == 4  # + the 20.2 m and 25 m points
    assert np.all(np.isfinite(no_range))


def test_project_points_rejects_bad_shapes():
    with pytest.raises(DataError, match="Nx3"):
        project_points_to_depth(np.zeros((4, 2)), np.eye(4), SMALL.matrix(), 100, 80)
    with pytest.raises(DataError, match="not rigid"):
        project_points_to_depth(np.zeros((4, 3)), np.diag([2.0, 1, 1, 1]), SMALL.matrix(), 100, 80)


# --- millimetres ---------------------------------------------------------------------------------------
def test_mm_conversion():
    mm = np.array([0, 1, 1500, 65534, 65535], np.uint16)
    m = depth_mm_to_m(mm)
    assert m.dtype == np.float32
    np.testing.assert_allclose(m, [0, 0.001, 1.5, 65.534, 0], rtol=1e-7)
    np.testing.assert_array_equal(depth_m_to_mm(m), [0, 1, 1500, 65534, 0])
    np.testing.assert_array_equal(depth_m_to_mm(np.array([np.nan, -1.0, 1.0004, 70.0])), [0, 0, 1000, 0])
