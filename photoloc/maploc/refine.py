"""Photometric refinement of a query pose against RGB-D keyframes: the paper's L_P + L_S (eq. 5, 7) at test time.

Each keyframe holds the depth, so it plays t-1's part and the query t's (photoloc.geometry.warp): the keyframe's
pixels are back-projected with its depth, moved by ``T = inv(c2w_query) @ c2w_keyframe``, projected with the
query's K, the query image is sampled there and compared with the keyframe image on the valid mask:
``cost = lambda_p * L_P + lambda_s * L_S`` (photoloc.losses), L_P and L_S pooled over all keyframes' valid pixels.

Pose update: a right (query-camera-frame) perturbation ``c2w = c2w_current @ Exp(xi)``, ``xi = (rho, omega)``,
rho a translation in metres along the query camera's axes, omega a rotation vector in radians;
``Exp(xi) = [R(omega), rho]`` (the SO(3) x R^3 retraction, first-order equal to se(3)'s exponential).

Optimisers (``RefineConfig.method``): ``"lm"`` Levenberg-Marquardt with the exact gradient (reverse-mode autograd
through the warp and the losses) and a Gauss-Newton matrix built from the query image's derivatives at the warped
pixels (see :func:`_evaluate`); ``"adam"`` a fixed number of Adam steps on the same cost. Both coarse to fine
over ``scales``; the returned pose is the initial one unless the cost at the finest level went down.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from kornia.filters import spatial_gradient
from kornia.geometry.conversions import axis_angle_to_rotation_matrix, normalize_pixel_coordinates
from torch import Tensor

from photoloc.data.camera import RIGID_TOL
from photoloc.errors import DataError
from photoloc.geometry import backproject, invert_pose, transform_points, warp
from photoloc.losses import box3, photometric_loss, ssim_loss
from photoloc.maploc.refine_config import METHODS, RefineConfig

__all__ = ["RefineConfig", "RefineView", "RefineResult", "refine_pose", "METHODS"]

class RefineView(NamedTuple):
    """One keyframe: image ``3xHxW`` float32 RGB in [0, 1]; depth ``1xHxW`` float32 metres (z, 0 = invalid,
    registered to the image); K ``3x3`` intrinsics at HxW; c2w ``4x4`` float64 camera-to-world."""

    image: Tensor
    depth: Tensor
    K: Tensor
    c2w: Tensor


class RefineResult(NamedTuple):
    """Output of :func:`refine_pose`.

    c2w: 4x4 float64 refined query pose (camera-to-world); equal to the initial pose when refinement did not
    lower the cost. cost_init / cost: lambda_p L_P + lambda_s L_S at the initial / returned pose, at the finest
    level. valid_fraction: share of the keyframes' pixels (finest level) that land inside the query at the
    returned pose. iterations: total over the levels. converged: the finest level stopped on its tolerance (or
    at a minimum no step improves) rather than on the iteration limit or a degenerate input. seconds: wall time.
    """

    c2w: np.ndarray
    cost_init: float
    cost: float
    valid_fraction: float
    iterations: int
    converged: bool
    seconds: float


# --- pyramids ----------------------------------------------------------------------------------------------
def _integer_factor(size: tuple[int, int], out: tuple[int, int]) -> int | None:
    """The integer block size f when ``out == size / f`` exactly, else None."""
    (H, W), (h, w) = size, out
    if h > 0 and H % h == 0 and W % w == 0 and H // h == W // w:
        return H // h
    return None


def _resize_image(image: Tensor, out: tuple[int, int]) -> Tensor:
    """``(1, C, H, W)`` -> ``(1, C, h, w)``: block means for an integer factor (matches the depth's), else
    antialiased bilinear (both keep pixel centres at ``(u + 0.5) s - 0.5``)."""
    f = _integer_factor(tuple(image.shape[-2:]), out)
    if f == 1:
        return image
    if f is not None:
        return F.avg_pool2d(image, f)
    return F.interpolate(image, size=out, mode="bilinear", align_corners=False, antialias=True)


def _clean_depth(depth: Tensor, max_step: float) -> Tensor:
    """``(1, 1, H, W)`` metres with object edges and non-finite values set to 0 (invalid).

    A pixel is on an edge when its depth and a 4-neighbour's differ by more than ``max_step`` of the depth (a
    slanted surface changes by well under 1 % between neighbours); edge pixels and their 8 neighbours are
    dropped: their colours mix two surfaces, and an averaged depth there would be a floating point.
    """
    valid = (depth > 0) & (depth < math.inf)
    d0 = torch.where(valid, depth, torch.zeros_like(depth))
    jump_u = (d0[..., :, 1:] - d0[..., :, :-1]).abs() > max_step * torch.minimum(d0[..., :, 1:], d0[..., :, :-1])
    jump_v = (d0[..., 1:, :] - d0[..., :-1, :]).abs() > max_step * torch.minimum(d0[..., 1:, :], d0[..., :-1, :])
    edge = torch.zeros_like(valid)
    edge[..., :, 1:] |= jump_u
    edge[..., :, :-1] |= jump_u
    edge[..., 1:, :] |= jump_v
    edge[..., :-1, :] |= jump_v
    edge = F.max_pool2d(edge.to(depth.dtype), 3, stride=1, padding=1) > 0
    return torch.where(valid & ~edge, d0, torch.zeros_like(d0))


def _resize_depth(depth: Tensor, out: tuple[int, int]) -> Tensor:
    """Cleaned depth ``(1, 1, H, W)`` (0 = invalid, see :func:`_clean_depth`) -> ``(1, 1, h, w)``: for an
    integer factor each block's mean of its valid depths, kept where >= 3/4 of the block is valid; any other
    size samples the nearest pixel."""
    f = _integer_factor(tuple(depth.shape[-2:]), out)
    if f == 1:
        return depth
    if f is None:
        return F.interpolate(depth, size=out, mode="nearest-exact")
    valid = (depth > 0).to(depth.dtype)
    count = F.avg_pool2d(valid, f)
    mean = F.avg_pool2d(depth, f) / count.clamp_min(1e-6)
    return torch.where(count >= 0.75, mean, torch.zeros_like(mean))


def _scale_K(K: Tensor, size: tuple[int, int], out: tuple[int, int]) -> Tensor:
    """Intrinsics at ``out`` of ``K`` at ``size`` (pixel centres: ``u -> (u + 0.5) s - 0.5``)."""
    sy, sx = out[0] / size[0], out[1] / size[1]
    K = K.clone()
    K[0, 0], K[0, 1], K[0, 2] = K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5
    K[1, 1], K[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
    return K


class _KeyLevel(NamedTuple):
    """Keyframes of one size at one level, batched: B = number of keyframes."""

    target: Tensor  # (B, 3, h, w) keyframe images
    depth: Tensor  # (B, 1, h, w) metres
    points: Tensor  # (B, h, w, 3) keyframe-camera points (0 where invalid)
    K: Tensor  # (B, 3, 3)
    c2w: Tensor  # (B, 4, 4) float64


class _QueryLevel(NamedTuple):
    image: Tensor  # (1, 3, h, w)
    grad: Tensor  # "central": (1, 6, h, w) d/du and d/dv; "bilinear": (1, 3, h, w - 1) forward differences in u
    grad_v: Tensor | None  # "bilinear": (1, 3, h - 1, w) forward differences in v
    K: Tensor  # (1, 3, 3)


def _key_levels(views: Sequence[RefineView], scale: float, cfg: RefineConfig) -> list[_KeyLevel]:
    """The keyframes (depth cleaned by :func:`_clean_depth`) at ``scale`` of their resolution, batched by size."""
    groups: dict[tuple[int, int], list] = {}
    for view in views:
        H, W = view.image.shape[-2:]
        out = (max(2, round(H * scale)), max(2, round(W * scale)))
        K = _scale_K(view.K, (H, W), out)
        groups.setdefault(out, []).append((_resize_image(view.image[None], out),
                                           _resize_depth(view.depth[None], out), K, view.c2w))
    levels = []
    for items in groups.values():
        target, depth = torch.cat([i[0] for i in items]), torch.cat([i[1] for i in items])
        K = torch.stack([i[2] for i in items])
        levels.append(_KeyLevel(target, depth, backproject(depth, K), K, torch.stack([i[3] for i in items])))
    return levels


def _query_level(query: Tensor, K_query: Tensor, out: tuple[int, int], cfg: RefineConfig) -> _QueryLevel:
    image = _resize_image(query[None], out)
    K = _scale_K(K_query, tuple(query.shape[-2:]), out)[None]
    if cfg.gradients == "central":
        g = spatial_gradient(image, mode="diff", normalized=True)  # (1, 3, 2, h, w): (I[u+1] - I[u-1]) / 2
        return _QueryLevel(image, torch.cat([g[:, :, 0], g[:, :, 1]], dim=1), None, K)
    return _QueryLevel(image, image[..., 1:] - image[..., :-1], image[..., 1:, :] - image[..., :-1, :], K)


# --- the cost and its Gauss-Newton system --------------------------------------------------------------------
def _affine(target: Tensor, warped: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """Per-keyframe, per-channel gain a ``(B, 3, 1, 1)`` and offset b of the least-squares fit
    ``target ~ a warped + b`` on ``mask``; the gain is kept within [0.25, 4], (1, 0) without contrast."""
    m = mask.to(warped.dtype)
    n = m.sum(dim=(2, 3), keepdim=True).clamp_min(1)
    mw = (warped * m).sum(dim=(2, 3), keepdim=True) / n
    mt = (target * m).sum(dim=(2, 3), keepdim=True) / n
    var = (((warped - mw) * m) ** 2).sum(dim=(2, 3), keepdim=True) / n
    cov = ((warped - mw) * (target - mt) * m).sum(dim=(2, 3), keepdim=True) / n
    ok = (var > 1e-6) & (n >= 16)
    a = torch.where(ok, cov / var.clamp_min(1e-6), torch.ones_like(var)).clamp(0.25, 4.0)
    b = torch.where(ok, mt - a * mw, torch.zeros_like(mt))
    return a, b


class _Eval(NamedTuple):
    cost: float
    valid_fraction: float
    H: np.ndarray | None  # (6, 6) Gauss-Newton matrix
    g: np.ndarray | None  # (6,) gradient


def _transform(c2w_query: Tensor, key: _KeyLevel) -> Tensor:
    """``T = inv(c2w_query) @ c2w_keyframe`` ``(B, 4, 4)`` float32 (keyframe camera -> query camera)."""
    return (invert_pose(c2w_query)[None] @ key.c2w).to(torch.float32)


def _warp(query: _QueryLevel, key: _KeyLevel, T: Tensor, cfg: RefineConfig):
    B = key.target.shape[0]
    return warp(query.image.expand(B, -1, -1, -1), key.depth, T, key.K, cfg.z_min, key.points,
                query.K.expand(B, 3, 3))


def _cost_terms(c2w_query: Tensor, query: _QueryLevel, keys: Sequence[_KeyLevel], cfg: RefineConfig):
    """(cost tensor, valid pixels, all pixels, WarpResult per keyframe group): lambda_p L_P + lambda_s L_S pooled
    over the keyframes' valid pixels (photoloc.losses, SSIM with the 3x3 window), differentiable in
    ``c2w_query`` ``(4, 4)`` float64."""
    lp_sum = ls_sum = query.image.new_zeros(())
    n_valid, n_all = 0, 0
    warps = []
    for key in keys:
        res = _warp(query, key, _transform(c2w_query, key), cfg)
        warps.append(res)
        n = int(res.valid.sum())
        n_valid, n_all = n_valid + n, n_all + res.valid.numel()
        if n == 0:
            continue
        warped = res.image
        if cfg.affine_brightness:
            a, b = _affine(key.target, warped.detach(), res.valid)
            warped = a * warped + b
        if cfg.lambda_p > 0:
            lp_sum = lp_sum + photometric_loss(key.target, warped, res.valid) * n
        if cfg.lambda_s > 0:
            ls_sum = ls_sum + ssim_loss(key.target, warped, res.valid, "avgpool3") * n
    cost = (cfg.lambda_p * lp_sum + cfg.lambda_s * ls_sum) / max(n_valid, 1)
    return cost, n_valid, n_all, warps


def _image_derivatives(query: _QueryLevel, pixels: Tensor, B: int) -> tuple[Tensor, Tensor]:
    """d I_query / du and d I_query / dv ``(B, 3, h, w)`` at the warped ``pixels`` ``(B, h, w, 2)``."""
    h, w = query.image.shape[-2:]
    u, v = pixels[..., 0], pixels[..., 1]
    if query.grad_v is None:  # central differences sampled bilinearly
        g = F.grid_sample(query.grad.expand(B, -1, -1, -1), normalize_pixel_coordinates(pixels, h, w),
                          mode="bilinear", padding_mode="border", align_corners=True)
        return g[:, :3], g[:, 3:]
    # the exact derivative of bilinear interpolation: forward differences at the cell's corner column / row
    u0 = u.floor().clamp(0, w - 2)
    v0 = v.floor().clamp(0, h - 2)
    grid_u = normalize_pixel_coordinates(torch.stack([u0, v], dim=-1), h, w - 1)
    grid_v = normalize_pixel_coordinates(torch.stack([u, v0], dim=-1), h - 1, w)
    gu = F.grid_sample(query.grad.expand(B, -1, -1, -1), grid_u, mode="bilinear", padding_mode="border",
                       align_corners=True)
    gv = F.grid_sample(query.grad_v.expand(B, -1, -1, -1), grid_v, mode="bilinear", padding_mode="border",
                       align_corners=True)
    return gu, gv


def _pixel_jacobian(query: _QueryLevel, key: _KeyLevel, T: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """d u / d xi and d v / d xi ``(6, B, h, w)`` (0 outside ``mask``) of the right perturbation
    (``X' = R(omega)^T (X - rho)``, so ``dX'/dxi = [-I, [X]_x]``)."""
    X = transform_points(T, key.points)  # (B, h, w, 3) query-camera points
    x, y = X[..., 0], X[..., 1]
    m = mask[:, 0]
    iz = torch.where(m, 1.0 / torch.where(m, X[..., 2], torch.ones_like(X[..., 2])), torch.zeros_like(x))
    fx, fy = query.K[0, 0, 0], query.K[0, 1, 1]
    xz, yz = x * iz, y * iz
    on = m.to(x.dtype)
    zero = torch.zeros_like(iz)
    du = torch.stack([-fx * iz, zero, fx * xz * iz, fx * xz * yz, -fx * (1 + xz * xz) * on, fx * yz])
    dv = torch.stack([zero, -fy * iz, fy * yz * iz, fy * (1 + yz * yz) * on, -fy * xz * yz, -fy * xz])
    return du, dv


def _ssim_denominators(x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
    """q1 = mu_x^2 + mu_y^2 + C1 and q2 = sigma_x^2 + sigma_y^2 + C2 ``(B, C, h, w)`` of
    photoloc.losses.ssim_avgpool3's 3x3 windows."""
    c1, c2 = 0.01**2, 0.03**2
    mu_x, mu_y, e_xx, e_yy = box3(torch.cat([x, y, x * x, y * y], dim=1)).chunk(4, dim=1)
    q1 = mu_x * mu_x + mu_y * mu_y + c1
    q2 = ((e_xx - mu_x * mu_x) + (e_yy - mu_y * mu_y)).clamp_min(0) + c2
    return q1, q2


