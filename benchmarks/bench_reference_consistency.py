"""Do the reference poses agree with the colour camera? (issue 26: the RedKitchen chain's miss.)

For frame pairs `--gap` frames apart, the relative rotation seen by the colour images alone (SIFT matches,
OpenCV's five-point essential matrix in RANSAC, recoverPose: no depth, no map, no photoloc pose) against the
relative rotation of the reference poses: the ratio of their angles and the angle between them. A reference that
tracked the colour camera gives a median ratio of 1 (the synthetic room, exact poses: the method's own spread);
7-Scenes' reference is KinectFusion on the *depth* camera, its poses moved into the colour camera by the published
extrinsics.

    .venv/bin/python -m benchmarks.bench_reference_consistency            # 7-Scenes sample + the synthetic room
    .venv/bin/python -m benchmarks.bench_reference_consistency --gap 25 --min-deg 5

Second, is the colour calibration wrong instead? (`calibration_scan`: no pose is used for its residual.) For the
same 7-Scenes pairs, SIFT matches of frame a back-projected through a's registered depth, PnP in frame b (RANSAC at
the published calibration, then LM on that inlier set): the median reprojection error under a common scale of
both focal lengths (colour 525 k, depth 585 k, the registration redone) and under a colour radial distortion k1
(OpenCV's model, keypoints undistorted). The calibration that fits the data best has the smallest error; the same
PnP's rotation against the reference's shows which calibration would make the two agree.

Each row: pairs used, median ratio (colour / reference) of the rotation angles with its quartiles, median angle
between the two rotations, median reference angle. Pairs whose reference rotation is below --min-deg or with fewer
than 50 essential-matrix inliers are left out (the rotation of a nearly pure translation is ill-conditioned).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import cv2
import numpy as np

from benchmarks.common import REPO, SYNTH, default_root, record, synth_room, write_results
from photoloc.data.cache import FrameStore
from photoloc.data.camera import Calibration, Intrinsics, load_calibration
from photoloc.data.depth import register_depth
from photoloc.data.frames import FrameSettings
from photoloc.data.images import read_color
from photoloc.data.sevenscenes import list_frames, read_depth_mm, read_pose
from photoloc.maploc.features import FeatureConfig, extract, match
from photoloc.poses import rotation_angle_deg

FEATURES = FeatureConfig(max_keypoints=3000)


def colour_rotation(a, b, K: np.ndarray, threshold_px: float = 0.75) -> tuple[np.ndarray | None, int]:
    """The rotation R_ab (3x3, camera a's axes -> b's camera-to-camera rotation as camera-to-world poses compose:
    pose_b = pose_a @ [R_ab | t]) from two LocalFeatures by the essential matrix, and its inlier count."""
    ia, ib = match(a.descriptors, b.descriptors, FEATURES.ratio)
    if len(ia) < 50:
        return None, 0
    pa, pb = a.keypoints[ia].astype(np.float64), b.keypoints[ib].astype(np.float64)
    try:
        E, mask = cv2.findEssentialMat(pa, pb, K, cv2.RANSAC, 0.999, threshold_px)
        if E is None or E.shape != (3, 3):
            return None, 0
        n, R, _, _ = cv2.recoverPose(E, pa, pb, K, mask=mask)
    except cv2.error:  # degenerate sample (OpenCV's polynomial solver)
        return None, 0
    return R.T, int(n)  # recoverPose: x_b = R x_a + t, so b's orientation relative to a is R^T


def sequence_row(name: str, store: FrameStore, gap: int, min_deg: float, step: int) -> dict:
    K = store.frame(0).K
    feats: dict[int, object] = {}  # the frames a kept pair uses, each extracted once

    def features(i: int):
        if i not in feats:
            feats[i] = extract(store.image(i), FEATURES)
        return feats[i]

    poses = store.poses()
    ratios, diffs, refs = [], [], []
    for a in range(0, len(store) - gap, step):
        b = a + gap
        T = np.linalg.inv(poses[a]) @ poses[b]
        ref = rotation_angle_deg(T[:3, :3], np.eye(3))
        if ref < min_deg:
            continue
        R, n = colour_rotation(features(a), features(b), K)
        if R is None or n < 50:
            continue
        ratios.append(rotation_angle_deg(R, np.eye(3)) / ref)
        diffs.append(rotation_angle_deg(R, T[:3, :3]))
        refs.append(ref)
    return row_of(name, ratios, diffs, refs)


def row_of(name: str, ratios: list[float], diffs: list[float], refs: list[float]) -> dict:
    q = np.percentile(ratios, [25, 50, 75]) if ratios else [float("nan")] * 3
    return {"sequence": name, "pairs": len(ratios), "values": [ratios, diffs, refs], "ratio_median": float(q[1]),
            "ratio_p25": float(q[0]),
            "ratio_p75": float(q[2]), "angle_between_median_deg": float(np.median(diffs)) if diffs else None,
            "reference_angle_median_deg": float(np.median(refs)) if refs else None}


def scene_rows(root: Path, scene: str, args, gap: int) -> list[dict]:
    calibration = load_calibration(root / scene)
    settings = FrameSettings(*calibration.color.size)
    rows = []
    for split in ("train", "test"):
        records = list_frames(root, scene, split)
        for seq in sorted({r.sequence for r in records}):
            store = FrameStore.from_records([r for r in records if r.sequence == seq], calibration, settings,
                                            progress=False, split=f"{split}-{seq}")
            rows.append(sequence_row(seq, store, gap, args.min_deg, args.step))
            r = rows[-1]
            print(f"{scene} {seq}: {r['pairs']} pairs, ratio {r['ratio_median']:.3f}", flush=True)
    pooled = [sum((r["values"][k] for r in rows), []) for k in range(3)]
    return rows + [row_of("all", *pooled)]


def scaled(calibration: Calibration, k: float) -> Calibration:
    """Both cameras' focal lengths times k (principal points and extrinsics kept)."""
    def one(i: Intrinsics) -> Intrinsics:
        return dataclasses.replace(i, fx=i.fx * k, fy=i.fy * k)
    return dataclasses.replace(calibration, color=one(calibration.color), depth=one(calibration.depth))


