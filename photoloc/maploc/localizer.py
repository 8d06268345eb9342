"""Localization against an RGB-D map, as a short composition of steps (hloc's picture):

    prior     the regressor's pose (optional: a checkpoint), milliseconds
    retrieve  top-k keyframes by global descriptor, together with the keyframes nearest the prior
    match     SIFT matches of the query against each candidate, lifted to 2D-3D through the keyframes' depth
    pnp       PnP inside LO-RANSAC with non-linear refinement of the inliers (PoseLib)
    refine    the paper's constraint at test time: λ_P·L_P + λ_S·L_S between the query and its best keyframes
              warped through their depth, minimised over the query pose (photoloc.maploc.refine)

Each stage can be switched off (LocalizerConfig); refinement runs by default only where PnP failed. When PnP
fails (fewer than min_inliers inliers) the answer falls back to refinement from the prior, then to the prior
itself, then to the top retrieved keyframe's pose,
and `stage` says which; `confidence` is 0 for a fallback that no geometric check supports. Never a NaN.
Poses are camera-to-world 4x4 float64, metres.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np
import poselib

from photoloc.choices import REFINE_MODES, STAGES
from photoloc.errors import ConfigError, DataError
from photoloc.maploc.features import FeatureConfig, LocalFeatures, extract, match
from photoloc.maploc.map import DescriptorModel, Map, file_sha256
from photoloc.poses import Posed, nearest_poses

__all__ = ["Correspondences", "FOREIGN_K_TOLERANCE", "LocalizerConfig", "LocalizeResult", "MapLocalizer", "PnPAnswer",
           "PnPEvidence", "Query", "REFINE_MODES", "STAGES", "no_points", "one_per_keypoint", "pnp_evidence",
           "solve_pnp"]

#: a query K within this of the map's camera (relative focal; principal point as a share of the width) is the map's
#: camera: an image rescaled by another tool lands within it
FOREIGN_K_TOLERANCE = 0.01


@dataclass(frozen=True)
class LocalizerConfig:
    """Settings of MapLocalizer; each stage can be switched off.

    retrieval_k: keyframes taken by global descriptor (0: none); prior_k: keyframes nearest the regressed
    pose (needs a checkpoint; 0: none); pnp: run PnP; refine: one of REFINE_MODES, "fallback" by default
    (refining PnP poses moved them away from the ground truth on held-out training data and costs ~10x the
    rest of the query: benchmarks/results/maploc_tune.md); min_inliers: PnP inliers needed to
    accept its pose; max_reproj_error_px: RANSAC inlier threshold at the map's source resolution (scaled with
    the query's size); refine_keyframes: keyframes the photometric refinement compares with; features: the
    matching settings (None: the map's); refine_config: photoloc.maploc.refine.RefineConfig (None: defaults);
    prior_engine: the regressor's inference engine (photoloc.export.ENGINES); min_coverage: a PnP pose whose
    inliers cover less of the query image (share of 4x4 grid cells, PnPEvidence) is rejected;
    confidence_weights: (bias, log inliers, coverage, residual) of the logistic confidence (`confidence`),
    fitted on held-out training queries by benchmarks/bench_confidence.py --fit; unsure_below: an answer
    below this confidence is "unsure" (LocalizeResult.unsure): above it, answers were within 10 cm / 10 deg
    on >= 99 % of every benchmark set (docs/maploc.md, benchmarks/results/confidence.md); overlap: the query's
    local features are detected on a second thread while the prior and retrieval run (the same answers; on 2
    cores the query costs the slower of the two, not their sum); descriptor_engine: the global descriptor's
    engine (photoloc.maploc.map.DESCRIPTOR_ENGINES: "onnx", 3.7x faster than "eager" torch, same descriptors);
    query_keypoints: the query keeps at most this many SIFT keypoints (the strongest; 0: the map's setting, 2000
    by default): 1500 gave the same answers as 2000 on the held-out training sequence at 3/4 of the matching
    cost (benchmarks/results/maploc_tune_speed.md); ignored when `features` is given;
    check_intrinsics: a PnP answer's inliers also estimate the query's intrinsics
    (photoloc.maploc.calibration.check_intrinsics, 5-8 ms of CPU); when the given ones disagree with the map, the
    answer's confidence is capped at intrinsics_confidence (below unsure_below: "unsure") and `note` says why;
    calibration: that check's thresholds (photoloc.maploc.calibration.CalibrationConfig; None: defaults);
    trust_intrinsics: a query K other than the map's camera (Query.foreign: focal or principal point more than
    1 % apart) is taken as right; off (the default), such an answer is capped at intrinsics_confidence ("unsure",
    `note` says why): a wrong K is the commonest mistake and one frame's inliers seldom show a focal 10-25 % off
    (benchmarks/results/confidence_calibration.md), so another camera's K must be vouched for (`photoloc
    calibrate` checks it against the map; then --trust-intrinsics); pnp_refine_px: the PnP pose refined once more
    on its inliers with a Cauchy loss of this scale (px at the map's source resolution, scaled like
    max_reproj_error_px; None: PoseLib's own refinement only; solve_pnp): 0.5 against None on the synthetic room
    0.87 -> 0.60 mm, the held-out training sequences seq-03 / seq-04 63.9 -> 62.1 / 39.1 -> 38.9 mm (per frame,
    every 3rd; 1.0: 0.74, 62.9, 38.7): within 3 % on the real ones; the test split and the TUM sample, run with it
    afterwards, went the other way (3.70 -> 3.87 cm with one answer sure and > 10 cm off, 2.78 -> 2.96 cm;
    benchmarks/results/tracker_*_localizer_refine.md): not the default. The tracker's PnPs, its relocalizations'
    too, follow TrackerConfig.pnp_refine_px."""

    retrieval_k: int = 5
    prior_k: int = 3
    pnp: bool = True
    refine: str = "fallback"
    min_inliers: int = 20
    max_reproj_error_px: float = 4.0
    refine_keyframes: int = 3
    features: FeatureConfig | None = None
    refine_config: Any = None
    prior_engine: str = "auto"
    min_coverage: float = 0.25
    confidence_weights: tuple[float, float, float, float] = (-0.766, 0.816, 0.42, -0.395)
    unsure_below: float = 0.91
    overlap: bool = True
    descriptor_engine: str = "onnx"
    query_keypoints: int = 1500
    check_intrinsics: bool = True
    intrinsics_confidence: float = 0.5
    calibration: Any = None
    trust_intrinsics: bool = False
    pnp_refine_px: float | None = None

    def confidence(self, evidence: PnPEvidence | None, min_inliers: int | None = None) -> float:
        """P(answer within 10 cm / 10 deg | its PnP evidence), a logistic of (1, ln inliers, coverage,
        residual) with confidence_weights; 0 without evidence or with fewer than min_inliers (default: the
        config's) inliers."""
        if evidence is None or evidence.inliers < (self.min_inliers if min_inliers is None else min_inliers):
            return 0.0
        b = self.confidence_weights
        z = b[0] + b[1] * math.log(evidence.inliers) + b[2] * evidence.coverage + b[3] * evidence.residual
        return float(1.0 / (1.0 + math.exp(-min(max(z, -50.0), 50.0))))

    def __post_init__(self) -> None:
        for name in ("retrieval_k", "prior_k", "min_inliers", "refine_keyframes", "query_keypoints"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ConfigError(f"localizer.{name}: must be a non-negative integer, got {value!r}")
        if self.min_inliers < 4:
            raise ConfigError(f"localizer.min_inliers: must be >= 4 (PnP needs 4 points), got {self.min_inliers}")
        if self.refine not in REFINE_MODES:
            raise ConfigError(f"localizer.refine: must be one of {', '.join(REFINE_MODES)}, got {self.refine!r}")
        if self.refine != "off" and self.refine_keyframes < 1:
            raise ConfigError("localizer.refine_keyframes: must be >= 1 when refine is on")
        from photoloc.choices import DESCRIPTOR_ENGINES

        if self.descriptor_engine not in DESCRIPTOR_ENGINES:
            raise ConfigError(f"localizer.descriptor_engine: must be one of {', '.join(DESCRIPTOR_ENGINES)}, got "
                              f"{self.descriptor_engine!r}")
        if not isinstance(self.overlap, bool):
            raise ConfigError(f"localizer.overlap: must be a bool, got {self.overlap!r}")
        if not isinstance(self.pnp, bool):
            raise ConfigError(f"localizer.pnp: must be a bool, got {self.pnp!r}")
        for name in ("check_intrinsics", "trust_intrinsics"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"localizer.{name}: must be a bool, got {getattr(self, name)!r}")
        if self.calibration is not None:
            from photoloc.maploc.calibration import CalibrationConfig

            if not isinstance(self.calibration, CalibrationConfig):
                raise ConfigError("localizer.calibration: must be a CalibrationConfig or None, got "
                                  f"{type(self.calibration).__name__}")
        if not (math.isfinite(self.max_reproj_error_px) and self.max_reproj_error_px > 0):
            raise ConfigError(f"localizer.max_reproj_error_px: must be positive, got {self.max_reproj_error_px!r}")
        if not valid_refine_px(self.pnp_refine_px):
            raise ConfigError(f"localizer.pnp_refine_px: must be None or a positive number, got {self.pnp_refine_px!r}")
        for name in ("min_coverage", "unsure_below", "intrinsics_confidence"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= value <= 1.0:
                raise ConfigError(f"localizer.{name}: must be a number in [0, 1], got {value!r}")
        weights = self.confidence_weights
        if (not isinstance(weights, (tuple, list)) or len(weights) != 4
                or not all(isinstance(w, (int, float)) and math.isfinite(w) for w in weights)):
            raise ConfigError(f"localizer.confidence_weights: must be 4 finite numbers, got {weights!r}")
        if self.check_intrinsics and self.intrinsics_confidence >= self.unsure_below:
            raise ConfigError(f"localizer.intrinsics_confidence: must be below unsure_below ({self.unsure_below}), "
                              f"got {self.intrinsics_confidence} (an answer whose intrinsics disagree is unsure)")
        object.__setattr__(self, "confidence_weights", tuple(float(w) for w in weights))
        if self.features is not None and not isinstance(self.features, FeatureConfig):
            raise ConfigError(f"localizer.features: must be a FeatureConfig or None, got "
                              f"{type(self.features).__name__}")
        if self.refine_config is not None:
            from photoloc.maploc.refine_config import RefineConfig

            if not isinstance(self.refine_config, RefineConfig):
                raise ConfigError("localizer.refine_config: must be a RefineConfig or None, got "
                                  f"{type(self.refine_config).__name__}")
        if self.pnp and self.retrieval_k == 0 and self.prior_k == 0:
            raise ConfigError("localizer: pnp needs candidate keyframes: set retrieval_k or prior_k > 0")
        from photoloc.choices import ENGINES

        if self.prior_engine not in ENGINES:
            raise ConfigError(f"localizer.prior_engine: unknown {self.prior_engine!r}; "
                              f"choose one of {', '.join(ENGINES)}")


@dataclass
class LocalizeResult(Posed):
    """One query's answer. pose: 4x4 float64 camera-to-world; stage: one of STAGES; confidence in [0, 1]
    (0: a fallback no geometric check supports; with PnP LocalizerConfig.confidence of its evidence);
    unsure: confidence < LocalizerConfig.unsure_below (do not trust the pose); inliers: distinct PnP inliers
    (0 without PnP); coverage, residual: their PnPEvidence (0 / None without PnP); photometric_error:
    λ_P·L_P + λ_S·L_S at the answer (None without refinement); keyframes: map indices used; timings_ms: per
    stage; note: why a fallback was taken; points2d Nx2 px (in the query as matched, see _query) / points3d
    Nx3 world m: the PnP inliers behind a "pnp" pose (empty otherwise; not in to_dict); intrinsics: the
    check of the query's intrinsics against the map (photoloc.maploc.calibration.IntrinsicsCheck; None when it
    did not run: no PnP pose, or LocalizerConfig.check_intrinsics off)."""

    pose: np.ndarray
    stage: str
    confidence: float
    inliers: int = 0
    photometric_error: float | None = None
    keyframes: list[int] = field(default_factory=list)
    timings_ms: dict[str, float] = field(default_factory=dict)
    note: str = ""
    unsure: bool = True
    coverage: float = 0.0
    residual: float | None = None
    points2d: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), np.float32), repr=False)
    points3d: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32), repr=False)
    intrinsics: Any = None

    def to_dict(self) -> dict[str, Any]:
        return {"position": self.position.tolist(), "quaternion": self.quaternion.tolist(), "pose": self.pose.tolist(),
                "stage": self.stage, "confidence": self.confidence, "unsure": self.unsure, "inliers": self.inliers,
                "coverage": self.coverage, "residual": self.residual,
                "photometric_error": self.photometric_error, "keyframes": self.keyframes,
                "timings_ms": self.timings_ms, "note": self.note,
                "intrinsics": self.intrinsics.to_dict() if self.intrinsics is not None else None}


def no_points() -> tuple[np.ndarray, np.ndarray]:
    """No 2D-3D correspondences: (0x2 float32 px, 0x3 float32 m)."""
    return np.zeros((0, 2), np.float32), np.zeros((0, 3), np.float32)


class Query(NamedTuple):
    """A query as it is matched (MapLocalizer.prepare_query): image HxWx3 uint8 RGB, K 3x3 at that size, scale:
    its width over the map's source width (the RANSAC threshold scales with it); foreign: why K is not the map's
    camera at that size (focal or principal point more than FOREIGN_K_TOLERANCE apart; "" when it is)."""

    image: np.ndarray
    K: np.ndarray
    scale: float
    foreign: str = ""

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) px."""
        return self.image.shape[1], self.image.shape[0]


class Correspondences(NamedTuple):
    """2D-3D matches of a query against keyframes: points2d Nx2 float32 px, points3d Nx3 float32 world m,
    keyframe N int64 (the map index each match came from)."""

    points2d: np.ndarray
    points3d: np.ndarray
    keyframe: np.ndarray


@dataclass(frozen=True)
class PnPAnswer:
    """MapLocalizer.accept_pnp's verdict: pose 4x4 camera-to-world, or None when PnP failed or was rejected;
    inliers N bool over the correspondences; evidence: PnPEvidence of the inliers (None when PnP gave no pose);
    note: why there is no pose ("" when there is one)."""

    pose: np.ndarray | None
    inliers: np.ndarray
    evidence: PnPEvidence | None
    note: str

    @property
    def count(self) -> int:
        """Distinct inliers."""
        return int(self.inliers.sum())


def one_per_keypoint(points2d: np.ndarray, points3d: np.ndarray, agree_m: float = 0.05) -> np.ndarray:
    """Indices of one 2D-3D correspondence per distinct 2D point (a query keypoint matched in several keyframes
    appears once per keyframe): of a keypoint's 3D candidates, the one the most others agree with (within
    agree_m metres), the first of equals (candidates come in retrieval order). points2d Nx2, points3d Nx3
    -> sorted int64 indices. Without this, RANSAC samples the same keypoint twice and counts it as support
    once per keyframe (issue 18: 20 "inliers" from 4 keypoints, 2.9 m off)."""
    points2d = np.asarray(points2d, np.float64).reshape(-1, 2)
    points3d = np.asarray(points3d, np.float64).reshape(-1, 3)
    if len(points2d) == 0:
        return np.zeros(0, np.int64)
    _, first, inverse, counts = np.unique(points2d, axis=0, return_index=True, return_inverse=True,
                                          return_counts=True)
    chosen = first.astype(np.int64)
    order = np.argsort(inverse.ravel(), kind="stable")  # the correspondences grouped by 2D point, in input order
    starts = np.concatenate([[0], np.cumsum(counts)])
    multi = np.flatnonzero(counts > 1)
    width = int(counts.max())
    step = max(1, (1 << 20) // (width * width))  # groups at a time, padded to the largest: <= ~1M pairs
    for begin in range(0, len(multi), step):  # (one group at a time cost ~30 ms an anchor: ~1000 groups)
        groups = multi[begin:begin + step]
        n = counts[groups][:, None]
        column = np.arange(int(n.max()))[None, :]
        valid = column < n  # G x W: a real candidate, not padding
        idx = order[starts[groups][:, None] + np.minimum(column, n - 1)]
        P = points3d[idx]
        agree = (np.linalg.norm(P[:, :, None] - P[:, None, :], axis=3) < agree_m) & valid[:, None, :]
        support = np.where(valid, agree.sum(axis=2), -1)
        chosen[groups] = idx[np.arange(len(groups)), np.argmax(support, axis=1)]
    return np.sort(chosen)


@dataclass(frozen=True)
class PnPEvidence:
    """What supports a PnP pose, computed on its inliers (each a distinct query keypoint): inliers: their
    number; coverage: the share of the cells of a 4x4 grid over the query image that hold one (0-1);
    residual: their median reprojection error relative to the RANSAC threshold (0-1)."""

    inliers: int
    coverage: float
    residual: float


def pnp_evidence(points2d: np.ndarray, points3d: np.ndarray, K: np.ndarray, size: tuple[int, int],
                 c2w: np.ndarray, threshold_px: float, grid: int = 4) -> PnPEvidence:
    """PnPEvidence of inlier correspondences points2d Nx2 px / points3d Nx3 world m under pose c2w (4x4),
    intrinsics K at size (width, height), RANSAC threshold threshold_px."""
    points2d = np.asarray(points2d, np.float64).reshape(-1, 2)
    if len(points2d) == 0:
        return PnPEvidence(0, 0.0, 1.0)
    w2c = np.linalg.inv(c2w)
    cam = np.asarray(points3d, np.float64).reshape(-1, 3) @ w2c[:3, :3].T + w2c[:3, 3]
    proj = cam @ np.asarray(K, np.float64).T
    uv = proj[:, :2] / np.maximum(proj[:, 2:], 1e-9)
    residual = float(np.median(np.linalg.norm(uv - points2d, axis=1))) / threshold_px
    cu = np.clip((points2d[:, 0] / size[0] * grid).astype(int), 0, grid - 1)
    cv = np.clip((points2d[:, 1] / size[1] * grid).astype(int), 0, grid - 1)
    coverage = len(np.unique(cu * grid + cv)) / grid ** 2
    return PnPEvidence(len(points2d), float(coverage), float(min(residual, 1.0)))


def valid_refine_px(value) -> bool:
    """Whether `value` is a setting of solve_pnp's refine_px: None or a finite number of pixels > 0."""
    return value is None or (not isinstance(value, bool) and isinstance(value, (int, float)) and math.isfinite(value)
                             and value > 0)


def solve_pnp(points2d: np.ndarray, points3d: np.ndarray, K: np.ndarray, size: tuple[int, int],
              max_reproj_error_px: float = 4.0, min_inliers: int = 20,
              depth_range: tuple[float, float] | None = None, min_iterations: int | None = None,
              refine_px: float | None = None) -> tuple[np.ndarray | None, np.ndarray]:
    """Camera pose from 2D-3D correspondences: PoseLib's LO-RANSAC (P3P) with non-linear refinement of the
    inliers (Cauchy loss). points2d Nx2 (u, v) px, points3d Nx3 world metres, K 3x3, size (width, height).

    Inliers are distinct 2D points: a 2D point given several times (with several 3D candidates) enters RANSAC
    once (one_per_keypoint). depth_range (near, far) metres: inliers whose camera-frame depth lies outside it
    do not count (a pose that puts its points behind the camera or hundreds of metres away is no support).
    min_iterations: RANSAC's least hypotheses (None: PoseLib's 1000; its adaptive stop still applies above it).
    refine_px: the pose refined once more on its inliers with a Cauchy loss of this scale (px; None: PoseLib's
    own refinement only, whose scale follows max_reproj_error_px): a few points with wrong 3D (a depth edge) pull
    a pose on many sub-pixel points less.
    -> (4x4 float64 camera-to-world, or None when fewer than min_inliers inliers; inlier mask N bool)."""
    points2d = np.asarray(points2d, np.float64).reshape(-1, 2)
    points3d = np.asarray(points3d, np.float64).reshape(-1, 3)
    none = np.zeros(len(points2d), bool)
    finite = np.flatnonzero(np.isfinite(points2d).all(axis=1) & np.isfinite(points3d).all(axis=1))
    keep = finite[one_per_keypoint(points2d[finite], points3d[finite])]
    if len(keep) < max(4, min_inliers):
        return None, none
    camera = {"model": "PINHOLE", "width": int(size[0]), "height": int(size[1]),
              "params": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]}
    ransac = {"max_reproj_error": float(max_reproj_error_px)}
    if min_iterations is not None:
        ransac["min_iterations"] = int(min_iterations)
    pose, info = poselib.estimate_absolute_pose(points2d[keep], points3d[keep], camera, ransac, {})
    inliers = none.copy()
    inliers[keep] = np.asarray(info.get("inliers", np.zeros(len(keep), bool)), bool)
    R, t = np.asarray(pose.R), np.asarray(pose.t)
    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
        return None, none
    if depth_range is not None and inliers.any():
        z = points3d[inliers] @ R[2] + t[2]
        plausible = (z >= depth_range[0]) & (z <= depth_range[1])
        inliers[np.flatnonzero(inliers)[~plausible]] = False
    if inliers.sum() < min_inliers:
        return None, inliers
    if refine_px is not None:
        pose, _ = poselib.refine_absolute_pose(points2d[inliers], points3d[inliers], pose, camera,
                                               {"loss_type": "CAUCHY", "loss_scale": float(refine_px)})
        R, t = np.asarray(pose.R), np.asarray(pose.t)
        if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t))):
            return None, none
    c2w = np.eye(4)
    c2w[:3, :3] = R.T
    c2w[:3, 3] = -R.T @ t
    return c2w, inliers


class MapLocalizer:
    """Images -> camera-to-world poses against a Map (see the module docstring).

    Args:
        map_or_path: a Map or the folder of one.
        checkpoint: a training checkpoint whose regressor gives the prior (optional). When the map's global
            descriptors come from a checkpoint, queries use that checkpoint's trunk too.
        cfg: LocalizerConfig.
    """

    def __init__(self, map_or_path: Map | str | os.PathLike, checkpoint: str | os.PathLike | None = None,
                 cfg: LocalizerConfig = LocalizerConfig()):
        if not isinstance(cfg, LocalizerConfig):
            raise ConfigError(f"MapLocalizer: cfg must be a LocalizerConfig, got {type(cfg).__name__}")
        self.map = map_or_path if isinstance(map_or_path, Map) else Map.open(map_or_path)
        self.cfg = cfg
        self.features = cfg.features or FeatureConfig(**self.map.manifest["settings"]["features"])
        if cfg.features is None and cfg.query_keypoints:  # the strongest query keypoints only (tuned, see cfg)
            self.features = dataclasses.replace(self.features, max_keypoints=min(cfg.query_keypoints,
                                                                                  self.features.max_keypoints))
        self.checkpoint = Path(checkpoint) if checkpoint is not None else None
        if self.checkpoint is None and cfg.prior_k > 0 and cfg.retrieval_k == 0:
            raise ConfigError("localizer: prior_k > 0 with retrieval off needs a checkpoint (--checkpoint)")
        if self.checkpoint is None and cfg.retrieval_k == 0:
            raise ConfigError("localizer: without a checkpoint, retrieval (retrieval_k > 0) is the only way to a "
                              "first pose")
        self._model = None
        self._prior = None
        if self.checkpoint is not None:
            from photoloc.checkpoint import Checkpoint
            from photoloc.export import Localizer

            self._model = Checkpoint.read(self.checkpoint).build_model()
            self._prior = Localizer(self._model, engine=cfg.prior_engine)
        self._descriptor = self._descriptor_model() if cfg.retrieval_k > 0 else None
        self._poses = self.map.poses()
        self._global = np.asarray(self.map.arrays["global"], np.float32)
        self._keyframe_cache: dict[int, Any] = {}
        self._pool = None

    def _descriptor_model(self) -> DescriptorModel:
        spec = self.map.manifest["descriptor"]
        size = tuple(spec["size"])
        if spec["kind"] == "imagenet":
            return DescriptorModel.imagenet(size, spec.get("backbone", "efficientnet_lite0"),
                                            self.cfg.descriptor_engine)
        path = self.checkpoint if self.checkpoint is not None else Path(spec["checkpoint"])
        if not path.is_file():
            raise DataError(f"the map's global descriptors come from checkpoint {spec['checkpoint']}; it is not there: "
                            "pass it with --checkpoint", self.map.path)
        if file_sha256(path) != spec["sha256"]:
            raise ConfigError(f"{path}: the map's global descriptors were computed with another checkpoint "
                              f"({spec['checkpoint']}); localize with that one or rebuild the map")
        if self._model is None:
            from photoloc.checkpoint import Checkpoint

            self._model = Checkpoint.read(path).build_model()
        return DescriptorModel(self._model, size, spec, self.cfg.descriptor_engine)

    # --- steps (public: the tracker and the mapper compose them too) ------------------------------
    def prepare_query(self, image: np.ndarray, K: np.ndarray | None = None) -> Query:
        """The query at the size it is matched at (Query: image HxWx3 uint8, K 3x3, scale vs the map's source).

        K is checked by the camera.json rules (photoloc.data.camera.Intrinsics: principal point inside the
        image, field of view 1-170 deg) plus a [0 0 1] last row and no skew; a query more than twice the map's
        source width is downscaled to it (K scaled). Without K, a query of another aspect ratio than the map's
        is refused (resizing would stretch it)."""
        from photoloc.data.camera import Intrinsics
        from photoloc.data.frames import resize_image

        image = np.asarray(image)
        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise DataError(f"query image must be HxWx3 uint8 RGB, got {image.shape} {image.dtype}")
        W, H = self.map.source_size
        h, w = image.shape[:2]
        if K is not None:
            K = np.asarray(K, np.float64)
            if K.shape != (3, 3) or not np.all(np.isfinite(K)):
                raise DataError(f"query intrinsics must be a finite 3x3 matrix, got {K.tolist()}")
            if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0.0:
                raise DataError(f"query intrinsics: the last row must be [0 0 1] and K[1,0] 0, got {K.tolist()}")
            if abs(K[0, 1]) > 1e-9 * abs(K[0, 0]):
                raise DataError(f"query intrinsics: skew K[0,1] = {K[0, 1]:g} is not supported (a pinhole camera "
                                "without skew)")
            try:
                intrinsics = Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h)
            except DataError as exc:
                raise DataError(f"query intrinsics for the {w}x{h} image: {exc}") from None
            if w > 2 * W:  # matching at the map's resolution; a 12-MP query would take GBs and find nothing more
                small = (W, max(8, round(h * W / w)))
                image, intrinsics = resize_image(image, *small), intrinsics.scaled(*small)
            K = intrinsics.matrix()
            return Query(image, K, image.shape[1] / W, self._foreign(K, image.shape[1], image.shape[0]))
        if abs(w / h - W / H) > 0.01 * (W / H):
            raise DataError(f"query is {w}x{h} (aspect {w / h:.3f}), the map's camera {W}x{H} ({W / H:.3f}): "
                            "resizing would stretch it; give the query's intrinsics (--intrinsics FX FY CX CY)")
        if (h, w) != (H, W):  # the map's camera, resized: scale its intrinsics
            image = resize_image(image, W, H)
        return Query(image, self.map.source_K, 1.0)

    def _foreign(self, K: np.ndarray, w: int, h: int) -> str:
        """Why K (3x3 at w x h) is not the map's camera scaled to that size ("" when it is, within
        FOREIGN_K_TOLERANCE of the width in principal point and relatively in focal)."""
        from photoloc.data.camera import Intrinsics

        W, H = self.map.source_size
        S = self.map.source_K
        ours = Intrinsics(S[0, 0], S[1, 1], S[0, 2], S[1, 2], W, H)
        ours = ours.scaled(w, h) if (w, h) != (W, H) else ours
        tol = FOREIGN_K_TOLERANCE
        focal = max(abs(K[0, 0] / ours.fx - 1.0), abs(K[1, 1] / ours.fy - 1.0))
        pp = max(abs(K[0, 2] - ours.cx), abs(K[1, 2] - ours.cy)) / w
        if focal <= tol and pp <= tol:
            return ""
        return (f"intrinsics (fx {K[0, 0]:.1f}, cx {K[0, 2]:.1f}, cy {K[1, 2]:.1f}) are not the map's camera's "
                f"(fx {ours.fx:.1f}, cx {ours.cx:.1f}, cy {ours.cy:.1f} at {w}x{h}) and one frame cannot confirm "
                "them: unsure (check them with `photoloc calibrate`, then --trust-intrinsics)")

    def prior(self, image: np.ndarray) -> np.ndarray | None:
        """The regressor's camera-to-world 4x4 pose of a query image (None without a checkpoint)."""
        if self._prior is None:
            return None
        from photoloc.export import pose_matrices

        position, quaternion = self._prior([image])
        return pose_matrices(position, quaternion)[0].astype(np.float64)

    def describe(self, images: np.ndarray) -> np.ndarray:
        """Global descriptors (NxD float32, unit norm) of N HxWx3 uint8 images, as the map's keyframes have."""
        if self._descriptor is None:
            raise ConfigError("localizer: retrieval is off (retrieval_k = 0): no global descriptor model")
        return self._descriptor(images)

    def retrieve(self, image: np.ndarray, k: int | None = None) -> list[int]:
        """The k (default cfg.retrieval_k) keyframes whose global descriptors are nearest the query's, best first."""
        order = np.argsort(-(self._global @ self.describe(image[None])[0]), kind="stable")
        return [int(i) for i in order[:self.cfg.retrieval_k if k is None else k]]

    def nearest_keyframes(self, c2w: np.ndarray, k: int, max_angle_deg: float = 45.0) -> list[int]:
        """k keyframes nearest a pose by position, among those looking within max_angle_deg of it (all if none)."""
        return nearest_poses(self._poses, c2w, k, max_angle_deg)

    def extract(self, image: np.ndarray) -> LocalFeatures:
        """The query's local features (SIFT with the localizer's settings) of HxWx3 uint8 RGB or HxW grey."""
        return extract(image, self.features)

    def correspondences(self, keypoints: np.ndarray, descriptors: np.ndarray, keyframes: Sequence[int],
                        database: Callable[[int], tuple[np.ndarray, np.ndarray]] | None = None,
                        matcher: Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]] | None = None
                        ) -> Correspondences:
        """The query's keypoints (Nx2 px) / descriptors matched against each keyframe, lifted to 2D-3D through
        its map points. database(i) -> (descriptors, Mx3 world points) of keyframe i (default: the map's SIFT);
        matcher(query, database) -> (query indices, database indices) (default: features.match with the
        localizer's ratio and mutual settings)."""
        p2d, p3d, owner = [], [], []
        for i in keyframes:
            desc, xyz = database(i) if database is not None else self.map.keypoints(i)[1:]
            iq, idb = (matcher(descriptors, desc) if matcher is not None
                       else match(descriptors, desc, self.features.ratio, self.features.mutual))
            p2d.append(keypoints[iq])
            p3d.append(xyz[idb])
            owner.append(np.full(len(iq), i, np.int64))
        if not p2d:
            return Correspondences(*no_points(), np.zeros(0, np.int64))
        return Correspondences(np.concatenate(p2d).astype(np.float32), np.concatenate(p3d).astype(np.float32),
                               np.concatenate(owner))

    def accept_pnp(self, points2d: np.ndarray, points3d: np.ndarray, K: np.ndarray, size: tuple[int, int],
                   scale: float = 1.0, min_inliers: int | None = None, min_coverage: float | None = None,
                   min_iterations: int | None = None, refine_px: float | None | str = "config") -> PnPAnswer:
        """The localizer's PnP acceptance: solve_pnp with the RANSAC threshold max_reproj_error_px * scale, the
        map's depth range (halved / doubled), min_inliers (default cfg.min_inliers) distinct inliers, then their
        PnPEvidence; a pose whose inliers cover less than min_coverage (default cfg.min_coverage) of the image is
        rejected. min_iterations: RANSAC's least hypotheses (solve_pnp); refine_px: solve_pnp's second refinement
        (px at the map's source resolution, scaled; "config": cfg.pnp_refine_px)."""
        cfg = self.cfg
        need = cfg.min_inliers if min_inliers is None else min_inliers
        least = cfg.min_coverage if min_coverage is None else min_coverage
        threshold = cfg.max_reproj_error_px * scale
        near, far = self.map.depth_range
        refine_px = cfg.pnp_refine_px if refine_px == "config" else refine_px
        refine = None if refine_px is None else float(refine_px) * scale
        c2w, inliers = solve_pnp(points2d, points3d, K, size, threshold, need, (near / 2, far * 2), min_iterations,
                                 refine)
        if c2w is None:
            return PnPAnswer(None, inliers, None, f"PnP failed ({int(inliers.sum())} distinct inliers of "
                                                  f"{len(points2d)} matches < {need})")
        evidence = pnp_evidence(points2d[inliers], points3d[inliers], K, size, c2w, threshold)
        if evidence.coverage < least:
            return PnPAnswer(None, inliers, evidence, f"PnP rejected: its {evidence.inliers} inliers cover "
                             f"{evidence.coverage:.0%} of the image (< {least:.0%})")
        return PnPAnswer(c2w, inliers, evidence, "")

    def check_intrinsics(self, query: Query, answer: PnPAnswer, corr: Correspondences):
        """Do the query's intrinsics agree with the map? photoloc.maploc.calibration.check_intrinsics on a PnP
        answer's inliers -> IntrinsicsCheck (None without a pose)."""
        from photoloc.maploc.calibration import CalibrationConfig, check_intrinsics

        if answer.pose is None:
            return None
        return check_intrinsics(corr.points2d[answer.inliers], corr.points3d[answer.inliers], query.K, query.size,
                                answer.pose, self.cfg.calibration or CalibrationConfig())

    def keyframe_view(self, i: int):
        """Keyframe i as a photoloc.maploc.refine.RefineView (image 3xHxW [0, 1], depth 1xHxW m, K, c2w), cached."""
        import torch

        from photoloc.maploc.refine import RefineView

        if i not in self._keyframe_cache:
            image, depth, K, c2w = self.map.keyframe(i)
            self._keyframe_cache[i] = RefineView(
                image=torch.from_numpy(np.array(image)).permute(2, 0, 1).float().div_(255.0),
                depth=torch.from_numpy(np.array(depth))[None], K=torch.from_numpy(K).float(),
                c2w=torch.from_numpy(c2w).double())
        return self._keyframe_cache[i]

    def refine(self, image: np.ndarray, K: np.ndarray, c2w: np.ndarray, keyframes: Sequence[int]):
        """The paper's λ_P·L_P + λ_S·L_S between the query (HxWx3 uint8, K at its size) and the keyframes warped
        through their depth, minimised over the query pose from c2w -> photoloc.maploc.refine.RefineResult
        (cfg.refine_config, else RefineConfig's defaults)."""
        import torch

        from photoloc.maploc.refine import refine_pose
        from photoloc.maploc.refine_config import RefineConfig

        query = torch.from_numpy(np.array(image)).permute(2, 0, 1).float().div_(255.0)
        views = [self.keyframe_view(i) for i in keyframes]
        config = self.cfg.refine_config if self.cfg.refine_config is not None else RefineConfig()
        return refine_pose(query, torch.from_numpy(K).float(), views, c2w, config)

    # --- the pipeline ------------------------------------------------------------------------------
    def beside(self):
        """The localizer's features thread (one, started on first use): work submitted to it runs beside the caller's
        thread (SIFT, ONNX Runtime and PoseLib release the GIL), e.g. a query's SIFT while its keyframes are
        retrieved; numpy's OpenBLAS is held to one thread from then on."""
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            from photoloc.cpu import one_blas_thread

            one_blas_thread()  # OpenBLAS's spinning threads would take the core SIFT's thread needs
            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="photoloc-features")
        return self._pool

    def _timed_extract(self, image: np.ndarray) -> tuple[LocalFeatures, float]:
        start = time.perf_counter()
        feats = self.extract(image)
        return feats, round(1000 * (time.perf_counter() - start), 2)

    def localize(self, image: np.ndarray, K: np.ndarray | None = None, features: LocalFeatures | None = None,
                 refine_px: float | None | str = "config") -> LocalizeResult:
        """One HxWx3 uint8 RGB query -> LocalizeResult. K: the query's own 3x3 intrinsics at its size;
        without it the query is taken to be the map's camera (resized to the map's source size if needed).
        features: the query's SIFT LocalFeatures already extracted (pixels of the image as matched, see
        prepare_query), e.g. by a tracker's anchor. refine_px: the PnP's second refinement (accept_pnp; "config":
        cfg.pnp_refine_px), e.g. a tracker's own setting.

        prepare_query -> (extract, on a second thread) | prior -> retrieve + nearest_keyframes(prior) ->
        correspondences -> accept_pnp -> refine (cfg.refine) -> the fallbacks (prior, top keyframe)."""
        cfg, clock = self.cfg, _Clock()
        query = self.prepare_query(image, K)
        pending = None
        if cfg.pnp and cfg.overlap and features is None:  # SIFT releases the GIL: a second core, beside retrieval
            pending = self.beside().submit(self._timed_extract, query.image)
        prior = self.prior(query.image)
        if prior is not None:
            clock.tick("prior")
        candidates = self.retrieve(query.image) if cfg.retrieval_k > 0 else []
        if cfg.retrieval_k > 0:
            clock.tick("retrieval")
        if prior is not None and cfg.prior_k > 0:
            candidates += [i for i in self.nearest_keyframes(prior, cfg.prior_k) if i not in candidates]
        answer, corr = None, None
        if cfg.pnp:
            if features is None and pending is not None:
                features, clock["features"] = pending.result()
                clock.restart()
            elif features is None:
                features = self.extract(query.image)
                clock.tick("features")
            corr = self.correspondences(features.keypoints, features.descriptors, candidates)
            answer = self.accept_pnp(corr.points2d, corr.points3d, query.K, query.size, query.scale,
                                     refine_px=refine_px)
            clock.tick("pnp")
        return self._answer(query, prior, candidates, answer, corr, clock)

    def _answer(self, query: Query, prior: np.ndarray | None, candidates: list[int], answer: PnPAnswer | None,
                corr: Correspondences | None, clock: "_Clock") -> LocalizeResult:
        """PnP's pose, else the prior; refined by cfg.refine; else the top keyframe's pose -> LocalizeResult."""
        cfg = self.cfg
        pose = answer.pose if answer is not None else None
        note = answer.note if answer is not None else ""
        stage = "pnp" if pose is not None else None
        confidence = cfg.confidence(answer.evidence) if pose is not None else 0.0
        intrinsics = None
        if pose is not None and cfg.check_intrinsics:
            intrinsics = self.check_intrinsics(query, answer, corr)
            clock.tick("intrinsics")
            if intrinsics.disagrees:  # a pose under intrinsics the map contradicts: not to be trusted (issue 29)
                confidence = min(confidence, cfg.intrinsics_confidence)
                note = intrinsics.reason
        if (pose is not None and query.foreign and not cfg.trust_intrinsics
                and not (intrinsics is not None and intrinsics.disagrees)):
            confidence = min(confidence, cfg.intrinsics_confidence)  # another camera's K, not vouched for
            note = query.foreign
        if pose is None and prior is not None:
            pose, stage = prior, "prior"
        photometric = None
        if pose is not None and (cfg.refine == "always" or (cfg.refine == "fallback" and stage == "prior")):
            if stage == "pnp":
                owners, counts = np.unique(corr.keyframe[answer.inliers], return_counts=True)
                best = [int(owners[j]) for j in sorted(range(len(owners)), key=lambda j: (-counts[j], owners[j]))]
                best = best[:cfg.refine_keyframes]
            else:
                best = self.nearest_keyframes(pose, cfg.refine_keyframes)
            result = self.refine(query.image, query.K, pose, best)
            clock.tick("refine")
            compared = result.valid_fraction > 0 and result.iterations > 0 and math.isfinite(result.cost_init)
            if not compared:  # no keyframe pixel landed in the query (no depth, tiny keyframes): nothing measured
                note = (note + "; " if note else "") + ("refinement had no pixels to compare (no valid keyframe "
                                                        "depth inside the query, or no texture): pose not refined")
            elif np.all(np.isfinite(result.c2w)) and result.cost <= result.cost_init:
                pose, photometric = np.asarray(result.c2w, np.float64), float(result.cost)
                stage = stage + "+refine"
                if stage == "prior+refine":
                    confidence = 0.0  # nothing geometric supports a pose refined from the regressor alone
            else:
                photometric = float(result.cost_init)
                note = (note + "; " if note else "") + "refinement did not lower the photometric error"
            candidates += [i for i in best if i not in candidates]
        if pose is None:
            if not candidates:
                raise DataError("no pose: retrieval and prior are both off")  # pragma: no cover - config forbids
            pose, stage, confidence = self._poses[candidates[0]].copy(), "retrieval", 0.0
            note = (note + "; " if note else "") + "answer is the top retrieved keyframe's pose"
        supported = stage.startswith("pnp")
        evidence = answer.evidence if supported else None
        matched = (corr.points2d[answer.inliers], corr.points3d[answer.inliers]) if supported else no_points()
        return LocalizeResult(pose=pose, stage=stage, confidence=float(confidence),
                              inliers=answer.count if answer is not None else 0,
                              photometric_error=photometric, keyframes=candidates, timings_ms=clock.done(), note=note,
                              unsure=bool(confidence == 0.0 or confidence < cfg.unsure_below),
                              coverage=evidence.coverage if supported else 0.0,
                              residual=evidence.residual if supported else None,
                              points2d=matched[0], points3d=matched[1],
                              intrinsics=intrinsics if supported else None)

    def __call__(self, images: Sequence[np.ndarray], K: np.ndarray | None = None) -> list[LocalizeResult]:
        return [self.localize(image, K) for image in images]


class _Clock(dict):
    """Milliseconds per stage (a dict name -> ms): tick(name) books the time since the last tick; done() adds
    "total" (since the clock started) and returns the dict."""

    def __init__(self) -> None:
        super().__init__()
        self._start = self._last = time.perf_counter()

    def restart(self) -> None:
        self._last = time.perf_counter()

    def tick(self, name: str) -> None:
        now = time.perf_counter()
        self[name] = round(1000 * (now - self._last), 2)
        self._last = now

    def done(self) -> dict[str, float]:
        self["total"] = round(1000 * (time.perf_counter() - self._start), 2)
        return dict(self)