def _linear_retract(c2w: Tensor, xi: Tensor) -> Tensor:
    """``c2w @ [I + [omega]_x, rho]``: the first-order retraction, for the gradient at ``xi = 0`` (kornia's
    Rodrigues formula has no finite gradient at a zero angle)."""
    zero = xi.new_zeros(())
    wx, wy, wz = xi[3], xi[4], xi[5]
    top = torch.stack([torch.stack([zero, -wz, wy, xi[0]]), torch.stack([wz, zero, -wx, xi[1]]),
                       torch.stack([-wy, wx, zero, xi[2]])])
    delta = torch.eye(4, dtype=xi.dtype) + torch.cat([top, xi.new_zeros(1, 4)])
    return c2w @ delta


def _evaluate(c2w_query: Tensor, query: _QueryLevel, keys: Sequence[_KeyLevel], cfg: RefineConfig,
              jacobian: bool) -> _Eval:
    """The cost at ``c2w_query`` and, with ``jacobian``, its gradient over xi and a Gauss-Newton matrix.

    The gradient is exact (reverse-mode autograd through the warp and photoloc.losses). The Gauss-Newton
    matrix is ``sum_j D_j M_j D_j^T`` with D_j = d(u, v)/d xi ``(6, 2)`` at keyframe pixel j and M_j a 2x2
    metric from the query image's derivatives there: L1 with IRLS weights ``1 / (2 max(|e|, cost_floor))``,
    SSIM from its second-order expansion ``(1 - S) / 2 ~ m^2 / (2 q1) + v / (2 q2)`` in the window's mean m
    and variance v of ``warped - target`` (q1, q2 its luminance and contrast denominators), whose Jacobian gives
    ``sum_j t_j t_j^T box(mask / q2)_j + sum_i box(t)_i box(t)_i^T (1/q1 - 1/q2)_i`` for a tangent image t,
    with ``box(t) ~ D box(grad I)`` (D varies slowly across a 3x3 window). PSD by construction, unlike the
    ``J_d J_d^T / d`` form, which vanishes at SSIM's minimum.
    """
    if not jacobian:
        with torch.no_grad():
            cost, n_valid, n_all, _ = _cost_terms(c2w_query, query, keys, cfg)
        return _Eval(float(cost), n_valid / max(n_all, 1), None, None)
    xi = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    with torch.enable_grad():
        c2w_xi = _linear_retract(c2w_query, xi)
        cost, n_valid, n_all, warps = _cost_terms(c2w_xi, query, keys, cfg)
        if n_valid == 0 or not cost.requires_grad:
            return _Eval(float(cost.detach()), 0.0, np.zeros((6, 6)), np.zeros(6))
        (g,) = torch.autograd.grad(cost, xi)
    H = torch.zeros(6, 6, dtype=torch.float64)
    with torch.no_grad():
        for key, res in zip(keys, warps):
            T = _transform(c2w_query, key)
            mask = res.valid
            if not bool(mask.any()):
                continue
            B = key.target.shape[0]
            gu, gv = _image_derivatives(query, res.pixels, B)
            warped = res.image.detach()
            if cfg.affine_brightness:
                a, b = _affine(key.target, warped, mask)
                warped, gu, gv = a * warped + b, a * gu, a * gv
            on = mask.to(gu.dtype)
            gu, gv = gu * on, gv * on
            m00 = m01 = m11 = torch.zeros_like(gu[:, 0])
            if cfg.lambda_p > 0:
                e = key.target - warped
                sg = -torch.sign(e)
                pu, pv = (sg * gu).mean(dim=1), (sg * gv).mean(dim=1)  # d pe / d(u, v), pe = mean_c |e|
                w = (cfg.lambda_p / n_valid) / (2 * e.abs().mean(dim=1).clamp_min(cfg.cost_floor))
                m00, m01, m11 = m00 + w * pu * pu, m01 + w * pu * pv, m11 + w * pv * pv
            if cfg.lambda_s > 0:
                filled = torch.where(mask, warped, key.target)  # as photoloc.losses.ssim_loss
                q1, q2 = _ssim_denominators(key.target, filled)
                s = cfg.lambda_s / (3 * n_valid)
                w_j = s * box3(on.expand_as(q2) / q2)
                w_i = s * on * (1.0 / q1 - 1.0 / q2)
                bu, bv = box3(torch.cat([gu, gv], dim=1)).chunk(2, dim=1)
                m00 = m00 + (w_j * gu * gu + w_i * bu * bu).sum(dim=1)
                m01 = m01 + (w_j * gu * gv + w_i * bu * bv).sum(dim=1)
                m11 = m11 + (w_j * gv * gv + w_i * bv * bv).sum(dim=1)
            du, dv = _pixel_jacobian(query, key, T, mask)
            du, dv = du.reshape(6, -1).double(), dv.reshape(6, -1).double()
            m00, m01, m11 = m00.reshape(-1).double(), m01.reshape(-1).double(), m11.reshape(-1).double()
            cross = (du * m01) @ dv.T
            H += (du * m00) @ du.T + cross + cross.T + (dv * m11) @ dv.T
    return _Eval(float(cost.detach()), n_valid / max(n_all, 1), H.numpy(), g.numpy())