def pair_residuals(a: dict, b: dict, calibration: Calibration, scales: list[float], k1s: list[float]) -> dict | None:
    """One pair's median PnP reprojection error (px) and PnP rotation angle (deg) per calibration variant
    ("k=.." common focal scale, "k1=.." colour radial distortion), all on the inlier set found at the published
    calibration (scales[0] must be 1); None if that PnP has < 40 inliers."""
    if scales[0] != 1.0:
        raise ValueError("the first scale must be 1 (the published calibration picks the inliers)")
    ia, ib = match(a["f"].descriptors, b["f"].descriptors, FEATURES.ratio)
    c = calibration.color
    # (name, focal scale, colour distortion); a's depth registered once per scale (the k1 variants share k = 1's)
    variants = [(f"k={k:g}", k, np.zeros(5)) for k in scales]
    variants += [(f"k1={k1:+g}", 1.0, np.array([k1, 0, 0, 0, 0.0])) for k1 in k1s if k1 != 0]
    cals = {k: scaled(calibration, k) for k in scales}
    depths = {k: register_depth(a["depth"], cal) for k, cal in cals.items()}
    setups = []
    for name, k, dist in variants:
        K = cals[k].color.matrix()
        ua = cv2.undistortPoints(a["f"].keypoints[ia].reshape(-1, 1, 2).astype(np.float64), K, dist, P=K)[:, 0]
        ub = cv2.undistortPoints(b["f"].keypoints[ib].reshape(-1, 1, 2).astype(np.float64), K, dist, P=K)[:, 0]
        z = depths[k]
        iu, iv = np.floor(ua[:, 0] + 0.5).astype(int), np.floor(ua[:, 1] + 0.5).astype(int)
        inside = (iu >= 0) & (iu < c.width) & (iv >= 0) & (iv < c.height)
        zz = np.where(inside, z[np.clip(iv, 0, c.height - 1), np.clip(iu, 0, c.width - 1)], 0)
        X = np.c_[(ua[:, 0] - c.cx) / K[0, 0] * zz, (ua[:, 1] - c.cy) / K[1, 1] * zz, zz]
        setups.append((name, K, X, ub, zz > 0))
    valid = np.all([s[4] for s in setups], axis=0)  # the same matches in every variant
    if valid.sum() < 40:
        return None
    _, K0, X0, u0, _ = setups[0]
    ok, _, _, inl = cv2.solvePnPRansac(X0[valid], u0[valid], K0, None, reprojectionError=3.0, iterationsCount=2000)
    if not ok or inl is None or len(inl) < 40:
        return None
    out = {}
    for name, K, X, ub, _ in setups:
        obj, img = X[valid][inl[:, 0]], ub[valid][inl[:, 0]]
        _, rv, tv = cv2.solvePnP(obj, img, K, None)
        rv, tv = cv2.solvePnPRefineLM(obj, img, K, None, rv, tv)
        err = np.linalg.norm(cv2.projectPoints(obj, rv, tv, K, None)[0][:, 0] - img, axis=1)
        out[name] = (float(np.median(err)), float(np.degrees(np.linalg.norm(rv))))
    return out


