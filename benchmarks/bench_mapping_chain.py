"""The chain of issue 26: a map built from the Mapper's estimated poses localizes the shared 7-Scenes test queries
as well as the map built from the ground-truth (KinectFusion) poses.

    .venv/bin/python -m benchmarks.bench_mapping_chain               # every 2nd keyframe and query (~10 min)
    .venv/bin/python -m benchmarks.bench_mapping_chain --every 1 --query-every 1

The Mapper maps the training split (seq-01, 03, 04, 06 in one stream, their pose files unused: the jumps between
sequences are relocalized or become segments); its main segment's poses are aligned to the ground truth by evo's
SE(3) Umeyama alignment (no scale) over the frames both have, and the map of those frames is built with them
(MapConfig(every=N), the same settings as the ground-truth map); a second map from the same poses aligned on their
orientations as well (align_poses), which fix the frame's rotation where positions only do through their errors.
The maps localize the test queries with the default MapLocalizer (retrieval + PnP, refinement where PnP fails);
median translation / rotation error and recall at 5 cm / 5 deg against the test split's ground truth. Target: the
estimated-pose map within 10 % of the other.
Writes benchmarks/results/mapping_chain.json and .md.

    .venv/bin/python -m benchmarks.bench_mapping_chain --synthetic --work /work/exp-chain/synthetic   (~15 min)

--synthetic: the same on a synthetic room (benchmarks.common.synth_room, Kinect-like depth, a lighting per sequence)
whose ground truth is exact, so that the gap shows what the chain itself loses (7-Scenes' KinectFusion poses have an
error of their own of a few cm). Writes benchmarks/results/mapping_chain_synthetic.json and .md.

    .venv/bin/python -m benchmarks.bench_mapping_chain --regressor --work /work/exp-chain/regressor   (~10-15 min)

--regressor: the regressor half of the chain. The same mapping and alignment on poses (align_poses, over the training
frames only; until stop 38 on positions alone, which left the training labels 3.45 deg off), then
the paper suite's "ours, L_D + L_P + L_S" training (benchmarks.paper_settings: PRESET, COMMON, EPOCHS, seed 0,
runtime.threads=1, validation each epoch as its cell) on the aligned estimated poses, through photoloc.train.train,
evaluated on the test split against its recorded poses. The estimated poses reach training as a 7-Scenes-layout
scene in WORK/scene (colour / depth files and the test split's pose files: symlinks to the sample; the training
split's pose files: the aligned estimate, converted back to the depth camera as the reader expects, pose_depth =
pose_color @ depth_to_color, and checked by reading them back); frames outside the main segment are left out.
Compared with the recorded-pose seed spread in benchmarks/results/paper_suite.json (cell t2_ours_full).
Writes benchmarks/results/mapping_chain_regressor.json and .md. --regressor --recorded: the control, the same
training on the recorded poses on this machine (no mapping) -> mapping_chain_regressor_recorded.json and .md.
"""

from __future__ import annotations

import argparse
import json
import os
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


