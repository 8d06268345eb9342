"""Are a query's intrinsics the ones the map agrees with (issue 29)? Test them on its 2D-3D matches.

A query's PnP inliers (pixels <-> map points, metres) over-determine its pose. Three nested least-squares
fits of their reprojections, from the PnP pose (SciPy's Levenberg-Marquardt with OpenCV's projectPoints
Jacobian; PoseLib 2.0.5, the version pinned here, refines poses only): the pose alone under the given K, the
pose and the focal (aspect ratio kept), the pose, the focal and the principal point. If the given values are
right, freeing them lowers the squared error by about the noise alone: the F statistic of each nested pair
is ~1 (F(1, 2N-7) / F(2, 2N-9) with independent pixel noise). The check says "disagree" when F exceeds
CalibrationConfig.f_max AND the estimate moves by more than rel_focal / pp_px (below that a pose barely
moves). Real matches are not independent pixel noise (map depth, lens distortion): with the right K the
F statistics reached 21 (focal) and 15 (principal point) on held-out 7-Scenes training frames and 11 / 6 on a
synthetic room with exact K, so f_max = 40 (about twice the largest) instead of a textbook quantile
(benchmarks/results/calibration_tune.md; never the test split).

What it cannot do: inliers chosen by RANSAC under a wrong K mostly agree with it (the pose moves along the
view to absorb a focal error), so a focal 10 % off is seldom visible in one query's inliers on these data,
25 % sometimes (the measured rates are in benchmarks/results/confidence_calibration.md). `check_views`
pools several frames of one camera (one pose each), as the tracker does; `calibrate_images` estimates the
camera from a few frames by profiling PoseLib's RANSAC inlier count over a grid of focals, then the pooled fit.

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
           "check_intrinsics", "check_views"]

#: "ok": the given intrinsics fit the map; "disagree": they do not; "unknown": too few points to tell.
VERDICTS = ("ok", "disagree", "unknown")



@dataclass(frozen=True)
class CalibrationConfig:
    """Thresholds of check_intrinsics / check_views. min_points: fewer inliers -> "unknown"; f_max: the F
    statistic of a nested fit (module docstring) above which the given value is not explained by the noise;
    rel_focal: relative focal difference below which the focal is not flagged; pp_px: principal-point
    difference (px at a 640-wide image, scaled with the query's width) below which it is not flagged."""

    min_points: int = 30
    f_max: float = 40.0
    rel_focal: float = 0.05
    pp_px: float = 40.0

    def __post_init__(self) -> None:
        if isinstance(self.min_points, bool) or not isinstance(self.min_points, int) or self.min_points < 8:
            raise ConfigError(f"calibration.min_points: must be an integer >= 8, got {self.min_points!r}")
        for name in ("f_max", "rel_focal", "pp_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ConfigError(f"calibration.{name}: must be a positive number, got {value!r}")


@dataclass(frozen=True)
class IntrinsicsCheck:
    """check_intrinsics' answer. fx, fy, cx, cy: the estimate (px); given: (fx, fy, cx, cy) of the given K;
    ratio: estimated / given focal; sigma: standard deviations of (focal fy, cx, cy) px; z: the differences
    in standard deviations (focal, cx, cy); residual_given / residual_estimated: RMS reprojection error (px)
    of the inliers with the pose refined under the given / the estimated intrinsics; points: inliers used;
    verdict: one of VERDICTS; reason: one line ("" when ok); F: the F statistics (focal, principal point)."""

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
    F: tuple[float, float] = (0.0, 0.0)

    @property
    def disagrees(self) -> bool:
        return self.verdict == "disagree"

    def to_dict(self) -> dict:
        """JSON-ready (a value that could not be computed is None, never NaN)."""
        def num(v: float) -> float | None:
            return float(v) if math.isfinite(v) else None

        return {"verdict": self.verdict, "fx": num(self.fx), "fy": num(self.fy), "cx": num(self.cx),
                "cy": num(self.cy), "given": list(self.given), "ratio": num(self.ratio),
                "z": [num(v) for v in self.z], "residual_given_px": num(self.residual_given),
                "residual_estimated_px": num(self.residual_estimated), "F": [num(v) for v in self.F],
                "points": self.points, "reason": self.reason}


def _as_arrays(points2d, points3d) -> tuple[np.ndarray, np.ndarray]:
    p2 = np.ascontiguousarray(np.asarray(points2d, np.float64).reshape(-1, 2), np.float32)
    p3 = np.ascontiguousarray(np.asarray(points3d, np.float64).reshape(-1, 3), np.float32)
    if len(p2) != len(p3):
        raise DataError(f"calibration: {len(p2)} pixels for {len(p3)} map points")
    ok = np.isfinite(p2).all(axis=1) & np.isfinite(p3).all(axis=1)
    return p2[ok], p3[ok]


def _refit_views(views: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], K: np.ndarray, free: str
                 ) -> tuple[np.ndarray, float, np.ndarray, int, list[np.ndarray]]:
    """Least squares of the reprojections of views [(pixels Nx2, world points Nx3, camera-to-world 4x4 start)]
    over each view's pose and the shared intrinsics in `free` ("": none, "f": the focal, the aspect ratio of K
    kept, "fc": focal and principal point): SciPy's Levenberg-Marquardt with OpenCV's projectPoints Jacobian
    -> (K 3x3, SSE px^2, covariance of the free intrinsics, residual dof, the fitted camera-to-world 4x4s)."""
    from scipy.optimize import least_squares

    K = np.asarray(K, np.float64)
    aspect = K[0, 0] / K[1, 1]
    V = len(views)
    x0 = []
    for _, _, c2w in views:
        w2c = np.linalg.inv(np.asarray(c2w, np.float64))
        x0 += [*cv2.Rodrigues(w2c[:3, :3])[0].ravel(), *w2c[:3, 3]]
    x0 += [K[1, 1]] if "f" in free else []
    x0 += [K[0, 2], K[1, 2]] if "c" in free else []
    pix = [np.asarray(v[0], np.float64).reshape(-1) for v in views]
    pts = [np.asarray(v[1], np.float64) for v in views]
    k = 6 * V
    n_free = len(x0) - k

    def camera(x: np.ndarray) -> np.ndarray:
        f = x[k] if "f" in free else K[1, 1]
        j = k + 1 if "f" in free else k
        cx, cy = (x[j], x[j + 1]) if "c" in free else (K[0, 2], K[1, 2])
        return np.array([[aspect * f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])

    def residuals(x: np.ndarray) -> np.ndarray:
        Kx = camera(x)
        return np.concatenate([cv2.projectPoints(P, x[6 * i:6 * i + 3], x[6 * i + 3:6 * i + 6], Kx, None)[0]
                               .reshape(-1) - u for i, (P, u) in enumerate(zip(pts, pix))])

    def jacobian(x: np.ndarray) -> np.ndarray:  # projectPoints' columns: rvec, tvec, fx, fy, cx, cy, distortion
        Kx, rows = camera(x), []
        for i, P in enumerate(pts):
            J = cv2.projectPoints(P, x[6 * i:6 * i + 3], x[6 * i + 3:6 * i + 6], Kx, None)[1]
            block = np.zeros((J.shape[0], len(x)))
            block[:, 6 * i:6 * i + 6] = J[:, :6]
            intr = ([(aspect * J[:, 6] + J[:, 7])[:, None]] if "f" in free else []) + (
                [J[:, 8:10]] if "c" in free else [])
            if intr:
                block[:, k:] = np.hstack(intr)
            rows.append(block)
        return np.vstack(rows)

    fit = least_squares(residuals, np.array(x0, np.float64), jac=jacobian, method="lm", xtol=1e-10, ftol=1e-10,
                        max_nfev=100)
    sse = float(fit.fun @ fit.fun)
    dof = sum(len(u) for u in pix) - len(x0)
    J = jacobian(fit.x)[:, k:] if n_free else np.zeros((1, 0))
    if n_free:  # the intrinsics' covariance with the poses marginalised: the Schur complement of J^T J
        Jp = jacobian(fit.x)[:, :k]
        A, B, C = Jp.T @ Jp, Jp.T @ J, J.T @ J
        cov = np.linalg.pinv(C - B.T @ np.linalg.pinv(A) @ B) * sse / max(dof, 1)
    else:
        cov = np.zeros((0, 0))
    poses = []
    for i in range(V):
        R = cv2.Rodrigues(fit.x[6 * i:6 * i + 3])[0]
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R.T, -R.T @ fit.x[6 * i + 3:6 * i + 6]
        poses.append(pose)
    return camera(fit.x), sse, cov, dof, poses


def _refit(p2: np.ndarray, p3: np.ndarray, K: np.ndarray, c2w: np.ndarray, free: str
           ) -> tuple[np.ndarray, float, np.ndarray, int, np.ndarray]:
    """_refit_views of one view."""
    K_, sse, cov, dof, poses = _refit_views([(p2, p3, c2w)], K, free)
    return K_, sse, cov, dof, poses[0]


def check_intrinsics(points2d: np.ndarray, points3d: np.ndarray, K: np.ndarray, size: tuple[int, int],
                     c2w: np.ndarray | None = None, cfg: CalibrationConfig = CalibrationConfig()) -> IntrinsicsCheck:
    """Do a query's inliers (points2d Nx2 px, points3d Nx3 world m) agree with the given K (3x3 at size
    (width, height))? c2w: their PnP pose under K (camera-to-world 4x4; None: solved here with SQPnP)
    -> IntrinsicsCheck (check_views of one view)."""
    p2, p3 = _as_arrays(points2d, points3d)
    if c2w is None and len(p2) >= 6:
        try:
            _, rvec, tvec = cv2.solvePnP(p3, p2, np.asarray(K, np.float64), None, flags=cv2.SOLVEPNP_SQPNP)
        except cv2.error:
            rvec = tvec = np.zeros(3)
        R = cv2.Rodrigues(np.asarray(rvec, np.float64))[0]
        c2w = np.eye(4)
        c2w[:3, :3], c2w[:3, 3] = R.T, -R.T @ np.asarray(tvec, np.float64).ravel()
    return check_views([(p2, p3, np.eye(4) if c2w is None else c2w)], K, size, cfg)


def check_views(views: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], K: np.ndarray, size: tuple[int, int],
                cfg: CalibrationConfig = CalibrationConfig()) -> IntrinsicsCheck:
    """Do views [(inlier pixels Nx2, their world points Nx3 m, PnP camera-to-world 4x4 under K)] of one camera
    agree with its K (3x3 at size (width, height))? -> IntrinsicsCheck.

    Three nested least-squares fits from those poses: the poses alone (the given K), poses + focal, poses +
    focal + principal point. The focal disagrees when freeing it lowers the squared reprojection error beyond
    the noise (the F statistic of the nested fits above cfg.f_max) and moves it by more than cfg.rel_focal;
    the principal point likewise (freeing it on top of the focal, by more than cfg.pp_px)."""
    K = np.asarray(K, np.float64)
    views = [(*_as_arrays(p2, p3), np.asarray(c2w, np.float64)) for p2, p3, c2w in views]
    given = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
    n = sum(len(v[0]) for v in views)

    def unknown(why: str) -> IntrinsicsCheck:
        nan = float("nan")
        return IntrinsicsCheck(*given, given, 1.0, (nan, nan, nan), (0.0, 0.0, 0.0), nan, nan, n, "unknown", why)

    if n < cfg.min_points:
        return unknown(f"{n} inliers < {cfg.min_points}: too few to check the intrinsics")
    if any(len(v[0]) < 6 for v in views):
        return unknown("a view with fewer than 6 inliers")
    for p2, p3, c2w in views:
        w2c = np.linalg.inv(c2w)
        depth = p3.astype(np.float64) @ w2c[2, :3] + w2c[2, 3]
        if np.ptp(p3, axis=0).max() < 1e-6 or np.ptp(p2, axis=0).max() < 1e-3 or np.any(depth <= 0):
            return unknown("the intrinsics could not be estimated from these points (degenerate: one point, or "
                           "points behind the camera)")
    try:
        _, sse0, _, _, _ = _refit_views(views, K, "")
        K_f, sse_f, cov_f, dof_f, _ = _refit_views(views, K, "f")
        K_c, sse_c, cov_c, dof_c, _ = _refit_views(views, K, "fc")
    except (cv2.error, np.linalg.LinAlgError, ValueError):
        return unknown("the intrinsics could not be estimated from these points (degenerate)")
    values = (K_f[1, 1], K_c[0, 2], K_c[1, 2], sse0, sse_f, sse_c, *np.diag(cov_f), *np.diag(cov_c))
    if not all(math.isfinite(float(v)) for v in values) or K_f[1, 1] <= 0 or sse_c <= 0:
        return unknown("the intrinsics could not be estimated from these points (no finite estimate)")
    # F statistics of the nested fits: how much more a free focal (1 parameter) / a free principal point on top
    # of it (2) explain than the noise left by the larger fit; ~1 when the given values are right
    F_focal = max(sse0 - sse_f, 0.0) / (sse_f / dof_f)
    F_pp = max(sse_f - sse_c, 0.0) / 2 / (sse_c / dof_c)
    fy, cx, cy = float(K_f[1, 1]), float(K_c[0, 2]), float(K_c[1, 2])
    sigma = tuple(float(math.sqrt(max(v, 0.0))) for v in (cov_f[0, 0], cov_c[1, 1], cov_c[2, 2]))
    z = tuple(float(d / max(s, 1e-12)) for d, s in ((fy - given[1], sigma[0]), (cx - given[2], sigma[1]),
                                                    (cy - given[3], sigma[2])))
    ratio = fy / given[1]
    pp_tol = cfg.pp_px * size[0] / 640.0
    focal_off = F_focal > cfg.f_max and abs(ratio - 1.0) > cfg.rel_focal
    pp_off = F_pp > cfg.f_max and max(abs(cx - given[2]), abs(cy - given[3])) > pp_tol
    rms_given, rms_est = math.sqrt(sse0 / n), math.sqrt((sse_c if pp_off else sse_f) / n)
    reason = ""
    if focal_off or pp_off:
        parts = []
        if focal_off:
            parts.append(f"focal ≈ {fy * given[0] / given[1]:.0f} px estimated, {given[0]:.0f} given")
        if pp_off:
            parts.append(f"principal point ≈ ({cx:.0f}, {cy:.0f}) px estimated, ({given[2]:.0f}, {given[3]:.0f}) "
                         "given")
        reason = (f"intrinsics disagree with the map: {'; '.join(parts)} (reprojection {rms_given:.2f} px with "
                  f"them, {rms_est:.2f} px with the estimate, {n} inliers)")
    return IntrinsicsCheck(fy * given[0] / given[1], fy, cx, cy, given, float(ratio), sigma, z, rms_given, rms_est,
                           n, "disagree" if reason else "ok", reason, (float(F_focal), float(F_pp)))


def calibrate(views: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]], K: np.ndarray, size: tuple[int, int],
              min_points: int = 30) -> tuple[np.ndarray, np.ndarray, float, int]:
    """The camera's intrinsics from several frames' inliers against a map, pooled: views [(pixels Nx2, world
    points Nx3 m, PnP camera-to-world 4x4 under K)], one pose each, shared focal (the aspect ratio of K kept)
    and principal point, fitted from K (3x3 at size (width, height)) -> (K 3x3, standard deviations (fx, fy,
    cx, cy) px, RMS px, frames used). Frames with fewer than min_points inliers are left out; DataError when
    none is left."""
    usable = [(*_as_arrays(p2, p3), np.asarray(c2w, np.float64)) for p2, p3, c2w in views]
    usable = [v for v in usable if len(v[0]) >= min_points]
    if not usable:
        raise DataError(f"calibrate: no frame has {min_points} inliers against the map (wrong map, or intrinsics "
                        "too far off to match: start from a closer guess)")
    try:
        K_est, sse, cov, dof, _ = _refit_views(usable, np.asarray(K, np.float64), "fc")
    except (cv2.error, np.linalg.LinAlgError, ValueError) as exc:
        raise DataError(f"calibrate: the intrinsics could not be estimated from the frames' matches ({exc})") \
            from None
    if not np.all(np.isfinite(K_est)) or K_est[0, 0] <= 0 or not np.all(np.isfinite(cov)):
        raise DataError("calibrate: no finite estimate from the frames' matches")
    sd_f, sd_cx, sd_cy = np.sqrt(np.maximum(np.diag(cov), 0.0))
    aspect = K[0, 0] / K[1, 1]
    n = sum(len(v[0]) for v in usable)
    return K_est, np.array([aspect * sd_f, sd_f, sd_cx, sd_cy]), float(math.sqrt(sse / n)), len(usable)


