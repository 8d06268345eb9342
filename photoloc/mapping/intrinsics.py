"""The Mapper's check of the given intrinsics: the pinhole K whose bundle adjustment leaves the least reprojection
RMS, searched about the given one, the keyframe poses and observations held (the readout's choice, for K).

Why: a wrong calibration maps without complaint, only worse. The TUM fr1/rpy sample mapped with the benchmark's
recommended ROS default (525 px, principal point 319.5 / 239.5) fits best 18 px lower in y (521 px, 316 / 257),
near the benchmark's own fr1 calibration (517 px, 319 / 255); mapped again with it, 17.6 -> 12.4 mm against the
motion capture (benchmarks/results/mapping_intrinsics.md). The check reports; it changes no pose: the calibration
is the user's to change (`data.recording.calibration="fx fy cx cy"`), since localizing and tracking against the map
take the recording's intrinsics too.

Search: one focal length (fx and fy scaled together) and the principal point, each through a parabola over the
given value and a step either side (the other two held), the three vertices together evaluated once more: 8
bundle adjustments. GTSAM has no stereo (depth) factor with the calibration as a variable, so K is not a variable of
the bundle adjustment itself.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = ["CENTRE_STEP_PX", "CHECK_ITERATIONS", "CHECK_POINTS_PER_EDGE", "FOCAL_STEP", "MIN_GAIN", "MIN_KEYFRAMES",
           "MIN_SHIFT_PX", "fit_intrinsics", "intrinsics_line", "intrinsics_verdict", "unchecked"]

FOCAL_STEP = 0.02  #: the focal length's step, a fraction of it (10 px at 525)
CENTRE_STEP_PX = 10.0  #: the principal point's step (px)
MIN_GAIN = 0.01  #: the best K must lower the RMS by this fraction (as the readout's choice) ...
MIN_SHIFT_PX = 2.0  #: ... and move some pixel of the image by this much, or the given K stands
#: no verdict below this many keyframes: on clips of the synthetic rooms with their exact K, 2-5 keyframes were
#: mostly "suspect" (gains up to 44 %), 8-10 in 2 of 10 clips, 12-15 in none of 16 (gains <= 0.89 %), 20-23 in
#: none of 10 (<= 0.34 %); the 7-Scenes sequences of 4-10 keyframes were suspect, those of 15-22 not
MIN_KEYFRAMES = 15
#: the bundle adjustments' size: 20 points an edge, 3 Levenberg-Marquardt iterations from the pose graph's poses
#: (against 40 / 6, the readout's, on the TUM sample: the same verdict, the best K within 2.4 px, 1.2 s against 2.6 s,
#: one run each)
CHECK_POINTS_PER_EDGE = 20
CHECK_ITERATIONS = 3


def _vertex(left: float, centre: float, right: float) -> float:
    """The parabola through (-1, left), (0, centre), (1, right): its least point in steps, within [-2, 2]; the
    lowest of the three where it opens downwards."""
    curvature = left + right - 2.0 * centre
    if curvature <= 0:
        return float(np.argmin([left, centre, right]) - 1)
    return float(np.clip((left - right) / (2.0 * curvature), -2.0, 2.0))


def _with(K: np.ndarray, focal: float = 0.0, cx: float = 0.0, cy: float = 0.0) -> np.ndarray:
    out = np.array(K, np.float64)
    out[0, 0] *= 1.0 + focal
    out[1, 1] *= 1.0 + focal
    out[0, 2] += cx
    out[1, 2] += cy
    return out


def fit_intrinsics(rms: Callable[[np.ndarray], float], K: np.ndarray, focal_step: float = FOCAL_STEP,
                   centre_step_px: float = CENTRE_STEP_PX) -> tuple[np.ndarray, dict[str, Any]]:
    """rms(K) -> the bundle adjustment's reprojection RMS (px) with every keyframe's intrinsics K (3x3); K the given
    ones -> (the best K found, {"rms_given", "rms_best", "tried": [[fx, fy, cx, cy, rms], ...]})."""
    K = np.asarray(K, np.float64)
    tried: list[list[float]] = []

    def measure(k: np.ndarray) -> float:
        value = float(rms(k))
        tried.append([float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), value])
        return value

    given = measure(K)
    steps = {"focal": focal_step, "cx": centre_step_px, "cy": centre_step_px}
    best = {}
    for name, step in steps.items():
        left, right = measure(_with(K, **{name: -step})), measure(_with(K, **{name: step}))
        best[name] = _vertex(left, given, right) * step
    K_best = _with(K, **best)
    found = measure(K_best)
    if found >= given:
        K_best, found = K, given
    return K_best, {"rms_given": given, "rms_best": found, "tried": tried}


def intrinsics_verdict(K: np.ndarray, K_best: np.ndarray, rms_given: float, rms_best: float,
                       size: tuple[int, int]) -> dict[str, Any]:
    """Whether K_best fits clearly better than the given K (at least MIN_GAIN lower RMS and MIN_SHIFT_PX at some image
    corner or the centre, for an image of size (w, h)) -> {"given": [fx, fy, cx, cy], "best": [...], "rms_given",
    "rms_best", "shift_px", "checked": True, "suspect": bool}."""
    w, h = size
    grid = np.array([[0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1], [(w - 1) / 2, (h - 1) / 2]], np.float64)
    rays = np.c_[grid, np.ones(len(grid))] @ np.linalg.inv(np.asarray(K, np.float64)).T
    moved = rays @ np.asarray(K_best, np.float64).T
    shift = float(np.max(np.linalg.norm(moved[:, :2] / moved[:, 2:] - grid, axis=1)))
    suspect = bool(rms_best <= (1.0 - MIN_GAIN) * rms_given and shift >= MIN_SHIFT_PX)
    return {"given": _four(K), "best": _four(K_best), "rms_given": rms_given, "rms_best": rms_best,
            "shift_px": round(shift, 2), "checked": True, "suspect": suspect}


def _four(k: np.ndarray) -> list[float]:
    return [round(float(k[0, 0]), 2), round(float(k[1, 1]), 2), round(float(k[0, 2]), 2), round(float(k[1, 2]), 2)]


def unchecked(K: np.ndarray, keyframes: int) -> dict[str, Any]:
    """The verdict of a recording with too few keyframes (< MIN_KEYFRAMES) for the check: none."""
    return {"given": _four(K), "checked": False, "keyframes": keyframes, "suspect": False}


def intrinsics_line(verdict: dict[str, Any]) -> str:
    """One line for the report and the command line: what the check found (intrinsics_verdict's or unchecked's
    dict)."""
    if not verdict.get("checked", True):
        return (f"intrinsics: the given fx fy cx cy {' '.join(f'{x:g}' for x in verdict['given'])} not checked "
                f"({verdict['keyframes']} keyframes; the check needs {MIN_KEYFRAMES})")
    given, best = (" ".join(f"{x:g}" for x in verdict[k]) for k in ("given", "best"))
    rms = f"reprojection RMS {verdict['rms_given']:.3f} -> {verdict['rms_best']:.3f} px"
    if not verdict["suspect"]:
        return f"intrinsics: the given fx fy cx cy {given} fit (the best nearby, {best}: {rms})"
    return (f"intrinsics: the bundle adjustment fits fx fy cx cy {best} better than the given {given} ({rms}, up to "
            f"{verdict['shift_px']:g} px apart in the image): the calibration may be off. Unless it is known to be "
            f"right, map again with these (a recording read with --dataset: data.recording.calibration=\"{best}\") or "
            "with the camera's own calibration, and compare")