def align_poses(est: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """est (Nx4x4 c2w) moved into ref's frame by the rotation that best maps its orientations onto ref's (scipy's
    chordal mean of the world offsets R_ref R_est^T), then the translation that best maps its positions (their mean
    offset): positions fix a frame's rotation only through their errors' pattern; orientations fix it directly."""
    from scipy.spatial.transform import Rotation

    M = np.eye(4)
    M[:3, :3] = Rotation.from_matrix(ref[:, :3, :3] @ np.transpose(est[:, :3, :3], (0, 2, 1))).mean().as_matrix()
    M[:3, 3] = np.mean(ref[:, :3, 3] - est[:, :3, 3] @ M[:3, :3].T, axis=0)
    return M @ est


def training_errors(est: np.ndarray, ref: np.ndarray) -> dict:
    """RMSE position (m) and median rotation (deg) of aligned poses est against ref (Nx4x4 each)."""
    t, r = zip(*(pose_error(a, b) for a, b in zip(est, ref)))
    return {"rmse_t_m": round(float(np.sqrt(np.mean(np.square(t)))), 4), "median_r_deg": round(float(np.median(r)), 3)}


def within_10_percent(e: dict, g: dict) -> dict:
    """The target: the estimated-pose map's figures within 10 % of the ground-truth map's."""
    return {"median_t": e["median_t_m"] <= 1.1 * g["median_t_m"],
            "median_r": e["median_r_deg"] <= 1.1 * g["median_r_deg"],
            "recall": e["recall_5cm_5deg"] >= 0.9 * g["recall_5cm_5deg"]}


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


#: --synthetic: benchmarks.common.synth_room's room (640x480, 4 sequences x 200 frames: 3 train, 1 test) with
#: Kinect-like depth (noise, holes, range) and a lighting of its own per sequence; poses exact
SYNTHETIC = {"kinect_depth": True, "lighting_change": True}
DATA_KEYS = ("data.root", "data.scene", "data.cache_dir")  #: where the data is, left out of the reports' overrides
REFERENCE_CELL = "t2_ours_full"  #: the paper suite's cell trained the same way on the recorded poses


def write_scene(src: Path, scene: str, out: Path, train_records, frames: np.ndarray, poses: np.ndarray,
                calibration) -> Path:
    """OUT/scene: a 7-Scenes-layout copy of SRC/scene whose training split holds only `train_records[frames]` with
    the colour-camera poses `poses` (Kx4x4 c2w) written as the depth camera's (the reader's convention), every
    colour / depth file and the test split's pose files symlinked to SRC. Written whole or not at all."""
    from photoloc.data.files import write_folder_atomic
    from photoloc.data.sevenscenes import SPLIT_FILES, list_frames

    written = {(train_records[i].sequence, train_records[i].frame): poses[k] @ calibration.depth_to_color
               for k, i in enumerate(frames)}

    def write(tmp: Path) -> None:
        for name in SPLIT_FILES.values():
            (tmp / name).write_text((src / scene / name).read_text())
        for r in list_frames(src, scene, "all"):
            train = r.sequence in {t.sequence for t in train_records}
            if train and (r.sequence, r.frame) not in written:
                continue  # not in the main segment: left out
            d = tmp / r.sequence
            d.mkdir(exist_ok=True)
            for path in (r.color_path, r.depth_path):
                os.symlink(Path(path).resolve(), d / Path(path).name)
            if train:
                np.savetxt(d / Path(r.pose_path).name, written[(r.sequence, r.frame)], fmt="%.12f")
            else:
                os.symlink(Path(r.pose_path).resolve(), d / Path(r.pose_path).name)

    return write_folder_atomic(out / scene, write, "the estimated-pose scene")


def check_scene(root: Path, scene: str, train_records, frames: np.ndarray, poses: np.ndarray, calibration,
                settings, ref_root: Path) -> dict:
    """Read the written scene back with the 7-Scenes reader: its training frames must be `frames` with `poses`,
    its test frames the reference's with their poses. Returns the largest matrix-element differences."""
    from photoloc.data.sevenscenes import frame_pose, list_frames

    got = list_frames(root, scene, "train")
    want = [train_records[i] for i in frames]
    if [(r.sequence, r.frame) for r in got] != [(r.sequence, r.frame) for r in want]:
        raise RuntimeError(f"{root / scene}: its training frames are not the main segment's")
    train_diff = max(float(np.abs(frame_pose(g, calibration, settings) - P).max()) for g, P in zip(got, poses))
    test, ref = list_frames(root, scene, "test"), list_frames(ref_root, scene, "test")
    test_diff = max(float(np.abs(frame_pose(a, calibration, settings) - frame_pose(b, calibration, settings)).max())
                    for a, b in zip(test, ref, strict=True))
    out = {"train_frames": len(got), "test_frames": len(test), "max_train_pose_difference": train_diff,
           "max_test_pose_difference": test_diff}
    if train_diff > 1e-9 or test_diff != 0.0:
        raise RuntimeError(f"{root / scene}: the poses read back differ from those written: {out}")
    return out


def reference_spread() -> dict:
    """The recorded-pose runs of REFERENCE_CELL in benchmarks/results/paper_suite.json: per seed the metrics,
    overrides, wall time; the machine."""
    suite = json.loads((REPO / "benchmarks" / "results" / "paper_suite.json").read_text())
    cell = suite["cells"][REFERENCE_CELL]
    runs = [suite["runs"][k] for k in cell["runs"]]
    return {"cell": REFERENCE_CELL, "source": "benchmarks/results/paper_suite.json", "machine": suite["machine"],
            "finished": suite["finished"],
            "runs": [{"seed": r["seed"], "overrides": r["overrides"], "wall_seconds": r["wall_seconds"],
                      "started": r["sessions"][0]["started"] if r["sessions"] else None,
                      "median_translation_m": r["metrics"]["median_translation_m"],
                      "median_rotation_deg": r["metrics"]["median_rotation_deg"],
                      "recall": r["metrics"]["recall"]} for r in runs]}


def suffix(seed: int) -> str:
    """The results files' suffix of a seed: none for seed 0 (the first runs), _seedN otherwise."""
    return "" if seed == 0 else f"_seed{seed}"


def train_cell(data_root: Path, scene: str, work: Path, seed: int) -> dict:
    """Train the suite's REFERENCE_CELL configuration (seed `seed`) on DATA_ROOT/scene into WORK/run (cache
    WORK/cache) through photoloc.train.train; returns the settings, wall time and the test split's metrics."""
    from benchmarks.paper_settings import COMMON, EPOCHS, PRESET
    from photoloc.train import resolve_config
    from photoloc.train import train as train_run

    # the cell's overrides as benchmarks.paper_suite.cell_overrides composes them (data <- COMMON <- epochs <-
    # ours (none) <- full loss (none) <- the cell's validation curves <- --set runtime.threads=1 <- seed)
    overrides = [f"data.root={data_root}", f"data.scene={scene}", f"data.cache_dir={work / 'cache'}",
                 *COMMON, f"optim.epochs={EPOCHS['real']}", "runtime.val_every=1", "runtime.threads=1",
                 f"runtime.seed={seed}"]
    out = {"preset": PRESET, "overrides": overrides, "run": str(work / "run")}
    cfg = resolve_config(PRESET, overrides=overrides)
    t = time.perf_counter()
    metrics = train_run(cfg, work / "run")
    out["wall_seconds"] = round(time.perf_counter() - t, 1)
    out["load_after"] = load_average()
    out["metrics"] = {k: metrics[k] for k in ("frames", "median_translation_m", "median_rotation_deg",
                                              "mean_translation_m", "mean_rotation_deg", "recall")}
    return out


def spread(value: dict, ref: dict) -> dict:
    """Per metric: the recorded-pose seeds' min and max and whether `value` lies in [min, max]."""
    out = {}
    for m in ("median_translation_m", "median_rotation_deg"):
        values = [r[m] for r in ref["runs"]]
        out[m] = {"min": min(values), "max": max(values), "value": value[m],
                  "within": min(values) <= value[m] <= max(values)}
    return out


#: the regressor tables' head
TABLE = ["| training poses | median t (m) | median r (deg) | 5 cm / 5 deg | 10 cm / 10 deg | wall (s) |",
         "|---|---|---|---|---|---|"]


def row(name: str, d: dict, wall: float) -> str:
    """One regressor run (its metrics d: medians, recall) as a row of TABLE."""
    rc = d["recall"]
    return (f"| {name} | {d['median_translation_m']:.3f} | {d['median_rotation_deg']:.2f} | "
            f"{rc['5cm_5deg']:.1%} | {rc['10cm_10deg']:.1%} | {wall:.0f} |")


def within(sp: dict) -> str:
    """spread()'s answer in words: each metric's value, the seeds' [min, max], inside or not."""
    return "; ".join(f"{k}: {v['value']:.3f} in [{v['min']:.3f}, {v['max']:.3f}]: {'yes' if v['within'] else 'NO'}"
                     for k, v in sp.items())


def regressor_chain(args, train, frames: np.ndarray, aligned: np.ndarray, calibration, settings, info: dict) -> None:
    """Train the suite's REFERENCE_CELL configuration (seed args.seed) on the aligned estimated poses; fill
    `info`."""
    work = args.work.absolute()
    left_out = sorted(set(range(len(train))) - set(int(i) for i in frames))
    info["training_frames"] = {"main_segment": len(frames), "left_out": len(left_out),
                               "left_out_frames": [f"{train.records[i].sequence}/{train.records[i].frame}"
                                                   for i in left_out]}
    write_scene(args.root, args.scene, work / "scene", train.records, frames, aligned, calibration)
    info["scene_check"] = check_scene(work / "scene", args.scene, train.records, frames, aligned, calibration,
                                      settings, args.root)
    info["training"] = train_cell(work / "scene", args.scene, work, args.seed)
    info["estimated_poses"] = info["training"].pop("metrics")
    info["recorded_poses"] = ref = reference_spread()
    info["within_seed_spread"] = spread(info["estimated_poses"], ref)


def recorded_markdown(info: dict) -> str:
    """--regressor --recorded: the control run beside the suite's seeds and (when written) the estimated-pose run."""
    c, ref, tr = info["recorded_poses_here"], info["recorded_poses"], info["training"]
    seed = info["settings"]["seed"]
    est_path = REPO / "benchmarks" / "results" / f"mapping_chain_regressor{suffix(seed)}.json"
    est = json.loads(est_path.read_text()) if est_path.is_file() else None

    lines = ["# The chain, regressor half, control: the same training on the recorded poses on this machine", "",
             f"Command: `{info['command']}`  ",
             f"Machine: {info['machine']['cpu']}, load at start {info['machine']['load_average_at_start']}, after "
             f"training {tr['load_after']}; git {info['commit']}.", "",
             f"The training of benchmarks/results/mapping_chain_regressor.md (the paper suite's cell `{ref['cell']}`, "
             f"seed {seed}, photoloc.train.train) on the sample's recorded poses, here and with today's code: what the "
             f"suite's seeds ({ref['source']}, on {ref['machine']['cpu']}, finished {ref['finished']}) do not "
             "control for.", "",
             *TABLE, row(f"recorded (seed {seed}, this machine)", c, tr["wall_seconds"])]
    if est is not None:
        lines.append(row(f"Mapper, aligned (seed {seed}, this machine; from {est_path.name}, git {est['commit']})",
                         est["estimated_poses"], est["training"]["wall_seconds"]))
    lines += [row(f"recorded (seed {r['seed']}, paper suite)", r, r["wall_seconds"]) for r in ref["runs"]]
    lines += ["", "This control within the suite's recorded-pose seed spread (min-max): "
              + within(info["within_seed_spread"]), ""]
    if est is not None:
        e = est["estimated_poses"]
        lines += [f"Estimated minus recorded, both seed {seed} on this machine: median t "
                  f"{e['median_translation_m'] - c['median_translation_m']:+.3f} m, median r "
                  f"{e['median_rotation_deg'] - c['median_rotation_deg']:+.2f} deg.", ""]
    return "\n".join(lines)


def regressor_markdown(info: dict, train_len: int) -> str:
    e, ref, sp = info["estimated_poses"], info["recorded_poses"], info["within_seed_spread"]
    tr = info["training"]
    m = info["mapping"]
    seed = info["settings"].get("seed", 0)

    lines = ["# The chain, regressor half: trained on the Mapper's poses vs on the recorded poses (7-Scenes RedKitchen "
             "sample)", "", f"Command: `{info['command']}`  ",
             f"Machine: {info['machine']['cpu']}, load at start {info['machine']['load_average_at_start']}, after "
             f"training {tr['load_after']}; git {info['commit']}.", "",
             f"Mapper on the training split ({train_len} frames, one stream, pose files unused): "
             f"{m['in_main_segment']} in the main segment, {len(m['segments'])} segments, ATE after SE(3) alignment "
             f"(training frames only) {m['ate_rmse_m_main_segment']} m, {m['seconds']} s. Trained on the "
             f"{info['training_frames']['main_segment']} main-segment frames with their estimated poses aligned "
             f"on {m.get('training_poses_aligned_on', 'positions')} (on poses: {m.get('aligned_on_poses')}; on "
             f"positions: {m.get('aligned_on_positions')}) ({info['training_frames']['left_out']} left out); "
             "read back by the 7-Scenes reader: largest pose "
             f"matrix-element difference {info['scene_check']['max_train_pose_difference']:.1e}.", "",
             f"Training: the paper suite's cell `{ref['cell']}` (preset {tr['preset']}, overrides "
             f"`{' '.join(o for o in tr['overrides'] if o.split('=')[0] not in DATA_KEYS)}`), seed {seed}, "
             "photoloc.train.train; "
             f"evaluated on the {e['frames']} test frames against their recorded poses. The recorded-pose rows are "
             f"from {ref['source']} (finished {ref['finished']}, on {ref['machine']['cpu']}; this run on "
             f"{info['machine']['cpu']}: wall times are not comparable).", "",
             *TABLE, row(f"Mapper, aligned (seed {seed})", e, tr["wall_seconds"])]
    lines += [row(f"recorded (seed {r['seed']})", r, r["wall_seconds"]) for r in ref["runs"]]
    lines += ["", "Within the recorded-pose seed spread (min-max): "
              + within(sp), ""]
    return "\n".join(lines)


def summary() -> int:
    """--summary: the regressor runs of every seed (estimated poses; recorded poses on this machine) beside the
    paper suite's recorded-pose seeds; within which min-max ranges the estimated-pose median lies."""
    results = REPO / "benchmarks" / "results"
    runs: dict[str, dict[int, dict]] = {"estimated": {}, "recorded_here": {}}
    for path in sorted(results.glob("mapping_chain_regressor*.json")):
        if path.stem.endswith("_summary"):
            continue
        d = json.loads(path.read_text())
        seed = d["settings"].get("seed", 0)
        kind = "recorded_here" if d["settings"].get("recorded") else "estimated"
        metrics = d["recorded_poses_here"] if kind == "recorded_here" else d["estimated_poses"]
        runs[kind][seed] = {"file": path.name, "commit": d["commit"], "machine": d["machine"]["cpu"],
                            "load_at_start": d["machine"]["load_average_at_start"],
                            "wall_seconds": d["training"]["wall_seconds"], **metrics}
    if not runs["estimated"]:
        raise SystemExit(f"no mapping_chain_regressor*.json with estimated poses in {results}")
    ref = reference_spread()
    info = {"command": command_line("benchmarks.bench_mapping_chain", ["--summary"]), "machine": machine(),
            "commit": git_commit(), "runs": runs, "paper_suite": ref}
    metric_names = ("median_translation_m", "median_rotation_deg")

    def median_of(rows):
        return {m: float(np.median([r[m] for r in rows])) for m in metric_names}

    est = median_of(runs["estimated"].values())
    info["estimated_median_over_seeds"] = est
    info["within"] = {"paper_suite_seeds": spread(est, ref)}
    if runs["recorded_here"]:
        here = {"runs": list(runs["recorded_here"].values())}
        info["recorded_here_median_over_seeds"] = median_of(here["runs"])
        info["within"]["recorded_here_seeds"] = spread(est, here)

    md = ["# The chain, regressor half: every seed (7-Scenes RedKitchen sample)", "",
          f"Command: `{info['command']}` (reads the results files below; trains nothing)  ",
          f"git {info['commit']}.", "",
          f"Each row: the paper suite's cell `{ref['cell']}` trained by benchmarks.bench_mapping_chain --regressor "
          "(on the Mapper's aligned training poses) or --regressor --recorded (on the recorded poses, the same "
          f"machine), evaluated on the 200 test frames; the suite's own seeds ran on {ref['machine']['cpu']} "
          f"(finished {ref['finished']}).", "",
          *TABLE]
    for label, kind in (("Mapper, aligned", "estimated"), ("recorded", "recorded_here")):
        md += [row(f"{label}, seed {s} ({r['machine']}, {r['file']})", r, r["wall_seconds"])
               for s, r in sorted(runs[kind].items())]
    md += [row(f"recorded, seed {r['seed']} (paper suite, {ref['machine']['cpu']})", r, r["wall_seconds"])
           for r in ref["runs"]]
    md += ["", f"Median over the estimated-pose seeds: {est['median_translation_m']:.3f} m, "
               f"{est['median_rotation_deg']:.2f} deg."]
    for name, sp in info["within"].items():
        md.append(f"Within the min-max of the {name.replace('_', ' ')}: " + within(sp) + ".")
    # the paper suite's rule (benchmarks.experiments.compare): a difference of medians no larger than the larger
    # of the two min-max ranges over seeds is "no difference"
    from benchmarks.experiments import aggregate, compare

    sets = {"recorded_here": list(runs["recorded_here"].values()), "paper_suite": ref["runs"]}
    info["suite_rule"] = {
        name: {m: compare(aggregate([r[m] for r in runs["estimated"].values()]), aggregate([r[m] for r in rows]))
               for m in metric_names} for name, rows in sets.items() if rows}
    for name, res in info["suite_rule"].items():
        md.append(f"The suite's rule, estimated (a) vs {name.replace('_', ' ')} (b): " + "; ".join(
            f"{m}: difference {v['difference']:+.3f}, spread {v['spread']:.3f}: {v['verdict']}" for m, v in res.items())
            + ".")
    md.append("")
    write_results(results, "mapping_chain_regressor_summary", info, "\n".join(md))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--root", type=Path, default=default_root())
    p.add_argument("--scene", default="redkitchen")
    p.add_argument("--every", type=int, default=2, help="every N-th mapped frame is a keyframe of both maps")
    p.add_argument("--query-every", type=int, default=2, help="every N-th test query")
    p.add_argument("--regressor", action="store_true",
                   help="train the regressor on the aligned estimated poses instead of building the maps")
    p.add_argument("--recorded", action="store_true",
                   help="with --regressor: the control, the same training on the recorded poses (no mapping)")
    p.add_argument("--seed", type=int, default=0, help="with --regressor: the training seed (results of seed N > 0: "
                   "mapping_chain_regressor[_recorded]_seedN)")
    p.add_argument("--summary", action="store_true", help="train nothing: every seed's mapping_chain_regressor*.json "
                   "side by side -> mapping_chain_regressor_summary.json and .md")
    p.add_argument("--synthetic", action="store_true",
                   help="the maps' chain on a synthetic room with exact ground truth (rendered into WORK/synthetic)")
    p.add_argument("--work", type=Path, default=Path("runs/mapping_chain"),
                   help="with --regressor: WORK/scene (the estimated-pose scene), WORK/cache, WORK/run; with "
                        "--synthetic: WORK/synthetic/room")
    args = p.parse_args(argv)
    if args.synthetic and args.regressor:
        p.error("--synthetic and --regressor: one at a time")
    if args.recorded and not args.regressor:
        p.error("--recorded goes with --regressor")
    if args.summary:
        return summary()
    if args.regressor and (args.work / "run").exists():
        p.error(f"{args.work / 'run'} exists: give another --work (runs are not overwritten)")
    name, title = "mapping_chain", "7-Scenes RedKitchen sample"
    if args.synthetic:
        from benchmarks.common import synth_room

        args.root = synth_room(args.work.absolute() / "synthetic", "room", **SYNTHETIC)
        args.scene = "room"
        name, title = "mapping_chain_synthetic", "synthetic room, Kinect-like depth, exact ground truth"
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
    info = {"command": command_line("benchmarks.bench_mapping_chain", argv), "machine": machine(),
            "commit": git_commit(),
            "settings": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()}}
    if args.recorded:
        info["training"] = train_cell(args.root.absolute(), args.scene, args.work.absolute(), args.seed)
        info["recorded_poses_here"] = info["training"].pop("metrics")
        info["recorded_poses"] = ref = reference_spread()
        info["within_seed_spread"] = spread(info["recorded_poses_here"], ref)
        write_results(REPO / "benchmarks" / "results", f"mapping_chain_regressor_recorded{suffix(args.seed)}", info,
                      recorded_markdown(info))
        return 0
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
    by_poses = align_poses(result.poses[frames], gt[frames])
    info["mapping"]["aligned_on_poses"] = training_errors(by_poses, gt[frames])
    info["mapping"]["aligned_on_positions"] = training_errors(aligned, gt[frames])
    if args.regressor:  # trained in the frame the orientations fix (a regressor learns the frame's rotation too)
        info["mapping"]["training_poses_aligned_on"] = "poses"
        regressor_chain(args, train, frames, by_poses, calibration, settings, info)
        write_results(REPO / "benchmarks" / "results", f"mapping_chain_regressor{suffix(args.seed)}", info,
                      regressor_markdown(info, len(train)))
        return 0
    queries = FrameStore.from_records(list_frames(args.root, args.scene, "test")[::args.query_every], calibration,
                                      settings, progress=False, split=f"test-every{args.query_every}")
    cfg = MapConfig(every=args.every)
    with tempfile.TemporaryDirectory() as tmp:
        build_map(PosedStore(train, frames, gt[frames]), Path(tmp) / "gt.map", cfg, progress=False)
        build_map(PosedStore(train, frames, aligned), Path(tmp) / "est.map", cfg, progress=False)
        build_map(PosedStore(train, frames, by_poses), Path(tmp) / "est-poses.map", cfg, progress=False)
        info["ground_truth_map"] = localize(Path(tmp) / "gt.map", queries)
        info["estimated_map"] = localize(Path(tmp) / "est.map", queries)
        info["estimated_map_aligned_on_poses"] = localize(Path(tmp) / "est-poses.map", queries)
    g, e, ep = info["ground_truth_map"], info["estimated_map"], info["estimated_map_aligned_on_poses"]
    info["within_10_percent"] = within_10_percent(e, g)
    info["within_10_percent_aligned_on_poses"] = within_10_percent(ep, g)
    md = [f"# The chain: a map from estimated poses vs one from ground-truth poses ({title})", "",
          f"Command: `{info['command']}`  ", f"Machine: {info['machine']['cpu']}, load at start "
          f"{info['machine']['load_average_at_start']}; git {info['commit']}.", "",
          f"Mapper on the training split ({len(train)} frames, one stream): {info['mapping']['in_main_segment']} "
          f"in the main segment, {len(info['mapping']['segments'])} segments, loops {info['mapping']['loops']}, "
          f"ATE after SE(3) alignment {info['mapping']['ate_rmse_m_main_segment']} m, "
          f"{info['mapping']['seconds']} s. Both maps: the main segment's frames, every {args.every}-th a keyframe; "
          f"{e['queries']} test queries (every {args.query_every}-th).", "",
          "| map | median t (m) | median r (deg) | recall 5 cm / 5 deg |", "|---|---|---|---|",
          f"| ground-truth poses | {g['median_t_m']} | {g['median_r_deg']} | {g['recall_5cm_5deg']:.1%} |",
          f"| estimated poses, aligned on positions (evo's Umeyama) | {e['median_t_m']} | {e['median_r_deg']} | "
          f"{e['recall_5cm_5deg']:.1%} |",
          f"| estimated poses, aligned on poses (orientations, then positions) | {ep['median_t_m']} | "
          f"{ep['median_r_deg']} | {ep['recall_5cm_5deg']:.1%} |", "",
          f"Within 10 %: aligned on positions {info['within_10_percent']}; aligned on poses "
          f"{info['within_10_percent_aligned_on_poses']}.", "",
          "The training frames' own error after each alignment (the Mapper's poses against the ground truth; the "
          "alignment's only input): on positions "
          f"{info['mapping']['aligned_on_positions']}; on poses {info['mapping']['aligned_on_poses']}. Both "
          "alignments use the training frames only; the frame is a gauge (any rigid motion of the map is as good), "
          "and positions fix its rotation only through the pattern of their errors.", ""]
    write_results(REPO / "benchmarks" / "results", name, info, "\n".join(md))
    return 0


if __name__ == "__main__":
    run(main)