@dataclass(frozen=True)
class Calibrated:
    """calibrate_images' answer: K 3x3 at the images' size; sigma: standard deviations of (fx, fy, cx, cy) px;
    rms: RMS reprojection error px of the pooled inliers; frames: images whose PnP inliers were used;
    points: those inliers; profile: (focal factor, PnP inliers summed over the images) of the grid search."""

    K: np.ndarray
    sigma: np.ndarray
    rms: float
    frames: int
    points: int
    profile: list[tuple[float, int]]


#: focal factors (relative to the start) tried by calibrate_images: 0.6-1.6, ~4 % apart
FOCAL_GRID = tuple(float(v) for v in np.exp(np.linspace(np.log(0.6), np.log(1.6), 25)))


def calibrate_images(localizer, images: Sequence[np.ndarray], K: np.ndarray | None = None,
                     grid: Sequence[float] = FOCAL_GRID, min_points: int = 30) -> Calibrated:
    """A camera's intrinsics from a few of its images (HxWx3 uint8 RGB, one size) against a map (a
    MapLocalizer): each image's 2D-3D matches are found once (retrieval, SIFT); the focal of the start (K 3x3
    at their size, else the map's camera) is scaled by each factor of `grid` and the localizer's PnP
    (PoseLib's RANSAC) run on every image: the factor with the most inliers summed over the images wins
    (inliers chosen under a wrong focal agree with it, so a grid, not a fit from the start); then the pooled
    least-squares fit of focal and principal point (`calibrate`) on that factor's inliers, and once more
    on the inliers under the estimate -> Calibrated. DataError when the images differ in size or none
    localizes."""
    if not images:
        raise DataError("calibrate: no images")
    sizes = {(im.shape[1], im.shape[0]) for im in images}
    if len(sizes) > 1:
        raise DataError(f"calibrate: the images must be of one camera and one size, got {sorted(sizes)}")
    width = sizes.pop()[0]
    queries = [localizer.prepare_query(image, K) for image in images]
    matches = []
    for q in queries:
        feats = localizer.extract(q.image)
        corr = localizer.correspondences(feats.keypoints, feats.descriptors, localizer.retrieve(q.image))
        matches.append(corr)
    K0, size, scale = queries[0].K, queries[0].size, queries[0].scale

    def views_under(Ks: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
        out = []
        for corr in matches:
            answer = localizer.accept_pnp(corr.points2d, corr.points3d, Ks, size, scale)
            if answer.pose is not None:
                out.append((corr.points2d[answer.inliers], corr.points3d[answer.inliers], answer.pose))
        return out

    profile = []
    for factor in grid:
        Ks = K0.copy()
        Ks[:2, :2] *= factor
        profile.append((float(factor), sum(len(v[0]) for v in views_under(Ks))))
    best = max(profile, key=lambda fp: (fp[1], -abs(math.log(fp[0]))))[0]
    K_est = K0.copy()
    K_est[:2, :2] *= best
    for _ in range(2):  # the pooled fit on the best factor's inliers, then on those under the estimate
        views = views_under(K_est)
        K_est, sd, rms, used = calibrate(views, K_est, size, min_points)
    views = [v for v in views if len(v[0]) >= min_points]
    back = width / size[0]  # to the images' own pixels (u -> (u + 0.5) s - 0.5)
    K_out = K_est.copy()
    K_out[:2, :2] *= back
    K_out[:2, 2] = (K_est[:2, 2] + 0.5) * back - 0.5
    return Calibrated(K_out, np.asarray(sd) * back, rms, used, sum(len(v[0]) for v in views), profile)
