"""Novel views rendered from the real sample's training RGB-D frames (photoloc.data.views): how close a
rendered view is to the real image of that pose, and what rendering costs.

Rendered vs real: a training frame is held out, its neighbours within `gap` frames of its sequence are
removed, and the view at its pose is rendered from the `sources` nearest remaining frames; the mean L1
(RGB in [0, 1], pixels a source saw) against the real image is compared with the GT-warp level, the L1 of
L_P at the ground-truth poses on real consecutive training pairs (photoloc.geometry.warp_pair), i.e. what
the loss already accepts as "photo-consistent". Larger gaps put the nearest source further away: the
binned results say how far from the training frames views stay useful (the default translation range).
Cost: rendering the view pairs of every training pair (ViewPairs, the cpu preset's 160x120), once.

    .venv/bin/python -m benchmarks.bench_views [--root R] [--frames 40] [--quick]

Writes benchmarks/results/views.{json,md} (views_quick.* with --quick) and docs/views_real_vs_rendered.png.
The TSDF comparison needs open3d (not a project dependency: `pip install open3d-cpu`; its import also wants
plotly and dash), and costs one fusion of the training frames per held-out frame.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from benchmarks.common import REPO, command_line, default_root, git_commit, machine, open_store, run, write_results
from photoloc.data.cache import FrameStore
from photoloc.data.pairs import PairDataset
from photoloc.data.views import ViewPairs, ViewSettings, nearest_frames, perturb_about, random_motion, render_view
from photoloc.geometry import warp_pair
from photoloc.poses import rotation_angle_deg


def gt_warp_level(store: FrameStore, frames: list, n: int, rng: np.random.Generator) -> float:
    """Median over `n` random consecutive training pairs of the masked L1 of the GT warp (L_P at GT)."""
    pairs = PairDataset(store)
    values = []
    for k in rng.choice(len(pairs), size=min(n, len(pairs)), replace=False):
        s = pairs[int(k)]
        w = warp_pair(s["image_cur"][None], s["depth_prev"][None], s["pose_prev"][None], s["pose_cur"][None],
                      s["K"][None])
        values.append(float((w.image - s["image_prev"][None]).abs().mean(1, keepdim=True)[w.valid].mean()))
    return float(np.median(values))


def held_out(store: FrameStore, frames: list, poses: np.ndarray, i: int, gap: int, sources: int, tol: float):
    rec = store.records
    keep = np.array([j for j in range(len(store))
                     if not (rec[j].sequence == rec[i].sequence and abs(rec[j].frame - rec[i].frame) <= gap)])
    src = keep[nearest_frames(poses[keep], poses[i], sources)]
    t0 = time.perf_counter()
    image, depth, valid = render_view(poses[i], frames[i].K, [frames[j].image for j in src],
                                      [frames[j].depth for j in src], [poses[j] for j in src], occlusion_tol=tol)
    ms = 1000 * (time.perf_counter() - t0)
    real = frames[i].image.astype(np.float64)
    l1 = float(np.abs(image.astype(np.float64) - real)[valid].mean() / 255.0) if valid.any() else float("nan")
    l1_all = float(np.abs(image.astype(np.float64) - real).mean() / 255.0)  # holes inpainted, as the network sees it
    d = float(np.linalg.norm(poses[src[0]][:3, 3] - poses[i][:3, 3]))
    return {"frame": int(i), "gap": gap, "sources": sources, "l1_valid": l1, "l1_all": l1_all,
            "coverage": float(valid.mean()), "nearest_source_m": d,
            "nearest_source_deg": float(rotation_angle_deg(poses[src[0]][:3, :3], poses[i][:3, :3])),
            "ms": ms}, image, valid


def tsdf_held_out(store: FrameStore, frames: list, poses: np.ndarray, i: int, gap: int, voxel_m: float = 0.01):
    """The alternative of issue 10: fuse the training frames except frame i and its `gap` neighbours into an
    Open3D TSDF voxel-block grid and ray-cast it at frame i's pose (colour and depth of the zero crossing).
    Returns (row dict like held_out, image, valid), or None without open3d."""
    try:
        import open3d as o3d
        import open3d.core as o3c
    except ImportError:
        return None
    rec = store.records
    H, W = frames[0].depth.shape
    K = o3c.Tensor(frames[0].K, o3c.float64)
    t0 = time.perf_counter()
    vbg = o3d.t.geometry.VoxelBlockGrid(attr_names=("tsdf", "weight", "color"),
                                        attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
                                        attr_channels=((1), (1), (3)), voxel_size=voxel_m, block_resolution=16,
                                        block_count=60000, device=o3c.Device("CPU:0"))
    for j in range(len(store)):
        if rec[j].sequence == rec[i].sequence and abs(rec[j].frame - rec[i].frame) <= gap:
            continue
        ext = o3c.Tensor(np.linalg.inv(poses[j]), o3c.float64)
        depth = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(frames[j].depth, dtype=np.float32)))
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(frames[j].image, dtype=np.float32) / 255.0))
        blocks = vbg.compute_unique_block_coordinates(depth, K, ext, 1.0, 6.0)
        vbg.integrate(blocks, depth, color, K, K, ext, 1.0, 6.0)
    fuse_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = vbg.ray_cast(vbg.hashmap().key_tensor(), K, o3c.Tensor(np.linalg.inv(poses[i]), o3c.float64), W, H,
                       render_attributes=["depth", "color"], depth_scale=1.0, depth_min=0.1, depth_max=6.0,
                       weight_threshold=1.0)
    depth = out["depth"].numpy().reshape(H, W)
    valid = depth > 0
    image = np.clip(255 * out["color"].numpy().reshape(H, W, 3) + 0.5, 0, 255).astype(np.uint8)
    image[~valid] = 0
    ms = 1000 * (time.perf_counter() - t0)
    real = frames[i].image.astype(np.float64)
    l1 = float(np.abs(image.astype(np.float64) - real)[valid].mean() / 255.0) if valid.any() else float("nan")
    return {"frame": int(i), "gap": gap, "l1_valid": l1, "coverage": float(valid.mean()), "fuse_seconds": fuse_s,
            "raycast_ms": ms, "voxel_m": voxel_m}, image, valid


def picture(rows: list[tuple[np.ndarray, ...]], path: Path, labels: list[str]) -> None:
    """A grid of HxWx3 uint8 images (each row: real, rendered, mask, ...), 2x upscaled, written atomically."""
    from PIL import Image, ImageDraw

    h, w = rows[0][0].shape[:2]
    cols = max(len(r) for r in rows)
    pad, top = 4, 14
    canvas = Image.new("RGB", (cols * (2 * w + pad) + pad, len(rows) * (2 * h + pad) + pad + top), "white")
    draw = ImageDraw.Draw(canvas)
    for c, label in enumerate(labels):
        draw.text((pad + c * (2 * w + pad), 2), label, fill="black")
    for r, row in enumerate(rows):
        for c, im in enumerate(row):
            tile = Image.fromarray(im).resize((2 * w, 2 * h), Image.NEAREST)
            canvas.paste(tile, (pad + c * (2 * w + pad), top + pad + r * (2 * h + pad)))
    tmp = path.with_name(path.name + ".tmp.png")
    canvas.save(tmp)
    tmp.replace(path)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root", type=Path, default=default_root())
    ap.add_argument("--scene", default="redkitchen")
    ap.add_argument("--frames", type=int, default=40, help="held-out frames per setting")
    ap.add_argument("--quick", action="store_true", help="few frames, no full rendering pass")
    ap.add_argument("--tsdf-frames", type=int, default=None,
                    help="held-out frames for the Open3D TSDF comparison (each fuses ~640 frames; default 4 with "
                         "--quick, else 10; 0 = skip; skipped anyway without open3d)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    started = time.perf_counter()
    info = machine()
    n = 8 if args.quick else args.frames
    store = open_store(args.root, args.scene, "train", 160, 120)
    frames = [store.frame(i) for i in range(len(store))]
    poses = np.stack([f.pose for f in frames])
    rng = np.random.default_rng(0)
    level = gt_warp_level(store, frames, 4 * n, rng)
    chosen = rng.choice(len(store), size=n, replace=False)
    rows = []
    setups = [(5, 3), (15, 3), (30, 3), (60, 3), (15, 1)]
    shots = {}
    for gap, k in setups:
        for i in chosen:
            row, image, valid = held_out(store, frames, poses, int(i), gap, k, ViewSettings().occlusion_tol)
            rows.append(row)
            if k == 3 and gap == 15 and len(shots) < 3:
                shots[int(i)] = (image, valid)
    tsdf_rows, tsdf_shots = [], {}
    n_tsdf = args.tsdf_frames if args.tsdf_frames is not None else (4 if args.quick else 10)
    for i in chosen[: min(len(chosen), n_tsdf)]:
        out = tsdf_held_out(store, frames, poses, int(i), 15)
        if out is None:
            break
        tsdf_rows.append(out[0])
        if int(i) in shots:
            tsdf_shots[int(i)] = out[1]
    tsdf = None
    if tsdf_rows:
        ids = {r["frame"] for r in tsdf_rows}
        splat = [r for r in rows if r["gap"] == 15 and r["sources"] == 3 and r["frame"] in ids]
        tsdf = {"frames": len(tsdf_rows), "median_l1_valid": float(np.nanmedian([r["l1_valid"] for r in tsdf_rows])),
                "median_coverage": float(np.median([r["coverage"] for r in tsdf_rows])),
                "median_fuse_seconds": float(np.median([r["fuse_seconds"] for r in tsdf_rows])),
                "median_raycast_ms": float(np.median([r["raycast_ms"] for r in tsdf_rows])),
                "splat_same_frames_l1_valid": float(np.nanmedian([r["l1_valid"] for r in splat])),
                "splat_same_frames_coverage": float(np.median([r["coverage"] for r in splat])),
                "splat_same_frames_ms": float(np.median([r["ms"] for r in splat])), "rows": tsdf_rows}
    summary = []
    for gap, k in setups:
        sel = [r for r in rows if r["gap"] == gap and r["sources"] == k]
        summary.append({"gap_frames": gap, "sources": k,
                        **{f"median_{key}": float(np.nanmedian([r[key] for r in sel]))
                           for key in ("l1_valid", "l1_all", "coverage", "nearest_source_m", "nearest_source_deg",
                                       "ms")}})
    bins = [(0.0, 0.1), (0.1, 0.2), (0.2, 0.3), (0.3, 10.0)]
    by_distance = []
    for lo, hi in bins:
        sel = [r for r in rows if r["sources"] == 3 and lo <= r["nearest_source_m"] < hi]
        if sel:
            by_distance.append({"nearest_source_m": f"{lo:.1f}-{hi:.1f}" if hi < 10 else f">= {lo:.1f}",
                                "frames": len(sel),
                                "median_l1_valid": float(np.nanmedian([r["l1_valid"] for r in sel])),
                                "median_coverage": float(np.median([r["coverage"] for r in sel]))})
    cost = None
    if not args.quick:
        pairs = PairDataset(store)
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            views = ViewPairs(pairs, ViewSettings(), cache_dir=tmp, progress=True)
            seconds = time.perf_counter() - t0
            cost = {"pairs": len(views), "views": 2 * len(views), "seconds": seconds,
                    "ms_per_view": 1000 * seconds / (2 * len(views)),
                    "median_coverage": float(np.median(views.valid.mean(axis=(2, 3)))),
                    "megabytes": sum(a.nbytes for a in (views.images, views.depth_mm, views.valid)) / 1e6,
                    "settings": ViewSettings().__dict__}
    # the picture: held-out real frames vs their renderings, and novel views at perturbed poses
    pics = []
    for i, (image, valid) in shots.items():
        R, t = random_motion(np.random.default_rng(i), ViewSettings().max_translation_m,
                             ViewSettings().max_rotation_deg)
        new = perturb_about(poses[i][None], poses[i][:3, 3], R, t)[0]
        src = nearest_frames(poses, new, 3)
        novel, _, novel_valid = render_view(new, frames[i].K, [frames[j].image for j in src],
                                            [frames[j].depth for j in src], [poses[j] for j in src])
        mask = np.repeat((valid * 255).astype(np.uint8)[..., None], 3, axis=2)
        pics.append((frames[i].image, image, mask, novel) + ((tsdf_shots[i],) if i in tsdf_shots else ()))
    pic_path = REPO / "docs" / ("views_real_vs_rendered_quick.png" if args.quick else "views_real_vs_rendered.png")
    picture(pics, pic_path, ["real (held out)", "rendered, gap 15", "seen by a source", "novel pose (0.2 m, 10 deg)"]
            + (["TSDF (Open3D), gap 15"] if tsdf_shots else []))

    command = command_line("benchmarks.bench_views") + (" (open3d importable)" if tsdf else "")
    result = {"command": command, "machine": info, "commit": git_commit(), "root": str(args.root),
              "resolution": [160, 120], "held_out_frames": n,
              "gt_warp_l1": level, "summary": summary, "tsdf": tsdf, "by_distance": by_distance, "rendering_cost": cost,
              "rows": rows, "picture": str(pic_path.relative_to(REPO)),
              "wall_seconds": time.perf_counter() - started}
    md = ["# Novel views from the training RGB-D frames (photoloc.data.views)", "",
          f"Real 7-Scenes RedKitchen sample, training split, 160x120; {n} held-out frames "
          f"per row. GT-warp level (L1 of L_P at the ground-truth poses, real consecutive pairs): **{level:.4f}**.",
          "", "| removed neighbours (frames each side) | sources | L1 on seen pixels | L1 whole image (inpainted) | "
          "pixels seen | nearest source | ms per view |", "|---|---|---|---|---|---|---|"]
    for s in summary:
        md.append(f"| {s['gap_frames']} | {s['sources']} | {s['median_l1_valid']:.4f} | {s['median_l1_all']:.4f} | "
                  f"{100 * s['median_coverage']:.1f} % | {s['median_nearest_source_m']:.3f} m, "
                  f"{s['median_nearest_source_deg']:.1f}° | {s['median_ms']:.0f} |")
    md += ["", "By distance to the nearest source (3 sources, all gaps):", "",
           "| nearest source | frames | L1 on seen pixels | pixels seen |", "|---|---|---|---|"]
    for b in by_distance:
        md.append(f"| {b['nearest_source_m']} m | {b['frames']} | {b['median_l1_valid']:.4f} | "
                  f"{100 * b['median_coverage']:.1f} % |")
    if tsdf:
        md += ["", f"Against a fused reconstruction (Open3D {__import__('open3d').__version__} VoxelBlockGrid TSDF, "
               f"{tsdf_rows[0]['voxel_m'] * 100:.0f} cm voxels, all training frames except the held-out one and 15 "
               f"neighbours each side, ray-cast at the held-out pose), {tsdf['frames']} of the same frames:", "",
               "| renderer | L1 on seen pixels | pixels seen | cost |", "|---|---|---|---|",
               f"| splatting, 3 nearest sources (photoloc.data.views) | {tsdf['splat_same_frames_l1_valid']:.4f} | "
               f"{100 * tsdf['splat_same_frames_coverage']:.1f} % | {tsdf['splat_same_frames_ms']:.0f} ms per view |",
               f"| TSDF ray-cast (Open3D) | {tsdf['median_l1_valid']:.4f} | {100 * tsdf['median_coverage']:.1f} % | "
               f"{tsdf['median_fuse_seconds']:.1f} s fusion + {tsdf['median_raycast_ms']:.0f} ms per view |"]
    if cost:
        md += ["", f"Rendering the view pairs of all {cost['pairs']} training pairs ({cost['views']} views, default "
               f"settings): **{cost['seconds']:.1f} s** ({cost['ms_per_view']:.0f} ms per view, one thread), "
               f"{cost['megabytes']:.0f} MB in memory / in the cache; median {100 * cost['median_coverage']:.1f} % of "
               "the pixels seen by a source."]
    md += ["", f"Picture: [{pic_path.name}](../../docs/{pic_path.name}). Wall time {result['wall_seconds']:.0f} s."]
    write_results(None, "views_quick" if args.quick else "views", result, "\n".join(md))
    return 0


if __name__ == "__main__":
    run(main)
