"""The tracker (issue 19) against the per-frame map localizer, side by side in one run, on the real sample's test
sequences (map = training split) or a synthetic room with Kinect-like depth and a lighting change.

    .venv/bin/python -m benchmarks.bench_tracker                  # real sample: map = train, streams = test
    .venv/bin/python -m benchmarks.bench_tracker --synth kinect   # synthetic room (exact ground truth)
    .venv/bin/python -m benchmarks.bench_tracker --tune           # map = train minus its last sequence, stream = it
    .venv/bin/python -m benchmarks.bench_tracker --held seq-04    # map = train minus seq-04, stream = seq-04
    .venv/bin/python -m benchmarks.bench_tracker --frames 40      # the first 40 frames of each sequence
    .venv/bin/python -m benchmarks.bench_tracker --tum ../shared/data/tum-fr1-rpy-sample  # map 2 s, track 2 s

Asynchronous rows (the anchor on a second thread) are fed at --fps as a camera is (30: frame i due at start + i /
30 s, a frame due while the tracker is busy waits in the queue; the anchor's thread gets the time a live stream
gives it) and report each frame's latency from its arrival too; in-line rows as fast as they go. Rows: the
per-frame localizer (today's default), then the tracker: the default, the same in line, the previous default and each
step from it to today's, then with each method (KLT flow anchored by features every N frames or only when needed,
features only (SIFT at half size, ORB), the photometric constraint from the prediction), constant velocity vs
constant pose. Each row: median m / deg, recall at 5 cm / 5 deg, median / p99 ms per frame, frames/s, share of
frames per state. Recovery rows: the default tracker on the first sequence with 30 frames cut out, and with 10
black frames inserted, in its middle: the states around the event, frames until a pose within 5 cm / 5 deg again,
and whether any frame in between gave a confident (>= 0.5) pose more than 10 cm / 10 deg off. Maps come from
benchmarks.bench_maploc (reused when built from the same frames).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import (
    REPO,
    SYNTH,
    caps_text,
    command_line,
    load_average,
    machine,
    reusable_map,
    stores,
    summary,
    use_synth,
    write_results,
)
from photoloc.data.cache import FrameStore
from photoloc.maploc import LocalizerConfig, MapConfig, MapLocalizer, build_map
from photoloc.maploc.evaluate import localize_store, stage_summary
from photoloc.maploc.stream import stream_starts, track_store, track_summary
from photoloc.maploc.tracker import Tracker, TrackerConfig

BEFORE = TrackerConfig(asynchronous=False, anchor_every=10, flow_check_px=0.0, anchor_retrieval=0,
                       grow_px=0.0)  # issue 19's

ROWS = {  # key -> (label, TrackerConfig); rows whose config is asynchronous are fed at --fps (a camera's rate)
    "flow": ("tracker, default: KLT flow (forward-backward check) + PnP, SIFT anchor (chosen + retrieved "
             "keyframes) every 3 frames on a second thread", TrackerConfig()),
    "flow_chosen": ("tracker, default but the asynchronous anchor matches only the keyframes chosen at the flow's "
                    "pose (async_retrieval=false)", TrackerConfig(async_retrieval=False)),
    "flow_sync": ("tracker, default settings, the anchor in line (tracker.asynchronous=false)",
                  TrackerConfig(asynchronous=False)),
    "flow_global": ("tracker, default, no rolling-shutter unroll (tracker.readout_s=0: a global shutter)",
                    TrackerConfig(readout_s=0.0)),
    "flow_sync_global": ("tracker, the anchor in line, no rolling-shutter unroll (tracker.readout_s=0)",
                         TrackerConfig(asynchronous=False, readout_s=0.0)),
    "rebase0": ("tracker, default but a carried anchor's points followed from the anchor's own frame "
                "(carry_rebase=false, the previous default)", TrackerConfig(carry_rebase=False)),
    "jump1": ("tracker, default but an anchor after lost frames held to one frame's jump bounds "
              "(jump_per_frame=false, the previous default)", TrackerConfig(jump_per_frame=False)),
    "grow0": ("tracker, default but the flow follows only the anchor's PnP inliers (grow_px=0, the previous "
              "default)", TrackerConfig(grow_px=0.0)),
    "grow0_sync": ("tracker, in line, grow_px=0 (the previous in-line default)",
                   TrackerConfig(asynchronous=False, grow_px=0.0)),
    "coast0": ("tracker, default but a frame whose flow and anchor fail relocalizes at once (coast_frames=0, the "
               "previous default)", TrackerConfig(coast_frames=0)),
    "coast0_sync": ("tracker, in line, coast_frames=0 (the previous in-line default)",
                    TrackerConfig(asynchronous=False, coast_frames=0)),
    "flow_window21": ("tracker, default but KLT's window 21 px (the previous default)", TrackerConfig(flow_window=21)),
    "flow_window21_sync": ("tracker, in line, KLT's window 21 px (the previous default)",
                           TrackerConfig(asynchronous=False, flow_window=21)),
    "flow_chained": ("tracker, default, the asynchronous anchor carried through the frames since (flow_chain)",
                     TrackerConfig(flow_chain=True)),
    "flow_every1": ("tracker, default, the asynchronous anchor resubmitted as soon as it is back (anchor_every=1)",
                    TrackerConfig(anchor_every=1)),
    "flow_every1_chained": ("tracker, anchor_every=1 and flow_chain", TrackerConfig(anchor_every=1, flow_chain=True)),
    "before": ("tracker, the previous default (issue 19: anchor in line every 10 frames, 2 chosen keyframes, no "
               "forward-backward check)", BEFORE),
    "step_check": ("tracker, the previous default + the forward-backward check (1 px)",
                   dataclasses.replace(BEFORE, flow_check_px=1.0)),
    "step_retrieval": ("tracker, + the anchor also matches the 5 retrieved keyframes",
                       dataclasses.replace(BEFORE, flow_check_px=1.0, anchor_retrieval=5)),
    "step_sets": ("tracker, default in line + the flow also follows the anchor before's points",
                  TrackerConfig(asynchronous=False, flow_sets=2)),
    "flow_every10": ("tracker, default (asynchronous) but anchored every 10 frames", TrackerConfig(anchor_every=10)),
    "flow_half": ("tracker: KLT flow + PnP, SIFT at 320 px (1000) as the anchor",
                  TrackerConfig(feature_width=320, max_keypoints=1000)),
    "flow_min12": ("tracker: default, 12 inliers suffice for a tracked frame", TrackerConfig(min_inliers=12)),
    "flow_min20": ("tracker, default but the flow needs 20 PnP inliers as an anchor does (the previous default)",
                   TrackerConfig(flow_min_inliers=20)),
    "flow_min20_sync": ("tracker, in line, the flow needs 20 PnP inliers (the previous in-line default)",
                        TrackerConfig(asynchronous=False, flow_min_inliers=20)),
    "flow_min30": ("tracker: KLT flow + PnP, anchor every 10 frames or under 30 points",
                   TrackerConfig(min_flow_points=30)),
    "flow_needed": ("tracker: KLT flow + PnP, features anchor only when needed", TrackerConfig(anchor_every=0)),
    "flow_constant": ("tracker: default, constant-pose prediction", TrackerConfig(motion="constant")),
    "features": ("tracker: SIFT at half size vs 2 keyframes + PnP, every frame",
                 TrackerConfig(method="features", feature_width=320, max_keypoints=1000)),
    "features_full": ("tracker: SIFT at full size vs 2 keyframes + PnP, every frame", TrackerConfig(method="features")),
    "orb": ("tracker: ORB vs 2 keyframes + PnP, every frame", TrackerConfig(method="features", features="orb",
                                                                             feature_width=0)),
    "xfeat": ("tracker: XFeat vs 2 keyframes + PnP, every frame", TrackerConfig(method="features", features="xfeat")),
    "flow_xfeat": ("tracker: KLT flow + PnP, XFeat anchor every 10 frames", TrackerConfig(features="xfeat")),
    "photometric": ("tracker: photometric L_P + L_S from the prediction", TrackerConfig(method="photometric")),
}


def limited(store: FrameStore, frames: int | None) -> FrameStore:
    """The first `frames` frames of each sequence of `store` (all when None)."""
    if not frames:
        return store
    keep, count = [], {}
    for r in store.records:
        count[r.sequence] = count.get(r.sequence, 0) + 1
        if count[r.sequence] <= frames:
            keep.append(r)
    return FrameStore.from_records(keep, store.calibration, store.settings, progress=False,
                                   split=f"{store.split}-first{frames}")


class CpuClock:
    """Wraps a method and records the CPU time (ms) of each call: on this shared 2-core machine the wall-clock
    latency is inflated by other jobs' load, the CPU time much less. clock: time.process_time (the process: the
    per-frame localizer's second thread included) or time.thread_time (the calling thread: the tracker's frame,
    its anchor's thread not included)."""

    def __init__(self, obj, name: str, clock=time.process_time):
        self.ms: list[float] = []
        original = getattr(obj, name)

        def timed(*a, **k):
            start = clock()
            try:
                return original(*a, **k)
            finally:
                self.ms.append(1000 * (clock() - start))

        setattr(obj, name, timed)
        self.restore = lambda: delattr(obj, name)


