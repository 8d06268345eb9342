"""Are a query's intrinsics the ones the map agrees with (issue 29)? Estimate them from its 2D-3D matches.

A query's PnP inliers (pixels <-> map points, metres) over-determine the pose: with the intrinsics free too
(focal with the given aspect ratio, principal point), the least-squares fit of their reprojections gives the
camera that fits the map best, with the standard deviation of each parameter. OpenCV's calibrateCamera does
that fit (Levenberg-Marquardt over pose and intrinsics, distortion fixed at 0, from the given K); PoseLib 2.0.5
(the version pinned here) refines the pose only, so it gives the pose, OpenCV the intrinsics.

The check (`check_intrinsics`) compares the given K with the estimate: "disagree" when the estimate lies more
than z_max standard deviations from the given focal (or principal point) AND the difference is large enough
to move a pose (rel_focal / pp_px; below it, the pose barely changes and real maps disagree with their own
camera that much: lens distortion, depth noise). The standard deviations are OpenCV's (residual variance x
(J^T J)^-1); they assume independent pixel noise, which real matches are not, so z_max was chosen on held-out
data: synthetic rooms with exact K and held-out 7-Scenes training frames (benchmarks/bench_confidence.py
--calibration-tune, never the test split). `calibrate` pools the inliers of several frames (one pose each,
shared intrinsics) to estimate a camera to use instead.

Pixels are those of the image as matched (MapLocalizer.prepare_query), K 3x3 at that size, poses
camera-to-world 4x4 metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from photoloc.errors import ConfigError, DataError

__all__ = ["Calibrated", "CalibrationConfig", "IntrinsicsCheck", "VERDICTS", "calibrate", "calibrate_images",
           "check_intrinsics", "fit_intrinsics"]

#: "ok": the given intrinsics fit the map; "disagree": they do not; "unknown": too few points to tell.
VERDICTS = ("ok", "disagree", "unknown")

# distortion stays 0 (the map's own camera model); intrinsics start at the given K
_FLAGS = (cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3
          | cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_ASPECT_RATIO)
_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 30, 1e-10)


@dataclass(frozen=True)
class CalibrationConfig:
    """Thresholds of check_intrinsics. min_points: fewer inliers -> "unknown"; z_max: standard deviations of
    the estimate beyond which the given value is not explained by the noise; rel_focal: relative focal
    difference below which the focal is not flagged; pp_px: principal-point difference (px at a 640-wide
    image, scaled with the query's width) below which it is not flagged."""

    min_points: int = 30
    z_max: float = 6.0
    rel_focal: float = 0.05
    pp_px: float = 40.0

    def __post_init__(self) -> None:
        if isinstance(self.min_points, bool) or not isinstance(self.min_points, int) or self.min_points < 8:
            raise ConfigError(f"calibration.min_points: must be an integer >= 8, got {self.min_points!r}")
        for name in ("z_max", "rel_focal", "pp_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ConfigError(f"calibration.{name}: must be a positive number, got {value!r}")


@dataclass(frozen=True)
class IntrinsicsCheck:
    """check_intrinsics' answer. fx, fy, cx, cy: the estimate (px); given: (fx, fy, cx, cy) of the given K;
    ratio: estimated / given focal; sigma: standard deviations of (focal fy, cx, cy) px; z: the differences
    in standard deviations (focal, cx, cy); residual_given / residual_estimated: RMS reprojection error (px)
    of the inliers with the pose refined under the given / the estimated intrinsics; points: inliers used;
    verdict: one of VERDICTS; reason: one line ("" when ok)."""

    fx: float
    fy: float
    cx: float
    cy: float
    given: tuple[float, float, float, float]
    ratio: float
    sigma: tuple[float, float, float]
    z: tuple[float, float, float]
    residual_given: float
    residual_estimated: float
    points: int
    verdict: str
    reason: str

    @property
    def disagrees(self) -> bool:
        return self.verdict == "disagree"

    def to_dict(self) -> dict:
        return {"verdict": self.verdict, "fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "given": list(self.given), "ratio": self.ratio, "z": list(self.z),
                "residual_given_px": self.residual_given, "residual_estimated_px": self.residual_estimated,
                "points": self.points, "reason": self.reason}


def _as_arrays(points2d, points3d) -> tuple[np.ndarray, np.ndarray]:
    p2 = np.ascontiguousarray(np.asarray(points2d, np.float64).reshape(-1, 2), np.float32)
    p3 = np.ascontiguousarray(np.asarray(points3d, np.float64).reshape(-1, 3), np.float32)
    if len(p2) != len(p3):
        raise DataError(f"calibration: {len(p2)} pixels for {len(p3)} map points")
    ok = np.isfinite(p2).all(axis=1) & np.isfinite(p3).all(axis=1)
    return p2[ok], p3[ok]


def fit_intrinsics(views: Sequence[tuple[np.ndarray, np.ndarray]], K: np.ndarray, size: tuple[int, int],
                   fix_principal_point: bool = False) -> tuple[np.ndarray, np.ndarray, float, list[np.ndarray]]:
    """Intrinsics shared by views [(pixels Nx2, world points Nx3 m), ...], one pose each, from K (3x3, at
    size (width, height)): OpenCV's calibrateCamera (LM over poses and intrinsics; aspect ratio fx/fy kept,
    no distortion) -> (K 3x3, standard deviations (fx, fy, cx, cy) px, RMS reprojection error px, per view
    its camera-to-world 4x4). cv2.error propagates (degenerate points)."""
    obj = [np.ascontiguousarray(v[1], np.float32) for v in views]
    img = [np.ascontiguousarray(v[0], np.float32) for v in views]
    flags = _FLAGS | (cv2.CALIB_FIX_PRINCIPAL_POINT if fix_principal_point else 0)
    rms, K_est, _, rvecs, tvecs, sd, _, _ = cv2.calibrateCameraExtended(
        obj, img, (int(size[0]), int(size[1])), np.asarray(K, np.float64).copy(), np.zeros(5), flags=flags,
        criteria=_CRITERIA)
    poses = []
    for r, t in zip(rvecs, tvecs):
        R = cv2.Rodrigues(r)[0]
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = R.T, -R.T @ np.asarray(t).ravel()
        poses.append(c2w)
    return np.asarray(K_est, np.float64), np.asarray(sd, np.float64).ravel()[:4], float(rms), poses


def _rms_given(p2: np.ndarray, p3: np.ndarray, K: np.ndarray, c2w: np.ndarray | None) -> float:
    """RMS reprojection error (px) with the pose refined under K (OpenCV LM), from c2w (else SQPnP)."""
    if c2w is not None:
        w2c = np.linalg.inv(np.asarray(c2w, np.float64))
        rvec, tvec = cv2.Rodrigues(w2c[:3, :3])[0], w2c[:3, 3].reshape(3, 1).copy()
    else:
        _, rvec, tvec = cv2.solvePnP(p3, p2, K, None, flags=cv2.SOLVEPNP_SQPNP)
    rvec, tvec = cv2.solvePnPRefineLM(p3, p2, K, None, rvec, tvec)
    proj = cv2.projectPoints(p3, rvec, tvec, K, None)[0].reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum((proj - p2) ** 2, axis=1))))


