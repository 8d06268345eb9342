"""photoloc.geometry: poses, errors, projection and the warp of eq. 1 — one test (or a few) per operation."""

from __future__ import annotations

import math

import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from kornia.geometry.depth import warp_frame_depth

from photoloc import geometry as G

DTYPES = [torch.float32, torch.float64]


def random_quaternions(n: int, gen: torch.Generator, dtype=torch.float64) -> torch.Tensor:
    return G.canonical_quaternion(torch.randn(n, 4, generator=gen, dtype=dtype))


def random_poses(n: int, gen: torch.Generator, dtype=torch.float64, scale: float = 1.0) -> torch.Tensor:
    return G.pose_to_matrix(scale * torch.randn(n, 3, generator=gen, dtype=dtype), random_quaternions(n, gen, dtype))


def axis_angle_quaternion(axis, angle_deg: float, dtype=torch.float64) -> torch.Tensor:
    axis = torch.as_tensor(axis, dtype=dtype)
    axis = axis / axis.norm()
    half = math.radians(angle_deg) / 2
    return torch.cat([torch.tensor([math.cos(half)], dtype=dtype), math.sin(half) * axis])


def intrinsics(f: float, H: int, W: int, B: int = 1, dtype=torch.float64) -> torch.Tensor:
    K = torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=dtype)
    return K.expand(B, 3, 3).clone()


# --- quaternions and poses ------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", DTYPES)
def test_normalize_and_canonical_quaternion(dtype):
    q = torch.tensor([[-2.0, 0.0, 0.0, 0.0], [0.0, 0.0, 3.0, 4.0], [-1.0, 1.0, -1.0, 1.0]], dtype=dtype)
    n = G.normalize_quaternion(q)
    assert torch.allclose(n.norm(dim=-1), torch.ones(3, dtype=dtype))
    c = G.canonical_quaternion(q)
    assert (c[:, 0] >= 0).all()
    assert torch.allclose(c[0], torch.tensor([1.0, 0, 0, 0], dtype=dtype))
    assert torch.allclose(c[2], torch.tensor([0.5, -0.5, 0.5, -0.5], dtype=dtype))
    # same rotation as before the flip
    assert torch.allclose(G.quaternion_to_matrix(c), G.quaternion_to_matrix(q), atol=1e-6)
    assert c.dtype == dtype


def test_quaternion_to_matrix_known_rotation_and_round_trip():
    q = axis_angle_quaternion([0, 0, 1], 90.0)  # +90 deg about z maps x to y
    R = G.quaternion_to_matrix(q)
    assert torch.allclose(R @ torch.tensor([1.0, 0, 0], dtype=torch.float64),
                          torch.tensor([0.0, 1, 0], dtype=torch.float64), atol=1e-12)
    gen = torch.Generator().manual_seed(0)
    qs = random_quaternions(100, gen)
    Rs = G.quaternion_to_matrix(qs)
    assert torch.allclose(Rs @ Rs.transpose(-1, -2), torch.eye(3, dtype=torch.float64).expand(100, 3, 3), atol=1e-12)
    assert torch.allclose(torch.linalg.det(Rs), torch.ones(100, dtype=torch.float64))
    back = G.matrix_to_quaternion(Rs)
    assert (back[:, 0] >= 0).all()
    assert torch.allclose(back, qs, atol=1e-9)
    # raw (non-unit) network outputs are normalised
    assert torch.allclose(G.quaternion_to_matrix(3.7 * qs), Rs, atol=1e-12)


@pytest.mark.parametrize("dtype", DTYPES)
def test_pose_matrix_round_trip_and_inverse(dtype):
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(5, 3, generator=gen, dtype=torch.float64).to(dtype)
    q = random_quaternions(5, gen).to(dtype)
    T = G.pose_to_matrix(x, q)
    assert T.shape == (5, 4, 4) and T.dtype == dtype
    assert torch.equal(T[:, 3], torch.tensor([0, 0, 0, 1], dtype=dtype).expand(5, 4))
    x2, q2 = G.matrix_to_pose(T)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    assert torch.allclose(x2, x, atol=tol) and torch.allclose(q2, q, atol=tol)
    assert torch.allclose(G.invert_pose(T), torch.linalg.inv(T), atol=tol)
    assert torch.allclose(G.invert_pose(T) @ T, torch.eye(4, dtype=dtype).expand(5, 4, 4), atol=tol)


