"""`photoloc eval --map`: localize every frame of a split against a map and write the same report as the
regressor's (metrics.json, predictions.csv, trajectory plots, error CDF), plus which stage answered each
query and the per-stage latency."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable

import numpy as np

from photoloc.data.cache import FrameStore
from photoloc.evaluate import Predictions, prepare_report_dir, record_timestamps, write_report
from photoloc.maploc.localizer import STAGES, LocalizeResult, MapLocalizer

__all__ = ["localize_store", "stage_summary", "evaluate_map"]


def localize_store(localizer: MapLocalizer, store: FrameStore, progress: bool = True,
                   on_result: Callable[[int, LocalizeResult], None] | None = None
                   ) -> tuple[Predictions, list[LocalizeResult]]:
    """Localize each frame of `store` (its image and intrinsics) -> (Predictions against the store's ground
    truth, the per-query results)."""
    from tqdm import tqdm

    results = []
    started = time.perf_counter()
    for i in tqdm(range(len(store)), desc="localize", unit="img", disable=not progress):
        frame = store.frame(i)
        result = localizer.localize(frame.image, frame.K)
        results.append(result)
        if on_result is not None:
            on_result(i, result)
    poses = np.stack([r.pose for r in results])
    gt = store.poses()
    pred = Predictions.from_poses(poses, gt, [r.sequence for r in store.records], [r.frame for r in store.records],
                                  seconds=time.perf_counter() - started, timestamps=record_timestamps(store.records),
                                  columns={"stage": [r.stage for r in results],
                                           "confidence": [f"{r.confidence:.4f}" for r in results],
                                           "unsure": [int(r.unsure) for r in results],
                                           "inliers": [r.inliers for r in results]})
    return pred, results


def stage_summary(results: list[LocalizeResult]) -> dict:
    """Counts of the answering stage, and median / 90th-percentile latency (ms) of every stage."""
    stages = {s: sum(r.stage == s for r in results) for s in STAGES}
    names = sorted({k for r in results for k in r.timings_ms})
    latency = {}
    for name in names:
        values = np.array([r.timings_ms[name] for r in results if name in r.timings_ms])
        latency[name] = {"median_ms": float(np.median(values)), "p90_ms": float(np.percentile(values, 90))}
    return {"stages": stages, "latency_ms": latency,
            "median_inliers": float(np.median([r.inliers for r in results])),
            "median_confidence": float(np.median([r.confidence for r in results])),
            "sure": int(sum(not r.unsure for r in results))}


def evaluate_map(localizer: MapLocalizer, store: FrameStore, out_dir: str | Path, progress: bool = True) -> dict:
    """Localize every frame of `store` and write the report into out_dir -> metrics (with "map" details).
    predictions.csv gets each query's stage, confidence, unsure flag and distinct PnP inliers."""
    prepare_report_dir(out_dir)  # an unwritable folder is found before the queries run
    pred, results = localize_store(localizer, store, progress)
    scene = store.records[0].scene
    extra = {"map": str(localizer.map.path), "split": store.split, "scene": scene,
             "checkpoint": str(localizer.checkpoint) if localizer.checkpoint else None,
             "localizer": {k: (vars(v) if k == "calibration" and v is not None else v)
                           for k, v in vars(localizer.cfg).items() if k not in ("features", "refine_config")},
             **stage_summary(results)}
    return write_report(pred, Path(out_dir), title=f"{scene} {store.split} (map)", extra=extra)