def check_intrinsics(points2d: np.ndarray, points3d: np.ndarray, K: np.ndarray, size: tuple[int, int],
                     c2w: np.ndarray | None = None, cfg: CalibrationConfig = CalibrationConfig()) -> IntrinsicsCheck:
    """Do a query's inliers (points2d Nx2 px, points3d Nx3 world m) agree with the given K (3x3 at size
    (width, height))? c2w: their PnP pose under K (camera-to-world 4x4; None: solved here) -> IntrinsicsCheck
    (see the module docstring for the test)."""
    K = np.asarray(K, np.float64)
    p2, p3 = _as_arrays(points2d, points3d)
    given = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    n = len(p2)

    def unknown(why: str) -> IntrinsicsCheck:
        nan = float("nan")
        return IntrinsicsCheck(*given, given, 1.0, (nan, nan, nan), (0.0, 0.0, 0.0), nan, nan, n, "unknown", why)

    if n < cfg.min_points:
        return unknown(f"{n} inliers < {cfg.min_points}: too few to check the intrinsics")
    try:
        K_est, sd, rms_est, _ = fit_intrinsics([(p2, p3)], K, size)
        rms_given = _rms_given(p2, p3, K, c2w)
    except cv2.error:
        return unknown("the intrinsics could not be estimated from these points (degenerate)")
    fx, fy, cx, cy = (float(K_est[0, 0]), float(K_est[1, 1]), float(K_est[0, 2]), float(K_est[1, 2]))
    if not all(math.isfinite(v) for v in (fx, fy, cx, cy, *sd)) or fx <= 0:
        return unknown("the intrinsics could not be estimated from these points (no finite estimate)")
    # the aspect ratio is fixed: fy is the free focal (OpenCV derives fx from it; its deviation is fy's)
    sigma = (max(float(sd[1]), 1e-9), max(float(sd[2]), 1e-9), max(float(sd[3]), 1e-9))
    z = ((fy - given[1]) / sigma[0], (cx - given[2]) / sigma[1], (cy - given[3]) / sigma[2])
    ratio = fy / given[1]
    pp_tol = cfg.pp_px * size[0] / 640.0
    focal_off = abs(z[0]) > cfg.z_max and abs(ratio - 1.0) > cfg.rel_focal
    pp_off = [abs(z[i]) > cfg.z_max and abs(d) > pp_tol
              for i, d in ((1, cx - given[2]), (2, cy - given[3]))]
    reason = ""
    if focal_off or any(pp_off):
        parts = []
        if focal_off:
            parts.append(f"focal ≈ {fx:.0f} px estimated, {given[0]:.0f} given")
        if any(pp_off):
            parts.append(f"principal point ≈ ({cx:.0f}, {cy:.0f}) px estimated, ({given[2]:.0f}, {given[3]:.0f}) "
                         "given")
        reason = (f"intrinsics disagree with the map: {'; '.join(parts)} (reprojection {rms_given:.2f} px with "
                  f"them, {rms_est:.2f} px with the estimate, {n} inliers)")
    return IntrinsicsCheck(fx, fy, cx, cy, given, float(ratio), sigma, tuple(float(v) for v in z), rms_given,
                           rms_est, n, "disagree" if reason else "ok", reason)