def test_relative_transform_direction_hand_case():
    # camera t-1 at the origin, camera t moved 1 m along world +x, same orientation. A world point 5 m ahead,
    # (0, 0, 5), is at (0, 0, 5) in camera t-1 and at (-1, 0, 5) in camera t: T_{t-1 -> t} must map one to the
    # other (the transposed reading inv(c2w_prev) @ c2w_cur would give (+1, 0, 5)).
    c2w_prev = torch.eye(4, dtype=torch.float64)[None]
    c2w_cur = c2w_prev.clone()
    c2w_cur[0, 0, 3] = 1.0
    T = G.relative_transform(c2w_prev, c2w_cur)
    p = G.transform_points(T, torch.tensor([[[0.0, 0.0, 5.0]]], dtype=torch.float64))
    assert torch.allclose(p, torch.tensor([[[-1.0, 0.0, 5.0]]], dtype=torch.float64))


def test_relative_transform_maps_camera_points_random():
    gen = torch.Generator().manual_seed(2)
    c2w_prev, c2w_cur = random_poses(8, gen), random_poses(8, gen)
    world = torch.randn(8, 10, 3, generator=gen, dtype=torch.float64)
    in_prev = G.transform_points(G.invert_pose(c2w_prev), world)
    in_cur = G.transform_points(G.invert_pose(c2w_cur), world)
    T = G.relative_transform(c2w_prev, c2w_cur)
    assert torch.allclose(G.transform_points(T, in_prev), in_cur, atol=1e-10)
    # the paper's eq. 2 with world-to-camera matrices T_w^i = inv(c2w_i)
    w2c_prev, w2c_cur = torch.linalg.inv(c2w_prev), torch.linalg.inv(c2w_cur)
    assert torch.allclose(T, w2c_cur @ torch.linalg.inv(w2c_prev), atol=1e-10)


# --- errors ---------------------------------------------------------------------------------------------
def test_translation_error():
    a = torch.tensor([[0.0, 0.0, 0.0], [1.0, 2.0, 2.0]])
    b = torch.tensor([[3.0, 4.0, 0.0], [1.0, 2.0, 2.0]])
    assert torch.allclose(G.translation_error(a, b), torch.tensor([5.0, 0.0]))


@pytest.mark.parametrize("angle", [0.0, 0.01, 0.5, 30.0, 90.0, 179.0, 180.0])
@pytest.mark.parametrize("dtype", DTYPES)
def test_rotation_error_known_angles_and_sign_invariance(angle, dtype):
    gen = torch.Generator().manual_seed(3)
    q = random_quaternions(4, gen)
    axes = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    dq = torch.stack([axis_angle_quaternion(a, angle) for a in axes])
    # q_ref = q * dq (Hamilton product): rotation by exactly `angle` relative to q
    R = G.quaternion_to_matrix(q) @ G.quaternion_to_matrix(dq)
    q_ref = G.matrix_to_quaternion(R)
    err = G.rotation_error_deg(q.to(dtype), q_ref.to(dtype))
    err_neg = G.rotation_error_deg(q.to(dtype), -q_ref.to(dtype))
    # float32: a unit quaternion's components carry ~6e-8 rounding, i.e. ~1e-5 deg of angle
    tol = 1e-3 if dtype == torch.float32 else 1e-9
    assert err.dtype == dtype
    assert torch.allclose(err.double(), torch.full((4,), angle, dtype=torch.float64), atol=tol)
    assert torch.allclose(err_neg, err)
    if 1.0 < angle < 179.0:  # the textbook form agrees where acos is well conditioned
        d = (G.normalize_quaternion(q) * G.normalize_quaternion(q_ref)).sum(-1).abs()
        assert torch.allclose(err.double(), torch.rad2deg(2 * torch.acos(d)), atol=10 * tol)


