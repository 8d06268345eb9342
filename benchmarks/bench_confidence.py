"""Is the map localizer's confidence calibrated (issue 18)? The share of answers within 10 cm / 10 deg among
those at or above each confidence level, on every benchmark set, and the fit of the confidence's weights.

    .venv/bin/python -m benchmarks.bench_confidence --fit --every 2   # tuning sets -> LocalizerConfig weights
    .venv/bin/python -m benchmarks.bench_confidence --every 2         # the reliability table on the test sets
    .venv/bin/python -m benchmarks.bench_confidence --calibration-tune --every 2  # the intrinsics check's statistics
    .venv/bin/python -m benchmarks.bench_confidence --calibration --every 5       # wrong-calibration rows (issue 29)

Tuning sets (--fit; never the test split): the real sample with map = training split minus its last sequence,
queries = that sequence; a synthetic room (320x240, 3 sequences) with map = sequence 1, queries = sequence 2.
Test sets: the real sample's test split against the map of its training split; the synthetic room's sequence 3
against the map of sequences 1-2; and queries from ANOTHER scene (the synthetic room's against the real map, the
real test split against the synthetic map), which must get confidence ~0. Every --every-th query of the real
sets (the synthetic sets are 30 queries each, all used).
Wrong calibrations (issue 29): the same queries given a wrong K (focal x 0.9, 1.1, 0.75, 1.25; principal point
+100 px in x and y at 640 px width, scaled with the width), per frame (MapLocalizer) and as a stream (Tracker,
every frame of the query sequences), on the real test split, a second synthetic room ("synth-b", seed 1: map =
its sequence 1, queries = its sequence 2; the test sequence of the first room localizes nowhere) and the TUM
fr1/rpy sample (map = its first 2 s, queries = the last 2 s, "ros" calibration; skipped when absent).
--calibration-tune records the check's statistics (photoloc.maploc.calibration) on the tuning sets only.
The confidence is recomputed from each answer's recorded evidence with LocalizerConfig.confidence (the same
function), so one localization run serves the fit and the table.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from benchmarks.common import REPO, command_line, default_root, machine, write_results
from photoloc.data.cache import FrameStore
from photoloc.data.camera import load_calibration
from photoloc.data.frames import FrameSettings
from photoloc.data.sevenscenes import list_frames
from photoloc.maploc import LocalizerConfig, Map, MapConfig, MapLocalizer, build_map
from photoloc.maploc.evaluate import localize_store
from photoloc.maploc.localizer import PnPEvidence

SYNTH = dict(width=320, height=240, sequences=3, frames=30, test_sequences=(3,))
LEVELS = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95]
RIGHT_M, RIGHT_DEG = 0.10, 10.0


def store(root: Path, scene: str, records, name: str) -> FrameStore:
    calibration = load_calibration(root / scene)
    W, H = calibration.color.size
    return FrameStore.from_records(records, calibration, FrameSettings(W, H), progress=False, split=name)


def scenes(args) -> dict[str, Callable[[], tuple[FrameStore, FrameStore]]]:
    """name -> a function giving (map frames, query frames), for the real sample and the synthetic room (the
    stores open, and cache their frames, only when asked for)."""
    from photoloc.data.synth import SynthConfig, write_scene

    real, synth = args.root, args.work / "synth"
    if not (synth / "room" / "TrainSplit.txt").is_file():
        write_scene(synth, "room", SynthConfig(**SYNTH), seed=0)
    train = list_frames(real, "redkitchen", "train")
    last = train[-1].sequence
    test = list_frames(real, "redkitchen", "test")
    strain = list_frames(synth, "room", "train")
    first = strain[0].sequence
    other = args.work / "synth-seed1"  # a second room (seed 1) for the calibration rows: not the tuning room
    if getattr(args, "calibration", False) and not (other / "room" / "TrainSplit.txt").is_file():
        write_scene(other, "room", SynthConfig(**SYNTH), seed=1)
    return {
        "synth-b": lambda: (store(other, "room", [r for r in list_frames(other, "room", "train") if r.sequence ==
                                                   list_frames(other, "room", "train")[0].sequence], "train-map"),
                            store(other, "room", [r for r in list_frames(other, "room", "train") if r.sequence !=
                                                   list_frames(other, "room", "train")[0].sequence], "tune")),
        "real-tune": lambda: (store(real, "redkitchen", [r for r in train if r.sequence != last], "train-map"),
                              store(real, "redkitchen", [r for r in train if r.sequence == last][::args.every],
                                    "tune")),
        "real": lambda: (store(real, "redkitchen", train, "train"),
                         store(real, "redkitchen", test[::args.every], "test")),
        "synth-tune": lambda: (store(synth, "room", [r for r in strain if r.sequence == first], "train-map"),
                               store(synth, "room", [r for r in strain if r.sequence != first], "tune")),
        "synth": lambda: (store(synth, "room", strain, "train"),
                          store(synth, "room", list_frames(synth, "room", "test"), "test")),
    }


def code_digest() -> str:
    """SHA-256 (12 hex) of photoloc/maploc's sources: what a set's records depend on."""
    import hashlib

    h = hashlib.sha256()
    for path in sorted((REPO / "photoloc" / "maploc").glob("*.py")):
        h.update(path.read_bytes())
    return h.hexdigest()[:12]


def open_or_build(path: Path, frames: FrameStore) -> Map:
    from benchmarks.common import reusable_map

    return reusable_map(path, frames) or build_map(frames, path, MapConfig(), progress=False)


def run_set(the_map: Map, queries: FrameStore) -> list[dict]:
    """Localize every query with the default LocalizerConfig -> one record per query (evidence and error)."""
    localizer = MapLocalizer(the_map, None, LocalizerConfig())
    pred, results = localize_store(localizer, queries, progress=False)
    t, r = pred.errors()
    return [{"stage": res.stage, "inliers": res.inliers, "coverage": res.coverage, "residual": res.residual,
             "confidence": res.confidence, "error_m": float(te), "error_deg": float(re),
             "right": bool(te < RIGHT_M and re < RIGHT_DEG), "ms": res.timings_ms.get("total")}
            for res, te, re in zip(results, t, r)]


def confidence(rec: dict, cfg: LocalizerConfig) -> float:
    if not rec["stage"].startswith("pnp"):
        return 0.0
    return cfg.confidence(PnPEvidence(rec["inliers"], rec["coverage"], rec["residual"]))


def fit(records: list[dict], l2: float = 1e-2) -> tuple[float, ...]:
    """Logistic regression of `right` on (1, ln inliers, coverage, residual) over PnP answers (scipy)."""
    from scipy.optimize import minimize

    pnp = [r for r in records if r["stage"].startswith("pnp")]
    X = np.array([[1.0, math.log(r["inliers"]), r["coverage"], r["residual"]] for r in pnp])
    y = np.array([r["right"] for r in pnp], np.float64)

    def loss(b):
        z = X @ b
        return float(np.mean(np.logaddexp(0, z) - y * z) + l2 * np.sum(b[1:] ** 2))

    b = minimize(loss, np.zeros(4), method="BFGS").x
    return tuple(round(float(v), 3) for v in b)


def table(records: list[dict], cfg: LocalizerConfig) -> list[dict]:
    conf = np.array([confidence(r, cfg) for r in records])
    right = np.array([r["right"] for r in records])
    rows = []
    for level in LEVELS + [cfg.unsure_below]:
        above = conf >= level if level > 0 else np.ones(len(conf), bool)
        rows.append({"level": level, "answers": int(above.sum()), "share_answered": float(above.mean()),
                     "right": float(right[above].mean()) if above.any() else None})
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=None, help="the real 7-Scenes sample (default: the shared one)")
    p.add_argument("--work", type=Path, default=REPO / "runs" / "bench_confidence", help="maps and the synthetic room")
    p.add_argument("--every", type=int, default=1, help="every n-th query of the real sets")
    p.add_argument("--fit", action="store_true", help="localize the tuning sets and fit the confidence weights")
    p.add_argument("--only", help="comma-separated maps (real, synth, real-tune, synth-tune): localize and cache "
                                  "only their sets, write no result")
    p.add_argument("--calibration", action="store_true", help="wrong-calibration rows on the test sets (issue 29)")
    p.add_argument("--calibration-tune", action="store_true", help="the intrinsics check's statistics on the "
                                                                   "tuning sets")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=REPO / "benchmarks" / "results")
    args = p.parse_args(argv)
    import cv2
    import torch

    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    args.root = args.root or default_root()
    args.work.mkdir(parents=True, exist_ok=True)
    if args.calibration or args.calibration_tune:
        return calibration_main(args, argv)
    wall = time.perf_counter()
    sets = scenes(args)
    cfg = LocalizerConfig()
    info = {"machine": machine(), "command": command_line("benchmarks.bench_confidence", argv),
            "settings": {"every": args.every, "right": f"< {RIGHT_M} m and < {RIGHT_DEG} deg",
                         "confidence_weights": list(cfg.confidence_weights), "unsure_below": cfg.unsure_below,
                         "min_inliers": cfg.min_inliers, "min_coverage": cfg.min_coverage},
            "sets": {}}
    maps = {}
    names = ["real-tune", "synth-tune"] if args.fit else ["real", "synth"]
    plan = [(name, name, name) for name in names]
    if not args.fit:  # queries of another scene against each map
        plan += [("other: synth queries -> real map", "real", "synth"), ("other: real queries -> synth map", "synth",
                                                                          "real")]
    if args.only:  # localize (and cache) only the sets that use these maps, e.g. while another map builds
        plan = [step for step in plan if step[1] in args.only.split(",")]
    for name in {step[1] for step in plan}:
        maps[name] = open_or_build(args.work / f"{name}.map", sets[name]()[0])
    for label, map_name, query_name in plan:
        started = time.perf_counter()
        every = args.every if query_name.startswith("real") else 1
        cache = args.work / f"records-{map_name}-{query_name}-every{every}-{code_digest()}.json"
        if cache.is_file():  # the same code's localization of the same set (another invocation ran it)
            records = json.loads(cache.read_text())
        else:
            records = run_set(maps[map_name], sets[query_name]()[1])
            cache.write_text(json.dumps(records))
        info["sets"][label] = {"map": map_name, "queries": query_name, "n": len(records), "records": records,
                               "seconds": round(time.perf_counter() - started, 1)}
        print(f"{label}: {len(records)} queries, {sum(r['right'] for r in records)} right", flush=True)
    if args.only:
        return 0
    if args.fit:
        everything = [r for s in info["sets"].values() for r in s["records"]]
        info["fit"] = {"confidence_weights": list(fit(everything)), "pnp_answers": sum(
            r["stage"].startswith("pnp") for r in everything)}
        cfg = LocalizerConfig(confidence_weights=tuple(info["fit"]["confidence_weights"]))
        wrong = [confidence(r, cfg) for r in everything if not r["right"]]
        # the threshold: the first 0.01 step above every wrong tuning answer (all answers above it were right)
        info["fit"]["unsure_below"] = round(math.floor(100 * max(wrong + [0.5])) / 100 + 0.01, 2)
        print("fitted confidence_weights:", info["fit"]["confidence_weights"], "unsure_below:",
              info["fit"]["unsure_below"], flush=True)
        cfg = LocalizerConfig(confidence_weights=cfg.confidence_weights, unsure_below=info["fit"]["unsure_below"])
    for s in info["sets"].values():
        s["table"] = table(s["records"], cfg)
    info["wall_seconds"] = round(time.perf_counter() - wall, 1)
    stem = "confidence_fit" if args.fit else "confidence"
    write_results(args.out, stem, info, markdown(info, cfg))
    plot(info, args.out / f"{stem}.png", cfg)
    return 0


def plot(info: dict, path: Path, cfg: LocalizerConfig) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for label, s in info["sets"].items():
        rows = [r for r in s["table"][:-1]]
        a.plot([r["level"] for r in rows], [100 * r["right"] if r["right"] is not None else np.nan for r in rows],
               marker="o", label=label)
        b.plot([r["level"] for r in rows], [100 * r["share_answered"] for r in rows], marker="o", label=label)
    for ax in (a, b):
        ax.axvline(cfg.unsure_below, color="k", ls="--", lw=1)
        ax.set_xlabel("confidence level")
    a.axhline(99, color="r", ls=":", lw=1)
    a.set_ylabel("% of answers >= level within 10 cm / 10 deg")
    b.set_ylabel("% of queries answered >= level")
    a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def markdown(info: dict, cfg: LocalizerConfig) -> str:
    lines = ["# Map localizer: confidence calibration" + (" (fit on the tuning sets)" if "fit" in info else ""), "",
             f"Right = within 10 cm and 10 deg of the ground truth. Confidence weights "
             f"{list(cfg.confidence_weights)}, unsure below {cfg.unsure_below}; every {info['settings']['every']}"
             "-th query. Each cell: share of the answers at or above the level that are right (answers at or above "
             "it).", ""]
    levels = [r["level"] for r in next(iter(info["sets"].values()))["table"]]
    lines += ["| set | queries | " + " | ".join(f">= {lv:g}" for lv in levels[:-1]) + f" | >= {levels[-1]:g} (sure) |",
              "|---|---:|" + "---:|" * len(levels)]
    for label, s in info["sets"].items():
        cells = [f"{100 * r['right']:.1f}% ({r['answers']})" if r["right"] is not None else f"- ({r['answers']})"
                 for r in s["table"]]
        lines.append(f"| {label} | {s['n']} | " + " | ".join(cells) + " |")
    if "fit" in info:
        lines += ["", f"Fitted weights (bias, ln inliers, coverage, residual): {info['fit']['confidence_weights']} "
                      f"over {info['fit']['pnp_answers']} PnP answers of the tuning sets; unsure below "
                      f"{info['fit']['unsure_below']} (the first 0.01 step above every wrong tuning answer)."]
    mc = info["machine"]
    load = ", ".join(f"{x:.2f}" for x in mc["load_average_at_start"])
    lines += ["", f"Machine: {mc['cpu']}, {mc['cores']} cores, load average at start {load} (shared). "
              f"Wall time {info['wall_seconds']:.0f} s.", "", f"Command: `{info['command']}`", ""]
    return "\n".join(lines)



# --- wrong calibrations (issue 29) ---------------------------------------------------------------------------
#: name -> (focal factor, principal-point offset in px at 640 px width[, crop px at 640 px width from the left and
#: top (another camera: the image cropped, its K the right one for the crop), trust_intrinsics])
WRONG_K = {"right": (1.0, 0.0), "focal -10%": (0.9, 0.0), "focal +10%": (1.1, 0.0), "focal -25%": (0.75, 0.0),
           "focal +25%": (1.25, 0.0), "pp +100 px": (1.0, 100.0), "focal -10%, trusted": (0.9, 0.0, 0, True),
           "another camera (crop 40 px, right K)": (1.0, 0.0, 40, False),
           "another camera (crop 40 px, right K), trusted": (1.0, 0.0, 40, True)}
#: the tuning variants (--calibration-tune): finer, to see where the check starts to see the error
TUNE_K = {"right": (1.0, 0.0), "focal -5%": (0.95, 0.0), "focal +5%": (1.05, 0.0), "focal -10%": (0.9, 0.0),
          "focal +10%": (1.1, 0.0), "focal -25%": (0.75, 0.0), "focal +25%": (1.25, 0.0), "pp +50 px": (1.0, 50.0),
          "pp +100 px": (1.0, 100.0)}
CLOSE_M, CLOSE_DEG = 0.05, 5.0


def wrong_K(K: np.ndarray, width: int, variant: tuple) -> np.ndarray:
    """K with its focal scaled and its principal point moved (px at 640 width, scaled to `width`)."""
    factor, offset = variant[:2]
    out = np.array(K, np.float64)
    out[0, 0] *= factor
    out[1, 1] *= factor
    out[0, 2] += offset * width / 640
    out[1, 2] += offset * width / 640
    return out


def variant_query(image: np.ndarray, K: np.ndarray, variant: tuple) -> tuple[np.ndarray, np.ndarray]:
    """(image, K) of a variant: K made wrong (wrong_K), or the image cropped by variant[2] px (at 640 px width)
    from the left and top with its K moved to match (the right K of another camera, not the map's)."""
    crop = round(variant[2] * image.shape[1] / 640) if len(variant) > 2 else 0
    K = wrong_K(K, image.shape[1], variant)
    if crop:
        image = np.ascontiguousarray(image[crop:, crop:])
        K[0, 2] -= crop
        K[1, 2] -= crop
    return image, K


def _trusted(variant: tuple) -> bool:
    return bool(variant[3]) if len(variant) > 3 else False


def tum_sets(args) -> tuple[Map, FrameStore] | None:
    """The TUM sample's protocol A (map = first 2 s, queries = last 2 s, calibration "ros"), or None."""
    import os

    from photoloc.config import DataConfig
    from photoloc.data.formats import open_dataset
    from photoloc.data.recording import RecordingSettings
    from photoloc.maploc.map import build_scene_map

    root = Path(os.environ.get("PHOTOLOC_TUM_SAMPLE", REPO.parent / "shared" / "data" / "tum-fr1-rpy-sample"))
    if not (root / "rgb.txt").is_file():
        return None
    data = DataConfig(root=str(root), dataset="tum", width=640, height=480,
                      recording=RecordingSettings(calibration="ros", block_s=4.0, test_share=0.5))
    path = args.work / "tum-A.map"
    try:
        the_map = Map.open(path)
    except Exception:
        the_map = build_scene_map(root, "", path, store=open_dataset(data, "train", progress=False, native=True),
                                  progress=False, overwrite=path.exists())
    return the_map, open_dataset(data, "test", progress=False)


def _error(pose: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    from photoloc.poses import rotation_angle_deg

    return float(np.linalg.norm(pose[:3, 3] - gt[:3, 3])), float(rotation_angle_deg(pose[:3, :3], gt[:3, :3]))


def calibration_frames(the_map: Map, queries: FrameStore, variants: dict) -> dict[str, list[dict]]:
    """Every query localized (MapLocalizer.localize, default settings) with each K variant -> variant -> records
    (error, confidence before / after the check, the check's statistics)."""
    localizers = {trust: MapLocalizer(the_map, None, LocalizerConfig(trust_intrinsics=trust))
                  for trust in (False, True)}
    cfg, gt = localizers[False].cfg, queries.poses()
    out: dict[str, list[dict]] = {name: [] for name in variants}
    for i in range(len(queries)):
        frame = queries.frame(i)
        for name, variant in variants.items():
            image, K = variant_query(frame.image, frame.K, variant)
            localizer = localizers[_trusted(variant)]
            cpu = time.process_time()
            res = localizer.localize(image, K)
            cpu = 1000 * (time.process_time() - cpu)
            check_cpu = None
            if res.intrinsics is not None:  # the check's own CPU time (the stage's wall time includes waiting)
                from photoloc.maploc.calibration import check_intrinsics

                size = (image.shape[1], image.shape[0])
                check_cpu = time.process_time()
                for _ in range(3):
                    check_intrinsics(res.points2d, res.points3d, K, size, res.pose)
                check_cpu = 1000 * (time.process_time() - check_cpu) / 3
            te, re = _error(res.pose, gt[i])
            check = res.intrinsics
            before = (cfg.confidence(PnPEvidence(res.inliers, res.coverage, res.residual))
                      if res.stage.startswith("pnp") else 0.0)
            out[name].append({"stage": res.stage, "inliers": res.inliers, "coverage": res.coverage,
                              "residual": res.residual, "confidence": res.confidence, "confidence_unchecked": before,
                              "error_m": te, "error_deg": re, "right": bool(te < RIGHT_M and re < RIGHT_DEG),
                              "close": bool(te < CLOSE_M and re < CLOSE_DEG),
                              "verdict": check.verdict if check else None,
                              "foreign": "not the map's camera" in res.note,
                              "ratio": check.ratio if check else None, "z": list(check.z) if check else None,
                              "F": list(check.F) if check else None,
                              "pp": [check.cx - check.given[2], check.cy - check.given[3]] if check else None,
                              "ms_check": res.timings_ms.get("intrinsics"), "ms": res.timings_ms.get("total"),
                              "cpu_ms": cpu, "check_cpu_ms": check_cpu})
    return out


def calibration_tracks(the_map: Map, queries: FrameStore, variants: dict) -> dict[str, list[dict]]:
    """Every query sequence tracked (Tracker, default settings) with each K variant -> variant -> per frame."""
    from photoloc.maploc.stream import store_sequences
    from photoloc.maploc.tracker import Tracker

    trackers = {trust: Tracker(MapLocalizer(the_map, None, LocalizerConfig(trust_intrinsics=trust)))
                for trust in (False, True)}
    unsure_below = trackers[False].localizer.cfg.unsure_below
    out: dict[str, list[dict]] = {name: [] for name in variants}
    for name, variant in variants.items():
        tracker = trackers[_trusted(variant)]
        for _, frames in store_sequences(queries):
            tracker.reset()
            for frame in frames:
                image, K = variant_query(frame.image, frame.K, variant)
                r = tracker.track(image, frame.timestamp, K)
                te, re = _error(r.pose, frame.gt)
                out[name].append({"state": r.state, "confidence": r.confidence, "error_m": te, "error_deg": re,
                                  "right": bool(te < RIGHT_M and re < RIGHT_DEG),
                                  "close": bool(te < CLOSE_M and re < CLOSE_DEG),
                                  "sure": bool(r.state != "lost" and r.confidence >= unsure_below),
                                  "intrinsics_note": "intrinsics disagree" in r.note, "ms": r.timings_ms["total"]})
    return out


def calibration_rows(records: dict[str, list[dict]], unsure_below: float, tracking: bool) -> list[dict]:
    """Per variant: answers, sure answers, sure answers > 5 cm / 5 deg off, right answers kept, flagged share;
    with "before" (the check off: the confidence unchecked, the tracker's states as it tracked) beside them."""
    rows = []
    for name, recs in records.items():
        if tracking:
            sure = [r["sure"] for r in recs]
            before = [r["state"] != "lost" or r["intrinsics_note"] for r in recs]  # what it claimed before the check
            flagged = sum(r["intrinsics_note"] for r in recs)
        else:
            sure = [r["confidence"] >= unsure_below and r["stage"].startswith("pnp") for r in recs]
            before = [r["confidence_unchecked"] >= unsure_below and r["stage"].startswith("pnp") for r in recs]
            flagged = sum(r["verdict"] == "disagree" or r.get("foreign", False) for r in recs)
        right = [r["right"] for r in recs]
        far = [not r["close"] for r in recs]
        rows.append({"variant": name, "n": len(recs), "flagged": flagged,
                     "sure": int(sum(sure)), "sure_far": int(sum(s and f for s, f in zip(sure, far))),
                     "sure_right": int(sum(s and g for s, g in zip(sure, right))),
                     "sure_before": int(sum(before)) if not tracking else None,
                     "sure_far_before": int(sum(s and f for s, f in zip(before, far))) if not tracking else None,
                     "sure_right_before": int(sum(s and g for s, g in zip(before, right))) if not tracking else None,
                     "max_error_sure_m": max([r["error_m"] for r, s in zip(recs, sure) if s], default=None),
                     "median_check_ms": (float(np.median([r["ms_check"] for r in recs if r.get("ms_check")]))
                                         if not tracking and any(r.get("ms_check") for r in recs) else None),
                     "median_check_cpu_ms": (float(np.median([r["check_cpu_ms"] for r in recs
                                                              if r.get("check_cpu_ms")]))
                                             if not tracking and any(r.get("check_cpu_ms") for r in recs) else None),
                     "median_cpu_ms": (float(np.median([r["cpu_ms"] for r in recs])) if not tracking else None)})
    return rows


def calibration_main(args, argv) -> int:
    """--calibration (the rows on the test sets) or --calibration-tune (the check's statistics on the tuning
    sets)."""
    wall = time.perf_counter()
    sets = scenes(args)
    cfg = LocalizerConfig()
    tune = args.calibration_tune
    variants = TUNE_K if tune else WRONG_K
    info = {"machine": machine(), "command": command_line("benchmarks.bench_confidence", argv),
            "settings": {"every": args.every, "variants": variants, "unsure_below": cfg.unsure_below,
                         "calibration": vars(cfg.calibration) if cfg.calibration else "defaults",
                         "close": f"< {CLOSE_M} m and < {CLOSE_DEG} deg"}, "sets": {}}
    plan = ["real-tune", "synth-tune"] if tune else ["real", "synth-b", "tum"]
    plan = [name for name in plan if not args.only or name in args.only.split(",")]
    for name in plan:
        if name == "tum":
            got = tum_sets(args)
            if got is None:
                print("tum: the TUM sample is absent, skipped", flush=True)
                continue
            the_map, queries, all_queries = got[0], got[1], got[1]
        else:
            maps, queries = sets[name]()
            the_map = open_or_build(args.work / f"{name}.map", maps)
            all_queries = queries
            if name == "real" and args.every > 1 and not tune:  # the stream: every frame of the test split
                all_queries = store(args.root, "redkitchen", list_frames(args.root, "redkitchen", "test"),
                                    "test-stream")
        started = time.perf_counter()
        entry = {"frames": calibration_frames(the_map, queries, variants)}
        print(f"{name}: per frame done ({time.perf_counter() - started:.0f} s)", flush=True)
        if not tune:
            entry["tracks"] = calibration_tracks(the_map, all_queries, variants)
            entry["rows_frames"] = calibration_rows(entry["frames"], cfg.unsure_below, False)
            entry["rows_tracks"] = calibration_rows(entry["tracks"], cfg.unsure_below, True)
        entry["seconds"] = round(time.perf_counter() - started, 1)
        info["sets"][name] = entry
        print(f"{name}: done ({entry['seconds']:.0f} s)", flush=True)
    info["wall_seconds"] = round(time.perf_counter() - wall, 1)
    info["load_average_at_end"] = [round(x, 2) for x in __import__("os").getloadavg()]
    stem = "calibration_tune" if tune else "confidence_calibration"
    write_results(args.out, stem, info, calibration_tune_markdown(info) if tune else calibration_markdown(info))
    return 0


def _machine_lines(info: dict) -> list[str]:
    """The wall time (write_results' footer adds the machine, the load and the command)."""
    return ["", f"Wall time {info['wall_seconds']:.0f} s; timings are under the load the footer names (a machine "
            "shared with other sessions).", ""]


def calibration_markdown(info: dict) -> str:
    s = info["settings"]
    lines = ["# Wrong calibrations: the intrinsics check against the map (issue 29)", "",
             "Each query given a wrong K (or, \"another camera\", cropped with the right K for the crop: not the map's "
             "camera; \"trusted\": LocalizerConfig(trust_intrinsics=True)); flagged: the check disagreed, or (per "
             "frame) the K is not the map's camera and was not trusted; "
             f"sure = confidence >= {s['unsure_below']} (per frame) / not lost and "
             f"confidence >= it (tracking); far = more than 5 cm or 5 deg off; right = within 10 cm / 10 deg. "
             "\"before\": the same answers with the check off (per frame: the confidence without the cap; tracking: "
             "every frame it claimed, tracking or relocalized, before the check stopped it). Check: "
             f"{s['calibration']}. Every {s['every']}-th real query per frame; every frame of the test sequences "
             "when tracking.", ""]
    for kind, key in (("Per frame (MapLocalizer)", "rows_frames"), ("Tracking (Tracker)", "rows_tracks")):
        lines += [f"## {kind}", "", "| set | K | queries | flagged | sure | sure far | sure right | sure before | "
                  "sure far before | sure right before | max error of a sure answer (m) | "
                  "check ms wall / CPU (median) | query CPU ms (median) |",
                  "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for name, entry in info["sets"].items():
            for r in entry[key]:
                cells = [r["sure_before"], r["sure_far_before"], r["sure_right_before"]]
                cells = ["-" if c is None else str(c) for c in cells]
                err = "-" if r["max_error_sure_m"] is None else f"{r['max_error_sure_m']:.3f}"
                ms = "-" if r["median_check_ms"] is None else f"{r['median_check_ms']:.1f}"
                ms += "" if r["median_check_cpu_ms"] is None else f" / {r['median_check_cpu_ms']:.1f}"
                cpu = "-" if r["median_cpu_ms"] is None else f"{r['median_cpu_ms']:.0f}"
                lines.append(f"| {name} | {r['variant']} | {r['n']} | {r['flagged']} | {r['sure']} | {r['sure_far']} "
                             f"| {r['sure_right']} | " + " | ".join(cells) + f" | {err} | {ms} | {cpu} |")
        lines.append("")
    return "\n".join(lines + _machine_lines(info))


def calibration_tune_markdown(info: dict) -> str:
    lines = ["# The intrinsics check's statistics on the tuning sets (issue 29)", "",
             "Per K variant, over the PnP answers the check could test (>= 30 inliers): the estimated / given "
             "focal ratio, and the F statistics of the nested fits (photoloc.maploc.calibration: freeing the "
             "focal; freeing the principal point on top of it): median and max for the right K (f_max must lie "
             "above them), median and min where it is wrong; flagged: verdict \"disagree\" with the check's "
             f"settings ({info['settings']['calibration']}).", "",
             "| set | K | checked | flagged | ratio median | F focal median | F focal max / min | F pp median | "
             "F pp max / min |", "|---|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, entry in info["sets"].items():
        for variant, recs in entry["frames"].items():
            checked = [r for r in recs if r.get("F") is not None and r["verdict"] != "unknown"]
            if not checked:
                lines.append(f"| {name} | {variant} | 0 | - | - | - | - | - | - |")
                continue
            ff = np.array([r["F"][0] for r in checked])
            fp = np.array([r["F"][1] for r in checked])
            pick = np.max if variant == "right" else np.min
            lines.append(f"| {name} | {variant} | {len(checked)} | {sum(r['verdict'] == 'disagree' for r in checked)} "
                         f"| {np.median([r['ratio'] for r in checked]):.3f} | {np.median(ff):.1f} | {pick(ff):.1f} | "
                         f"{np.median(fp):.1f} | {pick(fp):.1f} |")
    lines += ["", "The confidence model refitted with the wrong calibrations' answers among its examples (fit(), the "
              "same logistic and threshold rule as --fit, on these tuning answers):", ""]
    right_k = [r for e in info["sets"].values() for r in e["frames"]["right"] if r["stage"].startswith("pnp")]
    every = [r for e in info["sets"].values() for recs in e["frames"].values() for r in recs
             if r["stage"].startswith("pnp")]
    for label, recs in (("right K only", right_k), ("right K + wrong calibrations", every)):
        cfg = LocalizerConfig(confidence_weights=fit(recs))
        wrong = [confidence(r, cfg) for r in recs if not r["right"]]
        level = round(math.floor(100 * max(wrong + [0.5])) / 100 + 0.01, 2)
        kept = sum(confidence(r, cfg) >= level and r["right"] for r in right_k)
        lines.append(f"- {label} ({len(recs)} answers): weights {list(cfg.confidence_weights)}, threshold {level}: "
                     f"{kept} of the {sum(r['right'] for r in right_k)} right answers with the right K stay sure")
    return "\n".join(lines + _machine_lines(info))


if __name__ == "__main__":
    sys.exit(main())
