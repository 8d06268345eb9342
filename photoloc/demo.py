"""`photoloc demo`: the README's first command. Synthesise a room (or use the real 7-Scenes sample), train
the cpu preset with the full loss L_D + L_P + L_S, evaluate on the test split, build the map of the training
split and localize / track the test split against it, print the tables and say where the plots are; then the path
from a raw recording: the first training sequence mapped with no pose file (photoloc.mapping, `map build --poses
estimate`), its trajectory scored against the ground truth it never saw."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import numpy as np

from photoloc.errors import DataError

DEMO_SCENE = "synthroom"
#: The demo's synthetic scene: 640x480 like 7-Scenes, 4 training + 2 test sequences of hand-held motion.
DEMO_SYNTH = {"width": 640, "height": 480, "sequences": 6, "frames": 150, "test_sequences": [5, 6]}
QUICK_SYNTH = {"width": 160, "height": 120, "sequences": 3, "frames": 30, "test_sequences": [3]}
QUICK_OVERRIDES = ["data.width=96", "data.height=72", "optim.epochs=2", "optim.batch_pairs=4",
                   "runtime.val_every=0"]


def real_sample_root() -> Path:
    """The real sample: $PHOTOLOC_7SCENES_SAMPLE, else ../shared/data/7scenes-sample from the working
    directory or from the repository."""
    env = os.environ.get("PHOTOLOC_7SCENES_SAMPLE")
    candidates = [Path(env)] if env else []
    repo = Path(__file__).resolve().parents[1]
    candidates += [Path.cwd().parent / "shared/data/7scenes-sample", repo.parent / "shared/data/7scenes-sample"]
    for c in candidates:
        if (c / "redkitchen" / "TrainSplit.txt").is_file():
            return c
    raise DataError("real 7-Scenes sample not found: set PHOTOLOC_7SCENES_SAMPLE to the folder holding "
                    "redkitchen/ (looked in: " + ", ".join(str(c) for c in candidates) + ")")


def run_demo(real: bool = False, out: str | os.PathLike = "runs/demo", quick: bool = False,
             overrides: list[str] | None = None) -> dict:
    from photoloc import train as training

    out = Path(out)
    started = time.perf_counter()
    if real:
        root, scene = real_sample_root(), "redkitchen"
        print(f"data: the real 7-Scenes sample at {root}/{scene}")
    else:
        from photoloc.data.synth import SynthConfig, write_scene

        root, scene = out / "data", DEMO_SCENE
        params = QUICK_SYNTH if quick else DEMO_SYNTH
        if not (root / scene / "TrainSplit.txt").is_file() or _synth_params(root / scene) != params:
            t0 = time.perf_counter()
            shutil.rmtree(root / scene, ignore_errors=True)
            write_scene(root, scene, SynthConfig(**{**params, "test_sequences": tuple(params["test_sequences"])}),
                        seed=0)
            print(f"synthesised {root / scene} ({params['sequences']} sequences x {params['frames']} frames, "
                  f"{params['width']}x{params['height']}) in {time.perf_counter() - t0:.0f} s")
        else:
            print(f"data: reusing {root / scene}")
    run = out / ("run-real" if real else "run")
    shutil.rmtree(run, ignore_errors=True)
    cfg = training.resolve_config("cpu", overrides=[f"data.root={root}", f"data.scene={scene}"]
                                  + (QUICK_OVERRIDES if quick else []) + list(overrides or []))
    print(f"training the cpu preset ({cfg.model.backbone}, {cfg.data.width}x{cfg.data.height}, "
          f"{cfg.optim.epochs} epochs, L_D + L_P + L_S) into {run}")
    metrics = training.train(cfg, run)
    print("the regressor alone (test split):")
    print(training.format_table(metrics))
    map_metrics = _map_localizer(root, scene, run, quick)
    print(f"total {time.perf_counter() - started:.0f} s; metrics, predictions and plots in {run / 'eval'} "
          f"(regressor) and {run / 'eval-map'} (map localizer): " + ", ".join(metrics.get("plots", [])))
    metrics["map_localizer"] = map_metrics
    metrics["mapping"] = _raw_path(root, scene, run)
    return metrics


def _map_localizer(root: Path, scene: str, run: Path, quick: bool) -> dict:
    """Build the map of the training split and localize the test split against it, the trained regressor
    giving the prior; print its table beside the regressor's."""
    from photoloc.data.cache import FrameStore
    from photoloc.data.frames import FrameSettings
    from photoloc.evaluate import format_table
    from photoloc.maploc import LocalizerConfig, MapLocalizer, build_scene_map
    from photoloc.maploc.evaluate import evaluate_map

    t0 = time.perf_counter()
    checkpoint = run / "checkpoints" / "final.pt"
    the_map = build_scene_map(root, scene, run / "map", every=2 if quick else 1)
    print(f"map: {the_map.summary()} in {time.perf_counter() - t0:.0f} s")
    W, H = the_map.source_size
    store = FrameStore.open(root, scene, "test", FrameSettings(W, H))
    metrics = evaluate_map(MapLocalizer(the_map, checkpoint, LocalizerConfig()), store, run / "eval-map")
    print("the map localizer (regressor prior -> retrieval + PnP -> photometric refinement; test split):")
    print(format_table(metrics))
    print("stages: " + ", ".join(f"{k} {v}" for k, v in metrics["stages"].items() if v)
          + f"; median {metrics['latency_ms']['total']['median_ms']:.0f} ms per query, "
          f"{len(store) / max(metrics['inference_seconds'], 1e-9):.1f} frames/s")
    metrics["tracker"] = _track(the_map, checkpoint, store, run)
    return metrics


