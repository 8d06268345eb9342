"""Experiments of many training runs: a run's identity, reuse and resume, and the summaries over seeds.

A run is one resolved photoloc TrainConfig; its key hashes the config minus the settings that cannot change its
result (VOLATILE: progress bars, log/checkpoint intervals, cache location, threads), so equal configs share one
run folder `<runs_dir>/<data>-<backbone>-seed<k>-<key>`. `execute` trains a new run, resumes a killed one exactly
(photoloc.train.resume_run) and reuses a finished one (checkpoints/final.pt + eval/metrics.json, config.yaml
matching the key); a folder holding another config is refused. Over seeds: `aggregate` (median, min-max, IQR),
`compare` (the no-difference rule), validation curves and their summary.

A module of benchmarks/, not of photoloc: it is bookkeeping for the benchmark suites (paper_suite), not a stage
of pose regression, and it builds on photoloc.train's public functions only.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from benchmarks.common import read_log
from photoloc.config import RESUME_ALLOWED
from photoloc.errors import ConfigError, DataError

METRICS = ("median_translation_m", "median_rotation_deg")
#: Settings that cannot change a run's result, left out of its identity key: photoloc.config.RESUME_ALLOWED (the
#: one list) except data.root, which stays in the key (a suite's runs are told apart by their data's location too).
VOLATILE: dict[str, tuple[str, ...]] = {}
for _dotted in sorted(RESUME_ALLOWED - {"data.root"}):
    _section, _key = _dotted.split(".", 1)
    VOLATILE[_section] = VOLATILE.get(_section, ()) + (_key,)


# --- aggregation and the no-difference rule --------------------------------------------------------
def aggregate(values) -> dict:
    """Summary of one metric over seeds: n, median, min, max, range (max - min), q1, q3 (numpy's linear
    percentiles), values. Empty -> n = 0 and None elsewhere."""
    v = np.asarray([float(x) for x in values], dtype=np.float64)
    if v.size == 0:
        return {"n": 0, "median": None, "min": None, "max": None, "range": None, "q1": None, "q3": None,
                "values": []}
    if not np.all(np.isfinite(v)):
        raise DataError(f"non-finite metric among {v.tolist()}")
    return {"n": int(v.size), "median": float(np.median(v)), "min": float(v.min()), "max": float(v.max()),
            "range": float(v.max() - v.min()), "q1": float(np.percentile(v, 25)), "q3": float(np.percentile(v, 75)),
            "values": v.tolist()}


def compare(a: dict, b: dict) -> dict:
    """Is `a` lower (better) than `b`? Both are `aggregate` summaries of one error metric.

    difference = a.median - b.median; spread = the larger min-max range of the two (a single value, e.g. a
    deterministic reference row, has range 0). |difference| <= spread -> "no difference"; otherwise "a
    better" or "b better". Both with one value -> "one seed: no spread" (the rule cannot be applied).
    relative = difference / b.median (negative: a lower)."""
    if not a["n"] or not b["n"]:
        return {"verdict": "missing", "difference": None, "spread": None, "relative": None}
    diff = a["median"] - b["median"]
    spread = max(a["range"], b["range"])
    rel = diff / b["median"] if b["median"] else None
    if a["n"] < 2 and b["n"] < 2:
        verdict = "one seed: no spread"
    elif abs(diff) <= spread:
        verdict = "no difference"
    else:
        verdict = "a better" if diff < 0 else "b better"
    return {"verdict": verdict, "difference": diff, "spread": spread, "relative": rel}


# --- run identity and reuse -----------------------------------------------------------------------
def identity(cfg) -> dict:
    """The resolved TrainConfig as a dict without the VOLATILE settings: what decides a run's result."""
    from photoloc.train import config_to_dict

    d = config_to_dict(cfg)
    for section, keys in VOLATILE.items():
        for k in keys:
            d[section].pop(k, None)
    return d


def run_key(ident: dict) -> str:
    """12 hex digits of the SHA-256 of the identity (JSON, sorted keys)."""
    return hashlib.sha256(json.dumps(ident, sort_keys=True, default=str).encode()).hexdigest()[:12]