def cpu_stats(ms: list[float]) -> dict:
    return {"cpu_median_ms": float(np.median(ms)), "cpu_p99_ms": float(np.percentile(ms, 99)),
            "cpu_frames_per_second": 1000 * len(ms) / max(sum(ms), 1e-9)}


class Paced:
    """Feeds the tracker's frames as a camera does: frame i of a stream at its start + i / fps (a frame due while
    the tracker is still busy waits in the queue and is taken at once: a stall delays the frames after it too);
    `arrival_ms`: each frame's latency from its arrival to its answer (the stall's whole cost). fps 0: as fast as
    it goes (the latency is then the call's own). The schedule restarts at every reset() (a new stream) and starts
    when the stream's first frame is answered (its first fix, a full localization, is reported apart)."""

    def __init__(self, tracker: Tracker, fps: float):
        original, original_reset = tracker.track, tracker.reset
        self.start, self.count, self.arrival_ms = None, 0, []

        def track(*a, **k):
            now = time.perf_counter()
            due = self.start + self.count / fps if fps and self.start is not None else now
            self.count += 1
            time.sleep(max(0.0, due - now))
            try:
                return original(*a, **k)
            finally:
                end = time.perf_counter()
                self.arrival_ms.append(1000 * (end - due))
                if self.start is None and fps:  # the next frame arrives as the first fix is done
                    self.start = end - 1.0 / fps

        def reset(*a, **k):
            self.start, self.count = None, 0
            return original_reset(*a, **k)

        tracker.track, tracker.reset = track, reset


