"""The map localizer (issue 9): every stage as one row, side by side in one run, on the real sample or a
synthetic room with exact ground truth.

    .venv/bin/python -m benchmarks.bench_maploc              # real sample: map = train, queries = test
    .venv/bin/python -m benchmarks.bench_maploc --checkpoint RUN/checkpoints/final.pt   # + the regressor rows
    .venv/bin/python -m benchmarks.bench_maploc --synth kinect   # synthetic room, Kinect depth + lighting change
    .venv/bin/python -m benchmarks.bench_maploc --tune       # map = train minus its last sequence, queries = it
    .venv/bin/python -m benchmarks.bench_maploc --quick      # every 10th query (checks the script)

Rows: regressor only; retrieval top-1 pose; retrieval + PnP; regressor -> photometric refinement (no features);
retrieval + PnP + photometric refinement of every pose; the default (retrieval + PnP, refinement from the prior
where PnP fails); and the plain classical pipeline of the issue (retrieval
top-3 + SIFT ratio 0.8 + OpenCV EPnP RANSAC 4 px + LM) on the same map. Each row: median m / deg, recall at
2 cm / 2 deg, 5 / 5, 10 / 10, 25 / 10, per-stage latency. The "ground-truth floor" row starts the photometric
refinement at each query's ground truth: how far the photometric optimum against the map lies from it.
--tune evaluates on a held-out *training* sequence: settings are chosen there, never on the test split.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import (
    REPO,
    SYNTH,
    command_line,
    machine,
    reusable_map,
    stores,
    summary,
    use_synth,
    write_results,
)
from photoloc.data.cache import FrameStore
from photoloc.evaluate import Predictions
from photoloc.maploc import LocalizerConfig, MapConfig, MapLocalizer, build_map
from photoloc.maploc.evaluate import localize_store, stage_summary
from photoloc.maploc.features import FeatureConfig, extract, match
from photoloc.poses import pose_error


def classical(localizer: MapLocalizer, store: FrameStore) -> tuple[Predictions, list[float]]:
    """The issue's plain pipeline on the same map: retrieval top-3 + SIFT ratio 0.8 + OpenCV EPnP RANSAC
    (4 px) + Levenberg-Marquardt on the inliers."""
    import cv2

    the_map, feats_cfg = localizer.map, FeatureConfig(ratio=0.8)
    database, map_poses = np.asarray(the_map.arrays["global"]), the_map.poses()
    poses, ms = [], []
    for i in range(len(store)):
        frame = store.frame(i)
        start = time.perf_counter()
        query = localizer.describe(frame.image[None])[0]
        candidates = np.argsort(-(database @ query), kind="stable")[:3]
        feats = extract(frame.image, feats_cfg)
        p2, p3 = [], []
        for k in candidates:
            _, desc, xyz = the_map.keypoints(int(k))
            iq, idb = match(feats.descriptors, desc, 0.8)
            p2.append(feats.keypoints[iq])
            p3.append(xyz[idb])
        p2, p3 = np.concatenate(p2).astype(np.float64), np.concatenate(p3).astype(np.float64)
        pose = map_poses[int(candidates[0])]
        if len(p2) >= 6:
            ok, rvec, tvec, inl = cv2.solvePnPRansac(p3, p2, frame.K, None, flags=cv2.SOLVEPNP_EPNP,
                                                     reprojectionError=4.0, iterationsCount=1000)
            if ok and inl is not None and len(inl) >= 6:
                rvec, tvec = cv2.solvePnPRefineLM(p3[inl[:, 0]], p2[inl[:, 0]], frame.K, None, rvec, tvec)
                R = cv2.Rodrigues(rvec)[0]
                pose = np.eye(4)
                pose[:3, :3], pose[:3, 3] = R.T, (-R.T @ tvec).ravel()
        ms.append(1000 * (time.perf_counter() - start))
        poses.append(pose)
    return _predictions(np.stack(poses), store), ms


def _predictions(poses: np.ndarray, store: FrameStore) -> Predictions:
    gt = store.poses()
    return Predictions.from_poses(poses, gt, [r.sequence for r in store.records], [r.frame for r in store.records])


def floor(localizer: MapLocalizer, store: FrameStore, keyframes: int = 3) -> dict:
    """Refinement started at each query's ground truth against its nearest keyframes: the distance of the
    photometric optimum from the ground truth (the floor below which errors are not accuracy)."""
    t, r = [], []
    for i in range(len(store)):
        frame = store.frame(i)
        best = localizer.nearest_keyframes(frame.pose, keyframes)
        result = localizer.refine(frame.image, frame.K, frame.pose, best)
        dt, dr = pose_error(result.c2w, frame.pose)
        t.append(float(dt))
        r.append(float(dr))
    t, r = np.array(t), np.array(r)
    return {"median_translation_m": float(np.median(t)), "median_rotation_deg": float(np.median(r)),
            "quartiles_translation_m": np.percentile(t, [25, 75]).tolist(),
            "quartiles_rotation_deg": np.percentile(r, [25, 75]).tolist()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=None, help="dataset root (default: the real sample)")
    p.add_argument("--scene", default="redkitchen")
    p.add_argument("--synth", choices=sorted(SYNTH), help="render this synthetic room (into --synth-dir) and use it")
    p.add_argument("--synth-dir", type=Path, default=REPO / "runs" / "bench_maploc")
    p.add_argument("--checkpoint", type=Path, help="a trained regressor: adds the prior rows")
    p.add_argument("--tune", action="store_true", help="queries from the last training sequence (never the test split)")
    p.add_argument("--every", type=int, default=1, help="every n-th query")
    p.add_argument("--threads", type=int, default=1, help="torch / OpenCV threads (default 1)")
    p.add_argument("--rows", default="all", help="comma-separated row keys to run (default: all)")
    p.add_argument("--quick", action="store_true", help="every 10th query")
    p.add_argument("--map", type=Path, 
                   help="map folder (default: SYNTH_DIR/SCENE.map); reused when it holds these frames")
    p.add_argument("--rebuild", action="store_true", help="build the map even when a matching one exists")
    p.add_argument("--stem", help="result file name (default: maploc[_SYNTH][_tune][_quick])")
    p.add_argument("--descriptor-size", type=int, nargs=2, metavar=("W", "H"),
                   default=list(MapConfig().descriptor_size),
                   help="global descriptor input size of a map built here (default: MapConfig's)")
    p.add_argument("--feature-width", type=int, default=FeatureConfig().width,
                   help="SIFT detection width (px) of a map built here, and of its queries (default: FeatureConfig's)")
    p.add_argument("--max-keypoints", type=int, default=FeatureConfig().max_keypoints,
                   help="SIFT keypoints per frame of a map built here, and of its queries (default: FeatureConfig's)")
    p.add_argument("--jpeg-quality", type=int, default=MapConfig().jpeg_quality,
                   help="JPEG quality of the keyframe images of a map built here (default: MapConfig's)")
    p.add_argument("--jpeg-chroma", choices=("420", "444"), default=MapConfig().jpeg_chroma,
                   help="JPEG chroma sampling of the keyframe images of a map built here (default: MapConfig's)")
    p.add_argument("--max-overlap", type=float, default=MapConfig().max_overlap,
                   help="drop map frames seen by the last keyframe kept by this fraction or more (default: keep all)")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = p.parse_args(argv)
    import cv2

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    if args.quick:
        args.every = 10
    use_synth(args)
    info = {"machine": machine(), "command": command_line("benchmarks.bench_maploc", argv),
            "settings": {"root": str(args.root), "scene": args.scene, "tune": args.tune, "every": args.every,
                         "checkpoint": str(args.checkpoint) if args.checkpoint else None, "threads": args.threads,
                         "map_features": {"width": args.feature_width, "max_keypoints": args.max_keypoints}},
            "rows": {}}
    wall = time.perf_counter()
    map_store, queries, what = stores(args)
    info["what"] = what
    info["frames"] = {"map": len(map_store), "queries": len(queries)}
    map_dir = args.map or args.synth_dir / f"{args.scene}{'-tune' if args.tune else ''}.map"
    features = dataclasses.replace(FeatureConfig(), width=args.feature_width, max_keypoints=args.max_keypoints)
    the_map = (reusable_map(map_dir, map_store, tuple(args.descriptor_size), features, args.jpeg_quality,
                            args.max_overlap, args.jpeg_chroma) if not args.rebuild else None)
    reused = the_map is not None
    if the_map is None:
        the_map = build_map(map_store, map_dir, MapConfig(descriptor_size=tuple(args.descriptor_size),
                                                          features=features, jpeg_quality=args.jpeg_quality,
                                                          jpeg_chroma=args.jpeg_chroma,
                                                          max_overlap=args.max_overlap), progress=False)
    info["map"] = {"build_seconds": the_map.manifest["build_seconds"], "reused": reused, "path": str(map_dir),
                   "jpeg_quality": the_map.manifest["encoding"]["jpeg_quality"],
                   "jpeg_chroma": the_map.manifest["encoding"].get("jpeg_chroma", "420"),
                   "max_overlap": the_map.manifest["settings"].get("max_overlap", 1.0),
                   "keyframes": len(the_map),
                   "points": int(len(the_map.arrays["kp_xyz"])), "bytes": the_map.nbytes(),
                   "disk_bytes": sum(f.stat().st_size for f in map_dir.iterdir())}
    ckpt = args.checkpoint
    map_features = FeatureConfig(**the_map.manifest["settings"]["features"])
    rows = {  # key -> (label, LocalizerConfig, needs a checkpoint)
        "regressor": ("regressor only", LocalizerConfig(retrieval_k=0, prior_k=0, pnp=False, refine="off"), True),
        "retrieval": ("retrieval top-1 pose", LocalizerConfig(retrieval_k=1, prior_k=0, pnp=False, refine="off"),
                      False),
        "pnp": ("retrieval + PnP", LocalizerConfig(refine="off"), False),
        "regressor_refine": ("regressor -> photometric refinement (no features)",
                             LocalizerConfig(retrieval_k=0, prior_k=0, pnp=False, refine="always"), True),
        "pnp_refine": ("retrieval + PnP + photometric refinement", LocalizerConfig(refine="always"), False),
        "default": ("default: retrieval + PnP, refinement where PnP fails", LocalizerConfig(), False),
        **{f"w{w}{'_k' + str(k) if k else ''}{'_r' + str(r) if r else ''}": (
            f"default, query SIFT at {f'{w} px wide' if w else 'full size'}{f', {k} keypoints' if k else ''}"
            f"{f', top-{r} retrieval' if r else ''}",
            LocalizerConfig(features=dataclasses.replace(map_features, width=w, max_keypoints=k or
                                                         map_features.max_keypoints),
                            retrieval_k=r or LocalizerConfig().retrieval_k), False)
           for w in (0, 480, 320) for k in (0, 1000, 1500) for r in (0, 3) if w or k or r},
        "sequential": ("default, features after retrieval (no second thread)", LocalizerConfig(overlap=False), False),
        "reference": ("the previous default: eager descriptor, features after retrieval, the map's 2000 keypoints",
                      LocalizerConfig(overlap=False, descriptor_engine="eager", query_keypoints=0), False),
    }
    wanted = set(rows) | {"classical", "floor"} if args.rows == "all" else set(args.rows.split(","))
    unknown = wanted - set(rows) - {"classical", "floor"}
    if unknown:
        p.error(f"--rows: unknown {sorted(unknown)}; choose from {sorted(rows) + ['classical', 'floor']}")
    for key, (label, cfg, needs) in rows.items():
        if key not in wanted:
            continue
        if needs and ckpt is None:
            info["rows"][key] = {"label": label, "skipped": "needs --checkpoint"}
            continue
        localizer = MapLocalizer(the_map, ckpt if (needs or key == "default") else None, cfg)
        localizer.localize(queries.frame(0).image, queries.frame(0).K)  # warm-up (engine choice, first calls)
        pred, results = localize_store(localizer, queries, progress=False)
        info["rows"][key] = {"label": label, **summary(pred), **stage_summary(results)}
        print(f"{label}: {pred.errors()[0].mean():.4f} m mean", flush=True)
    if "classical" in wanted:
        localizer = MapLocalizer(the_map, None, LocalizerConfig(refine="off"))
        pred, ms = classical(localizer, queries)
        info["rows"]["classical"] = {"label": "classical: retrieval top-3 + SIFT + OpenCV EPnP RANSAC 4 px + LM",
                                     **summary(pred), "latency_ms": {"total": {"median_ms": float(np.median(ms)),
                                                                               "p90_ms": float(np.percentile(ms, 90))}}}
    if "floor" in wanted:
        info["floor"] = floor(MapLocalizer(the_map, None, LocalizerConfig(refine="always")), queries)
    info["wall_seconds"] = time.perf_counter() - wall
    stem = args.stem or ("maploc" + (f"_{args.synth}" if args.synth else "") + ("_tune" if args.tune else "")
                         + ("_quick" if args.quick else ""))
    write_results(args.out, stem, info, markdown(info))
    return 0


def markdown(info: dict) -> str:
    keys = ["2cm_2deg", "5cm_5deg", "10cm_10deg", "25cm_10deg"]
    m = info["map"]
    lines = [f"# Map localizer: {info['settings']['scene']} ({info['what']})", "",
             f"Map: {m['keyframes']} keyframes, {m['points']} 3D points, {m['disk_bytes'] / 1e6:.0f} MB on disk "
             f"({m['bytes'] / 1e6:.0f} MB of arrays, memory-mapped), built in {m['build_seconds']:.1f} s. "
             f"Queries: {info['frames']['queries']}.", "",
             "| row | median m | median deg | " + " | ".join(k.replace("_", " / ") for k in keys)
             + " | ms / query (median) | stages |", "|---|---:|---:|" + "---:|" * len(keys) + "---:|---|"]
    for row in info["rows"].values():
        if "skipped" in row:
            lines.append(f"| {row['label']} | - | - | " + " | ".join("-" for _ in keys) + f" | - | {row['skipped']} |")
            continue
        rec = " | ".join(f"{100 * row['recall'][k]:.1f}%" for k in keys)
        stages = ", ".join(f"{k} {v}" for k, v in row.get("stages", {}).items() if v)
        lines.append(f"| {row['label']} | {row['median_translation_m']:.4f} | {row['median_rotation_deg']:.3f} | "
                     f"{rec} | "
                     f"{row['latency_ms']['total']['median_ms']:.0f} | {stages} |")
    if "floor" in info:
        f = info["floor"]
        lines += ["", f"Ground-truth floor (refinement started at the ground truth): the photometric optimum lies a "
                      f"median {f['median_translation_m']:.4f} m / {f['median_rotation_deg']:.3f} deg from it "
                      "(quartiles "
                      f"{f['quartiles_translation_m'][0]:.4f}-{f['quartiles_translation_m'][1]:.4f} m, "
                      f"{f['quartiles_rotation_deg'][0]:.3f}-{f['quartiles_rotation_deg'][1]:.3f} deg)."]
    lat = next((r["latency_ms"] for r in info["rows"].values() if r.get("label", "").startswith("default")
                and "latency_ms" in r), None)
    if lat:
        lines += ["", "Default row, per-stage latency (median / p90 ms): "
                  + ", ".join(f"{k} {v['median_ms']:.1f} / {v['p90_ms']:.1f}" for k, v in lat.items())]
    mc = info["machine"]
    load = ", ".join(f"{x:.2f}" for x in mc["load_average_at_start"])
    lines += ["", f"Machine: {mc['cpu']}, {mc['cores']} cores, {info['settings']['threads']} thread(s), load average "
              f"at start {load}. Wall time {info['wall_seconds']:.0f} s.",
              "", f"Command: `{info['command']}`", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
