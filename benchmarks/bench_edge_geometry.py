"""Would depth alignment make the Mapper's keyframe edges better? (issue 26: 7-Scenes seq-02 / seq-05, where
Open3D's RGB-D odometry agrees better with KinectFusion than the Mapper does.)

Each recording is mapped (photoloc.mapping.Mapper, defaults, its poses hidden); for every keyframe edge (a, b) of
the final graph, the relative pose T_ab (b's camera in a's frame) is compared with the reference's:
  - the Mapper's optimised poses (bundle adjustment: colour reprojection with the depth as a prior; the default);
  - the edge's own PnP (SIFT / flow through a's depth, before any optimisation);
  - Open3D 0.20 point-to-plane ICP of b's depth onto a's, started from the edge's PnP (what KinectFusion tracks
    with: depth alone);
  - Open3D's coloured ICP (Park et al. 2017: geometry and colour), started from the same.
References: TUM's motion capture (independent), KinectFusion's poses on 7-Scenes (depth ICP on the depth camera),
the synthetic room's exact poses (Kinect-like depth noise). An alignment that agrees better with KinectFusion but
worse with motion capture and exact poses follows the reference's depth, not the camera.

    .venv/bin/python -m benchmarks.bench_edge_geometry                     # all (~15 min on 2 cores)
    .venv/bin/python -m benchmarks.bench_edge_geometry --only tum,synthetic

Point clouds: every second pixel with depth in (0.2, 4) m, a 1 cm voxel grid, normals from 5 cm neighbourhoods;
correspondences within 3 cm, 30 iterations. Writes benchmarks/results/edge_geometry.json and .md. Needs open3d
(`pip install -e .[bench]`).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks.common import (
    REPO,
    default_root,
    default_tum,
    mapping_sevenscenes,
    mapping_synthetic,
    mapping_tum,
    record,
    write_results,
)
from photoloc.mapping import Mapper, MapperConfig
from photoloc.poses import pose_error

ROWS = ("Mapper, optimised poses (default)", "edge's own PnP", "Open3D point-to-plane ICP (depth)",
        "Open3D coloured ICP (depth + colour)")


def _cloud(o3d, image: np.ndarray, depth: np.ndarray, K: np.ndarray):
    """Every second pixel with depth in (0.2, 4) m, lifted into the camera frame (m), coloured, on a 1 cm grid,
    with normals."""
    v, u = np.mgrid[0:depth.shape[0]:2, 0:depth.shape[1]:2]
    z = depth[v, u]
    ok = (z > 0.2) & (z < 4.0)
    xyz = np.stack([(u[ok] - K[0, 2]) * z[ok] / K[0, 0], (v[ok] - K[1, 2]) * z[ok] / K[1, 1], z[ok]], 1)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
    pc.colors = o3d.utility.Vector3dVector(image[v, u][ok].astype(np.float64) / 255.0)
    pc = pc.voxel_down_sample(0.01)
    pc.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05, max_nn=30))
    return pc


def recording_row(data: dict, reference: str) -> dict:
    import open3d as o3d

    reg = o3d.pipelines.registration
    t0 = time.perf_counter()
    mapper = Mapper(MapperConfig())
    result = mapper.run(data["frames"], times=data["times"])
    mapped = time.perf_counter() - t0
    kf, gt = mapper.keyframes, data["gt"]
    poses = {k: result.poses[kf[k].frame] for k in kf if result.tracked[kf[k].frame]}
    clouds: dict[int, object] = {}

    def cloud(k: int):
        if k not in clouds:
            clouds[k] = _cloud(o3d, data["frames"][kf[k].frame][0], kf[k].depth, kf[k].K)  # its colour: the input
        return clouds[k]

    criteria = reg.ICPConvergenceCriteria(max_iteration=30)
    errors: dict[str, list] = {name: [] for name in ROWS}
    failed = dict.fromkeys(ROWS, 0)
    t0 = time.perf_counter()
    for e in mapper.edges:
        if e.a not in poses or e.b not in poses:
            continue
        ref = np.linalg.inv(gt[kf[e.a].frame]) @ gt[kf[e.b].frame]
        aligned_T = []
        for name, register, estimation in (
                (ROWS[2], reg.registration_icp, reg.TransformationEstimationPointToPlane()),
                (ROWS[3], reg.registration_colored_icp, reg.TransformationEstimationForColoredICP())):
            try:
                aligned_T.append(register(cloud(e.b), cloud(e.a), 0.03, e.T_ab, estimation, criteria).transformation)
            except RuntimeError:  # Open3D: no correspondence within 3 cm: the alignment keeps its start
                aligned_T.append(e.T_ab)
                failed[name] += 1
        for name, T in zip(ROWS, (np.linalg.inv(poses[e.a]) @ poses[e.b], e.T_ab, *aligned_T)):
            errors[name].append([float(x) for x in pose_error(np.asarray(T), ref)])
    aligned = time.perf_counter() - t0
    rows = {}
    for name, errs in errors.items():
        a = np.asarray(errs, float).reshape(-1, 2)
        rows[name] = {"edges": len(a), "failed": failed[name], "median_m": float(np.median(a[:, 0])),
                      "median_deg": float(np.median(a[:, 1])), "mean_m": float(a[:, 0].mean()),
                      "mean_deg": float(a[:, 1].mean())}
    print(data["name"], {k: round(v["median_m"] * 1000, 1) for k, v in rows.items()}, flush=True)
    return {"name": data["name"], "reference": reference, "rows": rows, "mapping_seconds": round(mapped, 1),
            "alignment_seconds": round(aligned, 1)}


def markdown(info: dict) -> str:
    lines = ["# Keyframe edges against the reference: the Mapper's colour-and-depth poses vs depth alignment", "",
             "Every keyframe edge (a, b) of the Mapper's final graph: the error of its relative pose against the "
             "reference's, median translation mm / rotation deg (mean in brackets). ICP rows start from the edge's "
             "own PnP.", "",
             "| recording | reference | edges | " + " | ".join(ROWS) + " |",
             "|---|---|---:|" + "---:|" * len(ROWS)]
    for rec in info["recordings"]:
        cells = [f"{r['median_m'] * 1000:.1f} mm / {r['median_deg']:.2f}° ({r['mean_m'] * 1000:.1f} / "
                 f"{r['mean_deg']:.2f})" for r in rec["rows"].values()]
        lines.append(f"| {rec['name']} | {rec['reference']} | {rec['rows'][ROWS[0]]['edges']} | "
                     + " | ".join(cells) + " |")
    lines += ["", f"Wall time {info['wall_seconds']:.0f} s."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", default="tum,synthetic,7scenes")
    p.add_argument("--tum", type=Path, default=default_tum())
    p.add_argument("--sevenscenes", type=Path, default=default_root())
    p.add_argument("--synthetic-frames", type=int, default=120)
    p.add_argument("--cache", type=Path, default=Path("/tmp/photoloc-bench-mapping-cache"))
    p.add_argument("--stem", default="edge_geometry")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = p.parse_args(argv)
    only = set(args.only.split(","))
    started = time.perf_counter()
    info = {**record(__spec__.name, argv), "recordings": []}
    datasets = []
    if "tum" in only and args.tum.is_dir():
        datasets += [(mapping_tum(args.tum, args.cache, c), "motion capture (independent)") for c in ("fr1", "ros")]
    if "synthetic" in only:
        datasets.append((mapping_synthetic(args.synthetic_frames, (640, 480)), "exact (rendered)"))
    if "7scenes" in only and args.sevenscenes.is_dir():
        datasets += [(d, "KinectFusion (depth ICP)") for d in mapping_sevenscenes(args.sevenscenes, args.cache)]
    for data, reference in datasets:
        info["recordings"].append(recording_row(data, reference))
        info["wall_seconds"] = time.perf_counter() - started
        write_results(args.out, args.stem, info, markdown(info))
    return 0


if __name__ == "__main__":
    from benchmarks.common import run

    run(main)
