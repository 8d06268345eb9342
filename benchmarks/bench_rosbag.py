"""ROS bag reader (issue 20): reading speed of bags into the frame cache, on the real TUM fr1/rpy sample's frames.

    .venv/bin/python -m benchmarks.bench_rosbag            # 120 frames, 640x480, 3 bag kinds, 2 runs each
    .venv/bin/python -m benchmarks.bench_rosbag --quick    # 24 frames, 1 run (checks the script)

The sample's 120 colour + depth frames (read with photoloc.data.tum at 640x480, calibration "ros") and its
mocap poses are written with photoloc.testing.write_bag (rosbags) as: a ROS 1 .bag (Image rgb8, 16UC1 mm,
PoseStamped), a ROS 2 sqlite3 bag (the same messages, CDR) and a ROS 2 mcap bag (CompressedImage jpeg, compressedDepth
png). Each is then opened with `--dataset rosbag` into a fresh frame cache (photoloc.data.formats.open_dataset:
listing = every colour / depth / pose message read once for its stamp, CameraInfo, association, interpolation;
then the cache build: BagFrames decoding, resizing, the cache's thread pool) at 320x240 and 640x480. Reported:
frames / wall second of the whole open (target >= 30), the listing's share, CPU seconds, and a check that the
bag's frames equal the TUM reader's (poses, depth in mm; raw colour identical). Writes
benchmarks/results/rosbag.json and .md (rosbag_quick.* with --quick).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.common import REPO, command_line, default_tum, load_average, machine, write_results
from photoloc.config import DataConfig
from photoloc.data import rosbag
from photoloc.data.formats import open_dataset
from photoloc.data.frames import FrameSettings
from photoloc.data.recording import RecordingSettings
from photoloc.data.tum import open_tum
from photoloc.testing import write_bag

KINDS = {"ros1 raw": {"ros2": False}, "ros2 sqlite3 raw": {"ros2": True},
         "ros2 mcap jpeg + compressedDepth png": {"ros2": True, "storage": "mcap", "color": "jpeg", "depth": "png"}}


def tum_frames(root: Path, frames: int) -> tuple:
    """The sample's first `frames` frames at 640x480: images, depths (m), poses, K, timestamps."""
    store = open_tum(root, "all", FrameSettings(640, 480), RecordingSettings(calibration="ros"), use_cache=False,
                     progress=False)
    idx = range(min(frames, len(store)))
    got = [store.frame(i) for i in idx]
    stamps = np.array([store.records[i].timestamp for i in idx])
    return [f.image for f in got], [f.depth for f in got], np.stack([f.pose for f in got]), got[0].K, stamps


def open_bag(bag: Path, size: tuple[int, int], cache: str) -> tuple[object, dict]:
    options = RecordingSettings()
    t = time.perf_counter()
    rosbag.recordings(bag, options)
    listing = time.perf_counter() - t
    t, c = time.perf_counter(), time.process_time()
    store = open_dataset(DataConfig(root=str(bag), dataset="rosbag", width=size[0], height=size[1], cache_dir=cache),
                         "all", progress=False)
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    return store, {"seconds": round(wall, 3), "frames_per_s": round(len(store) / wall, 1),
                   "listing_seconds": round(listing, 3), "cpu_seconds": round(cpu, 3), "load": load_average()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=default_tum())
    p.add_argument("--quick", action="store_true")
    p.add_argument("--frames", type=int, default=None, help="frames of the sample (default 120; --quick 24)")
    p.add_argument("--runs", type=int, default=None, help="runs per bag and size (default 2; --quick 1)")
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = p.parse_args()
    frames = args.frames or (24 if args.quick else 120)
    runs = args.runs or (1 if args.quick else 2)
    result = {"command": command_line("benchmarks.bench_rosbag"), "machine": machine(), "data": str(args.data),
              "frames": frames, "runs": runs, "bags": []}
    images, depths, poses, K, stamps = tum_frames(args.data, frames)
    tum = open_tum(args.data, "all", FrameSettings(320, 240), RecordingSettings(calibration="ros"), use_cache=False,
                   progress=False)
    with tempfile.TemporaryDirectory() as work:
        for k, (kind, kw) in enumerate(KINDS.items()):
            bag = Path(work) / (f"b{k}" + ("" if kw.get("ros2") else ".bag"))
            t = time.perf_counter()
            write_bag(bag, images, depths, poses, K, stamps, **kw)
            size_mb = sum(f.stat().st_size for f in ([bag] if bag.is_file() else bag.iterdir())) / 2**20
            entry = {"bag": kind, "write_seconds": round(time.perf_counter() - t, 2), "size_mb": round(size_mb, 1),
                     "open": []}
            for size in ((320, 240), (640, 480)):
                for _ in range(runs):
                    with tempfile.TemporaryDirectory() as cache:
                        store, timing = open_bag(bag, size, cache)
                        entry["open"].append({"size": list(size), **timing})
                        if size == (320, 240) and "check" not in entry:
                            got = np.stack([store.frame(i).depth for i in range(len(store))])
                            want = np.stack([tum.frame(i).depth for i in range(len(store))])
                            same = [np.array_equal(store.frame(i).image, tum.frame(i).image) for i in range(len(store))]
                            entry["check"] = {"pose_max_diff_m": float(np.abs(store.poses() - poses).max()),
                                              "depth_max_diff_m": float(np.abs(got - want).max()),
                                              "images_identical": int(sum(same)), "frames": len(store)}
                    print(kind, entry["open"][-1], flush=True)
            result["bags"].append(entry)
    m = result["machine"]
    md = ["# ROS bag reader: reading speed into the frame cache (issue 20)", "",
          f"Command: `{result['command']}`  ", f"Machine: {m['cpu']}, {m['usable_cores']} usable cores, load at "
          f"start {m['load_average_at_start']} (other sessions share the CPU)  ",
          f"Frames: the first {frames} of the real TUM fr1/rpy sample (640x480), written as bags with "
          f"photoloc.testing.write_bag; each open into a fresh cache; median of {runs} run(s).", "",
          "| bag | MB | size | frames/s (wall, target >= 30) | s | of which listing s | frames per CPU s | load |",
          "|---|---|---|---|---|---|---|---|"]
    for b in result["bags"]:
        for size in ((320, 240), (640, 480)):
            rows = [o for o in b["open"] if tuple(o["size"]) == size]
            sec = statistics.median(o["seconds"] for o in rows)
            md.append(f"| {b['bag']} | {b['size_mb']} | {size[0]}x{size[1]} | {frames / sec:.1f} | {sec:.2f} | "
                      f"{statistics.median(o['listing_seconds'] for o in rows):.2f} | "
                      f"{frames / statistics.median(o['cpu_seconds'] for o in rows):.1f} | {rows[-1]['load']} |")
    md += ["", "Check against the TUM reader (320x240): the bag's frames read back as the sample's.", "",
           "| bag | frames | pose max diff m | depth max diff m | colour identical |", "|---|---|---|---|---|"]
    md += [f"| {b['bag']} | {b['check']['frames']} | {b['check']['pose_max_diff_m']:.1e} | "
           f"{b['check']['depth_max_diff_m']:.4f} | {b['check']['images_identical']} of {b['check']['frames']} |"
           for b in result["bags"]]
    write_results(args.out, "rosbag_quick" if args.quick else "rosbag", result, "\n".join(md))
    return 0


if __name__ == "__main__":
    from benchmarks.common import run

    run(main)