def calibration_scan(root: Path, scene: str, gap: int, step: int, min_deg: float, scales: list[float],
                     k1s: list[float]) -> dict:
    """Per calibration variant over every sequence's pairs: the median of the pairs' reprojection errors (px) and
    the median ratio PnP rotation / reference rotation (poses are read for that ratio and the pairs' choice only)."""
    calibration = load_calibration(root / scene)
    per: dict[str, list[tuple[float, float]]] = {}
    pairs = 0
    for split in ("train", "test"):
        records = list_frames(root, scene, split)
        for seq in sorted({r.sequence for r in records}):
            recs = [r for r in records if r.sequence == seq]
            cache: dict[int, dict] = {}

            def frame(i: int) -> dict:
                if i not in cache:
                    cache[i] = {"f": extract(read_color(recs[i].color_path), FEATURES),
                                "depth": read_depth_mm(recs[i].depth_path).astype(np.float32) / 1000.0}
                    cache[i]["depth"][cache[i]["depth"] >= 65.535] = 0
                return cache[i]

            for i in range(0, len(recs) - gap, step):
                ref = rotation_angle_deg((np.linalg.inv(read_pose(recs[i].pose_path))
                                          @ read_pose(recs[i + gap].pose_path))[:3, :3], np.eye(3))
                if ref < min_deg:
                    continue
                res = pair_residuals(frame(i), frame(i + gap), calibration, scales, k1s)
                if res is None:
                    continue
                pairs += 1
                for name, (err, angle) in res.items():
                    per.setdefault(name, []).append((err, angle / ref))
    variants = {name: {"reprojection_median_px": float(np.median([v[0] for v in vals])),
                       "rotation_ratio_median": float(np.median([v[1] for v in vals]))} for name, vals in per.items()}
    return {"pairs": pairs, "colour_f": calibration.color.fx, "depth_f": calibration.depth.fx, "variants": variants}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=None, help="7-Scenes-layout root (default: the real sample)")
    p.add_argument("--synth-dir", type=Path, default=REPO / "runs" / "bench_maploc")
    p.add_argument("--gap", type=int, default=25, help="frames between the two of a pair")
    p.add_argument("--synth-gap", type=int, default=8,
                   help="the synthetic room's gap (its camera turns ~3x faster: comparable reference angles)")
    p.add_argument("--min-deg", type=float, default=5.0, help="pairs with less reference rotation are left out")
    p.add_argument("--step", type=int, default=3, help="a pair starts every STEP frames")
    p.add_argument("--scales", default="1,0.88,0.92,0.96,1.04,1.08",
                   help="common focal scales of the calibration scan (the first must be 1)")
    p.add_argument("--k1", default="-0.2,-0.1,0.1,0.2", help="colour radial distortions of the calibration scan")
    p.add_argument("--scan-step", type=int, default=10, help="a scan pair starts every SCAN_STEP frames")
    p.add_argument("--stem", default="reference_consistency")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    started = time.perf_counter()
    info = {**record(__spec__.name, argv),
            "settings": {"gap": args.gap, "synth_gap": args.synth_gap, "min_deg": args.min_deg, "step": args.step},
            "scenes": {}}
    root = args.root or default_root()
    info["scenes"]["7-Scenes RedKitchen (KinectFusion, depth camera, moved by the published extrinsics)"] = (
        scene_rows(root, "redkitchen", args, args.gap))
    info["calibration_scan"] = calibration_scan(root, "redkitchen", args.gap, args.scan_step, args.min_deg,
                                                [float(x) for x in args.scales.split(",")],
                                                [float(x) for x in args.k1.split(",")])
    synth = synth_room(args.synth_dir, "room-kinect", **SYNTH["kinect"])
    info["scenes"]["synthetic Kinect room (exact colour-camera poses: the method's spread)"] = (
        scene_rows(synth, "room-kinect", args, args.synth_gap))
    info["wall_seconds"] = time.perf_counter() - started
    write_results(args.out, args.stem, info, markdown(info))
    return 0


