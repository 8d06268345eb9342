"""RobotCar reader (issue 13): preprocessing speed at the real image size and accuracy on synthetic traversals.

    .venv/bin/python -m benchmarks.bench_robotcar           # speed: 1280x960 traversal; accuracy: 320x240
    .venv/bin/python -m benchmarks.bench_robotcar --quick   # small sizes (checks the script)

Speed: a synthetic traversal in the RobotCar layout at the centre camera's real size (1280x960 raw Bayer PNGs,
LMS scans at 50 Hz) is prepared frame by frame without the cache (photoloc.data.robotcar: PNG decode, OpenCV
GBRG demosaicing, INTER_AREA shrink to the training size, LUT undistortion, LIDAR accumulation + projection +
z-buffer), one thread; images/s = frames / wall time, cold (fresh store: every scan read from disk once) and
warm (scans in the reader's cache), and per-stage medians. Target >= 20 images/s.
Accuracy: another traversal (smaller, more frames) at each output size: camera pose error vs the generator
(translation mm, rotation deg; target 1 mm / 0.01 deg); LIDAR points' distance to the scene's surfaces (the
alignment); share of depth pixels within 2 cm of the surfaces the camera sees in the pixel's footprint
(target 95 %; push-broom points behind faces the scanner never measured lower it); density; depth range;
for several accumulation windows (ahead_m).
Writes benchmarks/results/robotcar.json and .md (robotcar_quick.* with --quick).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from benchmarks.common import REPO, record, run, write_results
from photoloc.data.depth import project_points_to_depth
from photoloc.data.frames import FrameSettings
from photoloc.data.robotcar import BAYER_TO_RGB, RobotCarSettings, open_robotcar, read_bayer
from photoloc.data.synth.robotcar import (
    NED_FROM_SYNTH,
    RobotCarSynth,
    RobotCarSynthConfig,
    footprint_depth_range,
    read_truth,
    surface_distance,
    write_robotcar,
)


def speed(root: Path, native: tuple[int, int], out: tuple[int, int], frames: int, passes: int) -> dict:
    cfg = RobotCarSynthConfig(width=native[0], height=native[1], frames=frames)
    t = time.perf_counter()
    write_robotcar(root, "speed", cfg, seed=0, start=15.0)
    made = time.perf_counter() - t
    settings = FrameSettings(*out)
    runs = []
    for p in range(passes):
        store = open_robotcar(root, ["speed"], settings, use_cache=False, progress=False)
        timings = []
        for warm in (False, True):
            t, c = time.perf_counter(), time.process_time()
            for i in range(len(store)):
                store.frame(i)
            timings += [len(store) / (time.perf_counter() - t), len(store) / (time.process_time() - c)]
        runs.append(timings)
    # stages, warm
    tr = store.traversals["speed"]
    K = store.calibration.color.scaled(*out).matrix()
    st = {k: [] for k in ("decode", "demosaic", "shrink", "undistort", "lidar_gather", "project_zbuffer")}
    for i in range(len(store)):
        path = store.records[i].color_path
        t0 = time.process_time()
        raw = read_bayer(path)
        t1 = time.process_time()
        rgb = cv2.cvtColor(raw, BAYER_TO_RGB)
        t2 = time.process_time()
        small = cv2.resize(rgb, out, interpolation=cv2.INTER_AREA) if out != native else rgb
        t3 = time.process_time()
        m1, m2 = tr.model.maps(*out)
        cv2.remap(small, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        t4 = time.process_time()
        cloud, cam = tr._cloud(i)
        t5 = time.process_time()
        project_points_to_depth(cloud, cam, K, *out, max_range_m=20.0)
        t6 = time.process_time()
        for k, a, b in zip(st, (t0, t1, t2, t3, t4, t5), (t1, t2, t3, t4, t5, t6)):
            st[k].append(b - a)
    return {
        "native": list(native),
        "output": list(out),
        "frames": len(store),
        "passes": passes,
        "generate_s": round(made, 1),
        "images_per_s_cold": round(statistics.median(r[0] for r in runs), 1),
        "images_per_s_warm": round(statistics.median(r[2] for r in runs), 1),
        "images_per_cpu_s_cold": round(statistics.median(r[1] for r in runs), 1),
        "images_per_cpu_s_warm": round(statistics.median(r[3] for r in runs), 1),
        "stage_cpu_ms_median": {k: round(1e3 * statistics.median(v), 2) for k, v in st.items()},
        "lidar_points_per_image_median": int(statistics.median(len(tr._cloud(i)[0]) for i in range(len(store)))),
    }


def accuracy(
    root: Path, native: tuple[int, int], variants: list[tuple[str, tuple[int, int], float]], frames: int, every: int
) -> dict:
    """variants: (lidar, output size, ahead_m) rows of the depth table."""
    cfg = RobotCarSynthConfig(width=native[0], height=native[1], frames=frames, ldmrs=True)
    write_robotcar(root, "acc", cfg, seed=0, start=20.0)
    synth = RobotCarSynth(cfg, 0, 20.0)
    truth = read_truth(root / "acc")
    result = {"native": list(native), "frames": frames, "rows": []}
    store = open_robotcar(root, ["acc"], FrameSettings(*variants[0][1]), use_cache=False, progress=False)
    tr = store.traversals["acc"]
    T = truth["camera_poses_ned"].copy()
    T[:, :3, 3] -= tr.origin
    P = store.poses()
    dt = np.linalg.norm(P[:, :3, 3] - T[:, :3, 3], axis=1) * 1e3
    dr = np.degrees((Rotation.from_matrix(P[:, :3, :3]).inv() * Rotation.from_matrix(T[:, :3, :3])).magnitude())
    result["pose_error"] = {
        "translation_mm_max": round(float(dt.max()), 4),
        "translation_mm_median": round(float(np.median(dt)), 4),
        "rotation_deg_max": round(float(dr.max()), 6),
        "rotation_deg_median": round(float(np.median(dr)), 6),
        "path_m": round(float(np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1).sum()), 2),
    }
    dist = []
    for i in range(0, frames, every):
        pose = np.linalg.inv(NED_FROM_SYNTH) @ truth["camera_poses_ned"][i]
        pts = tr.camera_points(i)
        dist.append(surface_distance(synth.scene, pts @ pose[:3, :3].T + pose[:3, 3]))
    d = np.concatenate(dist)
    result["lidar_alignment"] = {
        "points": int(d.size),
        "within_2cm": round(float((d < 0.02).mean()), 5),
        "median_mm": round(float(np.median(d) * 1e3), 4),
        "p99_mm": round(float(np.percentile(d, 99) * 1e3), 4),
    }
    for lidar, out, ahead in variants:
        s = open_robotcar(
            root,
            ["acc"],
            FrameSettings(*out),
            RobotCarSettings(lidar=lidar, ahead_m=ahead),
            use_cache=False,
            progress=False,
        )
        ok = n = 0
        dens, vals = [], []
        for i in range(0, frames, every):
            f = s.frame(i)
            pose = f.pose.copy()
            pose[:3, 3] += tr.origin
            lo, hi = footprint_depth_range(synth.scene, np.linalg.inv(NED_FROM_SYNTH) @ pose, f.K, *out)
            m = f.depth > 0
            z = f.depth[m]
            ok += int(((lo[m] > 0) & (z >= lo[m] - 0.02) & (z <= hi[m] + 0.02)).sum())
            n += int(m.sum())
            dens.append(float(m.mean()))
            vals.append(z)
        v = np.concatenate(vals)
        row = {
            "lidar": lidar,
            "output": list(out),
            "ahead_m": ahead,
            "visible_within_2cm": round(ok / n, 4),
            "density_mean": round(float(np.mean(dens)), 4),
            "density_min": round(float(np.min(dens)), 4),
            "density_max": round(float(np.max(dens)), 4),
            "depth_min_m": round(float(v.min()), 3),
            "depth_median_m": round(float(np.median(v)), 3),
            "depth_max_m": round(float(v.max()), 3),
        }
        print(row, flush=True)
        result["rows"].append(row)
    return result


def markdown(r: dict) -> str:
    s, a = r["speed"], r["accuracy"]
    pe, al = a["pose_error"], a["lidar_alignment"]
    lines = [
        "# bench_robotcar: the RobotCar reader on synthetic traversals in the dataset's layout",
        "",
        "One thread (OpenCV, numpy).",
        "",
        "## Preprocessing speed (target >= 20 images/s)",
        "",
        f"{s['native'][0]}x{s['native'][1]} raw GBRG PNGs -> {s['output'][0]}x{s['output'][1]}, {s['frames']} images, "
        f"median of {s['passes']} passes, no frame cache (what the cache build does once per frame); "
        f"median {s['lidar_points_per_image_median']} LIDAR points per image.",
        "",
        "| | cold (scans read from disk) | warm (scans in the reader's cache) |",
        "|---|---:|---:|",
        f"| images per wall-clock second | {s['images_per_s_cold']} | {s['images_per_s_warm']} |",
        f"| images per CPU second of this process | {s['images_per_cpu_s_cold']} | {s['images_per_cpu_s_warm']} |",
        "",
        "The machine is shared (see the load average): the CPU-time rate is what one free core gives.",
        "",
        "Median CPU ms per image by stage (warm): "
        + ", ".join(f"{k} {v}" for k, v in s["stage_cpu_ms_median"].items())
        + ".",
        "",
        f"## Accuracy ({a['native'][0]}x{a['native'][1]} native, {a['frames']} images, {pe['path_m']} m driven)",
        "",
        f"- camera poses vs the generator (INS at 50 Hz, images at 16 Hz, unsynchronised; target 1 mm / 0.01 deg): "
        f"max {pe['translation_mm_max']} mm / {pe['rotation_deg_max']} deg, median {pe['translation_mm_median']} mm "
        f"/ {pe['rotation_deg_median']} deg",
        f"- LIDAR alignment: {al['points']} accumulated points (camera frame, range < 20 m) vs the scene's surfaces: "
        f"{100 * al['within_2cm']:.2f} % within 2 cm, median {al['median_mm']} mm, p99 {al['p99_mm']} mm",
        "",
        "Depth maps (per depth pixel: within 2 cm of the surfaces the camera sees in its footprint; target 95 %):",
        "",
        "| lidar | output | ahead_m | on visible surface | density mean (min-max) | depth min / median / max m |",
        "|---|---|---:|---:|---|---|",
    ]
    for row in a["rows"]:
        lines.append(
            f"| {row['lidar']} | {row['output'][0]}x{row['output'][1]} | {row['ahead_m']} | "
            f"{100 * row['visible_within_2cm']:.1f} % | {100 * row['density_mean']:.1f} % "
            f"({100 * row['density_min']:.1f}-{100 * row['density_max']:.1f}) | "
            f"{row['depth_min_m']} / {row['depth_median_m']} / {row['depth_max_m']} |"
        )
    lines += [
        "",
        "The points that miss the visible surface are real LIDAR hits (alignment above) on surfaces the camera "
        "cannot see: the push-broom scanner never measures faces looking along the road (the front of a tree "
        "canopy, of a building at a corner), so points scanned later behind them show through. A shorter window "
        "(data.robotcar.ahead_m) trades density for fewer of them.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small sizes: checks the script works")
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = parser.parse_args(argv)
    cv2.setNumThreads(1)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    result = {"benchmark": "robotcar", **record(__spec__.name, argv), "quick": args.quick, "target_images_per_s": 20}
    with tempfile.TemporaryDirectory() as tmp:
        if args.quick:
            result["speed"] = speed(Path(tmp) / "s", (160, 120), (80, 60), 4, 1)
            result["accuracy"] = accuracy(Path(tmp) / "a", (160, 120), [("lms_front", (80, 60), 20.0),
                                                                         ("lms_front,ldmrs", (80, 60), 20.0)], 8, 4)
        else:
            result["speed"] = speed(Path(tmp) / "s", (1280, 960), (320, 240), 16, 3)
            print(result["speed"], flush=True)
            lms = "lms_front"
            rows = [(lms, (320, 240), 20.0), (lms, (160, 120), 20.0), (lms, (160, 120), 10.0), (lms, (160, 120), 5.0),
                    ("lms_front,ldmrs", (160, 120), 20.0)]
            result["accuracy"] = accuracy(Path(tmp) / "a", (320, 240), rows, 40, 8)
    write_results(args.out, "robotcar_quick" if args.quick else "robotcar", result, markdown(result))
    return 0


if __name__ == "__main__":
    run(main)
