"""Do the reference poses agree with the colour camera? (issue 26: the RedKitchen chain's miss.)

For frame pairs `--gap` frames apart, the relative rotation seen by the colour images alone (SIFT matches,
OpenCV's five-point essential matrix in RANSAC, recoverPose: no depth, no map, no photoloc pose) against the
relative rotation of the reference poses: the ratio of their angles and the angle between them. A reference that
tracked the colour camera gives a median ratio of 1 (the synthetic room, exact poses: the method's own spread);
7-Scenes' reference is KinectFusion on the *depth* camera, its poses moved into the colour camera by the published
extrinsics.

    .venv/bin/python -m benchmarks.bench_reference_consistency            # 7-Scenes sample + the synthetic room
    .venv/bin/python -m benchmarks.bench_reference_consistency --gap 25 --min-deg 5

Each row: pairs used, median ratio (colour / reference) of the rotation angles with its quartiles, median angle
between the two rotations, median reference angle. Pairs whose reference rotation is below --min-deg or with fewer
than 50 essential-matrix inliers are left out (the rotation of a nearly pure translation is ill-conditioned).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from benchmarks.common import REPO, SYNTH, default_root, record, synth_room, write_results
from photoloc.data.cache import FrameStore
from photoloc.data.camera import load_calibration
from photoloc.data.frames import FrameSettings
from photoloc.data.sevenscenes import list_frames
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=None, help="7-Scenes-layout root (default: the real sample)")
    p.add_argument("--synth-dir", type=Path, default=REPO / "runs" / "bench_maploc")
    p.add_argument("--gap", type=int, default=25, help="frames between the two of a pair")
    p.add_argument("--synth-gap", type=int, default=8,
                   help="the synthetic room's gap (its camera turns ~3x faster: comparable reference angles)")
    p.add_argument("--min-deg", type=float, default=5.0, help="pairs with less reference rotation are left out")
    p.add_argument("--step", type=int, default=3, help="a pair starts every STEP frames")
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
    lines += ["", f"Wall time {info['wall_seconds']:.0f} s."]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    from benchmarks.common import run

    run(main)
