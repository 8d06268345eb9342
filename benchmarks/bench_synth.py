"""Synthetic scene generator speed: frames/s render-only and render+write at 640x480, and where the time goes.

    .venv/bin/python -m benchmarks.bench_synth            # 3 runs x 60 frames per variant
    .venv/bin/python -m benchmarks.bench_synth --quick    # 2 runs x 8 frames (checks the script)

Writes benchmarks/results/synth.json and .md (synth_quick.* with --quick). For each variant (indoor exact
depth, indoor Kinect-like depth, outdoor LIDAR) a run renders `--frames` consecutive frames of sequence 1
(SyntheticScene.frame: colour + sensor depth), and a render+write run calls write_scene for one sequence of
`--frames` frames into a temporary folder (rendering, PNG encoding in the writer thread, pose text,
synth.json; scene construction excluded and reported separately). Speeds are medians over `--runs`; the
per-stage milliseconds are medians over frames (CPU time of this process, less sensitive to other load);
the PNG comparison encodes the same rendered frame with this project's writer and with Pillow.
"""

from __future__ import annotations

import argparse
import io
import statistics
import tempfile
import time
from pathlib import Path

from PIL import Image

from benchmarks.common import REPO, record, run, write_results
from photoloc.data.depth import depth_m_to_mm
from photoloc.data.synth import SynthConfig, SyntheticScene, write_scene
from photoloc.data.synth.png import encode_png
from photoloc.data.synth.render import world_dirs

VARIANTS = {
    "indoor": dict(),
    "indoor_kinect": dict(kinect_depth=True),
    "outdoor_lidar": dict(outdoor=True),
}


def median_ms(samples: list[float]) -> float:
    return round(1e3 * statistics.median(samples), 2)


def stage_times(scene: SyntheticScene, frames: int) -> dict:
    """Median CPU milliseconds per frame of each stage of SyntheticScene.frame + writing."""
    c = scene.config
    traj = scene.trajectories()[0][:frames]
    out = {k: [] for k in ("rays_and_crops", "cast", "shade", "sensor_depth", "depth_to_mm",
                           "png_colour", "png_depth")}
    S = scene.layout.scene
    for i, pose in enumerate(traj):
        t = time.process_time()
        dirs = world_dirs(pose[:3, :3], *scene._rays)
        crops = S.crops(pose, scene.K, c.width, c.height)
        out["rays_and_crops"].append(time.process_time() - t)
        t = time.process_time()
        S.cast(pose[:3, 3], dirs, crops)
        out["cast"].append(time.process_time() - t)
        t = time.process_time()
        hits, rgb = scene._trace(pose, 0)
        both = time.process_time() - t
        out["shade"].append(max(0.0, both - out["cast"][-1] - out["rays_and_crops"][-1]))
        t = time.process_time()
        depth = scene.sensor_depth(hits, pose, 0, i)
        out["sensor_depth"].append(time.process_time() - t)
        t = time.process_time()
        mm = depth_m_to_mm(depth)
        out["depth_to_mm"].append(time.process_time() - t)
        t = time.process_time()
        encode_png(rgb, c.png_compress_level)
        out["png_colour"].append(time.process_time() - t)
        t = time.process_time()
        encode_png(mm, c.png_compress_level)
        out["png_depth"].append(time.process_time() - t)
    return {k: median_ms(v) for k, v in out.items()}


def png_comparison(scene: SyntheticScene, repeats: int) -> dict:
    rgb, depth, _ = scene.frame(0, 0)
    mm = depth_m_to_mm(depth)
    res = {}
    for name, img in (("colour", rgb), ("depth", mm)):
        ours, pil = [], []
        size_ours = size_pil = 0
        for _ in range(repeats):
            t = time.perf_counter()
            b = encode_png(img, 1)
            ours.append(time.perf_counter() - t)
            size_ours = len(b)
            buf = io.BytesIO()
            t = time.perf_counter()
            Image.fromarray(img).save(buf, format="PNG", compress_level=1)
            pil.append(time.perf_counter() - t)
            size_pil = len(buf.getvalue())
        res[name] = {"photoloc_ms": median_ms(ours), "pillow_ms": median_ms(pil),
                     "photoloc_kb": round(size_ours / 1e3, 1), "pillow_kb": round(size_pil / 1e3, 1)}
    return res