# --- pose updates -------------------------------------------------------------------------------------------
def _retract(c2w: Tensor, xi: Tensor) -> Tensor:
    """``c2w @ [R(omega), rho]`` for ``xi = (rho, omega)`` ``(6,)`` (float64, differentiable)."""
    R = axis_angle_to_rotation_matrix(xi[None, 3:])[0]
    top = torch.cat([R, xi[:3, None]], dim=1)
    delta = torch.cat([top, torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=xi.dtype)], dim=0)
    return c2w @ delta


def _lm_level(c2w: Tensor, query: _QueryLevel, keys: Sequence[_KeyLevel], cfg: RefineConfig, iterations: int,
              first: _Eval | None = None) -> tuple[Tensor, _Eval, int, bool]:
    """Levenberg-Marquardt on one level from ``c2w``: (pose, its evaluation, iterations, converged)."""
    cur = first if first is not None and first.H is not None else _evaluate(c2w, query, keys, cfg, True)
    mu = cfg.damping
    used = 0
    while used < iterations:
        Hm, g = cur.H, cur.g
        diag = np.diag(Hm)
        if not (np.isfinite(Hm).all() and np.isfinite(g).all()) or diag.max(initial=0.0) <= 1e-18:
            return c2w, cur, used, False  # no texture or no valid pixel: nothing to follow
        A = Hm + mu * np.diag(diag) + 1e-12 * diag.max() * np.eye(6)
        try:
            delta = -np.linalg.solve(A, g)
        except np.linalg.LinAlgError:
            return c2w, cur, used, False
        used += 1
        c2w_new = _retract(c2w, torch.from_numpy(delta))
        new = _evaluate(c2w_new, query, keys, cfg, True)
        small = np.linalg.norm(delta[:3]) < cfg.tolerance_m and np.linalg.norm(delta[3:]) < cfg.tolerance_rad
        if new.cost < cur.cost and new.valid_fraction > 0:
            gain = (cur.cost - new.cost) / max(cur.cost, 1e-12)
            c2w, cur = c2w_new, new
            mu = max(mu / 10, 1e-9)
            if small or gain < cfg.tolerance_cost:
                return c2w, cur, used, True
        else:
            if small:  # even a negligible step does not lower the cost: at the minimum
                return c2w, cur, used, True
            mu *= 10
            if mu > 1e6:
                return c2w, cur, used, True
    return c2w, cur, used, False