def saved_key(run_dir: Path) -> str:
    """The key of the config.yaml a run folder holds (ConfigError if unreadable)."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    from photoloc.train import TrainConfig

    path = run_dir / "config.yaml"
    try:
        cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(TrainConfig), OmegaConf.load(path)))
    except (OSError, OmegaConfBaseException) as exc:
        raise ConfigError(f"{path}: cannot read the run's config ({str(exc).splitlines()[0]})") from None
    return run_key(identity(cfg))


def run_state(run_dir: Path, key: str) -> str:
    """'finished' (final.pt + eval/metrics.json), 'partial' (a last.pt to resume), 'stale' (a folder killed
    before its first checkpoint: to restart) or 'absent'. A folder whose config.yaml has another key ->
    ConfigError (the suite never reuses a different config)."""
    if not run_dir.exists():
        return "absent"
    ckpt = run_dir / "checkpoints"
    if not (run_dir / "config.yaml").is_file():
        return "stale"
    if saved_key(run_dir) != key:
        raise ConfigError(f"{run_dir}: its config.yaml does not match the suite's config (key {key}); "
                          "move the folder away")
    if (ckpt / "final.pt").is_file() and (run_dir / "eval" / "metrics.json").is_file():
        return "finished"
    if (ckpt / "last.pt").is_file():
        if (run_dir / "eval" / "metrics.json").is_file():  # killed between the two final checkpoints
            from photoloc.checkpoint import Checkpoint

            if Checkpoint.read(ckpt / "last.pt").finished:
                shutil.copyfile(ckpt / "last.pt", ckpt / "final.pt")
                return "finished"
        return "partial"
    return "stale"


def read_curve(run_dir: Path) -> list[dict]:
    """Validation rows of val.csv (epoch, median_translation_m, median_rotation_deg), one per epoch (the
    last row wins: a resumed run may repeat the epoch it was killed in), by epoch."""
    rows = {int(r["epoch"]): {"epoch": int(r["epoch"]), **{m: float(r[m]) for m in METRICS}}
            for r in read_log(run_dir, "val.csv")}
    return [rows[e] for e in sorted(rows)]


def photometric_activity(run_dir: Path) -> dict | None:
    """How much the photometric terms acted, from log.csv (logged steps only): the mean over logged steps of
    mask_fraction (the share of pixels in L_P / L_S after the depth, visibility and self-adaption masks),
    the share of logged steps with any masked pixel, and the mean of L_P and L_S. None without those
    columns (L_D-only runs log no mask)."""
    rows = read_log(run_dir, "log.csv")
    if not rows or "mask_fraction" not in rows[0]:
        return None
    mask = np.array([float(r["mask_fraction"]) for r in rows])
    out = {"logged_steps": len(rows), "mean_mask_fraction": float(mask.mean()),
           "steps_with_mask": float(np.mean(mask > 0)),
           "last_epoch_mean_mask_fraction": float(np.mean([float(r["mask_fraction"]) for r in rows
                                                           if r["epoch"] == rows[-1]["epoch"]]))}
    for term in ("L_P", "L_S"):
        if term in rows[0]:
            out[f"mean_{term}"] = float(np.mean([float(r[term]) for r in rows]))
    return out


def curve_summary(curves: list[list[dict]]) -> list[dict]:
    """Per epoch present in every curve: the median, min and max over seeds of each metric."""
    if not curves:
        return []
    common = set.intersection(*({r["epoch"] for r in c} for c in curves))
    out = []
    for e in sorted(common):
        row: dict = {"epoch": e}
        for m in METRICS:
            vals = [next(r[m] for r in c if r["epoch"] == e) for c in curves]
            row[m] = {"median": float(np.median(vals)), "min": float(min(vals)), "max": float(max(vals))}
        out.append(row)
    return out


def epochs_to_reach(summary: list[dict], metric: str, target: float) -> int | None:
    """First epoch whose median over seeds is <= target; None if never."""
    for row in summary:
        if row[metric]["median"] <= target:
            return row["epoch"]
    return None


# --- the plan ---------------------------------------------------------------------------------------
@dataclass
class Run:
    """One unique training run: its key, data set name, seed, overrides and resolved TrainConfig, its identity
    (the config minus VOLATILE) and the cells (table entries) it serves; `name` is its folder's name."""

    key: str
    data: str
    seed: int
    overrides: list[str]
    cfg: object
    ident: dict
    cells: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return f"{self.data}-{self.cfg.model.backbone}-seed{self.seed}-{self.key}"


