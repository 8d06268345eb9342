"""Whether a recording's depth unit is right (docs/data.md: "never silently 5x off").

Where the recording has poses, the paper's own warp decides: for a few frame pairs with parallax, frame b's colour
is warped onto frame a's grid through a's depth scaled by x1, x5 and x1/5 (photoloc.geometry.warp, eq. 1) and
compared with a's colour by L_P (photoloc.losses.photometric_loss, eq. 5) over the pixels valid at every scale.
The recorded unit must win clearly (its L_P at most WARP_MARGIN of the best other's); when another scale wins
clearly the unit is refused, naming the depth factor that fits; when no scale wins clearly (too little parallax:
a camera that mostly rotates), the range check decides. Without poses (or without pairs with parallax) the range
check: the median valid depth must lie in DEPTH_MEDIAN_RANGE_M (0.3-10 m). `check_depth_unit` returns a
UnitCheck (which check ran, its numbers, the verdict); `require_depth_unit` raises DataError when it fails.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from photoloc.errors import DataError
from photoloc.poses import rotation_angle_deg

__all__ = ["UnitCheck", "check_depth_unit", "require_depth_unit", "SCALES", "WARP_MARGIN", "WARP_SIZE",
           "DEPTH_MEDIAN_RANGE_M"]

#: plausible median depth of an RGB-D recording (m): outside it the depth unit is almost surely wrong
DEPTH_MEDIAN_RANGE_M = (0.3, 10.0)
SCALES = (1.0, 5.0, 0.2)  #: depth multipliers the warp compares: the recorded unit, 5x, 1/5
WARP_MARGIN = 0.9  #: the winner's L_P must be at most this fraction of the runner-up's ("clearly")
WARP_SIZE = (160, 120)  #: the warp runs at this size (width, height): ~10 ms a pair
PAIR_BASELINE_M = (0.04, 0.6)  #: a pair's camera centres this far apart (parallax, yet overlapping views)
PAIR_MAX_ANGLE_DEG = 25.0


@dataclass
class UnitCheck:
    """What check_depth_unit found. method: "warp" or "range"; ok: the unit passes; median_m: median valid
    depth (m) of the sampled frames; losses: {scale: mean L_P} (warp); pairs: frame index pairs warped;
    better_factor: the depth factor (units per metre) that fits better, when one does; message: one line."""

    method: str
    ok: bool
    median_m: float | None
    message: str
    losses: dict[float, float] = field(default_factory=dict)
    pairs: list[tuple[int, int]] = field(default_factory=list)
    better_factor: float | None = None
    path: object = None  #: a depth file of the recording, for the error

    def describe(self) -> str:
        """'ok (warp: ...)' or 'FAILED (range: ...)': what `photoloc info` prints after "unit check:"."""
        return f"{'ok' if self.ok else 'FAILED'} ({self.method}: {self.message})"


def _pairs(poses: np.ndarray, count: int) -> list[tuple[int, int]]:
    """Up to `count` pairs (a, b) spread over the recording, each with its centres PAIR_BASELINE_M apart and
    rotated less than PAIR_MAX_ANGLE_DEG: for each anchor a, the nearest later frame that moved far enough."""
    n = len(poses)
    ok = np.all(np.isfinite(poses.reshape(n, -1)), axis=1)
    anchors = np.unique(np.linspace(0, n - 1, 4 * count).astype(int))
    found: list[tuple[int, int]] = []
    lo, hi = PAIR_BASELINE_M
    for a in anchors:
        if not ok[a]:
            continue
        for b in range(a + 1, n):
            if not ok[b]:
                continue
            dist = float(np.linalg.norm(poses[b, :3, 3] - poses[a, :3, 3]))
            if dist > hi or rotation_angle_deg(poses[a, :3, :3], poses[b, :3, :3]) > PAIR_MAX_ANGLE_DEG:
                break
            if dist >= lo:
                found.append((int(a), b))
                break
        if len(found) == count:
            break
    return found


def _range(median: float | None, path: object, why: str) -> UnitCheck:
    lo, hi = DEPTH_MEDIAN_RANGE_M
    if median is None:
        return UnitCheck("range", False, None, f"no valid depth in the sampled frames{why}", path=path)
    ok = lo <= median <= hi
    if ok:
        return UnitCheck("range", True, median, f"median depth {median:.2f} m within the plausible {lo}-{hi} m"
                         f"{why}", path=path)
    return UnitCheck("range", False, median, f"median depth {median:.3f} m over the sampled frames is outside the "
                     f"plausible {lo}-{hi} m of an RGB-D recording: the depth unit is likely wrong{why}", path=path)


def check_depth_unit(store, rec, pairs: int = 4, samples: int = 5) -> UnitCheck:
    """The depth unit of recording `rec` (a photoloc.data.recording.Recording) in `store` (its RecordingStore,
    which reads depth in metres): the warp where rec has poses with parallax, else the range (module docstring).
    Never raises for a failing unit (see require_depth_unit)."""
    import torch

    from photoloc.data.depth import resize_depth
    from photoloc.data.frames import resize_image
    from photoloc.geometry import relative_transform, warp
    from photoloc.losses import photometric_loss

    n = len(rec.depth_paths)
    factor = 1.0 / rec.depth_scale
    idx = np.unique(np.linspace(0, n - 1, min(samples, n)).astype(int))
    values = []
    for i in idx:
        d = store.depth_m(rec, int(i))
        values.append(d[np.isfinite(d) & (d > 0)])
    v = np.concatenate(values) if values else np.zeros(0)
    median = float(np.median(v)) if v.size else None
    path = rec.depth_paths[int(idx[0])] if n else None
    if not getattr(rec, "has_poses", True):  # identity placeholders (a recording read without poses)
        return _range(median, path, " (no poses: range check)")
    chosen = _pairs(np.asarray(rec.poses, np.float64), pairs) if n > 1 else []
    if not chosen:
        return _range(median, path, " (no poses with parallax: range check)")
    w, h = WARP_SIZE
    intr = rec.intrinsics
    K = torch.as_tensor(intr.scaled(w, h).matrix(), dtype=torch.float32)[None]
    totals = {s: [] for s in SCALES}
    used = []
    for a, b in chosen:
        image_a = torch.as_tensor(resize_image(store.color_native(rec, a), w, h), dtype=torch.float32)
        image_b = torch.as_tensor(resize_image(store.color_native(rec, b), w, h), dtype=torch.float32)
        image_a = image_a.permute(2, 0, 1)[None] / 255.0
        image_b = image_b.permute(2, 0, 1)[None] / 255.0
        depth_a = torch.as_tensor(resize_depth(store.depth_m(rec, a), w, h), dtype=torch.float32)[None, None]
        rel = relative_transform(torch.as_tensor(rec.poses[a], dtype=torch.float32)[None],
                                 torch.as_tensor(rec.poses[b], dtype=torch.float32)[None])
        results = {s: warp(image_b, depth_a * s, rel, K) for s in SCALES}
        common = results[SCALES[0]].valid
        for r in results.values():
            common = common & r.valid
        if int(common.sum()) < 0.05 * w * h:  # the views hardly overlap at some scale: no comparison
            continue
        used.append((a, b))
        for s, r in results.items():
            totals[s].append(float(photometric_loss(image_a, r.image, common)))
    if not totals[SCALES[0]]:
        return _range(median, path, " (no frame pair overlaps at every scale: range check)")
    losses = {s: float(np.mean(totals[s])) for s in SCALES}
    ranked = sorted(SCALES, key=lambda s: losses[s])
    best, second = ranked[0], ranked[1]
    shown = ", ".join(f"x{s:g} {losses[s]:.4f}" for s in SCALES)
    if best == 1.0 and losses[best] <= WARP_MARGIN * losses[second]:
        return UnitCheck("warp", True, median, f"L_P over {len(used)} frame pairs {shown}: the recorded unit "
                         "fits", losses, used, path=path)
    if best != 1.0 and losses[best] <= WARP_MARGIN * losses[second]:
        better = factor / best
        return UnitCheck("warp", False, median, f"L_P over {len(used)} frame pairs {shown}: depth x{best:g} fits "
                         f"clearly better than the recorded unit ({factor:g} units per metre); depth_factor "
                         f"{better:g} fits", losses, used, better, path)
    fallback = _range(median, path, f" (warp inconclusive over {len(used)} frame pairs: {shown})")
    fallback.losses, fallback.pairs = losses, used
    return fallback


def require_depth_unit(store, rec, hint: str = "") -> UnitCheck:
    """check_depth_unit, and DataError naming a depth file of `rec` when the unit fails (the fix: set
    data.recording.depth_factor, or data.recording.check_depth=false if the scene really is so)."""
    check = check_depth_unit(store, rec)
    if not check.ok:
        fix = (f"set data.recording.depth_factor={check.better_factor:g}" if check.better_factor
               else "set data.recording.depth_factor (units per metre)")
        raise DataError(f"{check.message}; the depth unit check ({check.method}) of {rec.name} failed (read as "
                        f"{rec.depth_scale:g} m per unit{hint}); {fix}, or data.recording.check_depth=false if "
                        "the scene really is so", check.path)
    return check
