"""Depth maps in numpy: registration into the colour camera, resizing, sparsification, point-cloud projection.

Depth maps are HxW float32 metres of z in the camera frame (not ray length); 0 = invalid. Pixels follow
docs/architecture.md: (u, v) = (column, row), the centre of the top-left pixel is (0, 0), so a point
projected to (u, v) lands in pixel (floor(u + 0.5), floor(v + 0.5)).

The z-buffer (`np.minimum.at` on flat pixel indices) is written here because it is a few lines on top of
numpy and neither kornia nor skimage offers a forward splat with a nearest-wins rule; it runs in ~2 ms
for a 640x480 frame.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from photoloc.data.camera import Calibration, validate_rigid
from photoloc.errors import ConfigError, DataError


def _check_depth(depth_m: np.ndarray, name: str = "depth") -> np.ndarray:
    depth = np.asarray(depth_m)
    if depth.ndim != 2:
        raise DataError(f"{name} must be an HxW array, got shape {depth.shape}")
    return depth


def _valid(depth: np.ndarray) -> np.ndarray:
    """Valid = finite and > 0 (NaN, inf and negative values count as invalid, never propagate)."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth) & (depth > 0)


def zbuffer(u: np.ndarray, v: np.ndarray, z: np.ndarray, width: int, height: int) -> np.ndarray:
    """Splat points at continuous pixel positions (u, v) with depth z into an HxW float32 depth map.

    u, v, z: arrays of one shape (any). Each point goes to pixel (floor(u + 0.5), floor(v + 0.5)); points
    outside the image, with z <= 0 or non-finite are dropped; where several land on one pixel the smallest
    z (the nearest surface) wins. Pixels nothing lands on are 0.
    """
    u = np.ravel(u)
    v = np.ravel(v)
    z = np.ravel(z)
    with np.errstate(invalid="ignore"):
        iu = np.floor(u + 0.5)
        iv = np.floor(v + 0.5)
        keep = (z > 0) & (iu >= 0) & (iu < width) & (iv >= 0) & (iv < height) & np.isfinite(z)
    flat = iv[keep].astype(np.int64) * width + iu[keep].astype(np.int64)
    out = np.full(width * height, np.inf, dtype=np.float32)
    np.minimum.at(out, flat, z[keep].astype(np.float32, copy=False))
    out[out == np.inf] = 0.0
    return out.reshape(height, width)


_RAY_CACHE: dict[tuple, tuple[np.ndarray, ...]] = {}


def _registration_grids(calibration: Calibration) -> tuple[np.ndarray, ...]:
    """Per depth pixel, the colour-camera point per metre of depth: X_color = g * z + t (float32 grids).

    With the depth ray r = ((u - cx) / fx, (v - cy) / fy, 1), X_color = R (r z) + t = (R r) z + t, so
    the three components of R r are precomputed once per calibration.
    """
    key = (calibration.depth, calibration.depth_to_color.tobytes())
    grids = _RAY_CACHE.get(key)
    if grids is None:
        d = calibration.depth
        rx = ((np.arange(d.width) - d.cx) / d.fx)[None, :]
        ry = ((np.arange(d.height) - d.cy) / d.fy)[:, None]
        R = calibration.depth_to_color[:3, :3]
        grids = tuple((R[i, 0] * rx + R[i, 1] * ry + R[i, 2]).astype(np.float32) for i in range(3))
        if len(_RAY_CACHE) > 8:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = grids
    return grids