def run_variant(name: str, extra: dict, args) -> dict:
    config = SynthConfig(width=args.width, height=args.height, sequences=2, frames=args.frames, **extra)
    t = time.perf_counter()
    scene = SyntheticScene(config, seed=args.seed)
    scene.trajectories()
    build_s = time.perf_counter() - t
    scene.frame(0, 0)  # warm-up (allocations, caches)
    render = []
    for _ in range(args.runs):
        t = time.perf_counter()
        for i in range(args.frames):
            scene.frame(0, i)
        render.append(args.frames / (time.perf_counter() - t))
    write = []
    one_seq = SynthConfig(width=args.width, height=args.height, sequences=2, frames=args.frames,
                          test_sequences=(2,), **extra)
    with tempfile.TemporaryDirectory(prefix="bench_synth_") as tmp:
        for r in range(args.runs):
            # write_scene builds the scene (textures cached after the first build) and writes both
            # sequences: time it, subtract a warm build measured just before, count 2 x frames
            t = time.perf_counter()
            SyntheticScene(one_seq, seed=args.seed).trajectories()
            warm_build = time.perf_counter() - t
            t = time.perf_counter()
            write_scene(tmp, f"s{r}", one_seq, seed=args.seed)
            elapsed = time.perf_counter() - t
            write.append(2 * args.frames / max(elapsed - warm_build, 1e-9))
    stages = stage_times(scene, min(args.frames, 20))
    return {
        "variant": name,
        "config": {k: v for k, v in config.to_dict().items() if k in ("width", "height", "kinect_depth",
                                                                         "outdoor", "mipmap", "png_compress_level")},
        "scene_build_s": round(build_s, 3),
        "boxes": scene.layout.scene.n_boxes,
        "render_fps_runs": [round(x, 2) for x in render],
        "render_fps_median": round(statistics.median(render), 2),
        "render_write_fps_runs": [round(x, 2) for x in write],
        "render_write_fps_median": round(statistics.median(write), 2),
        "stage_cpu_ms_median": stages,
    }


def markdown(result: dict) -> str:
    lines = [
        "# bench_synth: synthetic scene generator speed",
        "",
        f"Target: >= {result['target_fps']} frames/s at 640x480. Medians of {result['runs']} runs of "
        f"{result['frames']} frames ({result['width']}x{result['height']}); render+write excludes the one-off "
        "scene construction (shown separately).",
        "",
        "| variant | render-only frames/s | render+write frames/s | scene build s | boxes |",
        "|---|---|---|---|---|",
    ]
    for v in result["variants"]:
        lines.append(f"| {v['variant']} | {v['render_fps_median']} | {v['render_write_fps_median']} | "
                     f"{v['scene_build_s']} | {v['boxes']} |")
    lines += ["", "Median CPU ms per frame by stage (PNG encoding runs in a writer thread during write_scene):", ""]
    keys = list(result["variants"][0]["stage_cpu_ms_median"])
    lines.append("| variant | " + " | ".join(keys) + " |")
    lines.append("|---|" + "---|" * len(keys))
    for v in result["variants"]:
        lines.append(f"| {v['variant']} | " + " | ".join(str(v["stage_cpu_ms_median"][k]) for k in keys) + " |")
    p = result["png"]
    lines += ["", "PNG encoding of one frame, compress level 1 (median ms, size):", "",
              "| image | photoloc writer | Pillow |", "|---|---|---|"]
    for k, v in p.items():
        lines.append(f"| {k} | {v['photoloc_ms']} ms, {v['photoloc_kb']} kB | "
                     f"{v['pillow_ms']} ms, {v['pillow_kb']} kB |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="2 runs x 8 frames: checks the script works")
    parser.add_argument("--frames", type=int, default=60)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--variants", default=",".join(VARIANTS),
                        help="comma-separated subset of " + ", ".join(VARIANTS))
    parser.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = parser.parse_args(argv)
    if args.quick:
        args.frames, args.runs = 8, 2
    result = {"benchmark": "synth", **record(__spec__.name, argv), "quick": args.quick, "frames": args.frames,
              "runs": args.runs, "width": args.width, "height": args.height, "target_fps": 20, "variants": []}
    for name in args.variants.split(","):
        name = name.strip()
        if name not in VARIANTS:
            parser.error(f"unknown variant {name!r}")
        v = run_variant(name, VARIANTS[name], args)
        print(f"{name}: render {v['render_fps_median']} frames/s, render+write {v['render_write_fps_median']} "
              f"frames/s; stages (CPU ms) {v['stage_cpu_ms_median']}", flush=True)
        result["variants"].append(v)
    result["png"] = png_comparison(SyntheticScene(SynthConfig(width=args.width, height=args.height), args.seed),
                                   5 if args.quick else 15)
    write_results(args.out, "synth_quick" if args.quick else "synth", result, markdown(result))
    return 0


if __name__ == "__main__":
    run(main)