def tum_stores(path: Path) -> tuple:
    """The TUM sample: map = its first 2 s, stream = the last 2 s (photoloc.data.recording: block_s 4, test_share
    0.5; the ROS default intrinsics, as benchmarks/bench_tum.py protocol A)."""
    from photoloc.config import DataConfig
    from photoloc.data.formats import open_dataset
    from photoloc.data.recording import RecordingSettings

    data = DataConfig(root=str(path), dataset="tum", width=640, height=480,
                      recording=RecordingSettings(calibration="ros", block_s=4.0, test_share=0.5))
    return (open_dataset(data, "train", progress=False, native=True), open_dataset(data, "test", progress=False),
            "TUM fr1/rpy sample: map = its first 2 s, stream = the last 2 s")


def far(t_m: float, r_deg: float) -> bool:
    """A pose more than 10 cm or 10 deg from the ground truth: wrong, for the rows that count wrong answers."""
    return t_m > 0.10 or r_deg > 10.0


def sure_and_wrong(pred, results) -> int:
    """Frames answered sure (not `unsure`) yet `far` from the ground truth."""
    t, r = pred.errors()
    return int(sum(not x.unsure and far(a, b) for x, a, b in zip(results, t, r)))


def row_of(label: str, pred, results, cpu: list[float], trajectories: dict) -> dict:
    s = track_summary(results, stream_starts(trajectories))
    total = s["latency_ms"]["total"]
    return {"label": label, **summary(pred), **s, "frames_per_second": len(results) / max(pred.seconds, 1e-9),
            "median_ms": total["median_ms"], "p99_ms": total["p99_ms"],
            "p99_after_first_ms": s["after_first_ms"]["p99_ms"], "first_frame_ms": s["first_frame_ms"],
            "sure_and_wrong": sure_and_wrong(pred, results), **cpu_stats(cpu)}


