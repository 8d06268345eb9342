"""Mapping without poses (issue 26, photoloc.mapping): absolute trajectory error of the Mapper's poses against
ground truth it never sees, beside Open3D's RGB-D odometry and the published rows on TUM fr1/rpy.

    .venv/bin/python -m benchmarks.bench_mapping                    # everything (~40 min on the loaded 2-core box)
    .venv/bin/python -m benchmarks.bench_mapping --quick            # the synthetic room only, fewer frames
    .venv/bin/python -m benchmarks.bench_mapping --no-open3d        # without the library baseline
    .venv/bin/python -m benchmarks.bench_mapping --only 7scenes     # one kind of recording (mapping_7scenes.*)
    .venv/bin/python -m benchmarks.bench_mapping --only 7scenes-stream --no-open3d   # 850 frames in one stream
    .venv/bin/python -m benchmarks.bench_mapping --merge results/mapping_7scenes.json ...   # runs side by side
    .venv/bin/python -m benchmarks.bench_mapping --only synthetic --synthetic-seeds 1,2,3,4,5,6,7,8,9,10 --no-open3d \
        --stem mapping_synthetic_seeds                              # ten rooms and loops, not one (~10 min)

Recordings (every frame at 640x480; the poses of the readers are hidden from the mapper and compared only at the
end): the shared TUM fr1/rpy sample (120 frames, mocap ground truth, the ROS default calibration the benchmark
recommends for its registered frames: not chosen by ATE), each sequence of the shared 7-Scenes sample
(RedKitchen, depth registered, against KinectFusion's poses), and a synthetic room (photoloc.data.synth, exact
ground truth, Kinect-like depth noise, the lighting changing half way, a loop that returns to its start).
ATE: evo's APE translation RMSE after SE(3) Umeyama alignment (photoloc.evaluate.trajectory_metrics,
align=True) over every frame with a pose (frames without one are counted).
Rows per recording: the Mapper's steps (front end alone; + photometric L_P + L_S edges; + loops with the pose
graph; + bundle adjustment (a global shutter); + the rolling shutter's readout estimated by the BA's residual = the
default), Open3D 0.20 RGB-D odometry (hybrid term) frame to frame, and Open3D
with its pose graph (odometry edges + keyframe pairs every 10 frames as uncertain loop edges, its global
optimisation), with --orbslam3 ORB-SLAM3's RGB-D mode on the same frames (benchmarks/orbslam3_baseline.py: paced
at the camera's rate, its own vocabulary, the median of several runs), and for fr1/rpy the published ATE RMSE of
Kerl et al. 2013 (Table III, on the whole sequence).
Frames per second: frames / wall time of the whole mapping (front end to every frame's pose, the global descriptor
network warmed first), on this machine under the load recorded beside it.
Tuned on: the synthetic rooms of tests/test_mapping.py and this script's synthetic room only (the defaults of
MapperConfig); nothing on the TUM or 7-Scenes answers.
Writes benchmarks/results/mapping.json and .md (mapping_quick.* with --quick).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from benchmarks.common import (
    REPO,
    command_line,
    default_root,
    default_tum,
    git_commit,
    load_average,
    machine,
    mapping_kinect_room,
    mapping_sevenscenes,
    mapping_synthetic,
    mapping_tum,
    run,
    write_results,
)
from photoloc.evaluate import trajectory_metrics
from photoloc.mapping import Mapper, MapperConfig

PUBLISHED_FR1_RPY = {"DVO-SLAM": 0.020, "RGB-D SLAM": 0.026, "MRSMap": 0.027, "KinectFusion": 0.133}
STEPS = {  # row -> MapperConfig overrides (cumulative steps)
    "front end": dict(photometric=False, loops=False, pose_graph=False, bundle_adjustment=False),
    "+ photometric": dict(photometric=True, loops=False, pose_graph=False, bundle_adjustment=False),
    "+ loops, pose graph": dict(loops=True, pose_graph=True, bundle_adjustment=False),
    "+ bundle adjustment": dict(readout_s=0.0),
    "+ rolling shutter (default)": dict(),
}


def ate(times, poses, ok, data) -> dict:
    m = trajectory_metrics(times[ok], poses[ok], data["times"], data["gt"], align=True)  # rotations onto SO(3) there
    return {"ate_rmse_m": round(m["ape_translation_m"]["rmse"], 4), "ate_median_m": round(m["ape_translation_m"]
                                                                                            ["median"], 4),
            "rpe_rmse_m": round(m["rpe_translation_m"]["rmse"], 4) if m["rpe_translation_m"] else None,
            "frames_with_pose": int(ok.sum()), "frames": len(ok)}


def run_mapper(data: dict, overrides: dict, descriptor) -> dict:
    cfg = MapperConfig(**overrides)
    load = load_average()
    t = time.perf_counter()
    result = Mapper(cfg, descriptor=descriptor).run(data["frames"], times=data["times"])
    wall = time.perf_counter() - t
    r = result.report
    row = ate(data["times"], result.poses, result.tracked, data)
    row.update(seconds=round(wall, 2), frames_per_s=round(len(data["frames"]) / wall, 2), load_before=load,
               keyframes=r["keyframes"], edges=r["edges"], loops=r["loops"], relocalizations=r["relocalizations"],
               direct_frames=r["direct"]["frames"],
               rejected_by_pose_graph=r.get("edges_rejected_by_pose_graph") or {},
               unjoined_segments=len(r["unjoined_segments"]), stage_seconds=r["seconds"],
               tracking_pnp_px=r["residuals"]["tracking_pnp_px_median"],
               edge_depth_relative=r["residuals"]["edge_depth_relative_median"],
               bundle_adjustment=r["residuals"]["bundle_adjustment"], photometric=r["photometric"],
               rolling_shutter=r["rolling_shutter"], intrinsics=r["intrinsics"])
    return row


def open3d_odometry(data: dict, every: int = 10) -> tuple[dict, dict]:
    """Open3D 0.20 RGB-D odometry (hybrid term) frame to frame, then with its pose graph: keyframe pairs every
    `every` frames (started from the odometry's estimate) as uncertain edges and Open3D's global optimisation (its
    reconstruction system's fragment recipe) -> (frame-to-frame row, pose-graph row; its seconds include the
    odometry's)."""
    import open3d as o3d

    frames = data["frames"]
    H, W = frames[0][1].shape
    K = frames[0][2]
    intr = o3d.camera.PinholeCameraIntrinsic(W, H, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    odo = o3d.pipelines.odometry
    option = odo.OdometryOption(depth_diff_max=0.07, depth_min=0.1, depth_max=4.0)
    jac = odo.RGBDOdometryJacobianFromHybridTerm()
    load = load_average()
    t0 = time.perf_counter()

    def rgbd(i):
        rgb, depth, _ = frames[i]
        return o3d.geometry.RGBDImage.create_from_color_and_depth(
            o3d.geometry.Image(np.ascontiguousarray(rgb)), o3d.geometry.Image(np.ascontiguousarray(depth)),
            depth_scale=1.0, depth_trunc=4.0, convert_rgb_to_intensity=True)

    images = [rgbd(i) for i in range(len(frames))]
    poses = [np.eye(4)]
    ok = np.ones(len(frames), bool)
    graph = o3d.pipelines.registration.PoseGraph()
    graph.nodes.append(o3d.pipelines.registration.PoseGraphNode(np.eye(4)))
    for i in range(1, len(frames)):
        success, T, info = odo.compute_rgbd_odometry(images[i - 1], images[i], intr, np.eye(4), jac, option)
        if not success:  # Open3D gives up: keep the last pose (what a frame-to-frame user gets)
            T, info = np.eye(4), np.eye(6)
        poses.append(poses[-1] @ np.linalg.inv(T))
        graph.nodes.append(o3d.pipelines.registration.PoseGraphNode(poses[-1]))
        graph.edges.append(o3d.pipelines.registration.PoseGraphEdge(i - 1, i, T, info, uncertain=False))
    wall = time.perf_counter() - t0
    first = ate(data["times"], np.asarray(poses), ok, data)
    first.update(seconds=round(wall, 2), frames_per_s=round(len(frames) / wall, 2), load_before=load,
                 edges=len(graph.edges))
    if every:
        keys = list(range(0, len(frames), every))
        for a in keys:
            for b in keys:
                if b - a < 2 * every:
                    continue
                init = np.linalg.inv(poses[b]) @ poses[a]
                success, T, info = odo.compute_rgbd_odometry(images[a], images[b], intr, init, jac, option)
                if success:
                    graph.edges.append(o3d.pipelines.registration.PoseGraphEdge(a, b, T, info, uncertain=True))
        reg = o3d.pipelines.registration
        reg.global_optimization(graph, reg.GlobalOptimizationLevenbergMarquardt(),
                                reg.GlobalOptimizationConvergenceCriteria(),
                                reg.GlobalOptimizationOption(max_correspondence_distance=0.07,
                                                             edge_prune_threshold=0.25, reference_node=0))
        poses = [np.asarray(n.pose) for n in graph.nodes]
    wall = time.perf_counter() - t0
    row = ate(data["times"], np.asarray(poses), ok, data)
    row.update(seconds=round(wall, 2), frames_per_s=round(len(frames) / wall, 2), load_before=load,
               edges=len(graph.edges))
    return first, row


def orbslam3_row(data: dict, vocabulary: Path, runs: int) -> dict:
    """ORB-SLAM3 RGB-D (benchmarks.orbslam3_baseline) on the same frames, `runs` times (its threads make each run
    differ): the run of median ATE RMSE as the row, every run's ATE in "runs_ate_rmse_m"."""
    from benchmarks.orbslam3_baseline import run_orbslam3

    done = []
    for _ in range(runs):
        load = load_average()
        poses, info = run_orbslam3(data["frames"], data["times"], vocabulary)
        ok = np.isfinite(poses[:, 0, 0])
        row = ate(data["times"], poses, ok, data) if ok.sum() >= 3 else {
            "ate_rmse_m": float("nan"), "ate_median_m": float("nan"), "frames_with_pose": int(ok.sum()),
            "frames": len(ok)}
        done.append({**row, **info, "load_before": load})
    ordered = sorted(done, key=lambda r: (np.nan_to_num(r["ate_rmse_m"], nan=np.inf), -r["frames_with_pose"]))
    row = dict(ordered[(len(ordered) - 1) // 2])
    row["runs_ate_rmse_m"] = [r["ate_rmse_m"] for r in done]
    row["frames_per_s"] = "paced at 30"
    row["note"] = (f"median of {runs} runs ({', '.join(f'{r:.4f}' for r in row['runs_ate_rmse_m'])}); tracking "
                   f"{row['tracking_ms_per_frame']} ms/frame; its own vocabulary (weaker place recognition)")
    return row


def markdown(results: dict) -> str:
    m = results["machine"]
    lines = ["# Mapping without poses (photoloc.mapping, issue 26)", "",
             f"Command: `{results['command']}`  ", f"Machine: {m['cpu']}, {m['cores']} cores; load average at start "
             f"{m['load_average_at_start']} (other sessions share the machine: seconds and frames/s are under that "
             f"load, each row's load before it is in the JSON); git {results['commit']}.", "",
             "ATE: evo APE translation RMSE after SE(3) alignment, every frame with a pose, against ground truth the "
             "mapper never saw. Tuned on synthetic rooms only (MapperConfig defaults).", ""]
    for rec in results["recordings"]:
        lines += [f"## {rec['name']}", "", "| method | ATE RMSE (m) | ATE median (m) | frames with pose | keyframes | "
                  "loops accepted | frames/s | notes |", "|---|---|---|---|---|---|---|---|"]
        for name, row in rec["rows"].items():
            if "error" in row:
                lines.append(f"| {name} | failed | | | | | | {row['error']} |")
                continue
            notes = []
            if row.get("bundle_adjustment") and row["bundle_adjustment"].get("points"):
                ba = row["bundle_adjustment"]
                notes.append(f"BA reprojection {ba['reprojection_rms_px_before']:.2f} -> "
                             f"{ba['reprojection_rms_px_after']:.2f} px")
            shutter = row.get("rolling_shutter") or {}
            if shutter.get("estimated"):
                notes.append(f"readout {1000 * shutter['readout_s']:.0f} ms (estimated), {shutter['frames_resolved']}"
                             " frames re-solved")
            if row.get("intrinsics") and not row["intrinsics"].get("checked", True):
                notes.append(f"intrinsics not checked ({row['intrinsics']['keyframes']} keyframes)")
            elif row.get("intrinsics"):
                v = row["intrinsics"]
                notes.append(f"intrinsics check: best fx fy cx cy {' '.join(f'{x:g}' for x in v['best'])}, RMS "
                             f"{v['rms_given']:.3f} -> {v['rms_best']:.3f} px, {v['shift_px']:g} px apart: "
                             + ("**suspect**" if v["suspect"] else "the given ones fit"))
            if row.get("edge_depth_relative") is not None:
                notes.append(f"edge depth residual {100 * row['edge_depth_relative']:.2f} %")
            if row.get("photometric"):
                p = row["photometric"]
                notes.append(f"photometric cost {p['cost_before_mean']:.4f} -> {p['cost_after_mean']:.4f}")
            if row.get("relocalizations"):
                notes.append(f"{row['relocalizations']} relocalizations")
            if row.get("direct_frames"):
                notes.append(f"{row['direct_frames']} frames by the direct step (L_P + L_S, the flow failed)")
            if row.get("rejected_by_pose_graph"):
                notes.append("dropped after the pose graph (it contradicts them): " + ", ".join(
                    f"{n} {kind}" for kind, n in row["rejected_by_pose_graph"].items()))
            if row.get("unjoined_segments"):
                notes.append(f"{row['unjoined_segments']} unjoined segments")
            if row.get("note"):
                notes.append(row["note"])
            loops = row.get("loops", {}).get("accepted", "") if isinstance(row.get("loops"), dict) else ""
            lines.append(f"| {name} | {row['ate_rmse_m']:.4f} | {row['ate_median_m']:.4f} | "
                         f"{row['frames_with_pose']}/{row['frames']} | {row.get('keyframes', '')} | {loops} | "
                         f"{row['frames_per_s']} | {'; '.join(notes)} |")
        if rec.get("published"):
            for name, v in rec["published"].items():
                lines.append(f"| {name} (Kerl et al. 2013, Table III, whole sequence) | {v:.3f} | | | | | | "
                             "published |")
        lines.append("")
    rooms = [rec for rec in results["recordings"] if rec["name"].startswith("synthetic room (")]
    if len(rooms) > 1:  # --synthetic-seeds: the rooms side by side, and each step's median over them
        names = [n for n in rooms[0]["rows"] if all("ate_rmse_m" in r["rows"].get(n, {}) for r in rooms)]
        lines += [f"## The {len(rooms)} synthetic rooms side by side (ATE RMSE, mm)", "",
                  "| method | " + " | ".join(r["name"].partition("lighting change")[2].strip(", )") or "seed 1"
                                             for r in rooms) + " | median |",
                  "|---|" + "---:|" * (len(rooms) + 1)]
        for n in names:
            ates = [1000 * r["rows"][n]["ate_rmse_m"] for r in rooms]
            lines.append(f"| {n} | " + " | ".join(f"{a:.1f}" for a in ates) + f" | **{np.median(ates):.1f}** |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="the synthetic room only, 60 frames")
    p.add_argument("--no-open3d", action="store_true", help="skip the Open3D rows")
    p.add_argument("--tum", type=Path, default=default_tum())
    p.add_argument("--tum-calibrations", default="ros,fr1",
                   help="the TUM sample is mapped once per calibration (photoloc.data.tum.TUM_CALIBRATIONS; other than "
                        "ros: undistorted; or 'fx fy cx cy'); the residuals (no ground truth) say which fits; "
                        "'suggested': mapped again with the intrinsics the first calibration's check found best, as a "
                        "user told so would (front end and default rows)")
    p.add_argument("--sevenscenes", type=Path, default=default_root())
    p.add_argument("--synthetic-frames", type=int, default=120)
    p.add_argument("--synthetic-seeds", default="1",
                   help="the synthetic room's seeds (comma-separated; each another room and loop): one recording each")
    p.add_argument("--depth-lags", default="",
                   help="also the synthetic room with its depth rendered this many frames late (comma-separated, "
                        "e.g. 0.5,1,2: an unsynchronised RGB-D camera)")
    p.add_argument("--readouts", default="",
                   help="also the synthetic room seen by a rolling shutter of this readout (s, comma-separated, e.g. "
                        "0.02: a Kinect's)")
    p.add_argument("--only", default="synthetic,tum,7scenes",
                   help="recordings to run (default: all three kinds; 7scenes-stream: the 7-Scenes sample's six "
                        "sequences as one long stream, for the speed target; kinect-room: bench_maploc's synthetic "
                        "Kinect room's training split as one stream)")
    p.add_argument("--steps-on", default="synthetic,tum",
                   help="recordings (synthetic, tum, 7scenes) that get the loops / pose graph row too; the others "
                        "get the front end and the default only")
    p.add_argument("--photometric-on", default="",
                   help="recordings that get the '+ photometric' row (default none: 20 s an edge under this load; "
                        "--quick runs it on the synthetic room)")
    p.add_argument("--open3d-sequences", default="seq-02,seq-05",
                   help="7-Scenes sequences that get the Open3D rows (default: the two test sequences; Open3D runs at "
                        "~0.5 frames/s under this load)")
    p.add_argument("--orbslam3", type=int, default=0, metavar="RUNS",
                   help="also ORB-SLAM3 RGB-D on every recording, RUNS runs each (the median reported; needs "
                        "`make bench-orbslam3`, GPL-3.0, benchmarks only)")
    p.add_argument("--cache", type=Path, default=Path("/tmp/photoloc-bench-mapping-cache"))
    p.add_argument("--synth-dir", type=Path, default=REPO / "runs" / "bench_maploc",
                   help="where bench_maploc's synthetic rooms are (--only kinect-room)")
    p.add_argument("--stem", help="result file name (default: mapping, mapping_quick or mapping_<only>)")
    p.add_argument("--merge", nargs="+", type=Path,
                   help="no run: merge these result JSONs (runs of --only ... side by side) into mapping.json / .md")
    args = p.parse_args(argv)
    if args.merge:
        import json

        parts = [json.loads(f.read_text()) for f in args.merge]
        merged = {"command": " + ".join(r["command"] for r in parts), "merged_from": [str(f) for f in args.merge],
                  "machine": parts[0]["machine"], "commit": ", ".join(sorted({str(r["commit"]) for r in parts})),
                  "recordings": [rec for r in parts for rec in r["recordings"]]}
        write_results(REPO / "benchmarks" / "results", "mapping", merged, markdown(merged))
        return 0
    from photoloc.maploc.map import DescriptorModel

    descriptor = DescriptorModel.imagenet(MapperConfig().descriptor_size)
    descriptor(np.zeros((1, 240, 320, 3), np.uint8))  # the ONNX session is built once, outside the timings
    results = {"command": command_line("benchmarks.bench_mapping", argv), "machine": machine(), "recordings": []}
    results["commit"] = git_commit()
    only = set(args.only.split(","))
    datasets = []
    if "kinect-room" in only:
        datasets.append(("synthetic", mapping_kinect_room(args.synth_dir)))
    if "synthetic" in only or args.quick:
        datasets += [("synthetic", mapping_synthetic(60 if args.quick else args.synthetic_frames, (640, 480),
                                                     seed=int(seed)))
                     for seed in args.synthetic_seeds.split(",")]
        datasets += [("synthetic", mapping_synthetic(args.synthetic_frames, (640, 480), depth_lag=float(lag)))
                     for lag in args.depth_lags.split(",") if lag]
        datasets += [("synthetic", mapping_synthetic(args.synthetic_frames, (640, 480), readout_s=float(r)))
                     for r in args.readouts.split(",") if r]
    if not args.quick:
        if "tum" in only and args.tum.is_dir():
            datasets += [("tum", mapping_tum(args.tum, args.cache, c)) for c in args.tum_calibrations.split(",")
                         if c != "suggested"]
        parts = (mapping_sevenscenes(args.sevenscenes, args.cache) if only & {"7scenes", "7scenes-stream"}
                 and args.sevenscenes.is_dir() else [])
        if "7scenes" in only:
            datasets += [("7scenes", d) for d in parts]
        if "7scenes-stream" in only and parts:  # a long recording: the six in one stream
            frames = [f for d in parts for f in d["frames"]]
            datasets.append(("7scenes", {
                "name": f"7-Scenes RedKitchen, all six sequences as one stream ({len(frames)} frames, 10-frame jumps "
                        "where the test chunks were cut out)", "frames": frames,
                "gt": np.concatenate([d["gt"] for d in parts]), "times": np.arange(len(frames)) / 30.0,
                "sequence": "all"}))
    steps_on = set(args.steps_on.split(","))
    photometric_on = set(args.photometric_on.split(",")) | ({"synthetic"} if args.quick else set())
    stem = args.stem or ("mapping_quick" if args.quick else "mapping" if only >= {"synthetic", "tum", "7scenes"}
                         else "mapping_" + "_".join(sorted(only)))
    vocabulary = None
    if args.orbslam3:
        from benchmarks.orbslam3_baseline import available, vocabulary_for

        if (why := available()) is not None:
            raise SystemExit(f"--orbslam3: {why}")
        vocabulary = vocabulary_for([f[0] for _, d in datasets for f in d["frames"][::4]], args.cache / "orbslam3")
    suggested = None
    for kind, data in datasets:  # (a 'suggested' TUM recording is appended on the way)
        rec = {"name": data["name"], "rows": {}}
        if kind == "tum":
            rec["published"] = PUBLISHED_FR1_RPY
        steps = {k: v for k, v in STEPS.items() if (k != "+ photometric" or kind in photometric_on)
                 and (k != "+ loops, pose graph" or kind in steps_on)}
        for name, overrides in steps.items():
            rec["rows"][f"photoloc Mapper: {name}"] = run_mapper(data, overrides, descriptor)
            print(data["name"], name, rec["rows"][f"photoloc Mapper: {name}"]["ate_rmse_m"], flush=True)
        if not args.no_open3d and (kind != "7scenes" or data["sequence"] in args.open3d_sequences.split(",")):
            rows = open3d_odometry(data)
            rec["rows"]["Open3D RGB-D odometry, frame to frame"] = rows[0]
            rec["rows"]["Open3D RGB-D odometry + pose graph"] = rows[1]
            print(data["name"], "open3d", {k: v["ate_rmse_m"] for k, v in rec["rows"].items()}, flush=True)
        if vocabulary is not None:
            rec["rows"]["ORB-SLAM3 RGB-D (pyorbslam3 0.1.1)"] = orbslam3_row(data, vocabulary, args.orbslam3)
            print(data["name"], "orbslam3", rec["rows"]["ORB-SLAM3 RGB-D (pyorbslam3 0.1.1)"]["runs_ate_rmse_m"],
                  flush=True)
        results["recordings"].append(rec)
        write_results(REPO / "benchmarks" / "results", stem, results, markdown(results))
        check = rec["rows"].get("photoloc Mapper: + rolling shutter (default)", {}).get("intrinsics")
        if kind == "tum" and check and check.get("checked") and "suggested" in args.tum_calibrations.split(",") \
                and not suggested:
            suggested = " ".join(f"{x:g}" for x in check["best"])  # the first TUM recording's check, once
            again = mapping_tum(args.tum, args.cache, suggested)
            again["name"] += f", as suggested by the check of '{data['name']}'"
            datasets.append(("tum-suggested", again))
    return 0


if __name__ == "__main__":
    run(main)
