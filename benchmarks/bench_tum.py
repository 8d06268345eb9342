"""TUM RGB-D reader (issue 20) on the real fr1/rpy sample: reading speed, which calibration fits, and the map
localizer against the motion-capture ground truth.

    .venv/bin/python -m benchmarks.bench_tum                 # everything (~25 min on the loaded 2-core machine)
    .venv/bin/python -m benchmarks.bench_tum --quick         # speed + calibration only (checks the script)
    .venv/bin/python -m benchmarks.bench_tum --speed-only    # reading speed (4 configurations x 2 runs) + per-step ms

Speed: the 120 frames (640x480 colour + 16-bit depth PNGs) read into a fresh frame cache (photoloc.data.tum ->
RecordingStore -> photoloc.data.cache: decode, undistort when the calibration has distortion, resize, write the
memory-mapped arrays; the cache's thread pool), frames / wall time, at 320x240 and at 640x480. Target >= 50/s.
Calibration fit: photometric consistency through depth with the mocap poses: for frame pairs (i, i + 2) each
frame's depth and the ground-truth relative pose warp the other image (photoloc.geometry.warp_pair) and the
paper's L_P (mean L1, colours in [0, 1]) and L_S ((1 - SSIM) / 2, photoloc.losses) are averaged over the valid
pixels at 320x240; lower = the intrinsics explain the images better. Calibrations: "ros" (525, 319.5, 239.5, no
undistortion: the benchmark's recommendation for the registered frames), "fr1" (its own fr1 colour calibration,
images and depth undistorted), "fr1-K" (fr1's intrinsics without undistortion).
Map localizer (photoloc map build + eval --map, defaults: retrieval 5, PnP, refinement where PnP fails) per
calibration, two protocols: A map = the first 2 s (data.recording.block_s=4, test_share=0.5), queries = the
last 2 s; B map = every 4th frame of all 4 s (--every 4 over split all), queries = the other frames. Median
error, recall, evo APE/RPE from the eval's TUM trajectories; 7-Scenes figures are the README's
(benchmarks/results/maploc*.md), not rerun here.
Writes benchmarks/results/tum.json and .md (tum_quick.* with --quick, tum_speed.* with --speed-only).
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import REPO, command_line, default_tum, load_average, machine, write_results
from photoloc.data.frames import FrameSettings
from photoloc.data.recording import RecordingSettings
from photoloc.data.tum import open_tum

CALIBRATIONS = {"ros": "ros", "fr1": "fr1", "fr1-K": "517.3 516.5 318.6 255.3"}


def speed(root: Path, size: tuple[int, int], calibration: str, workers: int | None = None) -> dict:
    with tempfile.TemporaryDirectory() as cache:
        t = time.perf_counter()
        c = time.process_time()
        store = open_tum(root, "all", FrameSettings(*size), RecordingSettings(calibration=calibration),
                         cache_dir=cache, progress=False, workers=workers)
        wall, cpu = time.perf_counter() - t, time.process_time() - c
    return {"size": list(size), "calibration": calibration, "frames": len(store), "seconds": round(wall, 3),
            "frames_per_s": round(len(store) / wall, 1), "cpu_seconds": round(cpu, 3), "load": load_average()}


_SPEED_CHILD = """
import json, sys, tempfile, time
from pathlib import Path
from photoloc.data.recording import RecordingSettings
from photoloc.data.frames import FrameSettings
from photoloc.data.tum import open_tum
root, w, h, cal = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
with tempfile.TemporaryDirectory() as cache:
    t, c = time.perf_counter(), time.process_time()
    n = len(open_tum(root, "all", FrameSettings(w, h), RecordingSettings(calibration=cal), cache_dir=cache,
                     progress=False))
    import photoloc
    print(json.dumps({"frames": n, "seconds": time.perf_counter() - t, "cpu_seconds": time.process_time() - c,
                      "photoloc": photoloc.__file__}))
