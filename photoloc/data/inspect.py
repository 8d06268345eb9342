"""`photoloc info` and `photoloc import` for recordings read as they are (photoloc.data.formats).

describe(data): per recording the frames kept and skipped (why), the training pairs at data.gap kept and
skipped (identical colour files: the stream repeated an image), pairs that span skipped frames, the time span,
the path length, the intrinsics, and depth coverage / range over up to 20 frames with the depth-unit check's
verdict. import_recordings(data, OUT): a 7-Scenes-layout copy (module photoloc.data.sevenscenes) with
camera.json, written whole through photoloc.data.files.write_folder_atomic.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np
from PIL import Image

from photoloc.data.camera import CAMERA_JSON, Calibration
from photoloc.data.depth import depth_m_to_mm
from photoloc.data.depthunit import check_depth_unit
from photoloc.data.files import write_folder_atomic
from photoloc.data.formats import data_folder, find, require_poses_of
from photoloc.data.recording import (
    RecordingSettings,
    depth_coverage,
    open_recordings,
    select,
    settings_from_config,
)
from photoloc.errors import DataError

__all__ = ["describe", "format_description", "import_recordings"]


def _file_digest(path: Path) -> str:
    try:
        return hashlib.sha1(path.read_bytes()).hexdigest()
    except OSError as exc:
        raise DataError(f"cannot read ({exc.strerror or exc})", path) from None


def describe(data: object, depth_samples: int = 20) -> dict:
    """What the recordings of a data section hold (module docstring); a JSON-able dict."""
    d = data if isinstance(data, dict) else __import__("dataclasses").asdict(data)
    options, _ = settings_from_config(d)
    gap = int(d.get("gap", 1))
    recordings = find(d)
    folder = data_folder(d)
    unchecked = RecordingSettings(**{**__import__("dataclasses").asdict(options), "check_depth": False})
    store = open_recordings(recordings, "all", unchecked, scene=folder.name, scene_dir=folder, use_cache=False,
                            progress=False)
    out = {"folder": str(folder), "format": d.get("dataset"), "recordings": []}
    for rec in recordings:
        s = rec.summary
        n = len(rec.color_paths)
        digests = ([rec.frames.digest(i) for i in range(n)] if rec.frames is not None  # a bag's messages
                   else [_file_digest(p) for p in rec.color_paths])
        pairs = [(i - gap, i) for i in range(gap, n)]
        repeated = sum(digests[a] == digests[b] for a, b in pairs)
        steps = np.diff(rec.timestamps)
        typical = float(np.median(steps)) if len(steps) else 0.0
        spanning = int(np.count_nonzero(steps > 1.5 * typical)) if gap == 1 and len(steps) else 0
        idx = np.unique(np.linspace(0, n - 1, min(depth_samples, n)).astype(int))
        cover, values = [], []
        for i in idx:
            depth = store.depth_m(rec, int(i))
            cover.append(depth_coverage(depth))
            values.append(depth[np.isfinite(depth) & (depth > 0)])
        v = np.concatenate(values) if values else np.zeros(0)
        median = float(np.median(v)) if v.size else None
        unit = check_depth_unit(store, rec)  # the warp where there are poses, else the range: which one is said
        s.update({
            "pairs": {"gap": gap, "kept": len(pairs) - repeated, "skipped_identical_colour": int(repeated),
                      "spanning_skipped_frames": spanning},
            "frame_interval_s": typical,
            "split": {k: int(len(select(rec, k, options))) for k in ("train", "test")},
            "depth": {"frames_sampled": int(len(idx)), "coverage_mean": float(np.mean(cover)),
                      "coverage_min": float(np.min(cover)),
                      "min_m": float(v.min()) if v.size else None, "median_m": median,
                      "p95_m": float(np.percentile(v, 95)) if v.size else None,
                      "max_m": float(v.max()) if v.size else None,
                      "unit_check": unit.describe(), "unit_check_method": unit.method,
                      "unit_check_ok": unit.ok, "unit_check_losses": {f"x{k:g}": v for k, v in unit.losses.items()},
                      "better_depth_factor": unit.better_factor},
        })
        out["recordings"].append(s)
    return out


def format_description(info: dict) -> str:
    """describe()'s dict as a few lines per recording."""
    lines = [f"{info['folder']} ({info['format']}): {len(info['recordings'])} recording(s)"]
    for s in info["recordings"]:
        k, dep, p = s["intrinsics"], s["depth"], s["pairs"]
        skipped = ", ".join(f"{v} {r}" for r, v in s["skipped"].items() if v) or "none"
        lines += [
            f"  {s['recording']}: {s['frames']} frames kept (train {s['split']['train']}, test {s['split']['test']}), "
            f"skipped: {skipped}",
            f"    pairs at gap {p['gap']}: {p['kept']} kept, {p['skipped_identical_colour']} skipped (identical colour"
            f" files), {p['spanning_skipped_frames']} spanning skipped frames",
            f"    time span {s['time_span_s']:.2f} s (frame interval {1000 * s['frame_interval_s']:.1f} ms), "
            + (f"path length {s['path_length_m']:.3f} m" if s["path_length_m"] is not None else
               "no poses (estimate them: photoloc map build ... --poses estimate)"),
            f"    intrinsics {k['width']}x{k['height']} fx {k['fx']:g} fy {k['fy']:g} cx {k['cx']:g} cy {k['cy']:g}"
            + (f", distortion {s['distortion']} (undistorted)" if s["distortion"] else ", no distortion")
            + (f", calibration {s['calibration']}" if s.get("calibration") else "")
            + f"; depth {s['depth_scale_m_per_unit']:g} m per unit",
            f"    depth over {dep['frames_sampled']} frames: coverage {100 * dep['coverage_mean']:.1f} % (min "
            f"{100 * dep['coverage_min']:.1f} %), range "
            + (f"{dep['min_m']:.2f}-{dep['max_m']:.2f} m, median {dep['median_m']:.2f} m" if dep["median_m"] else "-")
            + f"; unit check: {dep['unit_check']}",
        ]
        if s.get("depth_time_gap_s"):
            gap = s["depth_time_gap_s"]
            lines.append(f"    colour-depth time gap: median {1000 * gap['median']:.1f} ms, max "
                         f"{1000 * gap['max']:.1f} ms")
        if s.get("realsense"):
            rs, dk = s["realsense"], s["realsense"]["depth_intrinsics"]
            shift = np.round(np.asarray(rs["depth_to_color"])[:3, 3], 4).tolist()
            lines.append(f"    RealSense SDK bag ({rs['device'] or 'device not named'}): colour "
                         f"{rs['fps']['color']:g} Hz, depth {rs['fps']['depth']:g} Hz in its own camera "
                         f"{dk['width']}x{dk['height']} fx {dk['fx']:g} (registered to colour), depth unit "
                         f"{rs['depth_unit_m']:g} m, depth-to-colour translation {shift} m")
    return "\n".join(lines)