def test_rotation_error_raw_quaternions_and_resolution_float32():
    # 0.01 deg in float32 is resolved (2 acos would give 0 or 0.028 deg here), raw scale does not matter
    q = torch.tensor([[1.0, 0, 0, 0]])
    q2 = axis_angle_quaternion([1, 1, 0], 0.01).float()[None] * 5.0
    assert abs(G.rotation_error_deg(2.0 * q, q2).item() - 0.01) < 1e-4


@pytest.mark.parametrize("dtype", DTYPES)
def test_rotation_error_gradient_finite_at_zero_and_half_turn(dtype):
    gen = torch.Generator().manual_seed(4)
    q = random_quaternions(3, gen).to(dtype)
    for q_ref in (q.clone(), -q.clone(), q + 1e-7):
        qq = q.clone().requires_grad_(True)
        G.rotation_error_deg(qq, q_ref).sum().backward()
        assert torch.isfinite(qq.grad).all()
    # and gradcheck away from zero
    qq = q.double().requires_grad_(True)
    q_ref = random_quaternions(3, gen)
    assert torch.autograd.gradcheck(lambda a: G.rotation_error_deg(a, q_ref), (qq,))


# --- projection -----------------------------------------------------------------------------------------
def test_backproject_project_round_trip_and_pixel_convention():
    H, W = 5, 7
    K = intrinsics(10.0, H, W)
    depth = torch.full((1, 1, H, W), 2.0, dtype=torch.float64)
    pts = G.backproject(depth, K)
    assert pts.shape == (1, H, W, 3)
    # the principal point (3, 2) is the pixel in row 2, column 3: its ray is the optical axis
    assert torch.allclose(pts[0, 2, 3], torch.tensor([0.0, 0.0, 2.0], dtype=torch.float64))
    # pixel (u, v) = (0, 0) is the top-left pixel centre: x = (0 - cx) z / f
    assert torch.allclose(pts[0, 0, 0], torch.tensor([-3 * 2 / 10, -2 * 2 / 10, 2.0], dtype=torch.float64))
    pix, front = G.project(pts, K)
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    assert torch.allclose(pix[0], torch.stack([u, v], -1)) and front.all()


def test_project_behind_camera_is_masked_and_finite():
    K = intrinsics(10.0, 4, 4)
    pts = torch.tensor([[[0.1, 0.2, -1.0], [0.1, 0.2, 0.0], [0.1, 0.2, 1e-4], [0.1, 0.2, 1.0]]], dtype=torch.float64,
                       requires_grad=True)
    pix, front = G.project(pts, K, z_min=1e-3)
    assert front.tolist() == [[False, False, False, True]]
    pix.sum().backward()
    assert torch.isfinite(pix).all() and torch.isfinite(pts.grad).all()


# --- warp -----------------------------------------------------------------------------------------------
def ramp_image(H: int, W: int, B: int = 1, dtype=torch.float64) -> torch.Tensor:
    """Channels linear in u, in v, and in both: bilinear sampling reproduces them exactly."""
    v, u = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
    img = torch.stack([u / (W - 1), v / (H - 1), (u + v) / (H + W - 2)])
    return img.expand(B, 3, H, W).clone()


@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("tx", [0.05, -0.1])
def test_fronto_parallel_plane_shift_hand_computed(dtype, tx):
    # plane at depth z, camera t moved by tx along its x axis: a point at pixel u of t-1 is at u - f tx / z in t
    H, W, f, z = 12, 16, 20.0, 2.0
    K = intrinsics(f, H, W, dtype=dtype)
    depth = torch.full((1, 1, H, W), z, dtype=dtype)
    c2w_prev = torch.eye(4, dtype=dtype)[None]
    c2w_cur = c2w_prev.clone()
    c2w_cur[0, 0, 3] = tx
    image_cur = ramp_image(H, W, dtype=dtype)
    res = G.warp_pair(image_cur, depth, c2w_prev, c2w_cur, K)
    shift = -f * tx / z  # pixels
    v, u = torch.meshgrid(torch.arange(H, dtype=dtype), torch.arange(W, dtype=dtype), indexing="ij")
    assert torch.allclose(res.pixels[0, ..., 0], u + shift, atol=1e-5)
    assert torch.allclose(res.pixels[0, ..., 1], v, atol=1e-5)
    inside = ((u + shift) >= 0) & ((u + shift) <= W - 1)
    assert torch.equal(res.valid[0, 0], inside)
    expected = torch.stack([(u + shift) / (W - 1), v / (H - 1), (u + shift + v) / (H + W - 2)])
    m = inside.expand(3, H, W)
    assert torch.allclose(res.image[0][m], expected[m], atol=1e-5)
    assert (res.image[0][~m] == 0).all()
    assert res.image.dtype == dtype