def register_depth(depth_m: np.ndarray, calibration: Calibration) -> np.ndarray:
    """Re-project a depth map from the depth camera into the colour camera.

    depth_m: HdxWd float32 metres in the depth camera (Hd, Wd = calibration.depth size), 0 = invalid.
    Each valid pixel is back-projected with the depth intrinsics, moved by calibration.depth_to_color
    (X_color = T @ X_depth), projected with the colour intrinsics and z-buffered (nearest wins).
    Returns HcxWc float32 z in the colour camera (calibration.color size), 0 where nothing landed
    (outside the depth camera's view, or disoccluded). With calibration.depth_registered it returns the
    input (invalid values set to 0).
    """
    depth = _check_depth(depth_m)
    d_in, c_in = calibration.depth, calibration.color
    if depth.shape != (d_in.height, d_in.width):
        raise DataError(
            f"depth map is {depth.shape[1]}x{depth.shape[0]} but the depth camera is {d_in.width}x{d_in.height}"
        )
    z = np.where(_valid(depth), depth, 0).astype(np.float32)
    if calibration.depth_registered:
        return z
    gx, gy, gz = _registration_grids(calibration)
    t = calibration.depth_to_color[:3, 3].astype(np.float32)
    zc = gz * z + t[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.float32(1.0) / zc
        uc = (gx * z + t[0]) * inv * np.float32(c_in.fx) + np.float32(c_in.cx)
        vc = (gy * z + t[1]) * inv * np.float32(c_in.fy) + np.float32(c_in.cy)
    zc[z == 0] = 0.0  # invalid input pixels: zc = t_z there, drop them
    return zbuffer(uc, vc, zc, c_in.width, c_in.height)


def register_depth_filled(depth_m: np.ndarray, calibration: Calibration) -> np.ndarray:
    """register_depth for a depth camera wider than the colour one (a RealSense D4xx: fx 390 px against 613):
    each depth pixel covers more than one colour pixel there, and one splat per pixel leaves holes between them.
    Each depth pixel is split into k x k sub-pixels of its depth (k = ceil(colour fx / depth fx), nearest),
    projected and z-buffered as register_depth does, so every colour pixel its footprint covers gets a value (the
    footprint rule of librealsense's rs2::align, through the same z-buffer). k = 1: register_depth itself."""
    depth = _check_depth(depth_m)
    c, d = calibration.color, calibration.depth
    k = int(np.ceil(max(c.fx / d.fx, c.fy / d.fy) - 1e-9))
    if k <= 1 or calibration.depth_registered:
        return register_depth(depth, calibration)
    if depth.shape != (d.height, d.width):
        raise DataError(f"depth map is {depth.shape[1]}x{depth.shape[0]} but the depth camera is {d.width}x{d.height}")
    fine = Calibration(color=c, depth=d.scaled(d.width * k, d.height * k), depth_to_color=calibration.depth_to_color)
    return register_depth(np.repeat(np.repeat(depth, k, axis=0), k, axis=1), fine)


def _resize_axis(depth: np.ndarray, n_out: int, axis: int) -> np.ndarray:
    """Resize along one axis: min-pool when shrinking, nearest when enlarging. Invalid is +inf here."""
    n_in = depth.shape[axis]
    if n_out == n_in:
        return depth
    s = n_out / n_in
    if n_out < n_in:
        # Source pixel i (centre i + 0.5 in edge units) falls into output cell floor((i + 0.5) s); cells
        # are contiguous runs of source pixels, each holding at least one (cell width 1/s >= 1).
        cell = np.floor((np.arange(n_in) + 0.5) * s).astype(np.int64)
        starts = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]])
        ends = np.r_[starts[1:], n_in]
        # min over each run as a few strided minima (runs differ in length by at most one; a clamped
        # index repeats the run's last pixel, which cannot change a minimum): ~5x faster than reduceat.
        out = np.take(depth, starts, axis=axis)
        for k in range(1, int((ends - starts).max())):
            np.minimum(out, np.take(depth, np.minimum(starts + k, ends - 1), axis=axis), out=out)
        return out
    src = np.minimum(np.floor((np.arange(n_out) + 0.5) / s).astype(np.int64), n_in - 1)
    return np.take(depth, src, axis=axis)