def _error(a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    from photoloc.poses import pose_error

    t, r = pose_error(a, b)
    return float(t), float(r)


def recovery(tracker: Tracker, store: FrameStore, kind: str) -> dict:
    """The first sequence of `store` (all its frames, whatever --frames says), its middle cut (30 frames out)
    or interrupted (10 black frames in)."""
    sequence = store.records[0].sequence
    idx = [i for i, r in enumerate(store.records) if r.sequence == sequence]
    mid = len(idx) // 2
    if kind == "cut":
        plan = [(i, False) for i in idx[:mid]] + [(i, False) for i in idx[mid + 30:]]
        event = mid
    else:
        plan = [(i, False) for i in idx[:mid]] + [(idx[mid], True)] * 10 + [(i, False) for i in idx[mid:]]
        event = mid
    tracker.reset()
    states, back, answered, wrong_confident, reloc_ms = [], None, None, 0, []
    for n, (i, black) in enumerate(plan):
        frame = store.frame(i)
        image = np.zeros_like(frame.image) if black else frame.image
        r = tracker.track(image, n / 30.0, frame.K)
        t, deg = _error(r.pose, frame.pose)
        states.append(r.state)
        if "relocalize" in r.timings_ms:
            reloc_ms.append(r.timings_ms["relocalize"])
        if n >= event and not black:
            if r.confidence >= 0.5 and far(t, deg):  # a lower bar than `unsure`'s: more answers count
                wrong_confident += 1
            if answered is None and r.state != "lost":
                answered = n - (event + (10 if kind == "black" else 0))
            if back is None and r.state != "lost" and t <= 0.05 and deg <= 5:
                back = n - (event + (10 if kind == "black" else 0))
    after = event + (10 if kind == "black" else 0)
    return {"sequence": sequence, "event_frame": event, "states_around": states[max(0, event - 2):after + 5],
            "frames_until_back": back, "frames_until_not_lost": answered, 
            "confident_wrong_after_event": wrong_confident,
            "relocalize_ms": reloc_ms}


def photometric_step(tracker: Tracker, store: FrameStore, frames: int = 60, every: int = 6) -> dict:
    """The paper's L_P + L_S (MapLocalizer.refine against the frame's first 3 keyframes, started from the tracker's
    pose) as a last step, on every `every`-th tracked frame of the first `frames` of the first sequence (in-line
    tracker): errors before / after and the refinement's CPU ms."""
    from photoloc.poses import pose_error

    sequence = store.records[0].sequence
    idx = [i for i, r in enumerate(store.records) if r.sequence == sequence][:frames]
    tracker.reset()
    rows = []
    for n, i in enumerate(idx):
        frame = store.frame(i)
        r = tracker.track(frame.image, n / 30.0, frame.K)
        if n % every != every - 1 or r.state != "tracking":
            continue
        query, K, _, _ = tracker.localizer.prepare_query(frame.image, frame.K)
        start = time.process_time()
        out = tracker.localizer.refine(query, K, r.pose, r.keyframes[:3] or tracker.localizer.nearest_keyframes(
            r.pose, 3))
        ms = 1000 * (time.process_time() - start)
        before, after = pose_error(r.pose, frame.pose), pose_error(np.asarray(out.c2w, np.float64), frame.pose)
        rows.append({"frame": n, "before_m": float(before[0]), "before_deg": float(before[1]),
                     "after_m": float(after[0]), "after_deg": float(after[1]), "cpu_ms": ms})
    med = {k: float(np.median([x[k] for x in rows])) for k in ("before_m", "before_deg", "after_m", "after_deg",
                                                                 "cpu_ms")} if rows else {}
    return {"sequence": sequence, "frames": rows, "median": med}


def orbslam3_row(map_store: FrameStore, stream: FrameStore, runs: int = 3) -> dict:
    """ORB-SLAM3's localization mode (benchmarks.orbslam3_baseline) as a tracker row: SLAM over the map's frames,
    then localization over the stream, both at 30 frames/s; its frame aligned to the ground truth's over the map
    frames' final poses (rotations, then positions); a frame it does not track keeps the last pose (as the
    tracker's lost frames do). The run of median translation error of `runs` (its threads make runs differ)."""
    from benchmarks.orbslam3_baseline import available, localize_orbslam3, vocabulary_for
    from photoloc.evaluate import Predictions

    if (why := available()) is not None:
        raise SystemExit(f"--rows orbslam3: {why}")

    def frames(store):
        items = [store.frame(i) for i in range(len(store))]
        times = np.array([r.timestamp if r.timestamp is not None else i / 30 for i, r in enumerate(store.records)])
        return [(f.image, f.depth, f.K) for f in items], times, np.stack([f.pose for f in items])

    mf, mt, mgt = frames(map_store)
    sf, st, sgt = frames(stream)
    vocabulary = vocabulary_for([f[0] for f in mf + sf][::2], REPO / "runs" / "orbslam3")
    done = []
    for _ in range(runs):
        final, live, ms = localize_orbslam3(mf, mt, sf, st, vocabulary)
        ok = np.isfinite(final[:, 0, 0])
        # the frames' rotations align the two worlds (chordal mean of R_gt R_est^T: the map's 2 s turn more than
        # they move, positions alone leave the rotation loose), then the positions the translation
        U, _, Vt = np.linalg.svd(np.einsum("nij,nkj->ik", mgt[ok, :3, :3], final[ok, :3, :3]))
        R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
        A = np.eye(4)
        A[:3, :3], A[:3, 3] = R, (mgt[ok, :3, 3] - final[ok, :3, 3] @ R.T).mean(0)
        lost = ~np.isfinite(live[:, 0, 0])
        poses, last = np.empty_like(live), np.eye(4)
        for i, pose in enumerate(live):
            last = A @ pose if np.isfinite(pose[0, 0]) else last
            poses[i] = last
        pred = Predictions.from_poses(poses, sgt, [r.sequence for r in stream.records], list(range(len(poses))))
        row = {**summary(pred), "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
               "cpu_median_ms": float("nan"), "cpu_p99_ms": float("nan"), "cpu_frames_per_second": float("nan"),
               "frames_per_second": 1000 / max(float(np.mean(ms)), 1e-9), "map_frames_tracked": int(ok.sum()),
               "states": {"tracking": float(np.mean(~lost)), "lost": float(np.mean(lost))}}
        done.append(row)
    done.sort(key=lambda r: r["median_translation_m"])
    row = dict(done[(len(done) - 1) // 2])
    row["runs_median_translation_m"] = [r["median_translation_m"] for r in done]
    row["label"] = (f"ORB-SLAM3 localization mode (pyorbslam3 0.1.1; its map: SLAM over the map's frames; fed at 30 "
                    f"frames/s; own vocabulary; median of {runs} runs: "
                    + ", ".join(f"{m:.4f}" for m in row["runs_median_translation_m"]) + " m)")
    return row


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=None, help="dataset root (default: the real sample)")
    p.add_argument("--scene", default="redkitchen")
    p.add_argument("--synth", choices=sorted(SYNTH), help="the synthetic room of benchmarks.bench_maploc")
    p.add_argument("--synth-dir", type=Path, default=REPO / "runs" / "bench_maploc")
    p.add_argument("--tune", action="store_true", help="stream = the last training sequence (never the test split)")
    p.add_argument("--held", help="with --tune: this training sequence is the stream (default: the last one)")
    p.add_argument("--tum", type=Path, help="the TUM RGB-D sample (map = its first 2 s, stream = the rest)")
    p.add_argument("--fps", type=float, default=30.0,
                   help="asynchronous rows: frames fed at this rate, a camera's (0: as fast as they go)")
    p.add_argument("--frames", type=int, help="only the first N frames of each sequence")
    p.add_argument("--rows", default="all",
                   help=f"comma-separated: localizer_reference,localizer,{','.join(ROWS)},files,recovery,"
                        "photometric_step,orbslam3 (ORB-SLAM3's localization mode: make bench-orbslam3)")
    p.add_argument("--readout", default="0",
                   help="the map's rolling-shutter readout (`map build --readout`), which the tracker unrolls its "
                        "poses with: seconds, or 'estimate': the Mapper's estimate on the map's frames (their poses "
                        "unused; `map build --poses estimate`'s); default 0")
    p.add_argument("--threads", type=int, default=1, help="torch / OpenCV threads (default 1)")
    p.add_argument("--repeat", type=int, default=1,
                   help="run each asynchronous row this many times, the rows' runs interleaved (their answers "
                        "depend on the timing); the table shows the last run, a second table every run's median and "
                        "lost frames")
    p.add_argument("--stem", help="result file name (default: tracker[_SYNTH][_tune])")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = p.parse_args(argv)
    import cv2

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    if not args.tum:
        use_synth(args)
    args.every = 1
    args.tune = args.tune or bool(args.held)
    wanted = (["localizer_reference", "localizer", *ROWS, "files", "recovery"] if args.rows == "all"
              else args.rows.split(","))
    unknown = set(wanted) - {"localizer", "localizer_reference", "recovery", "files", "photometric_step", "orbslam3",
                             *ROWS}
    if unknown:
        p.error(f"--rows: unknown {sorted(unknown)}")
    info = {"machine": machine(), "command": command_line("benchmarks.bench_tracker", argv),
            "settings": {"root": str(args.tum or args.root), "scene": "tum-fr1-rpy" if args.tum else args.scene,
                         "tune": args.tune, "frames": args.frames, "threads": args.threads, "fps": args.fps},
            "rows": {}}
    wall = time.perf_counter()
    map_store, full, what = tum_stores(args.tum) if args.tum else stores(args)
    queries = limited(full, args.frames)
    info["what"] = what
    info["frames"] = {"map": len(map_store), "stream": len(queries)}
    held = f"-{args.held}" if args.held else ""
    name = f"{args.scene}{'-tune' if args.tune else ''}{held}.map"
    map_dir = args.synth_dir / ("tum-fr1-rpy.map" if args.tum else name)
    if args.readout == "estimate":  # `map build --readout estimate`'s
        from photoloc.mapping.mapper import estimate_readout

        readout = estimate_readout(map_store)
    else:
        readout = float(args.readout)
    the_map = reusable_map(map_dir, map_store)
    if the_map is not None and the_map.readout_s != readout:
        the_map = None
    if the_map is None and args.tum:  # `photoloc map build --dataset tum`'s path: the recording at its own size
        from photoloc.maploc.map import build_scene_map

        the_map = build_scene_map(args.tum, "", map_dir, store=map_store, progress=False, overwrite=True,
                                  readout_s=readout)
    elif the_map is None:
        the_map = build_map(map_store, map_dir, MapConfig(readout_s=readout), progress=False, overwrite=True)
    info["map"] = {"path": str(map_dir), "keyframes": len(the_map), "bytes": the_map.nbytes(),
                   "readout_s": the_map.readout_s, "readout": args.readout}
    print(f"map: {len(the_map)} keyframes, readout {1000 * the_map.readout_s:.1f} ms ({args.readout})", flush=True)
    localizer = MapLocalizer(the_map, None, LocalizerConfig())
    localizer.localize(queries.frame(0).image, queries.frame(0).K)  # warm-up
    per_frame_rows = (
        ("localizer_reference", "per-frame localizer, the previous default (eager descriptor, features after "
         "retrieval, 2000 keypoints)", LocalizerConfig(overlap=False, descriptor_engine="eager", query_keypoints=0)),
        ("localizer", "per-frame localizer, default (ONNX descriptor, features on a second thread, 1500 keypoints)",
         None))
    for key, label, cfg in per_frame_rows:
        if key not in wanted:
            continue
        per_frame = localizer if cfg is None else MapLocalizer(the_map, None, cfg)
        per_frame.localize(queries.frame(0).image, queries.frame(0).K)  # warm-up
        clock = CpuClock(per_frame, "localize")
        pred, results = localize_store(per_frame, queries, progress=False)
        clock.restore()
        stats = stage_summary(results)
        ms = [r.timings_ms["total"] for r in results]
        info["rows"][key] = {"label": label, **summary(pred), **stats,
                             "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99)),
                             "frames_per_second": len(results) / max(pred.seconds, 1e-9), **cpu_stats(clock.ms),
                             "states": {"unsure": float(np.mean([r.unsure for r in results]))},
                             "sure_and_wrong": sure_and_wrong(pred, results)}
        print(f"{key}: {np.median(pred.errors()[0]):.4f} m median, {np.median(ms):.0f} ms", flush=True)
    chosen = [(key, label, cfg) for key, (label, cfg) in ROWS.items() if key in wanted]
    runs: dict[str, list[dict]] = {key: [] for key, _, _ in chosen}
    for repeat in range(args.repeat):  # the repeats interleaved: the machine's speed drifts between runs
        for key, label, cfg in chosen:
            if repeat and not cfg.asynchronous:  # in line: the same answers every run
                continue
            tracker = Tracker(localizer, cfg)
            clock = CpuClock(tracker, "track", time.thread_time)
            paced = Paced(tracker, args.fps) if cfg.asynchronous else None
            pred, results, trajectories = track_store(tracker, queries)
            tracker.close()
            row = row_of(label + (f" (fed at {args.fps:g} frames/s)" if cfg.asynchronous and args.fps else ""),
                         pred, results, clock.ms, trajectories)
            runs[key].append({name: row[name] for name in ("median_translation_m", "median_rotation_deg", "frames")}
                             | {"recall_5cm_5deg": row["recall"]["5cm_5deg"],
                                "lost_frames": sum(r.state == "lost" for r in results),
                                "p99_after_first_ms": row["p99_after_first_ms"],
                                "sure_and_wrong": row["sure_and_wrong"]})
            if len(runs[key]) > 1:
                row["runs"] = runs[key]
            info["rows"][key] = row  # the table shows the last run
            if paced is not None:  # from each frame's arrival (a stall delays the frames queued behind it)
                first = set(stream_starts(trajectories))
                arrival = [ms for i, ms in enumerate(paced.arrival_ms) if i not in first]
                row["arrival_p99_after_first_ms"] = float(np.percentile(arrival, 99))
                row["arrival_median_after_first_ms"] = float(np.median(arrival))
            print(f"{key}: {row['median_translation_m']:.4f} m, {row['median_ms']:.1f} ms median, "
                  f"{row['p99_ms']:.1f} p99, CPU {row['cpu_median_ms']:.1f} / {row['cpu_p99_ms']:.1f} ms, "
                  f"states {row['states']}", flush=True)
    if "orbslam3" in wanted:
        info["rows"]["orbslam3"] = orbslam3_row(map_store, queries)
        print(f"orbslam3: {info['rows']['orbslam3']['label']}", flush=True)
    if "files" in wanted:  # the CLI's path: each stream's colour files decoded as they are tracked, at once
        from photoloc.maploc.stream import folder_frames

        links = None
        if args.tum:  # the stream: the files after the map's (rgb.txt's order = the names' order), linked into a
            # folder of their own: the map's files are neither decoded nor timed
            links = tempfile.TemporaryDirectory(prefix="photoloc-bench-stream-")
            names = sorted(p.name for p in (args.tum / "rgb").iterdir() if p.suffix == ".png")
            for name in names[len(map_store):]:
                os.symlink((args.tum / "rgb" / name).resolve(), Path(links.name) / name)
            folders = [Path(links.name)]
        else:
            folders = [args.root / args.scene / seq for seq in sorted({r.sequence for r in queries.records})]
        info["files"] = {}
        for mode, cfg in (("asynchronous", TrackerConfig()), ("in line", TrackerConfig(asynchronous=False))):
            tracker, ms, started = Tracker(localizer, cfg), [], time.perf_counter()
            for folder in folders:
                tracker.reset()
                for frame in folder_frames(folder):
                    ms.append(tracker.track(frame.image, frame.timestamp).timings_ms["total"])
            seconds = time.perf_counter() - started
            tracker.close()
            info["files"][mode] = {"frames": len(ms), "seconds": seconds,
                                   "frames_per_second": len(ms) / max(seconds, 1e-9),
                                   "median_ms": float(np.median(ms)), "p99_ms": float(np.percentile(ms, 99))}
            print(f"files ({mode}): {len(ms)} frames in {seconds:.1f} s, {len(ms) / seconds:.1f} frames/s, "
                  f"median {np.median(ms):.1f} ms, p99 {np.percentile(ms, 99):.1f} ms", flush=True)
        if links is not None:
            links.cleanup()
    if "photometric_step" in wanted:
        info["photometric_step"] = photometric_step(Tracker(localizer, TrackerConfig(asynchronous=False)), full)
    if "recovery" in wanted:
        info["recovery"] = {}
        for kind in ("cut", "black"):
            tracker = Tracker(localizer, TrackerConfig())
            Paced(tracker, args.fps)
            info["recovery"][kind] = recovery(tracker, full, kind)
            tracker.close()
    info["wall_seconds"] = time.perf_counter() - wall
    info["load_average_at_end"] = load_average()
    stem = args.stem or ("tracker" + (f"_{args.synth}" if args.synth else "") + ("_tune" if args.tune else "")
                         + (f"_first{args.frames}" if args.frames else ""))
    write_results(args.out, stem, info, markdown(info))
    return 0


def first_fix(row: dict) -> str:
    """A tracker row's p99 after each stream's first frame, with the first frames' ms ("-" for per-frame rows:
    every frame is a full localization)."""
    if "p99_after_first_ms" not in row:
        return "-"
    return f"{row['p99_after_first_ms']:.1f} ({', '.join(f'{x:.0f}' for x in row['first_frame_ms'])})"


def from_arrival(row: dict) -> str:
    """A paced row's median / p99 latency from each frame's arrival, after each stream's first fix ("-": not
    paced)."""
    if "arrival_p99_after_first_ms" not in row:
        return "-"
    return f"{row['arrival_median_after_first_ms']:.1f} / {row['arrival_p99_after_first_ms']:.1f}"


def markdown(info: dict) -> str:
    lines = [f"# Tracker vs per-frame localizer: {info['settings']['scene']} ({info['what']})", "",
             f"Map: {info['map']['keyframes']} keyframes. Stream: {info['frames']['stream']} frames"
             + (f" (the first {info['settings']['frames']} of each sequence)" if info['settings']['frames'] else "")
             + ". Rolling-shutter readout of the map (which the tracker unrolls its poses with): "
             + f"{1000 * info['map'].get('readout_s', 0.0):.1f} ms"
             + (" (the Mapper's estimate on the map's frames, their poses unused)"
                if info['map'].get('readout') == "estimate" else "") + ".", "",
             "| row | median m | median deg | 5 cm / 5 deg | median ms | p99 ms | p99 ms after each stream's first "
             "frame (its first fix ms) | median / p99 ms from the frame's arrival (paced rows, after the first fix) "
             "| CPU median ms | CPU p99 ms | CPU frames/s | states |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for row in info["rows"].values():
        states = ", ".join(f"{k} {100 * v:.0f}%" for k, v in row.get("states", {}).items() if v)
        if "sure_and_wrong" in row:
            states += f"; sure but > 10 cm / 10 deg off: {row['sure_and_wrong']}"
        lines.append(f"| {row['label']} | {row['median_translation_m']:.4f} | {row['median_rotation_deg']:.3f} | "
                     f"{100 * row['recall']['5cm_5deg']:.1f}% | {row['median_ms']:.1f} | {row['p99_ms']:.1f} | "
                     f"{first_fix(row)} | {from_arrival(row)} | {row['cpu_median_ms']:.1f} | {row['cpu_p99_ms']:.1f} | "
                     f"{row['cpu_frames_per_second']:.1f} | "
                     f"{states} |")
    repeated = {key: row for key, row in info["rows"].items() if "runs" in row}
    if repeated:
        lines += ["", "Every run of the repeated rows (an asynchronous row's answers depend on which frames the "
                  "anchors land on); median cm, lost frames:", "",
                  "| row | runs | median cm, each run | lost frames, each run | runs losing over 10 % of the frames "
                  "| p99 ms after the first fix, each run |", "|---|---:|---|---|---:|---|"]
        for key, row in repeated.items():
            runs = row["runs"]
            cm = ", ".join(f"{100 * r['median_translation_m']:.2f}" for r in runs)
            lost = ", ".join(str(r["lost_frames"]) for r in runs)
            many = sum(r["lost_frames"] > 0.1 * r["frames"] for r in runs)
            p99 = ", ".join(f"{r['p99_after_first_ms']:.0f}" if "p99_after_first_ms" in r else "-" for r in runs)
            lines.append(f"| {key} | {len(runs)} | {cm} | {lost} | {many} | {p99} |")
    if "files" in info:
        lines += ["", "Default tracker on the stream's colour files, decoded as they are tracked, as fast as they go "
                  "(what `photoloc track FOLDER` does), latency per frame (decoding not included) and frames/s "
                  "(decoding included):", "", "| anchor | frames | seconds | frames/s | median ms | p99 ms |",
                  "|---|---:|---:|---:|---:|---:|"]
        for mode, f in info["files"].items():
            lines.append(f"| {mode} | {f['frames']} | {f['seconds']:.1f} | **{f['frames_per_second']:.1f}** | "
                         f"{f['median_ms']:.1f} | {f['p99_ms']:.1f} |")
    if "recovery" in info:
        lines += ["", "Recovery (default tracker, first sequence):", "",
                  "| event | states around it | frames until tracking/relocalized | frames until within 5 cm / 5 deg "
                  "| confident wrong poses | relocalization ms (median) |", "|---|---|---:|---:|---:|---:|"]
        for kind, r in info["recovery"].items():
            label = {"cut": "30 frames cut out", "black": "10 black frames inserted"}[kind]
            ms = f"{np.median(r['relocalize_ms']):.0f}" if r["relocalize_ms"] else "-"
            lines.append(f"| {label} (frame {r['event_frame']}) | {' '.join(r['states_around'])} | "
                         f"{r.get('frames_until_not_lost')} | {r['frames_until_back']} | "
                         f"{r['confident_wrong_after_event']} | {ms} |")
    if info.get("photometric_step", {}).get("median"):
        m = info["photometric_step"]["median"]
        lines += ["", f"The photometric L_P + L_S (MapLocalizer.refine, 3 keyframes) as a last step on "
                  f"{len(info['photometric_step']['frames'])} tracked frames of {info['photometric_step']['sequence']}"
                  f" (in-line tracker): median {1000 * m['before_m']:.2f} mm / {m['before_deg']:.3f} deg before, "
                  f"{1000 * m['after_m']:.2f} mm / {m['after_deg']:.3f} deg after, {m['cpu_ms']:.0f} ms CPU each."]
    mc = info["machine"]
    load = ", ".join(f"{x:.2f}" for x in mc["load_average_at_start"])
    end = ", ".join(f"{x:.2f}" for x in info.get("load_average_at_end", []))
    lines += ["", f"Machine: {mc['cpu']}, {mc['cores']} cores, {info['settings']['threads']} thread(s), load average "
              f"at start {load}, at the end {end} (shared with other jobs: wall-clock latencies are inflated by the "
              "contention; "
              "the CPU columns are CPU time per frame: the per-frame localizer's process (its SIFT thread included), "
              "the tracker's calling thread (an asynchronous anchor's thread not included: its own time is the "
              "anchor_worker latency in the JSON)). Wall time "
              f"{info['wall_seconds']:.0f} s. {isa_note(mc.get('isa') or [], mc.get('isa_caps') or {})}", "",
              f"Command: `{info['command']}`", ""]
    return "\n".join(lines)


def isa_note(isa: list[str], caps: dict[str, str]) -> str:
    """What `ONEDNN_MAX_CPU_ISA=AVX2` would change on this CPU (isa: photoloc.cpu's flags; caps: the capping
    environment variables this run had, benchmarks.common.ISA_CAPS)."""
    if caps:
        return (f"This CPU has {isa}; this run capped the kernels ({caps_text(caps)}): "
                "oneDNN's (torch: the descriptor network when it is eager) and OpenCV's (KLT, SIFT) as on an AVX2-only "
                "CPU; ONNX Runtime (the descriptor engine) and PoseLib still pick their own SIMD width.")
    if "avx512f" not in isa:
        return (f"`ONEDNN_MAX_CPU_ISA=AVX2` is moot here: this CPU's ISA is {isa} (AVX2, no AVX-512), so oneDNN "
                "already runs its AVX2 kernels; the tracker's own steps (OpenCV KLT, SIFT, PoseLib) do not use oneDNN.")
    return (f"This CPU has AVX-512 ({isa}): an AVX2-only CPU is slower; `ONEDNN_MAX_CPU_ISA=AVX2` caps only the "
            "descriptor network's oneDNN kernels (the tracker's own steps, OpenCV KLT and SIFT, PoseLib, pick their "
            "SIMD width themselves; OpenCV's through `OPENCV_CPU_DISABLE`).")


if __name__ == "__main__":
    sys.exit(main())
