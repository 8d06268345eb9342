"""The settings of the test-time refinement (photoloc.maploc.refine.refine_pose), in a module without torch, so a
MapLocalizer that may never refine (refinement only where PnP failed, the default) is built without loading it.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

from photoloc.errors import ConfigError

__all__ = ["GRADIENTS", "METHODS", "RefineConfig"]

METHODS = ("lm", "adam")
GRADIENTS = ("bilinear", "central")
_DEFAULT_ITERATIONS = {"lm": (4, 3, 2), "adam": (100, 60, 30)}


@dataclass(frozen=True)
class RefineConfig:
    """Settings of :func:`refine_pose`. The defaults are for a start within ~1 cm / 0.5 deg (after PnP) and
    640x480 keyframes, chosen by benchmarks/bench_refine.py (results/refine*.md): SSIM-dominated weights
    (the L1 term suffers from lighting changes), one keyframe, 80x60 -> 320x240 with 4/3/2 iterations (the
    320x240 level is what brings the error under a millimetre; a second keyframe costs 1.8x the time and
    makes the worst quarter of queries more robust). From a 10 cm / 5 deg start it does not converge reliably.

    lambda_p, lambda_s: weights of L_P (mean L1 colour error, colours in [0, 1]) and L_S (mean (1 - SSIM) / 2).
    scales: coarse-to-fine pyramid, fractions of the (first) keyframe's resolution, increasing; the query is
        resized to the same pixel size at each level (its K scaled with it).
    iterations: per level (one int for all, or one per scale); None = the method's default for the default
        scales (lm (4, 3, 2), adam (100, 60, 30)); with other scales, None means 6 (lm) or 60 (adam) per level.
        For lm an iteration is one Jacobian evaluation; for adam one step.
    method: ``"lm"`` or ``"adam"`` (see the module docstring).
    max_keyframes: at most this many views are used (the first ones: order them best first).
    gradients: the query image derivative in lm's Jacobian: ``"bilinear"`` (the exact derivative of the bilinear
        sampling, so lm's fixed point is the cost's minimum) or ``"central"`` (central differences sampled
        bilinearly, smoother; not benchmarked). L_S uses photoloc.losses' 3x3-window SSIM (``ssim="avgpool3"``).
    affine_brightness: compare each keyframe with ``a * warped + b`` (per keyframe and channel, least-squares
        fit on the valid pixels at each evaluation) instead of ``warped``: a gain/offset change of the lighting.
    damping: initial Levenberg-Marquardt damping, relative to diag(H).
    cost_floor: floor of a pixel's L1 error / SSIM dissimilarity in the IRLS weights (colour units).
    adam_lr_m, adam_lr_rad: Adam learning rates of the translation (m) and rotation (rad) parameters at the
        coarsest level; at level ``scale`` times ``(scales[0] / scale) ** adam_lr_decay`` (0: the same rates at
        every level, 1: the same step in pixels).
    tolerance_m, tolerance_rad, tolerance_cost: lm stops a level when a step is below both tolerances or lowers
        the cost by less than ``tolerance_cost`` of its value.
    min_valid_fraction: fewer keyframe pixels landing inside the query at the initial pose -> no refinement.
    max_depth_step: a depth jump between neighbouring pixels above this fraction of the depth is an object edge;
        edge pixels are left out (see ``_clean_depth``).
    z_min: points closer than this (m) to the query camera are masked.
    """

    lambda_p: float = 0.1
    lambda_s: float = 0.9
    scales: tuple[float, ...] = (0.125, 0.25, 0.5)
    iterations: int | tuple[int, ...] | None = None
    method: str = "lm"
    max_keyframes: int = 1
    gradients: str = "bilinear"
    affine_brightness: bool = False
    damping: float = 1e-3
    cost_floor: float = 0.01
    adam_lr_m: float = 2e-3
    adam_lr_rad: float = 2e-3
    adam_lr_decay: float = 0.0
    tolerance_m: float = 1e-5
    tolerance_rad: float = 1e-5
    tolerance_cost: float = 1e-4
    min_valid_fraction: float = 0.05
    max_depth_step: float = 0.01
    z_min: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("lambda_p", "lambda_s", "damping", "cost_floor", "adam_lr_m", "adam_lr_rad", "adam_lr_decay",
                     "tolerance_m", "tolerance_cost",
                     "tolerance_rad", "min_valid_fraction", "max_depth_step", "z_min"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"refine setting {name}={value!r}: must be a finite number")
            if value < 0:
                raise ConfigError(f"refine setting {name}={value!r}: must be >= 0")
        if self.lambda_p + self.lambda_s <= 0:
            raise ConfigError(f"refine settings lambda_p={self.lambda_p!r}, lambda_s={self.lambda_s!r}: "
                              "at least one must be > 0")
        for name in ("cost_floor", "z_min", "adam_lr_m", "adam_lr_rad", "max_depth_step"):
            if getattr(self, name) <= 0:
                raise ConfigError(f"refine setting {name}={getattr(self, name)!r}: must be > 0")
        if not 0 <= self.min_valid_fraction < 1:
            raise ConfigError(f"refine setting min_valid_fraction={self.min_valid_fraction!r}: must be in [0, 1)")
        scales = self.scales
        if not isinstance(scales, tuple) or not scales or any(
                isinstance(s, bool) or not isinstance(s, (int, float)) or not math.isfinite(s) or not 0 < s <= 1
                for s in scales):
            raise ConfigError(f"refine setting scales={scales!r}: must be a non-empty tuple of numbers in (0, 1]")
        if any(b <= a for a, b in itertools.pairwise(scales)):
            raise ConfigError(f"refine setting scales={scales!r}: must increase (coarse to fine)")
        its = self.iterations
        if its is not None:
            items = its if isinstance(its, tuple) else (its,)
            if any(isinstance(i, bool) or not isinstance(i, int) or i < 1 for i in items) or not items:
                raise ConfigError(f"refine setting iterations={its!r}: must be a positive int or a tuple of them")
            if isinstance(its, tuple) and len(its) != len(scales):
                raise ConfigError(f"refine setting iterations={its!r}: needs one entry per scale ({len(scales)})")
        if self.method not in METHODS:
            raise ConfigError(f"refine setting method={self.method!r}: must be one of {', '.join(METHODS)}")
        if isinstance(self.max_keyframes, bool) or not isinstance(self.max_keyframes, int) or self.max_keyframes < 1:
            raise ConfigError(f"refine setting max_keyframes={self.max_keyframes!r}: must be a positive integer")
        if self.gradients not in GRADIENTS:
            raise ConfigError(f"refine setting gradients={self.gradients!r}: must be one of {', '.join(GRADIENTS)}")
        if not isinstance(self.affine_brightness, bool):
            raise ConfigError(f"refine setting affine_brightness={self.affine_brightness!r}: must be a bool")

    def iterations_per_scale(self) -> tuple[int, ...]:
        """The number of iterations of each level."""
        its = self.iterations
        if its is None:
            its = _DEFAULT_ITERATIONS[self.method]
            if len(its) != len(self.scales):
                its = 6 if self.method == "lm" else 60
        return its if isinstance(its, tuple) else (its,) * len(self.scales)
