"""Poses, pose errors, back-projection, projection and the differentiable warp of eq. 1 (Tian et al. 2019).

Conventions (docs/architecture.md): poses are camera-to-world (c2w) 4x4 rigid transforms in metres;
quaternions are w-first ``(w, x, y, z)`` (kornia's order) and canonical with ``w >= 0``; pixel ``(u, v)`` =
(column, row) with the centre of the top-left pixel at ``(0, 0)``; depth is camera-frame z in metres, 0 =
invalid. Everything here is batched over leading dimensions, differentiable, and works in float32 and float64.

Frames of a training pair: ``prev`` = t-1 (the frame that has a depth map), ``cur`` = t.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from kornia.geometry.conversions import (
    normalize_pixel_coordinates,
    quaternion_to_rotation_matrix,
    rotation_matrix_to_quaternion,
)
from kornia.geometry.depth import depth_to_3d_v2
from torch import Tensor

__all__ = [
    "normalize_quaternion",
    "canonical_quaternion",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "pose_to_matrix",
    "matrix_to_pose",
    "invert_pose",
    "relative_transform",
    "transform_points",
    "translation_error",
    "rotation_error_deg",
    "backproject",
    "project",
    "reproject",
    "WarpResult",
    "warp",
    "warp_pair",
]


# --- quaternions ----------------------------------------------------------------------------------------
def normalize_quaternion(q: Tensor, eps: float = 1e-12) -> Tensor:
    """Unit quaternion ``(*, 4)`` from a raw one (e.g. a network output); the norm is floored at ``eps``."""
    return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True).clamp_min(eps)


def canonical_quaternion(q: Tensor) -> Tensor:
    """Normalise ``(*, 4)`` w-first quaternions and flip them into the hemisphere ``w >= 0`` (q and -q are
    the same rotation)."""
    q = normalize_quaternion(q)
    return torch.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Rotation matrices ``(*, 3, 3)`` of w-first quaternions ``(*, 4)`` (not necessarily unit: normalised)."""
    return quaternion_to_rotation_matrix(normalize_quaternion(q))


def matrix_to_quaternion(R: Tensor) -> Tensor:
    """Canonical (unit, ``w >= 0``) w-first quaternions ``(*, 4)`` of rotation matrices ``(*, 3, 3)``."""
    return canonical_quaternion(rotation_matrix_to_quaternion(R))


# --- poses ------------------------------------------------------------------------------------------------
def pose_to_matrix(position: Tensor, quaternion: Tensor) -> Tensor:
    """4x4 camera-to-world ``(*, 4, 4)`` from a camera position ``(*, 3)`` (metres, world frame) and a w-first
    quaternion ``(*, 4)`` (camera-to-world rotation; normalised here, so a raw network output is fine)."""
    R = quaternion_to_matrix(quaternion)
    top = torch.cat([R, position.unsqueeze(-1)], dim=-1)  # (*, 3, 4)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def matrix_to_pose(T: Tensor) -> tuple[Tensor, Tensor]:
    """(position ``(*, 3)``, canonical w-first quaternion ``(*, 4)``) of camera-to-world matrices ``(*, 4, 4)``."""
    return T[..., :3, 3], matrix_to_quaternion(T[..., :3, :3])


def invert_pose(T: Tensor) -> Tensor:
    """Inverse ``(*, 4, 4)`` of rigid transforms ``(*, 4, 4)``: ``[R^T, -R^T t]`` (exact, no general inverse)."""
    R_t = T[..., :3, :3].transpose(-1, -2)
    t = -(R_t @ T[..., :3, 3:])
    top = torch.cat([R_t, t], dim=-1)
    return torch.cat([top, T[..., 3:, :]], dim=-2)


def relative_transform(c2w_prev: Tensor, c2w_cur: Tensor) -> Tensor:
    """``T_{t-1 -> t}`` ``(*, 4, 4)``: maps a point in camera t-1's frame to camera t's frame.

    The paper's eq. 2 ``T_{t-1}^t = T_w^t (T_w^{t-1})^{-1}`` is written with world-to-camera matrices
    ``T_w^i``; with camera-to-world poses it reads ``inv(c2w_cur) @ c2w_prev`` (camera t-1 -> world -> camera t).
    """
    return invert_pose(c2w_cur) @ c2w_prev


def transform_points(T: Tensor, points: Tensor) -> Tensor:
    """Apply rigid transforms ``(B, 4, 4)`` to points ``(B, ..., 3)``: ``R p + t`` per batch element."""
    B = points.shape[0]
    flat = points.reshape(B, -1, 3)
    out = flat @ T[:, :3, :3].transpose(-1, -2) + T[:, None, :3, 3]
    return out.reshape(points.shape)