def test_identity_warp_reproduces_image_exactly():
    # a mismatch of align_corners between the normalisation and grid_sample would blur/shift this
    gen = torch.Generator().manual_seed(5)
    H, W = 9, 11
    img = torch.rand(2, 3, H, W, generator=gen)
    depth = 1 + torch.rand(2, 1, H, W, generator=gen)
    K = intrinsics(8.0, H, W, B=2, dtype=torch.float32)
    res = G.warp(img, depth, torch.eye(4).expand(2, 4, 4), K)
    assert res.valid.all()
    assert torch.allclose(res.image, img, atol=1e-5)


def test_warp_mask_excludes_invalid_depth_behind_and_outside():
    H, W = 6, 8
    K = intrinsics(10.0, H, W)
    depth = torch.full((1, 1, H, W), 2.0, dtype=torch.float64)
    depth[0, 0, 0, 0] = 0.0
    depth[0, 0, 1, 1] = float("nan")
    depth[0, 0, 2, 2] = float("inf")
    depth[0, 0, 3, 3] = -1.0
    T = torch.eye(4, dtype=torch.float64)[None]
    res = G.warp(ramp_image(H, W), depth, T, K)
    bad = torch.zeros(H, W, dtype=torch.bool)
    bad[0, 0] = bad[1, 1] = bad[2, 2] = bad[3, 3] = True
    assert torch.equal(res.valid[0, 0], ~bad)
    assert torch.isfinite(res.image).all() and torch.isfinite(res.pixels).all()
    # move camera t 3 m forward: the plane at 2 m is behind it
    T_fwd = T.clone()
    T_fwd[0, 2, 3] = -3.0
    assert not G.warp(ramp_image(H, W), depth, T_fwd, K).valid.any()
    # move it sideways by far more than the field of view: everything projects outside
    T_side = T.clone()
    T_side[0, 0, 3] = 10.0
    assert not G.warp(ramp_image(H, W), depth, T_side, K).valid.any()


def test_warp_matches_kornia_warp_frame_depth_where_valid():
    gen = torch.Generator().manual_seed(6)
    B, H, W = 3, 20, 24
    K = intrinsics(18.0, H, W, B=B, dtype=torch.float32)
    depth = 1.5 + torch.rand(B, 1, H, W, generator=gen)
    depth[:, :, :3, :5] = 0  # some invalid pixels
    image_cur = torch.rand(B, 3, H, W, generator=gen)
    c2w_prev = random_poses(B, gen, scale=0.5).float()
    small = G.pose_to_matrix(0.08 * torch.randn(B, 3, generator=gen, dtype=torch.float64),
                             torch.cat([torch.ones(B, 1, dtype=torch.float64),
                                        0.05 * torch.randn(B, 3, generator=gen, dtype=torch.float64)], -1)).float()
    c2w_cur = c2w_prev @ small
    T = G.relative_transform(c2w_prev, c2w_cur)
    ours = G.warp(image_cur, depth, T, K)
    theirs = warp_frame_depth(image_cur, depth, T, K)  # src = t, dst = t-1; src_trans_dst = T_{t-1 -> t}
    m = ours.valid.expand_as(ours.image)
    assert m.float().mean() > 0.5
    assert torch.allclose(ours.image[m], theirs[m], atol=1e-5)