def _track(the_map, checkpoint: Path, store, run: Path) -> dict:
    """Track each test sequence in order against the same map (photoloc.maploc.tracker); print its row."""
    from photoloc.evaluate import format_table
    from photoloc.maploc import LocalizerConfig, MapLocalizer, Tracker
    from photoloc.maploc.stream import evaluate_tracker

    tracker = Tracker(MapLocalizer(the_map, checkpoint, LocalizerConfig()))
    metrics = evaluate_tracker(tracker, store, run / "eval-track", progress=False)
    print("the tracker (KLT flow + PnP against the map, features anchor, relocalization; each test sequence in "
          "order):")
    print(format_table(metrics))
    print("states: " + ", ".join(f"{k} {100 * v:.1f}%" for k, v in metrics["states"].items())
          + f"; median {metrics['latency_ms']['total']['median_ms']:.1f} ms per frame, "
          f"{metrics['frames_per_second']:.1f} frames/s")
    return {k: metrics[k] for k in ("median_translation_m", "median_rotation_deg", "states", "frames_per_second")}


def _raw_path(root: Path, scene: str, run: Path) -> dict:
    """The first training sequence mapped without its pose files (`photoloc map build --poses estimate`) into
    RUN/map-estimated; its trajectory against the ground truth (evo APE, SE(3)-aligned); print the row."""
    from photoloc.data.cache import FrameStore
    from photoloc.data.camera import load_calibration
    from photoloc.data.frames import FrameSettings
    from photoloc.data.sevenscenes import list_frames
    from photoloc.evaluate import trajectory_metrics
    from photoloc.mapping import map_and_write

    records = list_frames(root, scene, "train")
    first = [r for r in records if r.sequence == records[0].sequence]
    calibration = load_calibration(root / scene)
    store = FrameStore.from_records(first, calibration, FrameSettings(*calibration.color.size), progress=False,
                                    split=first[0].sequence)
    print(f"mapping {len(store)} frames of {first[0].sequence} without poses (photoloc map build --poses estimate):")
    result = map_and_write(root, scene, "train", run / "map-estimated", store=store, overwrite=True, progress=False)
    ok = result.tracked
    t = np.arange(len(store), dtype=np.float64) / 30.0
    m = trajectory_metrics(t[ok], result.poses[ok], t, store.poses(), align=True)
    ate = m["ape_translation_m"]
    print(f"its trajectory against the ground truth it never saw: ATE RMSE {ate['rmse']:.4f} m, median "
          f"{ate['median']:.4f} m (SE(3)-aligned, {int(ok.sum())} of {len(store)} frames); "
          f"{result.report['frames_per_s']} frames/s")
    return {"frames": len(store), "with_pose": int(ok.sum()), "ate_rmse_m": float(ate["rmse"]),
            "ate_median_m": float(ate["median"]), "frames_per_s": result.report["frames_per_s"]}


def _synth_params(scene_dir: Path) -> dict | None:
    from photoloc.data.synth import read_synth_info

    try:
        info = read_synth_info(scene_dir)
    except Exception:
        return None
    cfg = info.get("config", info)
    return {k: cfg.get(k) for k in DEMO_SYNTH}