# --- errors -----------------------------------------------------------------------------------------------
def translation_error(position: Tensor, position_ref: Tensor) -> Tensor:
    """Euclidean distance ``(*)`` in metres between positions ``(*, 3)``."""
    return torch.linalg.vector_norm(position - position_ref, dim=-1)


def rotation_error_deg(q: Tensor, q_ref: Tensor) -> Tensor:
    """Rotation angle ``(*)`` in degrees between w-first quaternions ``(*, 4)`` (normalised here):
    ``2 acos(|<q, q_ref>|)``, the same for ``q`` and ``-q``.

    Computed as the equivalent ``4 atan2(||q - s q_ref||, ||q + s q_ref||)`` with ``s = sign(<q, q_ref>)``:
    for unit quaternions ``|<q, q_ref>| = cos(a/2)`` and the two norms are ``2 sin(a/4)`` and ``2 cos(a/4)``.
    ``acos`` next to 1 is the numerically unsafe spot of the textbook form: its slope is infinite there (a NaN
    or Inf gradient at zero error, so it has to be clamped below 1) and in float32 the clamped value cannot
    resolve angles under ~0.03 deg (the next float below 1 is ``1 - 6e-8``). The atan2 form has neither
    problem: it is exact to rounding at every angle and its gradient is finite everywhere (0 at zero error,
    torch's subgradient of the norm at 0).
    """
    q = normalize_quaternion(q)
    q_ref = normalize_quaternion(q_ref)
    dot = (q * q_ref).sum(dim=-1, keepdim=True)
    q_ref = torch.where(dot < 0, -q_ref, q_ref)
    diff = torch.linalg.vector_norm(q - q_ref, dim=-1)
    summ = torch.linalg.vector_norm(q + q_ref, dim=-1)
    return torch.rad2deg(4.0 * torch.atan2(diff, summ))


# --- cameras ----------------------------------------------------------------------------------------------
def backproject(depth: Tensor, K: Tensor) -> Tensor:
    """3D points ``(B, H, W, 3)`` in the camera frame of every pixel of a depth map ``(B, 1, H, W)`` (z, metres)
    with intrinsics ``(B, 3, 3)``: ``z K^-1 (u, v, 1)``, pixel centres at integer ``(u, v)`` (kornia's
    ``depth_to_3d_v2``). Invalid depth (0) gives the camera centre."""
    return depth_to_3d_v2(depth[:, 0], K)


def project(points: Tensor, K: Tensor, z_min: float = 1e-3) -> tuple[Tensor, Tensor]:
    """Pixels ``(B, ..., 2)`` = ``(fx x/z + cx, fy y/z + cy)`` of camera-frame points ``(B, ..., 3)`` with
    intrinsics ``(B, 3, 3)``, and the mask ``(B, ...)`` of points in front of the camera (``z > z_min``, metres).

    Points with ``z <= z_min`` are divided by 1 instead of z, so their (meaningless) pixels stay finite and
    carry finite gradients; use the mask.
    """
    z = points[..., 2]
    front = z > z_min
    z_safe = torch.where(front, z, torch.ones_like(z))
    shape = (K.shape[0],) + (1,) * (points.dim() - 2)
    fx, fy = K[:, 0, 0].reshape(shape), K[:, 1, 1].reshape(shape)
    cx, cy = K[:, 0, 2].reshape(shape), K[:, 1, 2].reshape(shape)
    # K is applied by hand (4 multiply-adds) rather than with kornia's project_points, which divides by any z
    # with |z| > 1e-8 (negative included) and so cannot give the finite, masked values needed here.
    u = fx * points[..., 0] / z_safe + cx
    v = fy * points[..., 1] / z_safe + cy
    return torch.stack([u, v], dim=-1), front


