"""The training losses of Tian et al. 2019: L_D (eq. 3-4), the mask M (eq. 5) with self-adaption, L_P (eq. 5),
L_S (eq. 7) and the total L (eq. 8), as a config dataclass and an nn.Module.

Normalisations (the lambdas only mean something with them):
- L_P = (1 / N) sum over masked pixels p of (1/C) sum_c |I_{t-1}(p, c) - warped_{t-1}(p, c)|, colours in [0, 1]:
  the mean over the valid pixels and the 3 channels, pooled over the batch (N = masked pixels of all pairs).
- L_S = the mean of clamp((1 - SSIM) / 2, 0, 1) over the same pixels and channels.
- L_D = L_D(I_{t-1}) + L_D(I_t), each the batch mean of ||x - x^||_2 + beta ||q - q^||_2 (metres, unit q).
A batch whose mask is empty gives L_P = L_S = 0 with zero gradient (never NaN or Inf).

The comparison is ``I_{t-1}`` vs ``warped_{t-1}`` (I_t sampled at the pixels where t-1's pixels land, see
photoloc.geometry.warp); the paper's eq. 5 and 7 name the same pair "I_t vs warped_{t-1}".
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

import kornia
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from photoloc.errors import ConfigError, DataError
from photoloc.geometry import (
    WarpResult,
    backproject,
    normalize_quaternion,
    pose_to_matrix,
    relative_transform,
    reproject,
    warp,
)

__all__ = [
    "LossConfig",
    "GeometryAwareLoss",
    "PoseLoss",
    "photometric_error",
    "masked_mean",
    "ssim_kornia",
    "ssim_avgpool3",
    "self_adaption_mask",
    "robust_mask",
    "photometric_loss",
    "ssim_loss",
]

STRATEGIES = ("self_supervised", "gt_current")
ADAPTIVE = ("gt", "flow", "off")
SSIM_KINDS = ("kornia", "avgpool3", "kornia_nchw")


@dataclass
class LossConfig:
    """Every setting of :class:`GeometryAwareLoss`. Defaults are the paper's (section IV-B) where it gives one.

    lambda_d, lambda_p, lambda_s: weights of eq. 8 (paper: 1, 0.01, 0.1). A term with weight 0 is skipped
        (not computed, absent from the output) unless ``log_unweighted`` is set, then computed without gradient.
    beta: the fixed weight of the quaternion error in eq. 4 (paper: 3).
    learn_beta: learn the weighting online (Kendall et al. 2017, homoscedastic uncertainty) instead:
        ``L_D = L_x exp(-s_x) + s_x + L_q exp(-s_q) + s_q`` with learnable ``s_x``, ``s_q`` (give the module's
        parameters to the optimiser); reported beta = ``exp(s_x - s_q)``.
    s_x_init, s_q_init: their initial values; the default ``s_q = -ln 3`` starts at the paper's beta = 3
        (Kendall et al. start at ``s_q = -3``, beta ~ 20).
    normalize_quaternion_in_ld: compare the normalised predicted quaternion in L_D (True), or the raw output.
    strategy: relative pose for the warp (section IV-F): ``"self_supervised"`` (default, from both predicted
        poses; gradients reach both) or ``"gt_current"`` (predicted pose of t-1, ground-truth pose of t).
    adaptive: self-adaption (section III-C), see :func:`self_adaption_mask`: ``"gt"`` (default), ``"flow"``
        (the literal reading) or ``"off"``; ``adaptive_threshold_px`` is h (paper: 10), in pixels of the batch's
        images (L1 distance).
    robust_drop_fraction: drop this fraction of each pair's masked pixels with the largest photometric error
        (moving objects; "ignore the pixels with large photometric errors"); 0 = off.
    ssim: ``"kornia"`` (kornia.metrics.ssim, Gaussian sigma = 1.5, ``ssim_window`` taps), ``"avgpool3"``
        (3x3 box window, monodepth2-style, cheaper) or ``"kornia_nchw"`` (the same kornia SSIM called on the
        tensors as they come, NCHW, as peers call it: same values, slower on the CPU; the benchmarks' peer loop).
    ssim_window: kornia's window size. Default 7: with kornia's fixed sigma = 1.5 it keeps +-2 sigma (~95 % of
        each axis' weight), so it stays close to the classic 11-tap SSIM while being cheaper and letting less of
        the masked-out border into each pixel (figures: benchmarks/results/losses.md). 11 = Wang et al. 2004.
    z_min: points with camera-t z <= z_min (metres) are "behind camera t" and masked.
    bidirectional: when the batch has ``depth_cur``, also warp I_{t-1} onto t's grid with D_t and pool both
        directions into L_P and L_S.
    log_unweighted: compute zero-weight terms (without gradient) for logging.
    """

    lambda_d: float = 1.0
    lambda_p: float = 0.01
    lambda_s: float = 0.1
    beta: float = 3.0
    learn_beta: bool = False
    s_x_init: float = 0.0
    s_q_init: float = -math.log(3.0)
    normalize_quaternion_in_ld: bool = True
    strategy: str = "self_supervised"
    adaptive: str = "gt"
    adaptive_threshold_px: float = 10.0
    robust_drop_fraction: float = 0.0
    ssim: str = "kornia"
    ssim_window: int = 7
    z_min: float = 1e-3
    bidirectional: bool = False
    log_unweighted: bool = False

    def __post_init__(self) -> None:
        for name in ("lambda_d", "lambda_p", "lambda_s", "beta", "adaptive_threshold_px", "z_min",
                     "s_x_init", "s_q_init", "robust_drop_fraction"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise ConfigError(f"loss setting {name}={value!r}: must be a finite number")
        for name in ("lambda_d", "lambda_p", "lambda_s", "beta"):
            if getattr(self, name) < 0:
                raise ConfigError(f"loss setting {name}={getattr(self, name)!r}: must be >= 0")
        if self.adaptive_threshold_px <= 0:
            raise ConfigError(f"loss setting adaptive_threshold_px={self.adaptive_threshold_px!r}: must be > 0")
        if self.z_min <= 0:
            raise ConfigError(f"loss setting z_min={self.z_min!r}: must be > 0 (metres)")
        if not 0 <= self.robust_drop_fraction < 1:
            raise ConfigError(f"loss setting robust_drop_fraction={self.robust_drop_fraction!r}: must be in [0, 1)")
        for name, allowed in (("strategy", STRATEGIES), ("adaptive", ADAPTIVE), ("ssim", SSIM_KINDS)):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"loss setting {name}={getattr(self, name)!r}: must be one of {', '.join(allowed)}")
        if not isinstance(self.ssim_window, int) or isinstance(self.ssim_window, bool) or self.ssim_window < 3 \
                or self.ssim_window % 2 == 0:
            raise ConfigError(f"loss setting ssim_window={self.ssim_window!r}: must be an odd integer >= 3")

    @classmethod
    def from_dict(cls, values: Mapping[str, object]) -> "LossConfig":
        """Build from a mapping (e.g. a YAML section); an unknown key is a ConfigError naming it."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"unknown loss setting(s): {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        return cls(**values)  # type: ignore[arg-type]


# --- per-pixel pieces ------------------------------------------------------------------------------------
def photometric_error(target: Tensor, warped: Tensor) -> Tensor:
    """Per-pixel L1 colour error ``(B, 1, H, W)``: the mean over channels of ``|target - warped|``."""
    return (target - warped).abs().mean(dim=1, keepdim=True)


def masked_mean(values: Tensor, mask: Tensor) -> Tensor:
    """Mean of ``values`` ``(B, C, H, W)`` over the pixels where ``mask`` ``(B, 1, H, W)`` is True and over the
    channels, pooled over the batch; 0 (with zero gradient, no NaN) when the mask is empty."""
    total = torch.where(mask, values, torch.zeros_like(values)).sum()
    count = mask.sum() * values.shape[1]
    return total / count.clamp_min(1).to(values.dtype)


def ssim_kornia(x: Tensor, y: Tensor, window: int = 7) -> Tensor:
    """SSIM map ``(B, C, H, W)`` of images in [0, 1], kornia's Gaussian window (sigma 1.5, ``window`` taps,
    reflect padding, C1 = 0.01^2, C2 = 0.03^2).

    float32 CPU images are handed to kornia in channels-last layout: oneDNN then runs the depthwise
    convolutions without re-blocking the channels, which halves the forward+backward time (6 pairs at
    240x320: 281 -> 138 ms on one core here) for bit-identical values and gradients. float64 has no oneDNN
    convolution and is slower that way, so it stays NCHW.
    """
    if x.device.type == "cpu" and x.dtype == torch.float32 and y.dtype == torch.float32:
        x = x.contiguous(memory_format=torch.channels_last)
        y = y.contiguous(memory_format=torch.channels_last)
    return kornia.metrics.ssim(x, y, window, max_val=1.0)


def box3(t: Tensor) -> Tensor:
    """3x3 mean of ``(B, C, H, W)`` with reflect padding: a depthwise convolution with a 1/9 kernel.

    Not ``avg_pool2d(3, stride=1)``, shifted-slice sums or kornia.filters.box_blur: on the CPU oneDNN's depthwise
    convolution was the fastest of them forward+backward when measured (that comparison is not yet a benchmark;
    the SSIM variants' timings are in benchmarks/results/losses.md).
    """
    C = t.shape[1]
    weight = torch.full((C, 1, 3, 3), 1.0 / 9.0, dtype=t.dtype, device=t.device)
    padded = F.pad(t, (1, 1, 1, 1), mode="reflect")
    if t.device.type == "cpu" and t.dtype == torch.float32:
        padded = padded.contiguous(memory_format=torch.channels_last)
    return F.conv2d(padded, weight, groups=C)


def ssim_avgpool3(x: Tensor, y: Tensor) -> Tensor:
    """SSIM map ``(B, C, H, W)`` of images in [0, 1] with a 3x3 box window and reflect padding (monodepth2's
    variant; C1 = 0.01^2, C2 = 0.03^2, population variances).

    Written here because no library has this variant (kornia's SSIM window is Gaussian). The moments of ``x``
    and those involving ``y`` are filtered as two stacks, so when only ``y`` needs a gradient (the warped
    image) the backward pass skips ``x``'s moments.
    """
    c1, c2 = 0.01**2, 0.03**2
    mu_x, e_xx = box3(torch.cat([x, x * x], dim=1)).chunk(2, dim=1)
    mu_y, e_yy, e_xy = box3(torch.cat([y, y * y, x * y], dim=1)).chunk(3, dim=1)
    mu_xx, mu_yy, mu_xy = mu_x * mu_x, mu_y * mu_y, mu_x * mu_y
    num = (2 * mu_xy + c1) * (2 * (e_xy - mu_xy) + c2)
    den = (mu_xx + mu_yy + c1) * ((e_xx - mu_xx) + (e_yy - mu_yy) + c2)
    return num / den


def pixel_grid(height: int, width: int, like: Tensor) -> Tensor:
    """Pixel centres ``(1, H, W, 2)`` as ``(u, v)`` in the dtype and on the device of ``like``."""
    v, u = torch.meshgrid(
        torch.arange(height, dtype=like.dtype, device=like.device),
        torch.arange(width, dtype=like.dtype, device=like.device),
        indexing="ij",
    )
    return torch.stack([u, v], dim=-1)[None]


def self_adaption_mask(pixels: Tensor, reference: Tensor, threshold_px: float) -> Tensor:
    """``(B, 1, H, W)`` True where ``||pixels - reference||_1 <= threshold_px`` (pixels ``(B, H, W, 2)``).

    Section III-C: "a photometric error is used for back-propagation only when the projection point u_{t-1}
    and u_t satisfies ||u_t - u_{t-1}||_1 <= h", motivated by "minimizing the photometric error takes effect
    only when the warped pixel is very close to the true correspondence". Two readings (LossConfig.adaptive):

    - ``"gt"`` (default): ``pixels`` = u_t warped with the predicted relative pose, ``reference`` = u_t warped
      with the ground-truth relative pose (the true correspondence, which training data provides). This is
      the reading that implements the stated purpose: it keeps a pixel exactly when the prediction puts it
      within h of where it really is, whatever the camera motion. The literal reading does not measure that:
      a prediction that collapses both poses onto one another (zero flow) passes every pixel however wrong
      it is, and a correct prediction of a fast motion (flow > h) is masked out entirely.
    - ``"flow"`` (literal): ``pixels`` = u_t, ``reference`` = u_{t-1} (the pixel grid): the flow magnitude.
    """
    return ((pixels - reference).abs().sum(dim=-1) <= threshold_px).unsqueeze(1)


def robust_mask(error: Tensor, mask: Tensor, drop_fraction: float) -> Tensor:
    """``mask`` ``(B, 1, H, W)`` without, per pair, the ``drop_fraction`` of its masked pixels with the largest
    ``error`` ``(B, 1, H, W)`` (ties at the threshold are dropped too)."""
    if drop_fraction <= 0:
        return mask
    keep = mask.clone()
    for b in range(error.shape[0]):
        values = error[b][mask[b]]
        n_drop = int(math.floor(drop_fraction * values.numel()))
        if n_drop == 0:
            continue
        threshold = torch.topk(values, n_drop, sorted=False).values.min()
        keep[b] &= error[b] < threshold
    return keep


def photometric_loss(target: Tensor, warped: Tensor, mask: Tensor) -> Tensor:
    """L_P (eq. 5): mean L1 colour error over the masked pixels and channels (see the module docstring)."""
    return masked_mean(photometric_error(target, warped), mask)


def ssim_loss(target: Tensor, warped: Tensor, mask: Tensor, kind: str = "kornia", window: int = 7) -> Tensor:
    """L_S (eq. 7): mean of clamp((1 - SSIM) / 2, 0, 1) over the masked pixels and channels.

    The masked-out pixels of ``warped`` are first replaced by ``target``'s, so a window straddling the mask
    border compares identical values there instead of the zeros of unsampled pixels (no spurious
    dissimilarity, no gradient from outside the mask).
    """
    filled = torch.where(mask, warped, target)
    if kind == "kornia":
        ssim = ssim_kornia(target, filled, window)
    elif kind == "kornia_nchw":
        ssim = kornia.metrics.ssim(target, filled, window, max_val=1.0)
    else:
        ssim = ssim_avgpool3(target, filled)
    return masked_mean(((1 - ssim) / 2).clamp(0, 1), mask)


# --- L_D --------------------------------------------------------------------------------------------------
class PoseLoss(nn.Module):
    """L_D (eq. 3-4) over both frames, with a fixed beta or the learned homoscedastic weighting.

    ``forward(pred, gt)`` takes lists of (position ``(B, 3)``, quaternion ``(B, 4)``) per frame and returns
    (L_D, L_x, L_q, beta): L_x / L_q = sum over frames of the batch-mean position error (m) / quaternion
    distance ``||q - q^||_2``. Fixed: ``L_D = L_x + beta L_q``. Learned: ``L_x e^{-s_x} + s_x + L_q e^{-s_q} + s_q``.
    The quaternion distance is not sign-invariant (as in the paper and PoseNet); ground truth is w >= 0.
    """

    def __init__(self, config: LossConfig):
        super().__init__()
        self.config = config
        if config.learn_beta:
            self.s_x = nn.Parameter(torch.tensor(float(config.s_x_init)))
            self.s_q = nn.Parameter(torch.tensor(float(config.s_q_init)))

    def forward(self, pred: list[tuple[Tensor, Tensor]], gt: list[tuple[Tensor, Tensor]]):
        L_x = sum((pp - gp).norm(dim=-1).mean() for (pp, _), (gp, _) in zip(pred, gt))
        L_q = sum(
            ((normalize_quaternion(pq) if self.config.normalize_quaternion_in_ld else pq) - gq).norm(dim=-1).mean()
            for (_, pq), (_, gq) in zip(pred, gt)
        )
        if self.config.learn_beta:
            s_x, s_q = self.s_x.to(L_x), self.s_q.to(L_x)  # dtype and device of the predictions
            L_d = L_x * torch.exp(-s_x) + s_x + L_q * torch.exp(-s_q) + s_q
            beta = torch.exp(s_x - s_q).detach()
        else:
            L_d = L_x + self.config.beta * L_q
            beta = torch.tensor(self.config.beta, dtype=L_x.dtype, device=L_x.device)
        return L_d, L_x, L_q, beta


# --- the whole loss -----------------------------------------------------------------------------------
_PAIR_KEYS = ("image_prev", "image_cur", "depth_prev", "pose_prev", "pose_cur", "position_prev", "position_cur",
              "quaternion_prev", "quaternion_cur", "K")


class GeometryAwareLoss(nn.Module):
    """Eq. 8: ``lambda_D L_D + lambda_P L_P + lambda_S L_S`` for a batch of (t-1, t) pairs.

    ``forward(position_prev, quaternion_prev, position_cur, quaternion_cur, batch)`` takes the network's raw
    outputs for both frames (positions ``(B, 3)`` m, quaternions ``(B, 4)`` w-first, not unit) and the pair
    batch dict of docs/architecture.md (image_prev/cur ``(B, 3, H, W)``, depth_prev ``(B, 1, H, W)``, poses
    ``(B, 4, 4)`` c2w, position/quaternion_prev/cur, K ``(B, 3, 3)``; depth_cur optional). Returns a dict of
    scalar tensors: ``total`` (to back-propagate), ``L_D``, ``L_x``, ``L_q``, ``beta``, ``L_P``, ``L_S``,
    ``valid_fraction`` (share of t-1 pixels with valid depth, in front of camera t and inside I_t) and
    ``mask_fraction`` (share used after self-adaption and the robust mask); plus ``s_x``, ``s_q`` when beta is
    learned. With ``learn_beta`` the module has parameters: give ``loss.parameters()`` to the optimiser.

    Predicted quaternions are normalised here, before the warp (in pose_to_matrix) and, by default, in L_D.
    Everything is computed in float32 (float64 if the predictions are float64) with autocast off: SSIM's
    variances and the projection lose too much in bf16.
    """

    def __init__(self, config: LossConfig | None = None):
        super().__init__()
        self.config = config if config is not None else LossConfig()
        self.pose_loss = PoseLoss(self.config)

    # The photometric part on its own, for tests, benchmarks and visualisation.
    def photometric_terms(self, c2w_prev: Tensor, c2w_cur: Tensor, batch: Mapping[str, Tensor],
                          want_ssim: bool = True, want_l1: bool = True) -> dict[str, Tensor]:
        """L_P, L_S, valid_fraction, mask_fraction (and the forward WarpResult under ``warp``) for predicted
        camera-to-world poses ``(B, 4, 4)`` of t-1 and t. Applies the strategy setting to ``c2w_cur``."""
        cfg = self.config
        if cfg.strategy == "gt_current":
            c2w_cur = batch["pose_cur"]
        K = batch["K"]
        gt_prev, gt_cur = batch["pose_prev"], batch["pose_cur"]
        directions = [(batch["image_prev"], batch["image_cur"], batch["depth_prev"],
                       relative_transform(c2w_prev, c2w_cur), relative_transform(gt_prev, gt_cur))]
        if cfg.bidirectional and batch.get("depth_cur") is not None:
            directions.append((batch["image_cur"], batch["image_prev"], batch["depth_cur"],
                               relative_transform(c2w_cur, c2w_prev), relative_transform(gt_cur, gt_prev)))
        targets, warpeds, masks, valids = [], [], [], []
        first: WarpResult | None = None
        for target, source, depth, T_pred, T_gt in directions:
            # one back-projection for both the predicted and the ground-truth reprojection
            points = backproject(torch.where((depth > 0) & (depth < math.inf), depth, torch.zeros_like(depth)), K)
            res = warp(source, depth, T_pred, K, cfg.z_min, points)
            first = first or res
            mask = res.valid
            with torch.no_grad():
                if cfg.adaptive == "gt":
                    ref_pixels, ref_valid = reproject(depth, T_gt, K, source.shape[-2:], cfg.z_min, points)
                    mask = mask & ref_valid & self_adaption_mask(res.pixels, ref_pixels, cfg.adaptive_threshold_px)
                elif cfg.adaptive == "flow":
                    grid = pixel_grid(depth.shape[-2], depth.shape[-1], res.pixels)
                    mask = mask & self_adaption_mask(res.pixels, grid, cfg.adaptive_threshold_px)
                if cfg.robust_drop_fraction > 0:
                    mask = robust_mask(photometric_error(target, res.image), mask, cfg.robust_drop_fraction)
            targets.append(target), warpeds.append(res.image), masks.append(mask), valids.append(res.valid)
        target, warped = torch.cat(targets), torch.cat(warpeds)
        mask, valid = torch.cat(masks), torch.cat(valids)
        out: dict[str, Tensor] = {
            "valid_fraction": valid.to(target.dtype).mean(),
            "mask_fraction": mask.to(target.dtype).mean(),
        }
        if want_l1:
            out["L_P"] = photometric_loss(target, warped, mask)
        if want_ssim:
            out["L_S"] = ssim_loss(target, warped, mask, cfg.ssim, cfg.ssim_window)
        out["warp"] = first  # type: ignore[assignment]
        return out

    def forward(self, position_prev: Tensor, quaternion_prev: Tensor, position_cur: Tensor, quaternion_cur: Tensor,
                batch: Mapping[str, Tensor]) -> dict[str, Tensor]:
        cfg = self.config
        dtype = torch.promote_types(position_prev.dtype, torch.float32)
        device = position_prev.device
        batch = _checked_batch(batch, position_prev.shape[0], dtype, device)
        with torch.autocast(device_type=device.type, enabled=False):
            preds = [(position_prev.to(dtype), quaternion_prev.to(dtype)),
                     (position_cur.to(dtype), quaternion_cur.to(dtype))]
            for position, quaternion in preds:
                if position.shape != (batch["K"].shape[0], 3) or quaternion.shape != (batch["K"].shape[0], 4):
                    raise DataError(f"predictions must be positions (B, 3) and quaternions (B, 4) with "
                                    f"B = {batch['K'].shape[0]}; got {tuple(position.shape)} and "
                                    f"{tuple(quaternion.shape)}")
            gts = [(batch["position_prev"], batch["quaternion_prev"]), (batch["position_cur"], batch["quaternion_cur"])]
            out: dict[str, Tensor] = {}
            zero = preds[0][0].sum() * 0
            total = zero
            if cfg.lambda_d != 0 or cfg.log_unweighted:
                with torch.set_grad_enabled(torch.is_grad_enabled() and cfg.lambda_d != 0):
                    L_d, L_x, L_q, beta = self.pose_loss(preds, gts)
                out.update(L_D=L_d, L_x=L_x, L_q=L_q, beta=beta)
                if cfg.learn_beta:
                    out.update(s_x=self.pose_loss.s_x.detach(), s_q=self.pose_loss.s_q.detach())
                if cfg.lambda_d != 0:
                    total = total + cfg.lambda_d * L_d
            want_p = cfg.lambda_p != 0 or cfg.log_unweighted
            want_s = cfg.lambda_s != 0 or cfg.log_unweighted
            if want_p or want_s:
                grad = torch.is_grad_enabled() and (cfg.lambda_p != 0 or cfg.lambda_s != 0)
                with torch.set_grad_enabled(grad):
                    c2w_prev = pose_to_matrix(*preds[0])
                    c2w_cur = pose_to_matrix(*preds[1])
                    terms = self.photometric_terms(c2w_prev, c2w_cur, batch, want_ssim=want_s, want_l1=want_p)
                terms.pop("warp")
                out.update(terms)
                if cfg.lambda_p != 0:
                    total = total + cfg.lambda_p * out["L_P"]
                if cfg.lambda_s != 0:
                    total = total + cfg.lambda_s * out["L_S"]
            out["total"] = total
        return out


def _checked_batch(batch: Mapping[str, Tensor], B: int, dtype: torch.dtype, device: torch.device) -> dict[str, Tensor]:
    """The batch's tensors on ``device`` in ``dtype``, after checking keys, shapes and finiteness (DataError)."""
    missing = [k for k in _PAIR_KEYS if k not in batch]
    if missing:
        raise DataError(f"pair batch lacks {', '.join(missing)} (keys of docs/architecture.md's pair dict)")
    where = f"pair batch (frames {_indices(batch)})"
    out = {k: batch[k].to(device=device, dtype=dtype) for k in _PAIR_KEYS}
    if batch.get("depth_cur") is not None:
        out["depth_cur"] = batch["depth_cur"].to(device=device, dtype=dtype)
    img = out["image_prev"]
    if img.dim() != 4 or img.shape[0] != B or img.shape[1] != 3:
        raise DataError(f"image_prev must be (B={B}, 3, H, W); got {tuple(img.shape)}", where)
    H, W = img.shape[-2:]
    expected = {"image_cur": (B, 3, H, W), "depth_prev": (B, 1, H, W), "depth_cur": (B, 1, H, W),
                "pose_prev": (B, 4, 4), "pose_cur": (B, 4, 4), "position_prev": (B, 3), "position_cur": (B, 3),
                "quaternion_prev": (B, 4), "quaternion_cur": (B, 4), "K": (B, 3, 3)}
    for key, shape in expected.items():
        if key in out and tuple(out[key].shape) != shape:
            raise DataError(f"{key} must have shape {shape}; got {tuple(out[key].shape)}", where)
    for key in ("image_prev", "image_cur", "pose_prev", "pose_cur", "position_prev", "position_cur",
                "quaternion_prev", "quaternion_cur", "K"):
        # One sum per tensor: a NaN or Inf anywhere makes it non-finite (the values are bounded, so a finite
        # tensor cannot overflow it); cheaper than an element-wise isfinite over the images.
        if not bool(torch.isfinite(out[key].sum())):
            raise DataError(f"{key} has NaN or Inf values", where)
    return out


def _indices(batch: Mapping[str, Tensor]) -> str:
    prev, cur = batch.get("index_prev"), batch.get("index_cur")
    if isinstance(prev, Tensor) and isinstance(cur, Tensor):
        return ", ".join(f"{int(a)}->{int(b)}" for a, b in zip(prev.reshape(-1).tolist(), cur.reshape(-1).tolist()))
    return "unknown"