def calibrate(views: Sequence[tuple[np.ndarray, np.ndarray]], K: np.ndarray, size: tuple[int, int],
              min_points: int = 30) -> tuple[np.ndarray, np.ndarray, float, int]:
    """The camera's intrinsics from several frames' inliers against a map, pooled (one pose per frame, shared
    fx, fy (their ratio from K), cx, cy): views [(pixels Nx2, world points Nx3 m)], K the starting 3x3 at size
    (width, height) -> (K 3x3, standard deviations (fx, fy, cx, cy) px, RMS px, frames used). Frames with
    fewer than min_points inliers are left out; DataError when none is left."""
    usable = [v for v in (_as_arrays(*view) for view in views) if len(v[0]) >= min_points]
    if not usable:
        raise DataError(f"calibrate: no frame has {min_points} inliers against the map (wrong map, or intrinsics "
                        "too far off to match: start from a closer guess)")
    try:
        K_est, sd, rms, _ = fit_intrinsics(usable, K, size)
    except cv2.error as exc:
        raise DataError(f"calibrate: the intrinsics could not be estimated from the frames' matches ({exc.msg})") \
            from None
    if not np.all(np.isfinite(K_est)) or K_est[0, 0] <= 0:
        raise DataError("calibrate: no finite estimate from the frames' matches")
    return K_est, sd, rms, len(usable)


@dataclass(frozen=True)
class Calibrated:
    """calibrate_images' answer: K 3x3 at the images' size; sigma: standard deviations of (fx, fy, cx, cy) px;
    rms: RMS reprojection error px of the pooled inliers; frames: images whose PnP inliers were used;
    points: those inliers; rounds: localize + fit rounds run."""

    K: np.ndarray
    sigma: np.ndarray
    rms: float
    frames: int
    points: int
    rounds: int


def calibrate_images(localizer, images: Sequence[np.ndarray], K: np.ndarray | None = None, rounds: int = 3,
                     tol_px: float = 0.5) -> Calibrated:
    """A camera's intrinsics from a few of its images (HxWx3 uint8 RGB, all one size) against a map: each
    round localizes them with the current K (a MapLocalizer; start: K 3x3 at their size, else the map's
    camera), pools their PnP inliers and fits shared intrinsics (`calibrate`), until K moves less than tol_px
    or after `rounds` -> Calibrated. DataError when the images differ in size or none localizes."""
    if not images:
        raise DataError("calibrate: no images")
    sizes = {(im.shape[1], im.shape[0]) for im in images}
    if len(sizes) > 1:
        raise DataError(f"calibrate: the images must be of one camera and one size, got {sorted(sizes)}")
    width, height = sizes.pop()
    current = None if K is None else np.asarray(K, np.float64)
    result = None
    for done in range(1, rounds + 1):
        views, matched = [], None
        for image in images:
            query = localizer.prepare_query(image, current)
            matched = query
            answer = localizer.localize(image, current)
            if answer.stage.startswith("pnp"):
                views.append((answer.points2d, answer.points3d))
        K_m, sd, rms, used = calibrate(views, matched.K, matched.size)
        scale = width / matched.size[0]  # back to the images' own pixels (u -> (u + 0.5) s - 0.5)
        K_new = K_m.copy()
        K_new[0, 0] *= scale
        K_new[1, 1] *= scale
        K_new[0, 2] = (K_m[0, 2] + 0.5) * scale - 0.5
        K_new[1, 2] = (K_m[1, 2] + 0.5) * scale - 0.5
        start = matched.K.copy() if current is None else current
        if current is None:
            start[:2] *= scale
        moved = float(np.max(np.abs(K_new - start)))
        result = Calibrated(K_new, np.asarray(sd) * scale, rms, used, sum(len(v[0]) for v in views), done)
        current = K_new
        if moved < tol_px:
            break
    return result