def _adam_level(c2w: Tensor, query: _QueryLevel, keys: Sequence[_KeyLevel], cfg: RefineConfig,
                iterations: int, lr_scale: float) -> tuple[Tensor, _Eval, int, bool]:
    """``iterations`` Adam steps on xi from ``c2w`` (learning rates times ``lr_scale``); returns the best pose
    seen."""
    rho = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    omega = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([{"params": [rho], "lr": cfg.adam_lr_m * lr_scale},
                            {"params": [omega], "lr": cfg.adam_lr_rad * lr_scale}])
    best_cost, best_xi, best_valid = math.inf, torch.zeros(6, dtype=torch.float64), 0.0
    for _ in range(iterations):
        opt.zero_grad()
        xi = torch.cat([rho, omega])
        cost, n_valid, n_all, _ = _cost_terms(_retract(c2w, xi), query, keys, cfg)
        value = float(cost.detach())
        if n_valid > 0 and value < best_cost:
            best_cost, best_xi, best_valid = value, xi.detach().clone(), n_valid / max(n_all, 1)
        if n_valid == 0 or not cost.requires_grad:
            break
        cost.backward()
        if not (torch.isfinite(rho.grad).all() and torch.isfinite(omega.grad).all()):
            break
        opt.step()
    with torch.no_grad():
        c2w_best = _retract(c2w, best_xi)
    return c2w_best, _Eval(best_cost if math.isfinite(best_cost) else 0.0, best_valid, None, None), iterations, False