def _png(array: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(array).save(buf, format="PNG", compress_level=1)
    return buf.getvalue()


def import_recordings(data: object, out: str | Path, overwrite: bool = False) -> Path:
    """Write the recordings of a data section as a 7-Scenes-layout scene OUT (returns it): per recording its
    train frames as seq-(2k+1) and its test frames as seq-(2k+2) (the reader's time-block split; TrainSplit.txt
    / TestSplit.txt list them), frame-XXXXXX.color.png (undistorted where the camera has distortion),
    .depth.png (uint16 mm), .pose.txt (camera-to-world of the colour camera), seq-NN/groundtruth.txt (TUM
    trajectory with the recording's timestamps), camera.json (registered depth) and import.json (source and
    skipped counts). OUT is written whole or not at all; an existing OUT is replaced only with `overwrite` and
    only if it holds import.json (a folder photoloc import wrote)."""
    import dataclasses

    from photoloc.data.frames import FrameSettings
    from photoloc.data.tum import trajectory_text

    d = data if isinstance(data, dict) else dataclasses.asdict(data)
    out = Path(out).absolute()
    if out.exists():
        if not overwrite:
            raise DataError("already exists (add --overwrite to replace a folder photoloc import wrote)", out)
        if not (out / "import.json").is_file():
            raise DataError("exists and was not written by photoloc import (no import.json): not replaced", out)
    options, _ = settings_from_config(d)
    recordings = find(d)
    require_poses_of(recordings, d.get("dataset", ""), "photoloc import")
    folder = data_folder(d)
    w, h = recordings[0].intrinsics.size
    store = open_recordings(recordings, "all", options, FrameSettings(w, h), scene=folder.name, scene_dir=folder,
                            use_cache=False, progress=False)

    def write(tmp: Path) -> None:
        train_seqs, test_seqs = [], []
        for k, rec in enumerate(recordings):
            for part, number in (("train", 2 * k + 1), ("test", 2 * k + 2)):
                idx = select(rec, part, options)
                if len(idx) == 0:
                    continue
                (train_seqs if part == "train" else test_seqs).append(number)
                seq = tmp / f"seq-{number:02d}"
                seq.mkdir()
                for j, i in enumerate(idx):
                    record = next(r for r in store.records if r.sequence == rec.name and r.frame == int(i))
                    frame = store._load_frame(record)
                    stem = seq / f"frame-{j:06d}"
                    (stem.parent / f"{stem.name}.color.png").write_bytes(_png(frame.image))
                    (stem.parent / f"{stem.name}.depth.png").write_bytes(_png(depth_m_to_mm(frame.depth)))
                    np.savetxt(stem.parent / f"{stem.name}.pose.txt", frame.pose, fmt="%.9f")
                (seq / "groundtruth.txt").write_text(trajectory_text(
                    rec.timestamps[idx], rec.poses[idx], f"{rec.name} ({part}), photoloc import"))
        (tmp / "TrainSplit.txt").write_text("".join(f"sequence{n}\n" for n in train_seqs))
        (tmp / "TestSplit.txt").write_text("".join(f"sequence{n}\n" for n in test_seqs))
        (tmp / CAMERA_JSON).write_text(json.dumps(Calibration.registered(store.calibration.color).to_dict(),
                                                  indent=2) + "\n")
        (tmp / "import.json").write_text(json.dumps({
            "source": str(folder), "format": d.get("dataset"), "recording": dataclasses.asdict(options),
            "recordings": [{**r.summary, "sequences": [2 * k + 1, 2 * k + 2]} for k, r in enumerate(recordings)],
        }, indent=2) + "\n")

    return write_folder_atomic(out, write, f"the imported scene {out.name}")