def plan_runs(requests, preset: str) -> dict[str, Run]:
    """Unique runs (by key) of `requests`, (cell, data, seed, overrides) tuples resolved as
    resolve_config(preset, overrides); each run lists the cells it serves, in the order first met."""
    from photoloc.train import resolve_config

    runs: dict[str, Run] = {}
    for cell, data, seed, overrides in requests:
        cfg = resolve_config(preset, overrides=overrides)
        ident = identity(cfg)
        key = run_key(ident)
        if key not in runs:
            runs[key] = Run(key=key, data=data, seed=seed, overrides=list(overrides), cfg=cfg, ident=ident)
        runs[key].cells.append(cell)
    return runs


# --- executing runs -------------------------------------------------------------------------------------
def execute(run: Run, runs_dir: Path, command: str) -> dict:
    """Train, resume or reuse `run`; returns its record for the JSON (status, wall time, metrics, curve)."""
    from photoloc.train import resume_run, train

    d = runs_dir / run.name
    state = run_state(d, run.key)
    meta_path = d / "suite_run.json"
    if state == "finished":
        status = "reused"
    else:
        if state == "stale":
            shutil.rmtree(d)
        meta = json.loads(meta_path.read_text()) if state == "partial" and meta_path.is_file() else {
            "key": run.key, "overrides": run.overrides, "sessions": []}
        t0 = time.perf_counter()
        started = datetime.now(timezone.utc).isoformat(timespec="seconds")
        if state == "partial":
            result = resume_run(d, ["runtime.progress=false"])
            status = "resumed"
        else:
            d.parent.mkdir(parents=True, exist_ok=True)
            result = train(run.cfg, d)
            status = "trained"
        if result.get("stopped"):
            raise ConfigError(f"{d}: the run stopped before its last epoch (a runtime.stop_after_* setting?); "
                              "run the suite again to resume it")
        # final.pt is the finished run (last.pt is the same state, flagged finished): drop the duplicate
        # (~70 MB per EfficientNet-Lite0 run)
        if (d / "checkpoints" / "final.pt").is_file():
            (d / "checkpoints" / "last.pt").unlink(missing_ok=True)
        meta["sessions"].append({"status": status, "started": started, "wall_seconds": time.perf_counter() - t0,
                                 "command": command})
        meta_path.write_text(json.dumps(meta, indent=2) + "\n")
    meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {"sessions": []}
    metrics = json.loads((d / "eval" / "metrics.json").read_text())
    return {
        "key": run.key, "dir": str(d), "data": run.data, "seed": run.seed, "cells": list(run.cells),
        "overrides": run.overrides, "status": status,
        "wall_seconds": sum(s["wall_seconds"] for s in meta["sessions"]) if meta["sessions"] else None,
        "sessions": meta["sessions"],
        "train_seconds": metrics.get("train_seconds"),
        "metrics": {k: metrics[k] for k in ("frames", *METRICS, "mean_translation_m", "mean_rotation_deg", "recall")},
        "per_sequence": {s: {k: v[k] for k in METRICS} for s, v in metrics.get("per_sequence", {}).items()},
        "plots": [str(d / "eval" / p) for p in metrics.get("plots", [])],
        "curve": read_curve(d),
        "photometric": photometric_activity(d),
        "config": {"backbone": run.cfg.model.backbone, "pretrained": run.cfg.model.pretrained,
                   "width": run.cfg.data.width, "height": run.cfg.data.height, "epochs": run.cfg.optim.epochs,
                   "batch_pairs": run.cfg.optim.batch_pairs, "lambda_d": run.cfg.loss.lambda_d,
                   "lambda_p": run.cfg.loss.lambda_p, "lambda_s": run.cfg.loss.lambda_s,
                   "learn_beta": run.cfg.loss.learn_beta, "strategy": run.cfg.loss.strategy,
                   "depth_fraction": run.cfg.data.depth_fraction, "val_every": run.cfg.runtime.val_every,
                   "bf16": run.cfg.runtime.bf16},
    }


def finished_record(run: Run, runs_dir: Path) -> dict | None:
    """The record of a run that is already finished (for --report-only and cells not trained now)."""
    d = runs_dir / run.name
    try:
        if run_state(d, run.key) != "finished":
            return None
    except ConfigError:
        return None
    return execute(run, runs_dir, command="")


def representative(records: list[dict]) -> dict:
    """The run whose median translation error is the median over seeds (the lower middle for even n)."""
    order = sorted(records, key=lambda r: (r["metrics"]["median_translation_m"], r["seed"]))
    return order[(len(order) - 1) // 2]