def markdown(info: dict) -> str:
    s = info["settings"]
    lines = ["# Do the reference poses agree with the colour camera?", "",
             f"Frame pairs {s['gap']} frames apart on 7-Scenes, {s['synth_gap']} on the synthetic room (one every "
             f"{s['step']}), reference rotation >= {s['min_deg']} deg: "
             "the relative rotation from the colour images alone (SIFT, five-point essential matrix, no depth) "
             "against the reference poses'. A median ratio of 1 is a reference that tracked the colour camera.", "",
             "| scene | sequence | pairs | angle ratio colour / reference, median (p25-p75) "
             "| angle between, median deg | reference angle, median deg |", "|---|---|---:|---:|---:|---:|"]
    for scene, rows in info["scenes"].items():
        for r in rows:
            between = r["angle_between_median_deg"]
            ref = r["reference_angle_median_deg"]
            lines.append(f"| {scene} | {r['sequence']} | {r['pairs']} | {r['ratio_median']:.3f} "
                         f"({r['ratio_p25']:.3f}-{r['ratio_p75']:.3f}) | "
                         f"{'-' if between is None else f'{between:.2f}'} | {'-' if ref is None else f'{ref:.1f}'} |")
    scan = info.get("calibration_scan")
    if scan:
        lines += ["", "## Is the colour calibration wrong instead?", "",
                  f"7-Scenes RedKitchen, {scan['pairs']} pairs {s['gap']} frames apart: frame a's SIFT keypoints "
                  "through its registered depth, PnP in frame b on the inliers found at the published calibration "
                  "(RANSAC 3 px, then LM). The variant the data fit best has the smallest reprojection error "
                  "(no pose used); the rotation ratio (PnP / reference) says which calibration would make the "
                  "reference agree.", "",
                  "| calibration variant | median reprojection error, px | rotation ratio PnP / reference, median |",
                  "|---|---:|---:|"]
        def label(name: str) -> str:
            if name.startswith("k="):
                k = float(name[2:])
                focal = f"colour {scan['colour_f'] * k:.0f} px, depth {scan['depth_f'] * k:.0f} px"
                return f"focal lengths x {k:g} ({focal})" + (", the published calibration" if k == 1 else "")
            return f"colour radial distortion k1 = {name[3:]}"
        def order(kv: tuple) -> tuple:
            return kv[0][:2] != "k=", float(kv[0].split("=")[1])
        for name, v in sorted(scan["variants"].items(), key=order):
            lines.append(f"| {label(name)} | {v['reprojection_median_px']:.3f} | {v['rotation_ratio_median']:.3f} |")
    lines += ["", f"Wall time {info['wall_seconds']:.0f} s."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    from benchmarks.common import run

    run(main)