def test_warp_gradcheck_float64_through_quaternions():
    gen = torch.Generator().manual_seed(7)
    H, W = 5, 6
    K = intrinsics(6.0, H, W)
    depth = 2.0 + 0.5 * torch.rand(1, 1, H, W, generator=gen, dtype=torch.float64)
    image_cur = torch.rand(1, 3, H, W, generator=gen, dtype=torch.float64)
    x_prev = torch.tensor([[0.01, -0.02, 0.03]], dtype=torch.float64, requires_grad=True)
    q_prev = torch.tensor([[0.99, 0.01, -0.02, 0.015]], dtype=torch.float64, requires_grad=True)
    x_cur = torch.tensor([[0.03, 0.01, 0.0]], dtype=torch.float64, requires_grad=True)
    q_cur = torch.tensor([[1.02, -0.01, 0.01, 0.02]], dtype=torch.float64, requires_grad=True)
    inner = torch.zeros(1, 1, H, W, dtype=torch.bool)
    inner[..., 1:-1, 1:-1] = True  # these stay inside I_t for the whole finite-difference stencil

    def f(xp, qp, xc, qc):
        res = G.warp_pair(image_cur, depth, G.pose_to_matrix(xp, qp), G.pose_to_matrix(xc, qc), K)
        assert res.valid[inner].all()
        return res.image[inner.expand_as(res.image)], res.pixels

    assert torch.autograd.gradcheck(f, (x_prev, q_prev, x_cur, q_cur))


def test_reverse_direction_with_both_depths():
    # a plane seen from two cameras: warping I_{t-1} onto t's grid with D_t and T_{t -> t-1} inverts the shift
    H, W, f, z, tx = 10, 14, 20.0, 2.0, 0.05
    K = intrinsics(f, H, W)
    depth = torch.full((1, 1, H, W), z, dtype=torch.float64)
    c2w_prev = torch.eye(4, dtype=torch.float64)[None]
    c2w_cur = c2w_prev.clone()
    c2w_cur[0, 0, 3] = tx
    res = G.warp(ramp_image(H, W), depth, G.relative_transform(c2w_cur, c2w_prev), K)
    u = torch.arange(W, dtype=torch.float64)
    assert torch.allclose(res.pixels[0, 0, :, 0], u + f * tx / z)


def test_rotation_only_warp_is_depth_independent():
    # a pure rotation moves pixels by a homography K R K^-1 whatever the depth
    gen = torch.Generator().manual_seed(8)
    H, W = 8, 10
    K = intrinsics(12.0, H, W)
    R = axis_angle_to_rotation_matrix(torch.tensor([[0.0, 0.05, 0.02]], dtype=torch.float64))
    T = torch.eye(4, dtype=torch.float64)[None].clone()
    T[0, :3, :3] = R[0]
    d1 = 1 + torch.rand(1, 1, H, W, generator=gen, dtype=torch.float64)
    p1 = G.reproject(d1, T, K, (H, W))[0]
    p2 = G.reproject(5 * d1, T, K, (H, W))[0]
    assert torch.allclose(p1, p2, atol=1e-10)


def test_warp_with_separate_source_intrinsics():
    # a destination camera at 8x10 and a source camera at twice the resolution (same pose): each destination
    # pixel u lands at (u + 0.5) * 2 - 0.5 in the source, and a source image that is the 2x upsampling of a ramp
    # is sampled back to the ramp; K_src=None keeps the shared-K behaviour
    H, W, f, s = 8, 10, 12.0, 2
    K = intrinsics(f, H, W)
    K_src = K.clone()
    K_src[:, :2] *= s
    K_src[:, 0, 2] = (K[:, 0, 2] + 0.5) * s - 0.5
    K_src[:, 1, 2] = (K[:, 1, 2] + 0.5) * s - 0.5
    depth = torch.full((1, 1, H, W), 2.0, dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)[None]
    v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64), indexing="ij")
    image_src = ramp_image(H * s, W * s)
    res = G.warp(image_src, depth, T, K, K_src=K_src)
    assert res.valid[0, 0, :, :].all()
    assert torch.allclose(res.pixels[0, ..., 0], (u + 0.5) * s - 0.5, atol=1e-9)
    assert torch.allclose(res.pixels[0, ..., 1], (v + 0.5) * s - 0.5, atol=1e-9)
    assert torch.allclose(res.image[0, 0], ((u + 0.5) * s - 0.5) / (W * s - 1), atol=1e-9)
    shared = G.warp(image_src, depth, T, K)
    assert torch.allclose(shared.pixels[0, ..., 0], u, atol=1e-9)