# --- the warp (eq. 1) -------------------------------------------------------------------------------------
def reproject(depth_dst: Tensor, dst_to_src: Tensor, K: Tensor, size_src: tuple[int, int] | torch.Size,
              z_min: float = 1e-3, points_dst: Tensor | None = None,
              K_src: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Where the pixels of the destination frame land in the source frame: ``u_src = K T D(u) K^-1 u``.

    depth_dst ``(B, 1, H, W)`` (z, metres; 0 or non-finite = invalid), dst_to_src ``(B, 4, 4)``, K ``(B, 3, 3)``
    (shared), size_src = (H_s, W_s). Returns pixels ``(B, H, W, 2)`` (u, v) and valid ``(B, 1, H, W)``: valid
    depth, ``z > z_min`` in the source camera and ``0 <= u <= W_s - 1``, ``0 <= v <= H_s - 1`` (all four
    bilinear neighbours are real pixels). ``points_dst`` ``(B, H, W, 3)``: ``backproject(depth_dst, K)`` if
    already computed (several poses, one depth map), with invalid depths as 0. ``K_src`` ``(B, 3, 3)``: the
    source camera's intrinsics when they differ from the destination's ``K`` (default: ``K`` for both).
    """
    Hs, Ws = int(size_src[0]), int(size_src[1])
    depth_ok = (depth_dst > 0) & (depth_dst < math.inf)  # NaN fails both; cheaper than isfinite
    if points_dst is None:
        points_dst = backproject(torch.where(depth_ok, depth_dst, torch.zeros_like(depth_dst)), K)
    points_src = transform_points(dst_to_src, points_dst)
    pixels, front = project(points_src, K if K_src is None else K_src, z_min)
    u, v = pixels[..., 0], pixels[..., 1]
    inside = (u >= 0) & (u <= Ws - 1) & (v >= 0) & (v <= Hs - 1)
    return pixels, depth_ok & (front & inside).unsqueeze(1)


class WarpResult(NamedTuple):
    """Output of :func:`warp`, all on the destination (depth-holding) frame's pixel grid.

    image: ``(B, C, H, W)`` the source image sampled at the projected pixels (0 where ``valid`` is False).
    valid: ``(B, 1, H, W)`` bool: valid depth, in front of the source camera, projected inside the source image.
    pixels: ``(B, H, W, 2)`` projected ``(u, v)`` in the source image (meaningful only where ``valid``).
    """

    image: Tensor
    valid: Tensor
    pixels: Tensor


def warp(image_src: Tensor, depth_dst: Tensor, dst_to_src: Tensor, K: Tensor, z_min: float = 1e-3,
         points_dst: Tensor | None = None, K_src: Tensor | None = None) -> WarpResult:
    """Synthesise the destination view from the source image (inverse warping, eq. 1).

    Each destination pixel ``u_dst`` is back-projected with its depth ``depth_dst`` ``(B, 1, H, W)`` (z, metres,
    0 or non-finite = invalid) and intrinsics ``K`` ``(B, 3, 3)``, moved by ``dst_to_src`` ``(B, 4, 4)`` (maps
    destination-camera points to source-camera points), projected to ``u_src = K T D(u_dst) K^-1 u_dst``, and
    ``image_src`` ``(B, C, H_s, W_s)`` is sampled there bilinearly. Both cameras share ``K`` unless ``K_src``
    ``(B, 3, 3)`` gives the source camera's own intrinsics (e.g. a query image of another size than the
    keyframe holding the depth; the projection then uses ``K_src``).

    For the paper's pair, destination = t-1 (the frame with depth), source = t, ``dst_to_src = T_{t-1 -> t}``:
    the result is ``warped_{t-1}``, I_t seen from camera t-1, to compare with ``I_{t-1}``. This is the only
    direction the paper's data allows (only ``D_{t-1}`` exists) and the one that gives the pose gradients:
    the synthetic image is dense on t-1's grid, and each of its pixels is a bilinear interpolation of I_t at
    ``u_t(pose)``, so ``d warped / d pose = grad I_t(u_t) . d u_t / d pose``. Forward splatting I_{t-1} into
    frame t would need a z-buffer and scatter, which leaves holes and has no gradient with respect to where
    a pixel lands. With both depths the other direction is ``warp(image_prev, depth_cur, T_{t -> t-1}, K)``.

    Pixel convention: pixel centres at integer coordinates, ``(0, 0)`` the top-left centre; kornia's
    ``normalize_pixel_coordinates`` maps centres 0 and W-1 to -1 and +1, which is grid_sample's
    ``align_corners=True`` — the two are used together (mixing them shifts the image by up to half a pixel,
    the monodepth2 pitfall). A pixel is inside when ``0 <= u <= W_s - 1`` and ``0 <= v <= H_s - 1``, so all
    four bilinear neighbours are real pixels. ``points_dst``: see :func:`reproject`.
    """
    pixels, valid = reproject(depth_dst, dst_to_src, K, image_src.shape[-2:], z_min, points_dst, K_src)
    Hs, Ws = image_src.shape[-2:]
    grid = normalize_pixel_coordinates(pixels, Hs, Ws)
    sampled = torch.nn.functional.grid_sample(
        image_src, grid.to(image_src.dtype), mode="bilinear", padding_mode="zeros", align_corners=True
    )
    sampled = torch.where(valid, sampled, torch.zeros_like(sampled))
    return WarpResult(sampled, valid, pixels)


def warp_pair(image_cur: Tensor, depth_prev: Tensor, c2w_prev: Tensor, c2w_cur: Tensor, K: Tensor,
              z_min: float = 1e-3) -> WarpResult:
    """``warped_{t-1}``: I_t ``(B, C, H, W)`` warped onto t-1's grid with D_{t-1} ``(B, 1, H, W)`` and the
    relative pose of two camera-to-world poses ``(B, 4, 4)`` (see :func:`warp`)."""
    return warp(image_cur, depth_prev, relative_transform(c2w_prev, c2w_cur), K, z_min)