"""


def speed_versus(root: Path, size: tuple[int, int], calibration: str, code: Path, label: str) -> dict:
    """speed() in a fresh process importing photoloc from `code` (a checkout: this one, or a baseline commit)."""
    import json
    import subprocess
    import sys

    # cwd = code: `python -c` puts the working directory ahead of PYTHONPATH on sys.path
    out = subprocess.run([sys.executable, "-c", _SPEED_CHILD, str(root), *map(str, size), calibration], check=True,
                         capture_output=True, text=True, cwd=code, env={**os.environ, "PYTHONPATH": str(code)}).stdout
    got = json.loads(out.strip().splitlines()[-1])
    assert Path(got["photoloc"]).resolve().is_relative_to(Path(code).resolve()), (got["photoloc"], code)
    return {"code": label, "size": list(size), "calibration": calibration, "frames": got["frames"],
            "seconds": round(got["seconds"], 3), "frames_per_s": round(got["frames"] / got["seconds"], 1),
            "cpu_seconds": round(got["cpu_seconds"], 3), "load": load_average()}


def baseline_comparison(root: Path, configs: list, commit: str, repeat: int) -> list[dict]:
    """Each configuration with the code of `commit` (git archive into a temporary folder) and with this checkout,
    interleaved run by run in fresh processes, so both meet the same machine load."""
    import subprocess

    rows = []
    with tempfile.TemporaryDirectory() as old:
        archive = subprocess.run(["git", "-C", str(REPO), "archive", commit], check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", old], input=archive, check=True)
        for _ in range(repeat):
            for size, cal in configs:
                rows.append(speed_versus(root, size, cal, Path(old), f"baseline {commit}"))
                rows.append(speed_versus(root, size, cal, REPO, "this checkout"))
    return rows


def steps(root: Path, size: tuple[int, int], calibration: str) -> dict:
    """Median ms per frame of each step of the cache build, one thread, uncached store (no cache write):
    colour PNG decode, undistortion, colour resize, depth PNG decode, depth units -> mm (undistortion, min-pool
    resize, lookup table), and the whole frame."""
    from photoloc.data.frames import resize_image
    from photoloc.data.images import read_color
    from photoloc.data.recording import read_depth_units

    store = open_tum(root, "all", FrameSettings(*size), RecordingSettings(calibration=calibration),
                     use_cache=False, progress=False)
    rec = next(iter(store.recordings.values()))
    ms: dict[str, list[float]] = {}

    def timed(name, fn, *args):
        t = time.perf_counter()
        out = fn(*args)
        ms.setdefault(name, []).append(1000 * (time.perf_counter() - t))
        return out

    for i, record in enumerate(store.records):
        timed("colour PNG decode", read_color, rec.color_paths[i])
        color = timed("colour decode + undistort", store.color_native, rec, i)
        timed("colour resize (PIL bilinear)", resize_image, color, *size)
        timed("depth PNG decode", read_depth_units, rec.depth_paths[i])
        timed("depth decode + to mm", store._depth_mm, rec, i)
        timed("whole frame", store._load_cached, record)
    out = {name: round(float(np.median(v)), 2) for name, v in ms.items()}
    out["colour undistort"] = round(out.pop("colour decode + undistort") - out["colour PNG decode"], 2)
    out["depth to mm (undistort, resize, table)"] = round(out.pop("depth decode + to mm") - out["depth PNG decode"], 2)
    return {"size": list(size), "calibration": calibration, "ms": out, "load": load_average()}


def calibration_fit(root: Path, name: str, spec: str, step: int = 2) -> dict:
    from photoloc.geometry import warp_pair
    from photoloc.losses import photometric_loss, ssim_loss

    store = open_tum(root, "all", FrameSettings(320, 240), RecordingSettings(calibration=spec), use_cache=False,
                     progress=False)
    lp, ls, valid = [], [], []
    for i in range(0, len(store) - step, step):
        a, b = store.frame(i), store.frame(i + step)
        for src, dst in ((a, b), (b, a)):  # dst's depth warps src's image into dst
            img_src = torch.from_numpy(src.image.transpose(2, 0, 1).copy()).float()[None] / 255
            img_dst = torch.from_numpy(dst.image.transpose(2, 0, 1).copy()).float()[None] / 255
            res = warp_pair(img_src, torch.from_numpy(dst.depth)[None, None],
                            torch.from_numpy(dst.pose)[None].float(), torch.from_numpy(src.pose)[None].float(),
                            torch.from_numpy(dst.K)[None].float())
            lp.append(float(photometric_loss(img_dst, res.image, res.valid)))
            ls.append(float(ssim_loss(img_dst, res.image, res.valid, "avgpool3")))
            valid.append(float(res.valid.float().mean()))
    return {"calibration": name, "spec": spec, "pairs": len(lp) // 2, "frame_step": step,
            "L_P_mean": float(np.mean(lp)), "L_S_mean": float(np.mean(ls)), "valid_share": float(np.mean(valid))}


def maploc(root: Path, name: str, spec: str, protocol: str, work: Path) -> dict:
    from photoloc.config import DataConfig
    from photoloc.data.formats import open_dataset
    from photoloc.maploc.evaluate import evaluate_map
    from photoloc.maploc.localizer import LocalizerConfig, MapLocalizer
    from photoloc.maploc.map import build_scene_map

    rec = {"calibration": spec}
    if protocol == "A":
        rec.update(block_s=4.0, test_share=0.5)
        map_split, query_split, every = "train", "test", 1
    else:
        map_split, query_split, every = "all", "all", 4
    data = DataConfig(root=str(root), dataset="tum", width=640, height=480, recording=RecordingSettings(**rec))
    t = time.perf_counter()
    built = build_scene_map(root, "", work / f"map-{name}-{protocol}", store=open_dataset(data, map_split,
                            progress=False, native=True), every=every, progress=False)
    build_s = time.perf_counter() - t
    queries = open_dataset(data, query_split, progress=False)
    if protocol == "B":  # the frames that are not keyframes
        from photoloc.data.recording import open_recordings

        keep = {str(n) for n in built.arrays["names"]}  # the keyframes' record names, "recording/frame-000004"
        recs = list(queries.recordings.values())
        n_all = len(recs[0].color_paths)
        recs[0] = _drop(recs[0], keep)
        queries = open_recordings(recs, "all", data.recording, FrameSettings(640, 480), scene=root.name,
                                  scene_dir=root, progress=False)
        # (not a second store of split "all": its cache entry would share the queries' family and prune it)
        assert metrics_frames_ok(len(queries), len(built), n_all)
    t = time.perf_counter()
    metrics = evaluate_map(MapLocalizer(built, None, LocalizerConfig()), queries, work / f"eval-{name}-{protocol}",
                           progress=False)
    traj = next(iter(metrics["trajectory"].values()))
    return {"calibration": name, "protocol": protocol, "keyframes": len(built), "queries": metrics["frames"],
            "build_s": round(build_s, 1), "localize_s": round(time.perf_counter() - t, 1),
            "median_translation_m": metrics["median_translation_m"],
            "median_rotation_deg": metrics["median_rotation_deg"], "recall": metrics["recall"],
            "stages": metrics["stages"], "median_latency_ms": metrics["latency_ms"]["total"]["median_ms"],
            "ape_translation_rmse_m": traj["ape_translation_m"]["rmse"],
            "ape_rotation_rmse_deg": traj["ape_rotation_deg"]["rmse"],
            "rpe_translation_rmse_m": (traj["rpe_translation_m"] or {}).get("rmse"),
            "rpe_rotation_rmse_deg": (traj["rpe_rotation_deg"] or {}).get("rmse"), "load": load_average()}


def metrics_frames_ok(queries: int, keyframes: int, n_all: int) -> bool:
    """Protocol B: the queries are exactly the frames that are not keyframes."""
    return queries + keyframes == n_all


def _drop(rec, names: set[str]):
    """The recording without the frames named ('recording/frame-XXXXXX', the keyframes' record names)."""
    import dataclasses

    idx = [i for i in range(len(rec.color_paths)) if f"{rec.name}/frame-{i:06d}" not in names]
    return dataclasses.replace(rec, color_paths=[rec.color_paths[i] for i in idx],
                               depth_paths=[rec.depth_paths[i] for i in idx], timestamps=rec.timestamps[idx],
                               poses=rec.poses[idx], names=[rec.names[i] for i in idx])


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=default_tum())
    p.add_argument("--quick", action="store_true")
    p.add_argument("--runs", default="ros:A,ros:B,fr1:A,fr1:B",
                   help="map localizer runs CALIBRATION:PROTOCOL, comma-separated (default: both protocols x ros, fr1)")
    p.add_argument("--maploc-only", action="store_true", help="skip the speed and calibration-fit parts")
    p.add_argument("--speed-only", action="store_true", help="only the reading speed (and its per-step times)")
    p.add_argument("--repeat", type=int, default=2, help="runs of each reading-speed configuration (median)")
    p.add_argument("--baseline", default=None, help="also time the reading speed with this git commit's code, "
                   "interleaved with this checkout's (the same load for both)")
    p.add_argument("--stem", default=None, help="result file stem (default tum, tum_quick with --quick)")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = p.parse_args()
    result = {"command": command_line("benchmarks.bench_tum"), "machine": machine(), "data": str(args.data)}
    result["speed"], result["steps"], result["calibration_fit"], result["maploc"] = [], [], [], []
    if not args.maploc_only:
        configs = [((320, 240), "ros"), ((640, 480), "ros"), ((320, 240), "fr1"), ((640, 480), "fr1")]
        result["speed"] = [dict(speed(args.data, size, cal), run=k)
                           for k in range(args.repeat) for size, cal in configs]
        result["steps"] = [steps(args.data, size, cal) for size, cal in configs]
        if args.baseline:
            result["baseline"] = baseline_comparison(args.data, configs, args.baseline, args.repeat)
        if not args.speed_only:
            result["calibration_fit"] = [calibration_fit(args.data, n, s) for n, s in CALIBRATIONS.items()]
    if not (args.quick or args.speed_only):
        with tempfile.TemporaryDirectory() as work:
            for run in args.runs.split(","):
                name, protocol = run.split(":")
                result["maploc"].append(maploc(args.data, name, CALIBRATIONS[name], protocol, Path(work)))
                print(result["maploc"][-1], flush=True)
    md = ["# TUM RGB-D fr1/rpy sample (issue 20)", "",
          f"Command: `{result['command']}`  ", f"Machine: {result['machine']['cpu']}, "
          f"{result['machine']['usable_cores']} usable cores, load at start "
          f"{result['machine']['load_average_at_start']} (other sessions share the CPU)", ""]
    if result["speed"]:
        md += ["## Reading speed into the frame cache (target >= 50 frames/s)", "",
               f"120 frames of 640x480 colour + depth PNGs into a fresh cache (listing, depth-unit check, build with "
               f"the cache's {min(4, os.cpu_count() or 1)} threads); median of {args.repeat} runs.", "",
               "| size | calibration | frames/s (wall, median) | runs s | frames per CPU second | load (1/5/15 min) |",
               "|---|---|---|---|---|---|"]
        for size, cal in dict.fromkeys((tuple(r["size"]), r["calibration"]) for r in result["speed"]):
            rows = [r for r in result["speed"] if tuple(r["size"]) == size and r["calibration"] == cal]
            sec = statistics.median(r["seconds"] for r in rows)
            cpu = statistics.median(r["cpu_seconds"] for r in rows)
            md.append(f"| {size[0]}x{size[1]} | {cal} | {rows[0]['frames'] / sec:.1f} | "
                      f"{', '.join(str(r['seconds']) for r in rows)} | {rows[0]['frames'] / cpu:.1f} | "
                      f"{'; '.join(str(r['load']) for r in rows)} |")
        names = list(result["steps"][0]["ms"])
        md += ["", "Per step, ms per frame (median over the 120 frames, one thread, no cache write):", "",
               "| size | calibration | " + " | ".join(names) + " | load |", "|---|---|" + "---|" * (len(names) + 1)]
        md += [f"| {st['size'][0]}x{st['size'][1]} | {st['calibration']} | "
               + " | ".join(str(st["ms"][n]) for n in names) + f" | {st['load']} |" for st in result["steps"]]
    if result.get("baseline"):
        md += ["", f"Against the code of {args.baseline} (fresh processes, interleaved; median of {args.repeat} runs):",
               "", "| size | calibration | code | frames/s (wall) | frames per CPU second | runs s | load |",
               "|---|---|---|---|---|---|---|"]
        for size, cal in dict.fromkeys((tuple(r["size"]), r["calibration"]) for r in result["baseline"]):
            for code in dict.fromkeys(r["code"] for r in result["baseline"]):
                rows = [r for r in result["baseline"]
                        if tuple(r["size"]) == size and r["calibration"] == cal and r["code"] == code]
                sec = statistics.median(r["seconds"] for r in rows)
                cpu = statistics.median(r["cpu_seconds"] for r in rows)
                md.append(f"| {size[0]}x{size[1]} | {cal} | {code} | {rows[0]['frames'] / sec:.1f} | "
                          f"{rows[0]['frames'] / cpu:.1f} | {', '.join(str(r['seconds']) for r in rows)} | "
                          f"{'; '.join(str(r['load']) for r in rows)} |")
    if result["calibration_fit"]:
        md += ["", "## Which calibration fits: photometric error through depth with the mocap poses (lower = better)",
               "", "| calibration | pairs (i, i+2) | L_P mean | L_S mean | valid share |", "|---|---|---|---|---|"]
        md += [f"| {c['calibration']} (`{c['spec']}`) | {c['pairs']} | {c['L_P_mean']:.4f} | {c['L_S_mean']:.4f} | "
               f"{c['valid_share']:.3f} |" for c in result["calibration_fit"]]
    if result["maploc"]:
        md += ["", "## Map localizer against the motion-capture ground truth", "",
               "A: map = first 2 s, queries = last 2 s. B: map = every 4th frame, queries = the others.", "",
               "| calibration | protocol | keyframes | queries | median cm | median deg | 2cm/2deg | 5cm/5deg | "
               "evo APE rmse cm / deg | evo RPE rmse cm / deg (1 frame) | stages | latency ms |",
               "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for m in result["maploc"]:
            rpe = (f"{100 * m['rpe_translation_rmse_m']:.2f} / {m['rpe_rotation_rmse_deg']:.2f}"
                   if m["rpe_translation_rmse_m"] is not None else "-")
            md.append(f"| {m['calibration']} | {m['protocol']} | {m['keyframes']} | {m['queries']} | "
                      f"{100 * m['median_translation_m']:.2f} | {m['median_rotation_deg']:.2f} | "
                      f"{100 * m['recall']['2cm_2deg']:.1f}% | {100 * m['recall']['5cm_5deg']:.1f}% | "
                      f"{100 * m['ape_translation_rmse_m']:.2f} / {m['ape_rotation_rmse_deg']:.2f} | {rpe} | "
                      + ", ".join(f"{k} {v}" for k, v in m["stages"].items() if v)
                      + f" | {m['median_latency_ms']:.0f} |")
        md += ["", "7-Scenes RedKitchen sample, same localizer (README, benchmarks/results): 3.7 cm / 1.78 deg median, "
               "70 % within 5 cm / 5 deg (650 map frames, 200 queries, KinectFusion ground truth)."]
    stem = args.stem or ("tum_quick" if args.quick else "tum_speed" if args.speed_only else "tum")
    write_results(args.out, stem, result, "\n".join(md))
    return 0


if __name__ == "__main__":
    from benchmarks.common import run

    run(main)