# --- entry point -------------------------------------------------------------------------------------------
def _as_image(t: Tensor, what: str) -> Tensor:
    if not isinstance(t, Tensor) or t.dim() != 3 or t.shape[0] != 3 or min(t.shape[1:]) < 2:
        raise DataError(f"{what} must be a 3xHxW tensor (RGB in [0, 1]); got "
                        f"{tuple(t.shape) if isinstance(t, Tensor) else type(t).__name__}")
    t = t.detach().to(torch.float32)
    if not bool(torch.isfinite(t.sum())):
        raise DataError(f"{what} has NaN or Inf values")
    return t


def _as_K(K, what: str) -> Tensor:
    K = torch.as_tensor(K).detach().to(torch.float32)
    if K.shape != (3, 3) or not bool(torch.isfinite(K).all()) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise DataError(f"{what} must be a finite 3x3 intrinsics matrix with positive focal lengths")
    return K


def _as_pose(c2w, what: str) -> Tensor:
    """A finite 4x4 rigid transform as float64; a rotation off orthonormal by up to 1e-2 (poses stored as text,
    e.g. 7-Scenes') is projected onto SO(3) (SVD), more is a DataError."""
    c2w = torch.as_tensor(np.asarray(c2w, dtype=np.float64) if not isinstance(c2w, Tensor) else c2w)
    c2w = c2w.detach().to(torch.float64).clone()
    if c2w.shape != (4, 4) or not bool(torch.isfinite(c2w).all()):
        raise DataError(f"{what} must be a finite 4x4 camera-to-world matrix; got shape {tuple(c2w.shape)}")
    R = c2w[:3, :3]
    if float((R.T @ R - torch.eye(3, dtype=torch.float64)).abs().max()) > RIGID_TOL or float(torch.det(R)) <= 0:
        raise DataError(f"{what} is not a rigid transform (its rotation is not orthonormal)")
    U, _, Vh = torch.linalg.svd(R)
    c2w[:3, :3] = U @ Vh
    c2w[3] = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)
    return c2w