def resize_depth(depth_m: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resize an HxW depth map (metres, 0 = invalid) to `height` x `width` without blending values.

    Shrinking: each output pixel is the MINIMUM of the valid source depths whose pixel centres fall in
    it (0 if none is valid). Enlarging: nearest neighbour. Why the minimum of valid values: every output
    is a real measurement (no value invented between foreground and background or between a surface and
    a hole, unlike bilinear or mean); it is the same nearest-surface-wins rule as the z-buffer; and, unlike
    nearest-neighbour decimation, it keeps sparse depth (LIDAR, sparsified maps) instead of dropping ~3/4
    of its points at a 2x reduction. The cost is that foreground edges grow by up to half an output pixel.
    Pixel centres follow u -> (u + 0.5) s - 0.5, as Intrinsics.scaled. Returns float32.
    """
    depth = _check_depth(depth_m)
    if width <= 0 or height <= 0:
        raise ConfigError(f"resize target must be positive, got {width}x{height}")
    work = np.where(_valid(depth), depth, np.inf).astype(np.float32)
    work = _resize_axis(work, height, axis=0)
    work = _resize_axis(work, width, axis=1)
    work[np.isinf(work)] = 0.0
    return np.ascontiguousarray(work, dtype=np.float32)


def resize_depth_units(depth: np.ndarray, width: int, height: int) -> np.ndarray:
    """resize_depth for an HxW uint16 depth image in its stored units (0 = invalid; every other value valid),
    returning uint16 units: the same cells and rules (minimum of the valid values when shrinking, nearest when
    enlarging). Any increasing unit-to-metre conversion f (float32 units x scale) commutes with a minimum, so
    f(resize_depth_units(u)) == resize_depth(f(u)); 2 bytes a pixel and no float conversion: ~3x faster."""
    units = np.asarray(depth)
    if units.ndim != 2 or units.dtype != np.uint16:
        raise DataError(f"depth units must be an HxW uint16 array, got {units.shape} {units.dtype}")
    if width <= 0 or height <= 0:
        raise ConfigError(f"resize target must be positive, got {width}x{height}")
    work = units - np.uint16(1)  # wraps: invalid 0 -> 65535 (the largest, as +inf in resize_depth), v -> v - 1
    work = _resize_axis(_resize_axis(work, height, axis=0), width, axis=1)
    work += np.uint16(1)  # back: an all-invalid cell (65535) -> 0
    return np.ascontiguousarray(work)


def check_fraction(fraction: float) -> float:
    """The contract of a depth fraction (library calls): a number in [0, 1]. Training configs are checked by
    photoloc.config.DataConfig."""
    if not 0.0 <= float(fraction) <= 1.0:
        raise ConfigError(f"depth fraction must be in [0, 1], got {fraction!r}")
    return float(fraction)


def sparsify_depth(depth_m: np.ndarray, fraction: float, seed: int | Sequence[int]) -> np.ndarray:
    """Keep `fraction` of the VALID pixels of a depth map, chosen uniformly at random; zero the rest.

    Exactly round(fraction * n_valid) pixels are kept (paper Table 3: 0.2, 0.6, 1.0). `seed` is an int or
    a sequence of ints (numpy SeedSequence entropy): the same seed keeps the same pixels. Returns a new
    float32 array; invalid pixels stay 0. fraction=1 returns a copy with invalid values set to 0.
    """
    depth = _check_depth(depth_m)
    fraction = check_fraction(fraction)
    valid = _valid(depth)
    out = np.where(valid, depth, 0).astype(np.float32)
    if fraction >= 1.0:
        return out
    flat_valid = np.flatnonzero(valid)
    keep = int(round(float(fraction) * flat_valid.size))
    rng = np.random.default_rng(seed)
    drop = rng.permutation(flat_valid.size)[keep:]
    out.reshape(-1)[flat_valid[drop]] = 0.0
    return out


def project_points_to_depth(
    points_world: np.ndarray,
    pose_c2w: np.ndarray,
    K: np.ndarray,
    width: int,
    height: int,
    max_range_m: float | None = None,
) -> np.ndarray:
    """Render a sparse depth map from a point cloud (e.g. LIDAR) seen by a camera.

    points_world: Nx3 metres in the world (or sensor) frame; pose_c2w: 4x4 camera-to-world pose of the
    camera in that same frame (for LIDAR points in the LIDAR frame, pass the camera-to-LIDAR extrinsics);
    K: 3x3 intrinsics of the `width` x `height` image. Points behind or on the camera plane (z <= 0), with
    a Euclidean distance from the camera centre >= max_range_m (paper: < 20 m for RobotCar), non-finite,
    or outside the image are dropped; the z-buffer keeps the nearest point per pixel. Returns HxW float32
    z in metres, 0 = no point.
    """
    pts = np.asarray(points_world, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise DataError(f"points must be an Nx3 array, got shape {pts.shape}")
    T = validate_rigid(pose_c2w, "camera pose")
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise DataError(f"K must be 3x3, got shape {K.shape}")
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    w2c = np.linalg.inv(T)
    cam = pts @ w2c[:3, :3].T + w2c[:3, 3]
    keep = cam[:, 2] > 0
    if max_range_m is not None:
        keep &= np.linalg.norm(cam, axis=1) < float(max_range_m)
    cam = cam[keep]
    x, y, z = cam[:, 0], cam[:, 1], cam[:, 2]
    u = (K[0, 0] * x + K[0, 1] * y) / z + K[0, 2]
    v = K[1, 1] * y / z + K[1, 2]
    return zbuffer(u, v, z, int(width), int(height))


#: Largest storable depth in uint16 millimetres; 65535 itself means "invalid" in 7-Scenes.
MAX_DEPTH_MM = 65534


def depth_mm_to_m(depth_mm: np.ndarray) -> np.ndarray:
    """uint16 millimetres (0 and 65535 invalid) -> float32 metres with 0 = invalid."""
    mm = np.asarray(depth_mm)
    out = mm.astype(np.float32) / np.float32(1000.0)
    out[(mm == 0) | (mm == 65535)] = 0.0
    return out


def depth_m_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """float metres (0/NaN/negative invalid) -> uint16 millimetres rounded to nearest, 0 = invalid.

    Depths that would not fit (>= 65.5345 m) become 0 (invalid) rather than wrapping or clipping.
    """
    mm = np.asarray(depth_m, dtype=np.float64) * 1000.0
    np.rint(mm, out=mm)
    with np.errstate(invalid="ignore"):
        keep = (mm >= 1.0) & (mm <= MAX_DEPTH_MM)  # False for NaN, inf, <= 0 and what rounds to 0
    return np.where(keep, mm, 0.0).astype(np.uint16)
