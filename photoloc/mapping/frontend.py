"""The mapper's front end: keyframes, and each frame's pose relative to a keyframe through its depth.

A keyframe keeps its colour, depth (metres, registered), K, SIFT keypoints lifted to its own camera frame, KLT
corners lifted the same way and (for retrieval) a global descriptor. A frame is tracked by KLT optical flow of the
keyframe's corners from the keyframe image into the frame (started at their last positions, so no drift
accumulates between keyframes), then PnP (photoloc.maploc.localizer.solve_pnp) against the corners' 3D points:
the pose of the frame's camera in the keyframe's camera frame. SIFT against a keyframe (`relative_pose`) gives the
same through descriptor matches: keyframe-to-keyframe edges, relocalization and loop verification. Where neither
has the texture (a bare wall), `align` gives it by the paper's L_P + L_S through the keyframe's depth
(photoloc.maploc.refine) and `agreement` checks it with the frame's own depth and grey levels.

Conventions: a relative pose T_ab is camera b's pose in camera a's frame (c2w_a^-1 @ c2w_b), 4x4 float64, metres;
pixels (u, v), the centre of the top-left pixel at (0, 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from photoloc.maploc.features import FeatureConfig, extract, lift, match, project
from photoloc.maploc.localizer import PnPEvidence, pnp_evidence, solve_pnp

__all__ = ["Keyframe", "Edge", "Relative", "Agreement", "agreement", "align", "depth_at", "make_keyframe",
           "relative_pose", "track_flow"]

_EYE = np.eye(4)


@dataclass
class Keyframe:
    """One keyframe. id: its number (order of creation); frame: the input frame it is; segment: the segment it
    started in; image HxWx3 uint8 (None once described, unless the photometric edges need it), grey HxW uint8,
    depth HxW float32 m (0 invalid), K 3x3; kp Mx2 px / desc MxD RootSIFT / xyz Mx3 m (camera frame): its SIFT
    keypoints with valid depth; corners Cx2 px / corner_xyz Cx3 m: the KLT corners with valid depth; global_desc:
    C float32 unit vector (or None before it is computed)."""

    id: int
    frame: int
    segment: int
    image: np.ndarray | None
    grey: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    kp: np.ndarray
    desc: np.ndarray
    xyz: np.ndarray
    corners: np.ndarray
    corner_xyz: np.ndarray
    global_desc: np.ndarray | None = None


class Edge(NamedTuple):
    """A relative-pose constraint between keyframes a and b: T_ab (b's camera in a's frame); kind: "track"
    (b was created from a by the front end), "local" (SIFT against a recent keyframe), "reloc", "loop";
    inliers / coverage: its PnP support; uv_b Nx2 px in b with xyz_a Nx3 m in a's camera frame and uv_a Nx2 px
    in a: the inlier correspondences (bundle adjustment's observations)."""

    a: int
    b: int
    T_ab: np.ndarray
    kind: str
    inliers: int
    coverage: float
    uv_a: np.ndarray
    xyz_a: np.ndarray
    uv_b: np.ndarray


class Relative(NamedTuple):
    """A PnP result against a keyframe: T (the frame's camera in the keyframe's frame) or None; evidence;
    uv (frame px), xyz (keyframe camera m), uv_key (keyframe px) of the inliers."""

    T: np.ndarray | None
    evidence: PnPEvidence
    uv: np.ndarray
    xyz: np.ndarray
    uv_key: np.ndarray


class Agreement(NamedTuple):
    """How a frame at a pose agrees with a keyframe (`agreement`): overlap: the share of the keyframe's depth pixels
    that land inside the frame on its valid depth; depth_error: the median |z moved - z frame| / z frame there;
    ncc: the zero-mean normalised correlation of the grey levels there (-1..1; 0 without overlap)."""

    overlap: float
    depth_error: float
    ncc: float


def depth_at(depth: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Depth (HxW, m, 0 invalid) at the nearest pixel of each of uv Nx2 px (clipped to the image) -> N float64."""
    H, W = depth.shape
    u = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, W - 1)
    v = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, H - 1)
    return depth[v, u].astype(np.float64)


def _grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)


def make_keyframe(kid: int, frame: int, segment: int, image: np.ndarray, depth: np.ndarray, K: np.ndarray,
                  features: FeatureConfig, corners: int, window: int, levels: int, grey: np.ndarray | None = None
                  ) -> Keyframe:
    """A Keyframe of frame `frame`: SIFT (features) and up to `corners` Shi-Tomasi corners (searched 3 px or more
    inside the valid depth), both kept where the depth is valid (lift's edge test)."""
    grey = _grey(image) if grey is None else grey
    feats = extract(image, features)
    keep, xyz = lift(feats.keypoints, depth, K, _EYE, features.edge_tolerance)
    # only 3 px or more inside the valid depth (a corner without depth is dropped by the lift anyway): the quality
    # bar is then relative to the strongest corner there, not to the edge of an undistorted image's black border,
    # whose corners had set it: 94 of 500 corners were found on a TUM fr1 frame undistorted, 500 with the mask
    mask = cv2.erode((depth > 0).astype(np.uint8), np.ones((7, 7), np.uint8))
    found = cv2.goodFeaturesToTrack(grey, maxCorners=corners, qualityLevel=0.005, minDistance=8, blockSize=5,
                                    mask=mask)
    found = np.zeros((0, 2), np.float32) if found is None else found.reshape(-1, 2).astype(np.float32)
    ckeep, cxyz = lift(found, depth, K, _EYE, features.edge_tolerance)
    return Keyframe(kid, frame, segment, image, grey, depth, K, feats.keypoints[keep], feats.descriptors[keep], xyz,
                    found[ckeep], cxyz, None)


def relative_pose(key: Keyframe, kp: np.ndarray, desc: np.ndarray, K: np.ndarray, size: tuple[int, int],
                  ratio: float, threshold_px: float, min_inliers: int, depth_range: tuple[float, float],
                  extra: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None, refine_px: float | None = None
                  ) -> Relative:
    """The pose of a frame (SIFT kp Nx2 px / desc NxD RootSIFT, intrinsics K at size (w, h)) in `key`'s camera
    frame: ratio-test matches against key's lifted keypoints + PnP (solve_pnp: LO-RANSAC, min_inliers distinct
    inliers within threshold_px, their depth in depth_range). extra: more correspondences (frame px, key camera
    m, key px), e.g. the flow's, solved together with the matches."""
    iq, ik = match(desc, key.desc, ratio)
    uv, xyz, uv_key = kp[iq], key.xyz[ik], key.kp[ik]
    if extra is not None and len(extra[0]):
        uv, xyz, uv_key = (np.concatenate([a, b]) for a, b in zip((uv, xyz, uv_key), extra))
    return _solve(uv, xyz, uv_key, K, size, threshold_px, min_inliers, depth_range, refine_px)


def _solve(uv, xyz, uv_key, K, size, threshold_px, min_inliers, depth_range, refine_px=None) -> Relative:
    T, inliers = solve_pnp(uv, xyz, K, size, threshold_px, min_inliers, depth_range, refine_px=refine_px)
    if T is None:
        return Relative(None, PnPEvidence(int(inliers.sum()), 0.0, 1.0), uv[:0], xyz[:0], uv_key[:0])
    ev = pnp_evidence(uv[inliers], xyz[inliers], K, size, T, threshold_px)
    return Relative(T, ev, uv[inliers], xyz[inliers], uv_key[inliers])


def track_flow(key: Keyframe, grey: np.ndarray, idx: np.ndarray, last_uv: np.ndarray, K: np.ndarray,
               size: tuple[int, int], window: int, levels: int, threshold_px: float, min_inliers: int,
               depth_range: tuple[float, float], refine_px: float | None = None
               ) -> tuple[Relative, np.ndarray, np.ndarray]:
    """KLT flow of key's corners `idx` from the keyframe image into `grey`, started at their last positions
    last_uv (Nx2 px), checked backwards (< 1 px), then PnP against their 3D points.
    -> (Relative, the corner indices still followed (PnP inliers), their positions in this frame)."""
    if len(idx) < 4:
        return _solve(last_uv[:0], key.corner_xyz[:0], last_uv[:0], K, size, threshold_px, min_inliers,
                      depth_range), idx[:0], last_uv[:0]
    ref = key.corners[idx].reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 0.03)
    moved, status, _ = cv2.calcOpticalFlowPyrLK(key.grey, grey, ref, last_uv.reshape(-1, 1, 2).copy(),
                                                winSize=(window, window), maxLevel=levels, criteria=criteria,
                                                flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    back, status_b, _ = cv2.calcOpticalFlowPyrLK(grey, key.grey, moved, ref.copy(), winSize=(window, window),
                                                 maxLevel=levels, criteria=criteria, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    moved, back = moved.reshape(-1, 2), back.reshape(-1, 2)
    ok = (status.ravel() == 1) & (status_b.ravel() == 1) & np.all(np.isfinite(moved), axis=1)
    ok &= np.linalg.norm(back - key.corners[idx], axis=1) < 1.0
    ok &= (moved[:, 0] >= 0) & (moved[:, 0] <= size[0] - 1) & (moved[:, 1] >= 0) & (moved[:, 1] <= size[1] - 1)
    sel = idx[ok]
    uv = moved[ok].astype(np.float32)
    T, inliers = solve_pnp(uv, key.corner_xyz[sel], K, size, threshold_px, min_inliers, depth_range,
                           refine_px=refine_px)
    if T is None:
        return Relative(None, PnPEvidence(int(inliers.sum()), 0.0, 1.0), uv[:0], key.corner_xyz[:0],
                        uv[:0]), sel[:0], uv[:0]
    ev = pnp_evidence(uv[inliers], key.corner_xyz[sel[inliers]], K, size, T, threshold_px)
    rel = Relative(T, ev, uv[inliers], key.corner_xyz[sel[inliers]], key.corners[sel[inliers]])
    return rel, sel[inliers], uv[inliers]


def align(key: Keyframe, rgb: np.ndarray, start: np.ndarray):
    """The pose (4x4, in key's camera frame) of the frame `rgb` (HxWx3 uint8, key's size and K) by L_P + L_S
    (photoloc.maploc.refine): key's image warped through its depth, started at `start`, at half resolution
    (80x60 -> 320x240 for 640x480 frames) -> RefineResult (key.image must be kept)."""
    import torch

    from photoloc.data.camera import Intrinsics
    from photoloc.data.depth import resize_depth
    from photoloc.data.frames import resize_image
    from photoloc.maploc.refine import RefineConfig, RefineView, refine_pose

    H, W = key.depth.shape
    w, h = max(8, W // 2), max(8, H // 2)
    K = Intrinsics(key.K[0, 0], key.K[1, 1], key.K[0, 2], key.K[1, 2], W, H).scaled(w, h).matrix()

    def tensor(image):
        return torch.from_numpy(np.ascontiguousarray(resize_image(image, w, h))).permute(2, 0, 1).float() / 255.0

    view = RefineView(tensor(key.image), torch.from_numpy(resize_depth(key.depth, w, h))[None],
                      torch.from_numpy(K).float(), torch.from_numpy(_EYE).double())
    return refine_pose(tensor(rgb), torch.from_numpy(K).float(), [view], start, RefineConfig(scales=(0.25, 0.5, 1.0)))


def agreement(key: Keyframe, grey: np.ndarray, depth: np.ndarray, K: np.ndarray, T: np.ndarray,
              edge_tolerance: float = 0.05, step: int = 4) -> Agreement:
    """A frame (grey HxW uint8, depth HxW m, K) at T (its pose in key's camera frame) against the keyframe: key's
    pixels with depth (every `step`-th, off depth edges: lift) moved into the frame -> Agreement. A black frame or
    another place has no correlation; a change of lighting keeps it."""
    H, W = key.depth.shape
    grid = np.stack(np.meshgrid(np.arange(0, W, step), np.arange(0, H, step)), -1).reshape(-1, 2).astype(np.float64)
    keep, xyz = lift(grid, key.depth, key.K, _EYE, edge_tolerance)
    uv_key = grid[keep]
    uv, front = project(xyz, T, K)
    inside = front & (uv[:, 0] >= 0) & (uv[:, 0] <= W - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= H - 1)
    z_frame = np.zeros(len(uv))
    z_frame[inside] = depth_at(depth, uv[inside])
    seen = inside & (z_frame > 0)
    if seen.sum() < 2:
        return Agreement(float(seen.mean()) if len(seen) else 0.0, math.inf, 0.0)
    w2c = np.linalg.inv(T)
    z_moved = xyz[seen].astype(np.float64) @ w2c[2, :3] + w2c[2, 3]
    depth_error = float(np.median(np.abs(z_moved - z_frame[seen]) / z_frame[seen]))
    a = key.grey[uv_key[seen, 1].astype(np.int64), uv_key[seen, 0].astype(np.int64)].astype(np.float64)
    q = uv[seen].astype(np.float32)
    b = cv2.remap(grey, q[:, :1], q[:, 1:], cv2.INTER_LINEAR).ravel().astype(np.float64)
    a, b = a - a.mean(), b - b.mean()
    ncc = float(a @ b / max(math.sqrt(float(a @ a) * float(b @ b)), 1e-9))
    return Agreement(float(seen.mean()), depth_error, ncc)
