"""What `photoloc map build --poses estimate` writes: the photoloc map of the mapped frames (the same format,
built by photoloc.maploc.map.build_map with the estimated poses), and beside its arrays

    MAP/trajectory.txt       every mapped frame, TUM format `timestamp tx ty tz qx qy qz qw` (camera-to-world,
                             the first frame's camera at the origin)
    MAP/trajectory-segment-S.txt   each segment never joined to the main one, in its own frame
    MAP/segment-S/           ... and of those with SEGMENT_MAP_MIN_FRAMES frames or more, their own photoloc map
                             (in their own frame; `photoloc localize --map MAP/segment-S`)
    MAP/mapping.json         the Mapper's report (keyframes, edges, loops found / accepted, segments,
                             residuals before / after, seconds per stage)
    MAP/mapping.md           the same, readable
    MAP/trajectory.png       top-down plot of the trajectory, keyframes and loop edges (matplotlib, Agg)

The whole folder is written as a partial folder and renamed into place (photoloc.data.files.write_folder_atomic):
Ctrl-C leaves no partial map.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path

import numpy as np

from photoloc.data.files import write_folder_atomic
from photoloc.errors import DataError
from photoloc.mapping.intrinsics import intrinsics_line
from photoloc.mapping.mapper import MappingResult, frame_timestamps

__all__ = ["MAPPING_FILES", "SEGMENT_MAP_MIN_FRAMES", "PosedStore", "check_mapping_target", "map_and_write",
           "mapping_entry", "plot_trajectory", "report_markdown", "write_mapping"]

MAPPING_FILES = ("trajectory.txt", "mapping.json", "mapping.md", "trajectory.png")
SEGMENT_MAP_MIN_FRAMES = 10  #: an unjoined segment this long gets its own map (shorter: its trajectory only)


def mapping_entry(path: Path) -> bool:
    """Whether `path`, inside a map folder, is what write_mapping writes beside the map's arrays: the trajectory,
    the report, a segment's trajectory, a segment's map (a replaceable photoloc map itself)."""
    from photoloc.maploc.map import check_map_target

    name = path.name
    if path.is_file():
        return name in MAPPING_FILES or (name.startswith("trajectory-segment-") and name.endswith(".txt"))
    if path.is_dir() and name.startswith("segment-") and name[8:].isdigit():
        try:
            check_map_target(path, False, mapping_entry)
        except DataError:
            return False
        return True
    return False


def check_mapping_target(out: str | os.PathLike, overwrite: bool = False) -> None:
    """Whether `out` may be (re)placed by write_mapping (photoloc.maploc.map.check_map_target, with the mapping's
    own files: a mapped map is replaced like a map) -> DataError naming it if not. Before the mapping, not after."""
    from photoloc.maploc.map import check_map_target

    check_map_target(Path(out), overwrite, mapping_entry)


class PosedStore:
    """A FrameStore's frames `indices` with `poses` (Kx4x4 c2w) instead of its own: what build_map reads
    (frame, records, calibration, settings, scene_dir, split, len)."""

    def __init__(self, store, indices: np.ndarray, poses: np.ndarray):
        self._store = store
        self._indices = [int(i) for i in indices]
        self._poses = np.asarray(poses, np.float64)
        self.records = [store.records[i] for i in self._indices]

    def __getattr__(self, name):
        return getattr(self._store, name)

    def __len__(self) -> int:
        return len(self._indices)

    def frame(self, i: int):
        return dataclasses.replace(self._store.frame(self._indices[i]), pose=self._poses[i].copy())

    def image(self, i: int) -> np.ndarray:
        return self._store.image(self._indices[i])

    def poses(self) -> np.ndarray:
        return self._poses.copy()


def report_markdown(report: dict) -> str:
    """The Mapper's report as readable Markdown."""
    r = report
    res = r["residuals"]
    lines = ["# Mapping report (photoloc.mapping)", "",
             f"- frames: {r['frames']}, in the map: {r['tracked_in_main']}, lost: {r['lost']}",
             f"- frames by method: {r['frames_by_method']}",
             f"- keyframes: {r['keyframes']}; edges: {r['edges']}",
             f"- loops: {r['loops']['candidates']} candidates retrieved, {r['loops']['verified']} verified by PnP, "
             f"{r['loops']['accepted']} accepted ({r['loops']['rejected_jump']} rejected: too far from the estimate)"
             + "".join(f"; {n} {kind} edges dropped after the pose graph (it contradicts them)"
                       for kind, n in (r.get("edges_rejected_by_pose_graph") or {}).items()),
             f"- relocalizations: {r['relocalizations']}; frames without depth: {r['frames_without_depth']}",
             f"- segments: {len(r['segments'])}" + (", NOT joined to the main one: " + "; ".join(
                 f"segment {s['segment']} ({s['frames']} frames" + (f", its own map {s['map']})" if s.get("map")
                                                                     else ")") for s in r["unjoined_segments"])
                 if r["unjoined_segments"] else " (all joined)"),
             "", "## Residuals", "",
             f"- tracking PnP reprojection error, median: {_f(res['tracking_pnp_px_median'])} px "
             f"(inlier threshold {res['pnp_threshold_px']} px; near it: wrong intrinsics or depth)",
             f"- depth agreement of the keyframe edges, median |z moved - z measured| / z: "
             f"{_f(res.get('edge_depth_relative_median'))} (the depth's noise; wrong intrinsics or depth scale raise "
             "it)"]
    pg = res.get("pose_graph")
    if pg:
        lines.append(f"- pose graph error: {_f(pg['error_before'])} -> {_f(pg['error_after'])} ({pg['edges']} edges)")
    ba = res.get("bundle_adjustment")
    if ba and ba.get("points"):
        lines.append(f"- bundle adjustment: {ba['points']} points, {ba['observations']} observations, reprojection "
                     f"RMS {_f(ba['reprojection_rms_px_before'])} -> {_f(ba['reprojection_rms_px_after'])} px")
    shutter = r.get("rolling_shutter") or {}
    if shutter.get("readout_s") is not None:
        how = "estimated: least BA reprojection RMS" if shutter.get("estimated") else "given"
        lines.append(f"- rolling shutter: readout {_f(1000 * shutter['readout_s'])} ms ({how}; 0: a global shutter), "
                     f"{shutter['frames_resolved']} frames re-solved at their middle row's instant")
        if shutter.get("estimated"):
            lines.append("  - BA reprojection RMS by readout: " + ", ".join(
                f"{1000 * float(k):.0f} ms {v:.3f} px" for k, v in shutter["estimated"]["rms_px_by_readout_s"].items()))
    if r.get("intrinsics"):
        lines.append("- " + intrinsics_line(r["intrinsics"]))
    if r.get("photometric"):
        p = r["photometric"]
        lines.append(f"- photometric edges: {p['edges']}, cost {_f(p['cost_before_mean'])} -> "
                     f"{_f(p['cost_after_mean'])}, median shift {_f(p['shift_m_median'] * 1000)} mm / "
                     f"{_f(p['shift_deg_median'])} deg")
    lines += ["", "## Seconds per stage", "", "| stage | s |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in r["seconds"].items()]
    lines += ["", f"{r['frames_per_s']} frames/s end to end", ""]
    return "\n".join(lines)


def _f(x) -> str:
    return "n/a" if x is None else f"{x:.3g}"


def plot_trajectory(result: MappingResult, path: Path, title: str = "") -> None:
    """Top-down (x-z of the first camera: x right, z forward) plot of the frames' positions, the keyframes and the
    loop edges, to `path` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    P = result.poses[result.tracked][:, :3, 3]
    ax.plot(P[:, 0], P[:, 2], "-", lw=1, color="tab:blue", label="frames")
    K = result.keyframe_poses[:, :3, 3]
    ok = np.all(np.isfinite(K), axis=1)
    ax.plot(K[ok, 0], K[ok, 2], "o", ms=3, color="tab:orange", label="keyframes")
    loops = [(a, b) for a, b, kind in result.edges if kind == "loop"]
    for n, (a, b) in enumerate(loops):
        if ok[a] and ok[b]:
            ax.plot([K[a, 0], K[b, 0]], [K[a, 2], K[b, 2]], "-", lw=0.8, color="tab:red",
                    label="loop edges" if n == 0 else None)
    ax.plot([0], [0], "k*", ms=10, label="first frame")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(title or f"{int(result.tracked.sum())} frames, {len(result.keyframes)} keyframes, {len(loops)} loops")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_mapping(store, result: MappingResult, out: str | os.PathLike, build=None, progress: bool = True,
                  overwrite: bool = False) -> Path:
    """Write the map of `store`'s frames with the estimated poses (the main segment's) into `out`, with
    trajectory.txt, mapping.json / .md and trajectory.png (module docstring); all or nothing.
    build(posed_store, folder, readout_s): how the map is built (default: build_map with MapConfig()), with the
    readout the mapper used (its estimate; 0: none). Each of result.report's unjoined segments gains "map" (its
    own map's folder name in `out`, or None) and, where its build was refused, "map_refused" (why)."""
    from photoloc.data.tum import trajectory_text
    from photoloc.maploc.map import MapConfig, build_map

    out = Path(out)
    check_mapping_target(out, overwrite)
    frames = result.frames_in_main()
    if len(frames) == 0:
        raise DataError("the mapper found no pose for any frame: nothing to build", out)
    times, recorded = frame_timestamps(store)
    report = dict(result.report, timestamps="recording" if recorded else "frame index / 30 Hz")
    readout = float((report.get("rolling_shutter") or {}).get("readout_s") or 0.0)

    def build_into(indices: np.ndarray, poses: np.ndarray, folder: Path) -> None:
        posed = PosedStore(store, indices, poses)
        if build is None:
            build_map(posed, folder, MapConfig(readout_s=readout), progress=progress, overwrite=True)
        else:
            build(posed, folder, readout)

    def write(tmp: Path) -> None:
        build_into(frames, result.poses[frames], tmp)
        (tmp / "trajectory.txt").write_text(trajectory_text(times[frames], result.poses[frames],
                                                            "photoloc map build --poses estimate"))
        for s, poses in result.segment_poses.items():
            sel = np.flatnonzero(result.segment == s)
            (tmp / f"trajectory-segment-{s}.txt").write_text(
                trajectory_text(times[sel], poses[sel], f"segment {s}, not joined to the main one: its own frame"))
            entry = next(u for u in report["unjoined_segments"] if u["segment"] == s)
            entry["map"] = None
            if len(sel) >= SEGMENT_MAP_MIN_FRAMES:  # its own map: its frames can be localized, in its own frame
                try:
                    build_into(sel, poses[sel], tmp / f"segment-{s}")
                    entry["map"] = f"segment-{s}"
                except DataError as e:  # e.g. no 3D point: the main map does not depend on it
                    entry["map_refused"] = str(e)
        (tmp / "mapping.json").write_text(json.dumps(report, indent=2, default=_json))
        (tmp / "mapping.md").write_text(report_markdown(report))
        plot_trajectory(result, tmp / "trajectory.png")

    write_folder_atomic(out, write, f"the map {out.name}")
    return out


