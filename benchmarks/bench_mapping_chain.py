"""The chain of issue 26: a map built from the Mapper's estimated poses localizes the shared 7-Scenes test queries
as well as the map built from the ground-truth (KinectFusion) poses.

    .venv/bin/python -m benchmarks.bench_mapping_chain               # every 2nd keyframe and query (~10 min)
    .venv/bin/python -m benchmarks.bench_mapping_chain --every 1 --query-every 1

The Mapper maps the training split (seq-01, 03, 04, 06 in one stream, their pose files unused: the jumps between
sequences are relocalized or become segments); its main segment's poses are aligned to the ground truth by evo's
SE(3) Umeyama alignment (no scale) over the frames both have, and the map of those frames is built with them
(MapConfig(every=N), the same settings as the ground-truth map). Both maps localize the test queries with the
default MapLocalizer (retrieval + PnP, refinement where PnP fails); median translation / rotation error and recall
at 5 cm / 5 deg against the test split's ground truth. Target: the estimated-pose map within 10 % of the other.
Writes benchmarks/results/mapping_chain.json and .md.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import REPO, command_line, default_root, git_commit, load_average, machine, run, write_results
from photoloc.poses import pose_error


def align(est: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """est (Nx4x4 c2w) moved into ref's frame by evo's SE(3) Umeyama alignment of the positions (no scale)."""
    from evo.core.trajectory import PoseTrajectory3D

    t = np.arange(len(est), dtype=np.float64)
    e = PoseTrajectory3D(poses_se3=list(est), timestamps=t)
    r = PoseTrajectory3D(poses_se3=list(ref), timestamps=t)
    R, tr, _ = e.align(r, correct_scale=False)
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, tr
    return M @ est


def localize(map_path: Path, queries) -> dict:
    from photoloc.maploc import LocalizerConfig, MapLocalizer

    loc = MapLocalizer(map_path, None, LocalizerConfig())
    loc.localize(queries.frame(0).image, queries.frame(0).K)  # warm-up
    gt = queries.poses()
    t_err, r_err = [], []
    for i in range(len(queries)):
        f = queries.frame(i)
        P = loc.localize(f.image, f.K).pose
        t, r = pose_error(P, gt[i])
        t_err.append(float(t))
        r_err.append(float(r))
    t_err, r_err = np.array(t_err), np.array(r_err)
    return {"queries": len(t_err), "median_t_m": round(float(np.median(t_err)), 4),
            "median_r_deg": round(float(np.median(r_err)), 3),
            "recall_5cm_5deg": round(float(np.mean((t_err < 0.05) & (r_err < 5))), 4)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", type=Path, default=default_root())
    p.add_argument("--scene", default="redkitchen")
    p.add_argument("--every", type=int, default=2, help="every N-th mapped frame is a keyframe of both maps")
    p.add_argument("--query-every", type=int, default=2, help="every N-th test query")
    args = p.parse_args(argv)
    from photoloc.data.cache import FrameStore
    from photoloc.data.camera import load_calibration
    from photoloc.data.frames import FrameSettings
    from photoloc.data.sevenscenes import list_frames
    from photoloc.maploc import MapConfig, build_map
    from photoloc.mapping import Mapper, MapperConfig
    from photoloc.mapping.output import PosedStore

    calibration = load_calibration(args.root / args.scene)
    settings = FrameSettings(640, 480, register_depth=True)
    train = FrameStore.from_records(list_frames(args.root, args.scene, "train"), calibration, settings,
                                    progress=False, split="train")
    queries = FrameStore.from_records(list_frames(args.root, args.scene, "test")[::args.query_every], calibration,
                                      settings, progress=False, split=f"test-every{args.query_every}")
    info = {"command": command_line("benchmarks.bench_mapping_chain", argv), "machine": machine(),
            "commit": git_commit(), "settings": vars(args) | {"root": str(args.root)}}
    t = time.perf_counter()
    result = Mapper(MapperConfig()).run(train)
    info["mapping"] = {"seconds": round(time.perf_counter() - t, 1), "load_after": load_average(),
                       "frames": len(train), "in_main_segment": int(result.tracked.sum()),
                       "segments": result.report["segments"], "loops": result.report["loops"],
                       "relocalizations": result.report["relocalizations"]}
    frames = result.frames_in_main()
    gt = train.poses()
    aligned = align(result.poses[frames], gt[frames])
    info["mapping"]["ate_rmse_m_main_segment"] = round(float(np.sqrt(np.mean(
        np.sum((aligned[:, :3, 3] - gt[frames][:, :3, 3]) ** 2, axis=1)))), 4)
    cfg = MapConfig(every=args.every)
    with tempfile.TemporaryDirectory() as tmp:
        build_map(PosedStore(train, frames, gt[frames]), Path(tmp) / "gt.map", cfg, progress=False)
        build_map(PosedStore(train, frames, aligned), Path(tmp) / "est.map", cfg, progress=False)
        info["ground_truth_map"] = localize(Path(tmp) / "gt.map", queries)
        info["estimated_map"] = localize(Path(tmp) / "est.map", queries)
    g, e = info["ground_truth_map"], info["estimated_map"]
    info["within_10_percent"] = {
        "median_t": e["median_t_m"] <= 1.1 * g["median_t_m"], "median_r": e["median_r_deg"] <= 1.1 * g["median_r_deg"],
        "recall": e["recall_5cm_5deg"] >= 0.9 * g["recall_5cm_5deg"]}
    md = ["# The chain: a map from estimated poses vs one from ground-truth poses (7-Scenes RedKitchen sample)", "",
          f"Command: `{info['command']}`  ", f"Machine: {info['machine']['cpu']}, load at start "
          f"{info['machine']['load_average_at_start']}; git {info['commit']}.", "",
          f"Mapper on the training split ({len(train)} frames, one stream): {info['mapping']['in_main_segment']} "
          f"in the main segment, {len(info['mapping']['segments'])} segments, loops {info['mapping']['loops']}, "
          f"ATE after SE(3) alignment {info['mapping']['ate_rmse_m_main_segment']} m, "
          f"{info['mapping']['seconds']} s. Both maps: the main segment's frames, every {args.every}-th a keyframe; "
          f"{e['queries']} test queries (every {args.query_every}-th).", "",
          "| map | median t (m) | median r (deg) | recall 5 cm / 5 deg |", "|---|---|---|---|",
          f"| ground-truth poses | {g['median_t_m']} | {g['median_r_deg']} | {g['recall_5cm_5deg']:.1%} |",
          f"| estimated poses (aligned) | {e['median_t_m']} | {e['median_r_deg']} | {e['recall_5cm_5deg']:.1%} |",
          "", f"Within 10 %: {info['within_10_percent']}", ""]
    write_results(REPO / "benchmarks" / "results", "mapping_chain", info, "\n".join(md))
    return 0


if __name__ == "__main__":
    run(main)