def _check_view(view: RefineView, i: int) -> RefineView:
    what = f"keyframe {i}"
    image = _as_image(view.image, f"{what} image")
    depth = view.depth
    if not isinstance(depth, Tensor) or depth.shape != (1, *image.shape[1:]):
        raise DataError(f"{what} depth must be a 1xHxW tensor matching its image {tuple(image.shape[1:])}; got "
                        f"{tuple(depth.shape) if isinstance(depth, Tensor) else type(depth).__name__}")
    depth = depth.detach().to(torch.float32)
    return RefineView(image, depth, _as_K(view.K, f"{what} K"), _as_pose(view.c2w, f"{what} c2w"))


def _textured(image: Tensor) -> bool:
    return float(image.std()) > 1e-3


def refine_pose(query: Tensor, K_query: Tensor, views: Sequence[RefineView], c2w_init: np.ndarray,
                cfg: RefineConfig = RefineConfig()) -> RefineResult:
    """Refine the query's camera-to-world pose by minimising ``lambda_p L_P + lambda_s L_S`` against ``views``.

    query: ``3xHqxWq`` float32 RGB in [0, 1]; K_query: its ``3x3`` intrinsics; views: keyframes (best first, at
    most ``cfg.max_keyframes`` used); c2w_init: ``4x4`` float64 initial pose. Degenerate input (no keyframe,
    no valid pixel, a texture-less image, too little overlap) returns ``c2w_init`` with ``converged=False``;
    the returned pose never has a higher cost (finest level) than ``c2w_init``. Malformed tensors (shapes, NaN,
    a non-rigid pose) raise DataError.
    """
    start = time.perf_counter()
    query = _as_image(query, "query image")
    K_query = _as_K(K_query, "query K")
    c2w0 = _as_pose(c2w_init, "initial pose c2w_init")
    views = [_check_view(v, i) for i, v in enumerate(list(views)[: cfg.max_keyframes])]
    init = np.array(c2w_init, dtype=np.float64)  # given up: exactly the caller's pose back

    def give_up(cost: float = 0.0, valid: float = 0.0, iterations: int = 0) -> RefineResult:
        return RefineResult(init, cost, cost, valid, iterations, False, time.perf_counter() - start)

    with torch.no_grad():
        views = [v._replace(depth=_clean_depth(v.depth[None], cfg.max_depth_step)[0]) for v in views]
    views = [v for v in views if _textured(v.image) and int((v.depth > 0).sum()) >= 16]
    if not views:
        return give_up()
    with torch.no_grad():
        ref_w = views[0].image.shape[-1]
        Hq, Wq = query.shape[-2:]
        levels = []
        for scale in cfg.scales:
            keys = _key_levels(views, scale, cfg)
            s = scale * ref_w / Wq
            out = (max(2, round(Hq * s)), max(2, round(Wq * s)))
            levels.append((_query_level(query, K_query, out, cfg), keys))
        finest_query, finest_keys = levels[-1]
        first = _evaluate(c2w0, finest_query, finest_keys, cfg, cfg.method == "lm" and len(levels) == 1)
    if first.valid_fraction < max(cfg.min_valid_fraction, 1e-9) or not _textured(query):
        return give_up(first.cost, first.valid_fraction)
    c2w, total, converged = c2w0, 0, False
    last = first
    for (qlevel, keys), iterations, scale in zip(levels, cfg.iterations_per_scale(), cfg.scales):
        if cfg.method == "lm":
            with torch.no_grad():
                start_eval = first if qlevel is finest_query else None
                c2w, last, used, converged = _lm_level(c2w, qlevel, keys, cfg, iterations, start_eval)
        else:
            # a step of the same size in pixels at every level: learning rates proportional to the pixel size
            lr_scale = (cfg.scales[0] / scale) ** cfg.adam_lr_decay
            c2w, last, used, converged = _adam_level(c2w, qlevel, keys, cfg, iterations, lr_scale)
        total += used
    # lm's last evaluation is the returned pose's on the finest level
    final = last if cfg.method == "lm" else _evaluate(c2w, finest_query, finest_keys, cfg, False)
    if not final.cost < first.cost or not np.isfinite(c2w.numpy()).all():
        # refinement did not help: the initial pose back
        return RefineResult(init, first.cost, first.cost, first.valid_fraction, total, converged and
                            final.cost == first.cost, time.perf_counter() - start)
    return RefineResult(c2w.numpy().copy(), first.cost, final.cost, final.valid_fraction, total, converged,
                        time.perf_counter() - start)