def _json(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


def map_and_write(root, scene: str | None, split: str, out: str | os.PathLike, build=None, store=None,
                  overwrite: bool = False, cfg=None, progress: bool = True) -> MappingResult:
    """`photoloc map build --poses estimate`: map `store` (else ROOT/scene's split of a 7-Scenes-layout scene at
    its colour size, depth registered; its pose files are not used) with the Mapper, write `out` (write_mapping)
    and print the report's summary."""
    from photoloc.mapping.mapper import Mapper, MapperConfig

    check_mapping_target(out, overwrite)  # before the mapping, not after it
    if store is None:
        from photoloc.maploc.map import scene_store

        store = scene_store(root, scene, split, progress)
    result = Mapper(cfg or MapperConfig()).run(store, progress=progress)
    write_mapping(store, result, out, build, progress=progress, overwrite=overwrite)
    r = result.report
    print(f"mapped {r['tracked_in_main']} of {r['frames']} frames ({r['lost']} lost), {r['keyframes']} keyframes, "
          f"loops {r['loops']['accepted']} accepted of {r['loops']['candidates']} candidates"
          + "".join(f" ({n} {kind} edges dropped after the pose graph)"
                    for kind, n in (r.get("edges_rejected_by_pose_graph") or {}).items())
          + f", {len(r['unjoined_segments'])} segments not joined; {r['frames_per_s']} frames/s")
    readout = (r.get("rolling_shutter") or {}).get("readout_s")
    if readout is not None:
        how = "estimated" if r["rolling_shutter"]["estimated"] else "given"
        print(f"rolling shutter: readout {1000 * readout:.0f} ms ({how}; 0: a global shutter)")
    if (r.get("intrinsics") or {}).get("suspect"):
        print(intrinsics_line(r["intrinsics"]))
    for s in result.report["unjoined_segments"]:
        own = (f"; its own map in {s['map']}" if s.get("map") else
               f"; too short for a map of its own (< {SEGMENT_MAP_MIN_FRAMES} frames)" if "map_refused" not in s else
               f"; no map of its own ({s['map_refused']})")
        print(f"  segment {s['segment']}: frames {s['first_frame']}-{s['last_frame']} ({s['frames']}) never joined "
              f"the main one: left out of the map, its trajectory in trajectory-segment-{s['segment']}.txt{own}")
    print(f"wrote {out} (trajectory.txt, mapping.json, mapping.md, trajectory.png)")
    return result
