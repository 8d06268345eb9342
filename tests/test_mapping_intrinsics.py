"""photoloc.mapping.intrinsics: the search for the intrinsics whose bundle adjustment fits best (on a known bowl of
the RMS), the verdict's two bars (gain and shift) and its line (the Mapper's own check: tests/test_mapping.py)."""

from __future__ import annotations

import numpy as np

from photoloc.mapping.intrinsics import (
    CENTRE_STEP_PX,
    MIN_GAIN,
    MIN_KEYFRAMES,
    fit_intrinsics,
    intrinsics_line,
    intrinsics_verdict,
    unchecked,
)

K = np.array([[525.0, 0.0, 319.5], [0.0, 525.0, 239.5], [0.0, 0.0, 1.0]])


def bowl(true: np.ndarray, floor: float = 0.5):
    """An RMS that is least at `true`: quadratic in the focal ratio and the principal point (px), as measured."""
    def rms(k: np.ndarray) -> float:
        df = k[0, 0] / true[0, 0] - 1.0
        return floor + 40.0 * df ** 2 + 1e-4 * ((k[0, 2] - true[0, 2]) ** 2 + (k[1, 2] - true[1, 2]) ** 2)
    return rms


def test_the_search_finds_the_least_rms_about_the_given_intrinsics():
    true = K.copy()
    true[1, 2] += 16.0  # the TUM sample: the ROS default's principal point ~16 px too high
    true[0, 0] = true[1, 1] = 518.0
    best, fit = fit_intrinsics(bowl(true), K)
    assert abs(best[1, 2] - true[1, 2]) < 0.5 and abs(best[0, 2] - true[0, 2]) < 0.5
    assert abs(best[0, 0] - 518.0) < 0.5 and best[0, 0] == best[1, 1]
    assert fit["rms_best"] < fit["rms_given"] and len(fit["tried"]) == 8  # given, 2 x 3 steps, the vertex

    far = K.copy()
    far[1, 2] += 60.0  # beyond the search's two steps either side: it goes as far as it may, toward it
    best, _ = fit_intrinsics(bowl(far), K)
    assert best[1, 2] == K[1, 2] + 2 * CENTRE_STEP_PX

    best, fit = fit_intrinsics(bowl(K), K)  # the given ones are the best: they stay
    np.testing.assert_allclose(best, K, atol=1e-6)
    assert fit["rms_best"] == fit["rms_given"]


def test_the_verdict_needs_both_a_gain_and_a_shift():
    moved = K.copy()
    moved[1, 2] += 16.0
    size = (640, 480)
    suspect = intrinsics_verdict(K, moved, 0.90, 0.88, size)
    assert suspect["suspect"] and abs(suspect["shift_px"] - 16.0) < 1e-6
    assert suspect["given"] == [525.0, 525.0, 319.5, 239.5] and suspect["best"][3] == 255.5
    assert not intrinsics_verdict(K, moved, 0.90, 0.90 * (1 - MIN_GAIN / 2), size)["suspect"]  # too little gain
    nudged = K.copy()
    nudged[0, 2] += 1.0
    assert not intrinsics_verdict(K, nudged, 0.90, 0.80, size)["suspect"]  # a pixel: not worth a word
    longer = K @ np.diag([1.02, 1.02, 1.0])  # 2 % longer: the corners move by ~8 px
    assert intrinsics_verdict(K, longer, 0.90, 0.85, size)["shift_px"] > 7.0

    line = intrinsics_line(suspect)
    assert "may be off" in line and 'data.recording.calibration="525 525 319.5 255.5"' in line
    assert "fit" in intrinsics_line(intrinsics_verdict(K, K, 0.9, 0.9, size)) and "may be off" not in intrinsics_line(
        intrinsics_verdict(K, K, 0.9, 0.9, size))
    none = unchecked(K, 7)
    assert not none["suspect"]
    assert f"not checked (7 keyframes; the check needs {MIN_KEYFRAMES})" in intrinsics_line(none)
