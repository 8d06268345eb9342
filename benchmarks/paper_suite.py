"""The paper-reproduction suite (issue 5): Tables 2-5 of Tian, Nie, Shen 2019, the convergence claim and the
reference rows, on the data we have, over several seeds; JSON + Markdown + docs/results.md.

    .venv/bin/python benchmarks/paper_suite.py                    # every cell, 3 seeds (the lead's run)
    .venv/bin/python benchmarks/paper_suite.py --plan             # list the cells and unique runs, train nothing
    .venv/bin/python benchmarks/paper_suite.py --quick            # toy size, 2 seeds, 1 epoch (smoke test)
    .venv/bin/python benchmarks/paper_suite.py --only 't2_*' --seeds 3
    .venv/bin/python benchmarks/paper_suite.py --report-only      # rebuild the reports from finished runs

Cells (the table SETTINGS below is the one place to size the budget): each trained cell is one config over
`--seeds` seeds; cells that name the same resolved config share its runs (Table 3's 100 % depth and Table
4's self-supervised column ARE Table 2's "ours, full loss" runs; nothing is trained twice). A run folder is
`<work>/runs/<data>-<backbone>-seed<k>-<key>` where key hashes the resolved TrainConfig (minus settings that
cannot change the result: progress bars, log/checkpoint intervals, cache location, threads). A finished run
(checkpoints/final.pt + eval/metrics.json, config.yaml matching the key) is reused; a killed one (last.pt) is
resumed exactly (photoloc.train.resume_run); one killed before its first checkpoint is restarted.

"Ours" is PRESETS[PRESET]'s network and resolution, read at run time; "PoseNet" is GoogLeNet at the same
resolution and optimiser settings (ImageNet weights when torchvision's file is in the torch hub cache, else
trained from scratch: recorded in the JSON). Per cell the report gives the median over seeds and the spread
(min-max, IQR); a difference between two cells no larger than the larger of their two min-max ranges is
reported as "no difference".

Outputs: <out>.json (every run and cell), <out>.md (the tables), <out>/ (convergence plot, trajectory plots
of a representative seed) and --docs (default docs/results.md; with --quick <out>/results.md): the tables
beside the paper's numbers, the plots, the machine, the commands and the time. The docs file's conclusion
section (between the CONCLUSION markers) is written by hand and kept as it is by every regeneration.
"""

from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import hashlib
import json
import os
import shlex
import shutil
import sys
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import machine, read_log  # noqa: E402

from photoloc.data.synth import SynthConfig  # noqa: E402
from photoloc.errors import ConfigError, DataError  # noqa: E402

# =====================================================================================================
# SETTINGS: the whole suite in one table. Every trained run is PRESET <- COMMON <- network <- loss <- cell
# extras <- --set overrides <- runtime.seed. Cost: see benchmarks/README.md (measured seconds per epoch).
# =====================================================================================================
PRESET = "cpu"  #: "ours" = this preset's backbone, resolution, optimiser (read from photoloc.train.PRESETS)
SEEDS = 3  #: seeds per trained cell (--seeds)
EPOCHS = {"real": 7, "outdoor": 7}  #: epochs of every trained run per data set (--epochs overrides both)
COMMON = ["runtime.progress=false", "runtime.log_every_steps=5", "runtime.val_every=0"]
CURVES = ["runtime.val_every=1"]  #: validate after every epoch: the convergence curves (val.csv)
NETWORKS = {
    "ours": [],  # the preset's backbone (efficientnet_lite0 ImageNet at the time of writing)
    "posenet": ["model.backbone=googlenet", "model.pretrained={googlenet}"],  # {googlenet}: imagenet | none
}
LOSSES = {
    "L_D": ["loss.lambda_p=0", "loss.lambda_s=0"],
    "full": [],  # L_D + L_P + L_S with the preset's lambdas (the paper's 1, 0.01, 0.1 unless the preset says)
    # PoseNet with learned weighting (Kendall & Cipolla 2017): s_x = 0, s_q = -3 as Kendall et al. start
    "learned_beta": ["loss.lambda_p=0", "loss.lambda_s=0", "loss.learn_beta=true", "loss.s_x_init=0.0",
                     "loss.s_q_init=-3.0"],
}
#: cell id -> table, data set, network, loss, extra overrides. Cells with equal resolved configs share runs.
CELLS: dict[str, dict] = {
    "t2_posenet_LD": dict(table="table2", data="real", network="posenet", loss="L_D", extra=[]),
    "t2_posenet_full": dict(table="table2", data="real", network="posenet", loss="full", extra=[]),
    "t2_ours_LD": dict(table="table2", data="real", network="ours", loss="L_D", extra=CURVES),
    "t2_ours_full": dict(table="table2", data="real", network="ours", loss="full", extra=CURVES),
    "t3_depth20": dict(table="table3", data="real", network="ours", loss="full", extra=["data.depth_fraction=0.2"]),
    "t3_depth60": dict(table="table3", data="real", network="ours", loss="full", extra=["data.depth_fraction=0.6"]),
    "t3_depth100": dict(table="table3", data="real", network="ours", loss="full", extra=CURVES),  # = t2_ours_full
    "t4_gt_current": dict(table="table4", data="real", network="ours", loss="full",
                          extra=["loss.strategy=gt_current"]),
    "t4_self_supervised": dict(table="table4", data="real", network="ours", loss="full", extra=CURVES),  # = t2
    "t5_posenet_LD": dict(table="table5", data="outdoor", network="posenet", loss="L_D", extra=[]),
    "t5_ours_LD": dict(table="table5", data="outdoor", network="ours", loss="L_D", extra=[]),
    "t5_ours_full": dict(table="table5", data="outdoor", network="ours", loss="full", extra=[]),
    "ref_posenet_learned_beta": dict(table="reference", data="real", network="posenet", loss="learned_beta",
                                     extra=[]),
}
#: The data sets. "real": the 7-Scenes sample; "outdoor": a synthetic street loop (sparse LIDAR depth,
#: < 5 % of the pixels, < 20 m; a lighting change per sequence, as RobotCar's train/test days differ).
#: Synthetic scenes are rendered AT THE TRAINING RESOLUTION (width/height here are replaced by the runs'
#: data.width/height): resizing sparse depth min-pools it onto more pixels (320x240 -> 224x168 turned 3.2 %
#: of the pixels into 6.6 %), rendering at 224x168 keeps ~3.4 %.
OUTDOOR_SYNTH = SynthConfig(width=320, height=240, sequences=4, frames=200, outdoor=True, lighting_change=True)
SYNTH_SEED = 0
#: --quick: toy synthetic scenes for both data sets (rendered at the quick training size), 2 seeds, 1 epoch,
#: tiny images, one step per epoch.
QUICK_SYNTH = {
    "real": SynthConfig(width=96, height=72, sequences=3, frames=6),
    "outdoor": SynthConfig(width=96, height=72, sequences=3, frames=6, outdoor=True, lighting_change=True),
}
QUICK = {"seeds": 2, "epochs": 1, "overrides": ["data.width=64", "data.height=48", "optim.batch_pairs=8"]}
#: The reference rows that need no training (photoloc.baselines), on every data set used.
REFERENCE_BASELINES = ("mean_pose", "nearest_position_oracle", "retrieval")
#: Cells whose representative seed's eval/trajectory_*.png are copied next to the report.
TRAJECTORY_CELLS = ("t2_posenet_LD", "t2_ours_LD", "t2_ours_full", "t5_posenet_LD", "t5_ours_full")
#: The convergence plot: (label, cell) curves from val.csv (cells must carry CURVES).
CONVERGENCE = (("L_D", "t2_ours_LD"), ("L_D + L_P + L_S", "t2_ours_full"))

# The paper's numbers (median translation m, rotation deg): the 7-Scenes RedKitchen row of Tables 2-4 and
# the RobotCar row of Table 5 (test subset 2014-05-14-13-53-47).
PAPER = {
    "t2_posenet_LD": (0.59, 8.64), "t2_posenet_full": (0.24, 7.19), "t2_ours_LD": (0.23, 8.53),
    "t2_ours_full": (0.21, 6.71),
    "t3_depth20": (0.23, 10.76), "t3_depth60": (0.22, 10.18), "t3_depth100": (0.21, 6.71),
    "t4_gt_current": (0.23, 7.53), "t4_self_supervised": (0.21, 6.71),
    "t5_posenet_LD": (25.59, 15.96), "t5_ours_LD": (22.09, 10.60), "t5_ours_full": (16.28, 7.17),
}
PAPER_SOURCE = {"real": "paper: full 7-Scenes RedKitchen",
                "outdoor": "paper: Oxford RobotCar LOOP, 2014-05-14-13-53-47"}
#: (table, a, b): "is a better than b" comparisons reported with the no-difference rule. "ref:<data>:<name>"
#: names a reference row.
COMPARISONS = (
    ("table2", "t2_posenet_full", "t2_posenet_LD"),
    ("table2", "t2_ours_full", "t2_ours_LD"),
    ("table2", "t2_ours_LD", "t2_posenet_LD"),
    ("table2", "t2_ours_full", "t2_posenet_full"),
    ("table3", "t3_depth20", "t3_depth100"),
    ("table3", "t3_depth60", "t3_depth100"),
    ("table3", "t3_depth20", "t3_depth60"),
    ("table4", "t4_self_supervised", "t4_gt_current"),
    ("table5", "t5_ours_LD", "t5_posenet_LD"),
    ("table5", "t5_ours_full", "t5_posenet_LD"),
    ("table5", "t5_ours_full", "t5_ours_LD"),
    ("reference", "t2_ours_full", "ref:real:retrieval"),
    ("reference", "t2_ours_LD", "ref:real:retrieval"),
    ("reference", "t5_ours_full", "ref:outdoor:retrieval"),
    ("reference", "ref_posenet_learned_beta", "t2_posenet_LD"),
)
METRICS = ("median_translation_m", "median_rotation_deg")
TABLE_TITLES = {
    "table2": "Table 2: network x loss",
    "table3": "Table 3: depth fraction (ours, L_D + L_P + L_S)",
    "table4": "Table 4: self-supervised (both poses predicted) vs ground-truth pose of I_t",
    "table5": "Table 5 analogue: outdoor, sparse LIDAR-like depth",
    "reference": "Reference rows",
}
CELL_TITLES = {
    "t2_posenet_LD": "PoseNet (GoogLeNet), L_D", "t2_posenet_full": "PoseNet (GoogLeNet), L_D + L_P + L_S",
    "t2_ours_LD": "Ours, L_D", "t2_ours_full": "Ours, L_D + L_P + L_S",
    "t3_depth20": "20 % depth", "t3_depth60": "60 % depth", "t3_depth100": "100 % depth",
    "t4_gt_current": "w/o self-supervision (GT pose of I_t)", "t4_self_supervised": "w/ self-supervision",
    "t5_posenet_LD": "PoseNet (GoogLeNet), L_D", "t5_ours_LD": "Ours, L_D", "t5_ours_full": "Ours, L_D + L_P + L_S",
    "ref_posenet_learned_beta": "PoseNet (GoogLeNet), learned beta (Kendall 2017), L_D",
}
REFERENCE_TITLES = {"mean_pose": "mean training pose", "nearest_position_oracle": "ORACLE: nearest training position",
                    "retrieval": "image retrieval (ImageNet EfficientNet-Lite0 features)"}
CONCLUSION_BEGIN = "<!-- BEGIN CONCLUSION: hand-written; the generator keeps this section exactly as it is -->"
CONCLUSION_END = "<!-- END CONCLUSION -->"
CONCLUSION_PLACEHOLDER = ("_Placeholder: the lead writes the conclusion here after the real run (where the "
                          "constraint helps, where it does not, by how much, and why; whether ours beats "
                          "retrieval). The generator never overwrites this section._")
#: Settings that cannot change a run's result; left out of its identity key.
VOLATILE = {"data": ("cache_dir", "use_cache", "num_workers"),
            "runtime": ("progress", "log_every_steps", "checkpoint_every_steps", "checkpoint_every_minutes",
                        "stop_after_steps", "stop_after_minutes", "threads")}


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
            from photoloc.train import load_checkpoint

            if load_checkpoint(ckpt / "last.pt").get("finished"):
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


def googlenet_weights() -> dict:
    """Whether torchvision's ImageNet GoogLeNet weights are in the torch hub cache (nothing is downloaded)."""
    import torch
    import torchvision.models as tvm

    path = Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(tvm.GoogLeNet_Weights.IMAGENET1K_V1.url)
    cached = path.is_file()
    return {"imagenet_weights_cached": cached, "checked_path": str(path),
            "pretrained": "imagenet" if cached else "none"}


def cell_overrides(cell: str, seed: int, data_overrides: list[str], epochs: int, extra: list[str],
                   googlenet: str) -> list[str]:
    spec = CELLS[cell]
    net = [o.format(googlenet=googlenet) for o in NETWORKS[spec["network"]]]
    return [*data_overrides, *COMMON, f"optim.epochs={epochs}", *net, *LOSSES[spec["loss"]], *spec["extra"],
            *extra, f"runtime.seed={seed}"]


def build_plan(cells: list[str], seeds: list[int], data_overrides: dict[str, list[str]], epochs: dict[str, int],
               extra: list[str], googlenet: str) -> dict[str, Run]:
    """Unique runs (by key) of `cells` x `seeds`, each listing the cells it serves, in the order first met."""
    from photoloc.train import resolve_config

    runs: dict[str, Run] = {}
    for cell in cells:
        data = CELLS[cell]["data"]
        for seed in seeds:
            ov = cell_overrides(cell, seed, data_overrides[data], epochs[data], extra, googlenet)
            cfg = resolve_config(PRESET, overrides=ov)
            ident = identity(cfg)
            key = run_key(ident)
            if key not in runs:
                runs[key] = Run(key=key, data=data, seed=seed, overrides=ov, cfg=cfg, ident=ident)
            runs[key].cells.append(cell)
    return runs


def select_cells(patterns: list[str] | None) -> list[str]:
    """Cells matching any of the shell patterns (cell ids or table names: 't2_*', 'table5', 'reference')."""
    if not patterns:
        return list(CELLS)
    chosen = [c for c in CELLS if any(fnmatch.fnmatch(c, p) or fnmatch.fnmatch(CELLS[c]["table"], p)
                                      for p in patterns)]
    if not chosen:
        raise ConfigError(f"--only {' '.join(patterns)}: matches no cell; cells: {', '.join(CELLS)}")
    return chosen


# --- data sets ---------------------------------------------------------------------------------------
def prepare_data(quick: bool, work: Path, needed: set[str], size: tuple[int, int],
                 render: bool = True) -> dict[str, dict]:
    """Each data set's root, scene, label and facts; synthetic scenes are rendered once into <work>/data at
    `size` = (width, height), the training resolution (not with render=False: only the paths, for --plan)."""
    from photoloc.data.synth import read_synth_info, write_scene
    from photoloc.demo import real_sample_root

    out = {}
    for name in sorted(needed):
        if name == "real" and not quick:
            out[name] = {"root": str(real_sample_root()), "scene": "redkitchen", "kind": "real 7-Scenes sample"}
            continue
        config = dataclasses.replace(QUICK_SYNTH[name] if quick else OUTDOOR_SYNTH, width=size[0], height=size[1])
        root, scene = work / "data", f"{name}-synth"
        want = {"seed": SYNTH_SEED, "config": config.to_dict()}
        try:
            info = read_synth_info(root / scene)
            have = {"seed": info.get("seed"), "config": info.get("config")}
        except DataError:
            have = None
        if not render:
            train_seqs, _ = config.split()
            out[name] = {"root": str(root.resolve()), "scene": scene, "rendered": have == want,
                         "train_pairs_estimate": len(train_seqs) * (config.frames - 1)}
            continue
        if have != want:
            t0 = time.perf_counter()
            write_scene(root, scene, config, SYNTH_SEED, overwrite=True)
            print(f"rendered {root / scene} in {time.perf_counter() - t0:.0f} s", flush=True)
        info = read_synth_info(root / scene)
        coverage = [s["depth_coverage"] for s in info["sequences"]]
        out[name] = {"root": str(root.resolve()), "scene": scene,
                     "kind": "synthetic outdoor" if config.outdoor else "synthetic indoor",
                     "synth": {"seed": SYNTH_SEED, **config.to_dict()},
                     "depth_coverage_at_render": {"min": min(coverage), "max": max(coverage)}}
    return out


def data_overrides(data: dict[str, dict], work: Path, quick: bool) -> dict[str, list[str]]:
    return {name: [f"data.root={d['root']}", f"data.scene={d['scene']}", f"data.cache_dir={work / 'cache'}",
                   *(QUICK["overrides"] if quick else [])] for name, d in data.items()}


def describe_data(name: str, d: dict, cfg) -> dict:
    """Frame counts, training pairs and (outdoor) the depth coverage at the training resolution; builds the
    frame caches the runs use."""
    from photoloc.data.pairs import PairDataset
    from photoloc.train import open_store

    train, test = (open_store(cfg, split, progress=False) for split in (cfg.data.train_split, cfg.data.val_split))
    pairs = PairDataset(train, gap=cfg.data.gap)
    d = dict(d)
    d["frames"] = {"train": len(train), "test": len(test)}
    d["train_pairs"] = len(pairs)
    d["repeated_pairs_dropped"] = len(pairs.repeated)
    d["resolution"] = f"{cfg.data.width}x{cfg.data.height}"
    if d["kind"] == "real 7-Scenes sample":
        d["label"] = f"real RedKitchen sample ({len(train)}/{len(test)} frames)"
    else:
        d["label"] = f"{d['kind']} ({len(train)}/{len(test)} frames)"
    depth = train.arrays["depth_mm"] if train.arrays is not None else None
    if depth is not None and d.get("synth", {}).get("outdoor"):  # the LIDAR-like depth: < 5 %, < 20 m?
        valid = depth > 0
        d["depth_at_training_resolution"] = {
            "valid_fraction": float(valid.mean()),
            "max_depth_m": float(depth[valid].max() / 1000.0) if valid.any() else 0.0}
    return d


# --- reference rows ---------------------------------------------------------------------------------------
def references(cfg, work: Path, data: str) -> dict:
    """photoloc.baselines rows on the data set of `cfg` at its resolution, cached in <work>/references."""
    from photoloc.baselines import BASELINE_DESCRIPTIONS, run_baseline
    from photoloc.evaluate import pose_metrics
    from photoloc.train import open_store

    settings = {"root": cfg.data.root, "scene": cfg.data.scene, "width": cfg.data.width, "height": cfg.data.height,
                "register_depth": cfg.data.register_depth, "train": cfg.data.train_split, "test": cfg.data.val_split,
                "baselines": list(REFERENCE_BASELINES)}
    path = work / "references" / f"{data}-{run_key(settings)}.json"
    if path.is_file():
        return json.loads(path.read_text())
    train, test = (open_store(cfg, split, progress=False) for split in (cfg.data.train_split, cfg.data.val_split))
    rows = {}
    for name in REFERENCE_BASELINES:
        t0 = time.perf_counter()
        pred = run_baseline(name, train, test)
        m = pose_metrics(*pred.errors())
        rows[name] = {**m, "wall_seconds": time.perf_counter() - t0, "description": BASELINE_DESCRIPTIONS[name]}
    out = {"settings": settings, "rows": rows}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2) + "\n")
    return out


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


# --- assembling the results ---------------------------------------------------------------------------
def cell_results(runs: dict[str, Run], records: dict[str, dict], seeds: list[int]) -> dict:
    """Per cell: its runs, the seeds done/missing, and the aggregate of each metric and of the wall time."""
    cells: dict[str, dict] = {}
    for cell, spec in CELLS.items():
        keys = [k for k, r in runs.items() if cell in r.cells]
        if not keys:
            continue
        done = [records[k] for k in keys if k in records]
        shared = sorted({c for k in keys for c in runs[k].cells if c != cell})
        cells[cell] = {
            "table": spec["table"], "data": spec["data"], "network": spec["network"], "loss": spec["loss"],
            "title": CELL_TITLES.get(cell, cell), "runs": keys, "shares_runs_with": shared,
            "seeds_done": sorted(r["seed"] for r in done),
            "seeds_missing": sorted(set(seeds) - {r["seed"] for r in done}),
            **{m: aggregate([r["metrics"][m] for r in done]) for m in METRICS},
            "wall_seconds": aggregate([r["wall_seconds"] for r in done if r["wall_seconds"] is not None]),
            "paper": PAPER.get(cell),
        }
        active = [r["photometric"] for r in done if r.get("photometric")]
        if active:
            cells[cell]["photometric"] = {k: aggregate([a[k] for a in active])
                                          for k in ("mean_mask_fraction", "steps_with_mask")}
        curves = [r["curve"] for r in done if r["curve"]]
        if curves:
            cells[cell]["curve"] = curve_summary(curves)
    return cells


def reference_cell(ref: dict, name: str) -> dict:
    row = ref["rows"][name]
    return {m: aggregate([row[m]]) for m in METRICS}


def comparisons(cells: dict, refs: dict) -> list[dict]:
    out = []
    for table, a, b in COMPARISONS:
        def get(c):
            if c.startswith("ref:"):
                _, data, name = c.split(":")
                return reference_cell(refs[data], name) if data in refs and name in refs[data]["rows"] else None
            return cells.get(c)
        ca, cb = get(a), get(b)
        if ca is None or cb is None:
            continue
        for m in METRICS:
            res = compare(ca[m], cb[m])
            if res["verdict"] == "missing":
                continue
            out.append({"table": table, "a": a, "b": b, "metric": m, "a_median": ca[m]["median"],
                        "b_median": cb[m]["median"], **res})
    return out


def convergence(cells: dict, refs: dict) -> dict:
    """Epochs for each CONVERGENCE curve to reach (median over seeds) the first curve's final error and the
    retrieval row's error, per metric."""
    curves = {label: cells[c]["curve"] for label, c in CONVERGENCE if c in cells and cells[c].get("curve")}
    if not curves:
        return {}
    out: dict = {"curves": {label: c for label, c in CONVERGENCE if label in curves}, "targets": {}}
    first = curves.get(CONVERGENCE[0][0])
    for m in METRICS:
        targets = {f"final error of {CONVERGENCE[0][0]}": first[-1][m]["median"]} if first else {}
        data = CELLS[CONVERGENCE[0][1]]["data"]
        if data in refs and "retrieval" in refs[data]["rows"]:
            targets["retrieval"] = refs[data]["rows"]["retrieval"][m]
        out["targets"][m] = {
            name: {"value": value, "epochs": {label: epochs_to_reach(c, m, value) for label, c in curves.items()}}
            for name, value in targets.items()}
    out["epochs_run"] = {label: c[-1]["epoch"] for label, c in curves.items()}
    return out


def representative(records: list[dict]) -> dict:
    """The run whose median translation error is the median over seeds (the lower middle for even n)."""
    order = sorted(records, key=lambda r: (r["metrics"]["median_translation_m"], r["seed"]))
    return order[(len(order) - 1) // 2]


def make_plots(results: dict, out_dir: Path) -> dict:
    """convergence.png and the trajectory plots of a representative seed, in out_dir; paths relative to it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    plots: dict = {"trajectories": {}}
    conv = results.get("convergence") or {}
    if conv.get("curves"):
        fig, axes = plt.subplots(1, 2, figsize=(10, 4))
        for ax, m, unit in ((axes[0], METRICS[0], "median translation error (m)"),
                            (axes[1], METRICS[1], "median rotation error (deg)")):
            for label, cell in CONVERGENCE:
                curve = results["cells"].get(cell, {}).get("curve")
                if not curve:
                    continue
                e = [r["epoch"] for r in curve]
                line, = ax.plot(e, [r[m]["median"] for r in curve], marker="o", ms=3,
                                label=f"{label} (median of {results['cells'][cell][m]['n']} seeds)")
                ax.fill_between(e, [r[m]["min"] for r in curve], [r[m]["max"] for r in curve],
                                color=line.get_color(), alpha=0.2)
            ref = results["references"].get(CELLS[CONVERGENCE[0][1]]["data"], {}).get("rows", {}).get("retrieval")
            if ref:
                ax.axhline(ref[m], color="gray", ls="--", lw=1, label="image retrieval")
            ax.set_xlabel("epoch")
            ax.set_ylabel(unit)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        data = results["data"].get(CELLS[CONVERGENCE[0][1]]["data"], {})
        fig.suptitle(f"test error against epoch, ours, {data.get('label', '')} (band: min-max over seeds)")
        fig.savefig(out_dir / "convergence.png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        plots["convergence"] = "convergence.png"
    for cell in TRAJECTORY_CELLS:
        keys = results["cells"].get(cell, {}).get("runs", [])
        recs = [results["runs"][k] for k in keys if k in results["runs"]]
        if not recs:
            continue
        rep = representative(recs)
        names = []
        for src in rep["plots"]:
            src = Path(src)
            if src.name.startswith("trajectory_") and src.is_file():
                dst = out_dir / f"{cell}_{src.name}"
                shutil.copyfile(src, dst)
                names.append(dst.name)
        plots["trajectories"][cell] = {"seed": rep["seed"], "files": names}
    return plots


# --- Markdown ----------------------------------------------------------------------------------------------
def fmt_pair(t: float | None, r: float | None, unit: str = "m") -> str:
    if t is None or r is None:
        return "-"
    return f"{t:.3f} {unit}, {r:.2f}°" if t < 10 else f"{t:.2f} {unit}, {r:.2f}°"


def fmt_cell(c: dict | None) -> str:
    if c is None or not c[METRICS[0]]["n"]:
        return "not run"
    return fmt_pair(c[METRICS[0]]["median"], c[METRICS[1]]["median"])


def fmt_spread(c: dict | None) -> str:
    if c is None or not c[METRICS[0]]["n"]:
        return "-"
    t, r = c[METRICS[0]], c[METRICS[1]]
    if t["n"] < 2:
        return "1 seed"
    return f"{t['min']:.3f}-{t['max']:.3f} m, {r['min']:.2f}-{r['max']:.2f}°"


def fmt_iqr(c: dict | None) -> str:
    if c is None or c[METRICS[0]]["n"] < 2:
        return "-"
    t, r = c[METRICS[0]], c[METRICS[1]]
    return f"{t['q1']:.3f}-{t['q3']:.3f} m, {r['q1']:.2f}-{r['q3']:.2f}°"


def fmt_comparison(c: dict, results: dict) -> str:
    def title(x):
        if x.startswith("ref:"):
            _, data, name = x.split(":")
            return f"{REFERENCE_TITLES.get(name, name)} ({data})"
        return f"{CELL_TITLES.get(x, x)} [{x}]"
    unit = "m" if c["metric"].endswith("_m") else "°"
    what = "translation" if unit == "m" else "rotation"
    nums = (f"{c['a_median']:.3f} vs {c['b_median']:.3f} {unit}" if unit == "m"
            else f"{c['a_median']:.2f} vs {c['b_median']:.2f}{unit}")
    diff = f"difference {c['difference']:+.3f}, spread {c['spread']:.3f}"
    if c["verdict"] == "no difference":
        v = "**no difference**"
    elif c["verdict"] == "one seed: no spread":
        v = "one seed each: no spread, the rule cannot decide"
    else:
        better = c["a"] if c["verdict"] == "a better" else c["b"]
        pct = abs(c["relative"]) * 100 if c["relative"] is not None else float("nan")
        side = "lower" if c["verdict"] == "a better" else "higher"
        v = f"**{title(better)} better** ({pct:.0f} % {side} for the first)"
    return f"- {what}: {title(c['a'])} vs {title(c['b'])}: {nums} ({diff}): {v}"


def table_md(results: dict, table: str, cells: list[str]) -> list[str]:
    cs = results["cells"]
    data = CELLS[cells[0]]["data"]
    dlabel = results["data"].get(data, {}).get("label", data)
    head = "| | " + " | ".join(CELL_TITLES[c] for c in cells) + " |"
    lines = [head, "|---" * (len(cells) + 1) + "|"]
    if any(c in PAPER for c in cells):
        lines.append(f"| {PAPER_SOURCE[data]} | " + " | ".join(
            fmt_pair(*PAPER[c]) if c in PAPER else "-" for c in cells) + " |")
    n = max((cs[c][METRICS[0]]["n"] for c in cells if c in cs), default=0)
    lines.append(f"| ours: {dlabel}, median of {n} seed(s) | " + " | ".join(fmt_cell(cs.get(c)) for c in cells) + " |")
    lines.append("| spread (min-max over seeds) | " + " | ".join(fmt_spread(cs.get(c)) for c in cells) + " |")
    lines.append("| IQR over seeds | " + " | ".join(fmt_iqr(cs.get(c)) for c in cells) + " |")
    lines.append("| median wall time per run | " + " | ".join(
        f"{cs[c]['wall_seconds']['median'] / 60:.1f} min" if c in cs and cs[c]["wall_seconds"]["n"] else "-"
        for c in cells) + " |")
    if any(cs.get(c, {}).get("photometric") for c in cells):
        def act(c):
            a = cs.get(c, {}).get("photometric")
            if not a:
                return "-"
            return (f"{100 * a['mean_mask_fraction']['median']:.2f} % of pixels, "
                    f"{100 * a['steps_with_mask']['median']:.0f} % of steps")
        lines.append("| photometric mask (median over seeds of the mean share of pixels in L_P/L_S; share of logged "
                     "steps with any) | " + " | ".join(act(c) for c in cells) + " |")
    shared = [f"{c} = {', '.join(cs[c]['shares_runs_with'])}" for c in cells if c in cs and cs[c]["shares_runs_with"]]
    if shared:
        lines += ["", "Shared runs (one config, trained once): " + "; ".join(shared) + "."]
    comps = [c for c in results["comparisons"] if c["table"] == table]
    if comps:
        lines += ["", "Comparisons (a difference no larger than the larger min-max spread of the two is "
                  "no difference):"]
        lines += [fmt_comparison(c, results) for c in comps]
    lines += ["", commands_for(results, cells)]
    return lines


def commands_for(results: dict, cells: list[str]) -> str:
    """'Produced by' line: the commands whose sessions trained these cells' runs, and the report command."""
    keys = {k for c in cells for k in results["cells"].get(c, {}).get("runs", [])}
    cmds = sorted({s["command"] for k in keys if k in results["runs"] for s in results["runs"][k]["sessions"]
                   if s["command"]})
    return ("Produced by " + ("; ".join(f"`{c}`" for c in cmds) if cmds else "(no recorded training command)")
            + f"; tabulated by `{results['command']}`.")


def references_md(results: dict) -> list[str]:
    refs, cs = results["references"], results["cells"]
    datas = [d for d in ("real", "outdoor") if d in refs]
    if not datas:
        return []
    lines = ["| row | " + " | ".join(results["data"][d]["label"] for d in datas) + " |",
             "|---" * (len(datas) + 1) + "|"]
    for name in REFERENCE_BASELINES:
        lines.append(f"| {REFERENCE_TITLES[name]} | " + " | ".join(
            fmt_pair(refs[d]["rows"][name][METRICS[0]], refs[d]["rows"][name][METRICS[1]])
            if name in refs[d]["rows"] else "-" for d in datas) + " |")
    trained = [("ref_posenet_learned_beta", {"real": "ref_posenet_learned_beta"}),
               ("PoseNet (GoogLeNet), L_D", {"real": "t2_posenet_LD", "outdoor": "t5_posenet_LD"}),
               ("Ours, L_D", {"real": "t2_ours_LD", "outdoor": "t5_ours_LD"}),
               ("Ours, L_D + L_P + L_S", {"real": "t2_ours_full", "outdoor": "t5_ours_full"})]
    for label, by_data in trained:
        label = CELL_TITLES.get(label, label)
        vals = []
        for d in datas:
            c = cs.get(by_data.get(d, ""))
            vals.append(f"{fmt_cell(c)} ({fmt_spread(c)})" if c and c[METRICS[0]]["n"] else "-")
        lines.append(f"| {label} (median of seeds, spread) | " + " | ".join(vals) + " |")
    comps = [c for c in results["comparisons"] if c["table"] == "reference"]
    if comps:
        lines += ["", "Does ours beat image retrieval? (same no-difference rule; the retrieval row is deterministic):"]
        lines += [fmt_comparison(c, results) for c in comps]
    return lines


def settings_md(results: dict) -> list[str]:
    lines = ["| cell | data | network | loss | depth | strategy | resolution | epochs | runs (seeds) | "
             "overrides beyond "
             f"preset `{results['settings']['preset']}` |", "|---" * 10 + "|"]
    for cell, c in results["cells"].items():
        keys = c["runs"]
        rec = next((results["runs"][k] for k in keys if k in results["runs"]), None)
        plan = results["plan"][keys[0]]
        conf = rec["config"] if rec else plan["config"]
        loss = {"L_D": "L_D", "full": "L_D + L_P + L_S", "learned_beta": "L_D, learned beta"}[c["loss"]]
        skip = ("data.root=", "data.scene=", "data.cache_dir=", "runtime.seed=")
        ov = " ".join(o for o in plan["overrides"] if not o.startswith(skip))
        lines.append(f"| {cell} | {c['data']} | {conf['backbone']} ({conf['pretrained']}) | {loss} | "
                     f"{conf['depth_fraction']:g} | {conf['strategy']} | {conf['width']}x{conf['height']} | "
                     f"{conf['epochs']} | {len(c['seeds_done'])}/{len(keys)} | `{ov}` |")
    return lines


def convergence_md(results: dict, plots_rel: str | None) -> list[str]:
    conv = results.get("convergence") or {}
    if not conv:
        return ["Not run (needs the Table 2 'ours' cells)."]
    lines = []
    if plots_rel:
        lines += [f"![convergence]({plots_rel}/convergence.png)", ""]
    labels = list(conv["curves"])
    lines += ["| metric | target | " + " | ".join(f"epochs to reach it: {lab}" for lab in labels) + " |",
              "|---" * (len(labels) + 2) + "|"]
    for m, targets in conv["targets"].items():
        unit = "m" if m.endswith("_m") else "°"
        for name, t in targets.items():
            lines.append(f"| {m} | {name}: {t['value']:.3f} {unit} | " + " | ".join(
                str(t["epochs"][lab]) if t["epochs"][lab] is not None else f"not reached in {conv['epochs_run'][lab]}"
                for lab in labels) + " |")
    lines += ["", "The paper: ours converges in 50 epochs where MapNet needs 300 and PoseNet more (section IV-C); "
              "MapNet is not run here. Each curve is the median over seeds of the validation error (the test split) "
              "after each epoch (runtime.val_every=1)."]
    return lines


def report_md(results: dict, plots_rel: str | None, docs: bool) -> str:
    s = results["settings"]
    mach = results["machine"]
    lines = [("# Results: reproducing Tian, Nie, Shen 2019 on the data we have" if docs
              else "# paper_suite: Tables 2-5, convergence, reference rows"), ""]
    if results.get("quick"):
        lines += ["**QUICK MODE: toy synthetic scenes, tiny images, 1 epoch: these numbers say nothing about the "
                  "method; they check that the suite works.**", ""]
    lines += [f"Generated by `benchmarks/paper_suite.py` from `{results['json_path']}` on {results['finished']}. "
              f"Errors are median translation (m) and rotation (deg) over the test frames; each cell is the median "
              f"over seeds with its spread. A difference no larger than the larger min-max spread of the two cells "
              f"is reported as no difference.", ""]
    lines += ["Data:"]
    for name, d in results["data"].items():
        extra = ""
        if "depth_at_training_resolution" in d:
            dd = d["depth_at_training_resolution"]
            ok = dd["valid_fraction"] < 0.05 and dd["max_depth_m"] < 20.0
            extra = (f"; LIDAR-like depth on {100 * dd['valid_fraction']:.2f} % of the pixels at {d['resolution']}, "
                     f"max {dd['max_depth_m']:.1f} m" + ("" if ok else " (**NOT within < 5 %, < 20 m**)"))
        lines.append(f"- {name}: {d['label']}, {d['train_pairs']} training pairs, trained at {d['resolution']}{extra}")
    pn = s["googlenet"]
    lines += ["", f"Networks: ours = preset `{s['preset']}` ({s['ours']['backbone']}, {s['ours']['pretrained']}, "
              f"{s['ours']['width']}x{s['ours']['height']}, batch {s['ours']['batch_pairs']} pairs); PoseNet = "
              f"GoogLeNet at the same resolution and optimiser settings, "
              + ("ImageNet weights (torchvision, from the torch hub cache)." if pn["imagenet_weights_cached"] else
                 f"**trained from scratch**: torchvision's ImageNet GoogLeNet weights are not available offline "
                 f"(not in `{pn['checked_path']}`), unlike the paper's ImageNet-initialised PoseNet."),
              f"Paper numbers: the RedKitchen row of the full 7-Scenes Tables 2-4 (ResNet-50 at 320x240, 50 epochs, "
              f"TITAN V) and the RobotCar row of Table 5; ours: "
              f"{', '.join(d['label'] for d in results['data'].values())}.",
              ""]
    for table in ("table2", "table3", "table4", "table5"):
        cells = [c for c in CELLS if CELLS[c]["table"] == table]
        if not any(c in results["cells"] for c in cells):
            continue
        lines += [f"## {TABLE_TITLES[table]}", ""] + table_md(results, table, cells) + [""]
    ref = references_md(results)
    if ref:
        lines += [f"## {TABLE_TITLES['reference']}", "",
                  "Mean pose, ORACLE (reads the test ground truth: how far the test frames are from the training "
                  "frames, no method can do this), image retrieval (pose of the most similar training image), and "
                  "trained rows for comparison. Issue 5 measured once on the real sample: mean pose ~0.80 m / 24°, "
                  "retrieval ~0.20 m / 16°, a plain pretrained EfficientNet-Lite0 PoseNet (~20 min) ~0.58 m / 19°.",
                  ""] + ref + [""]
    lines += ["## Convergence", ""] + convergence_md(results, plots_rel) + [""]
    traj = results.get("plots", {}).get("trajectories", {})
    if traj and plots_rel:
        lines += ["## Trajectories (representative seed: the median one by translation error)", ""]
        for cell, t in traj.items():
            for f in t["files"]:
                lines.append(f"![{cell} seed {t['seed']}]({plots_rel}/{f})")
        lines.append("")
    lines += ["## Settings per cell", ""] + settings_md(results) + [""]
    load = ", ".join(f"{x:.2f}" for x in mach["load_average_at_start"] or [])
    lines += ["## Cost, machine, commands", "",
              f"- Machine: {mach['cpu']}, {mach['cores']} cores ({mach['usable_cores']} usable), "
              f"torch {mach['torch']}, Python {mach['python']}; load average at start {load}.",
              f"- This invocation: {results['wall_seconds'] / 60:.1f} min wall "
              f"({results['counts']['trained']} trained, "
              f"{results['counts']['resumed']} resumed, {results['counts']['reused']} reused runs); the runs' own "
              f"wall time sums to {results['total_run_seconds'] / 60:.1f} min over {len(results['runs'])} unique runs.",
              f"- Report command: `{results['command']}`"]
    commands = sorted({s_['command'] for r in results["runs"].values() for s_ in r["sessions"] if s_["command"]})
    if commands:
        lines.append("- Commands that trained the runs (every table above comes from these): "
                     + "; ".join(f"`{c}`" for c in commands))
    if results.get("failed"):
        lines.append("- FAILED runs (their seeds are missing above): "
                     + "; ".join(f"{n}: {e}" for n, e in results["failed"].items()))
    lines.append("")
    return "\n".join(lines)


def write_docs(path: Path, body: str) -> None:
    """Write the docs report, keeping the hand-written conclusion section of an existing file verbatim."""
    conclusion = CONCLUSION_PLACEHOLDER
    if path.is_file():
        old = path.read_text()
        i, j = old.find(CONCLUSION_BEGIN), old.find(CONCLUSION_END)
        if i >= 0 and j > i:
            conclusion = old[i + len(CONCLUSION_BEGIN):j].strip("\n")
    text = (body.rstrip("\n") + "\n\n## Conclusion\n\n" + CONCLUSION_BEGIN + "\n" + conclusion + "\n"
            + CONCLUSION_END + "\n")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


# --- main ------------------------------------------------------------------------------------------------------
def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="toy size: tiny synthetic scenes, 2 seeds, 1 epoch")
    p.add_argument("--only", nargs="+", metavar="CELL", help="train only these cells (shell patterns on cell ids or "
                   "table names, e.g. 't2_*' table5); the reports include every cell whose runs are finished")
    p.add_argument("--seeds", type=int, default=None,
                   help=f"seeds per cell (default {SEEDS}; --quick {QUICK['seeds']})")
    p.add_argument("--epochs", type=int, default=None,
                   help="epochs of every trained run (default: EPOCHS per data set)")
    p.add_argument("--set", nargs="+", default=[], metavar="key=value", dest="set_",
                   help="training overrides for every run (part of each run's identity)")
    p.add_argument("--out", type=Path, default=None, help="output stem: OUT.json, OUT.md, OUT/ plots "
                   "(default benchmarks/results/paper_suite, --quick: benchmarks/results/paper_suite_quick)")
    p.add_argument("--work", type=Path, default=None, help="run folders, data, caches (default runs/paper_suite, "
                   "--quick runs/paper_suite_quick)")
    p.add_argument("--docs", type=Path, default=None,
                   help="the docs report (default docs/results.md; --quick: OUT/results.md)")
    p.add_argument("--plan", action="store_true", help="print the cells and unique runs and exit")
    p.add_argument("--rate", type=float, default=None, help="with --plan: training images/s to estimate the time")
    p.add_argument("--report-only", action="store_true", help="train nothing; report the finished runs")
    args = p.parse_args(argv)
    stem = "paper_suite_quick" if args.quick else "paper_suite"
    args.out = args.out or REPO / "benchmarks" / "results" / stem
    args.work = args.work or REPO / "runs" / stem
    args.docs = args.docs or (args.out / "results.md" if args.quick else REPO / "docs" / "results.md")
    args.seeds = args.seeds if args.seeds is not None else (QUICK["seeds"] if args.quick else SEEDS)
    if args.seeds < 1:
        raise ConfigError("--seeds must be >= 1")
    if args.epochs is not None and args.epochs < 1:
        raise ConfigError("--epochs must be >= 1")
    return args


def print_plan(plan: dict[str, Run], to_train: list[str], data: dict, runs_dir: Path, gnet: dict,
               rate: float | None) -> int:
    """--plan: the unique runs, their state and cells, and (with --rate, training images/s) the estimated
    training time: pairs x 2 images x epochs / rate (validation, evaluation and setup not included)."""
    pairs = {}
    for d, info in data.items():
        if info.get("rendered", True):
            cfg = next(r.cfg for r in plan.values() if r.data == d)
            pairs[d] = describe_data(d, info, cfg)["train_pairs"]
        else:  # not rendered yet: frames - 1 pairs per training sequence
            pairs[d] = info["train_pairs_estimate"]
    print(f"{len(plan)} unique runs ({len(to_train)} selected); GoogLeNet pretrained: {gnet['pretrained']}; "
          f"training pairs: {pairs}")
    total = 0.0
    for k, r in plan.items():
        state = run_state(runs_dir / r.name, k)
        images = 2 * (pairs[r.data] // r.cfg.optim.batch_pairs) * r.cfg.optim.batch_pairs * r.cfg.optim.epochs \
            if r.data in pairs else None
        est = ""
        if rate and images:
            est = f"  ~{images / rate / 60:5.1f} min"
            total += images / rate if k in to_train and state != "finished" else 0.0
        print(f"  {'*' if k in to_train else ' '} {r.name:52s} {state:8s} epochs {r.cfg.optim.epochs:3d}"
              f"  images {images if images is not None else '?':>6}{est}  cells: {', '.join(r.cells)}")
    if rate:
        print(f"estimated training time of the selected unfinished runs at {rate:g} images/s: {total / 3600:.2f} h "
              "(plus validation, evaluation and setup)")
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except (ConfigError, DataError) as exc:
        print(f"paper_suite: error: {exc}", file=sys.stderr)
        return 2


def _main(argv: list[str] | None) -> int:
    args = parse_args(argv)
    wall = time.perf_counter()
    script = os.path.relpath(Path(__file__).resolve(), Path.cwd())
    command = " ".join(shlex.quote(a) for a in [sys.executable, script, *(argv if argv is not None else sys.argv[1:])])
    command = command.replace(str(REPO) + "/", "")
    seeds = list(range(args.seeds))
    selected = select_cells(args.only)
    epochs = {d: (QUICK["epochs"] if args.quick else args.epochs or e) for d, e in EPOCHS.items()}
    if args.quick and args.epochs:
        epochs = {d: args.epochs for d in EPOCHS}
    gnet = googlenet_weights()
    all_cells = list(CELLS)
    from photoloc.train import resolve_config

    sized = resolve_config(PRESET, overrides=(QUICK["overrides"] if args.quick else []) + list(args.set_))
    data = prepare_data(args.quick, args.work, {CELLS[c]["data"] for c in all_cells},
                        (sized.data.width, sized.data.height), render=not args.plan)
    dov = data_overrides(data, args.work, args.quick)
    plan = build_plan(all_cells, seeds, dov, epochs, list(args.set_), gnet["pretrained"])
    to_train = [k for k, r in plan.items() if set(r.cells) & set(selected)]
    runs_dir = args.work / "runs"
    if args.plan:
        return print_plan(plan, to_train, data, runs_dir, gnet, args.rate)

    ours_cfg = {d: next(r.cfg for r in plan.values() if r.data == d and r.cfg.model.backbone != "googlenet")
                for d in data}
    data_info = {d: describe_data(d, data[d], ours_cfg[d]) for d in data}
    records: dict[str, dict] = {}
    failed: dict[str, str] = {}
    trained_order = [] if args.report_only else to_train
    for i, k in enumerate(trained_order, 1):
        r = plan[k]
        t0 = time.perf_counter()
        print(f"[{i}/{len(trained_order)}] {r.name} ({', '.join(r.cells)}) ...", flush=True)
        try:
            rec = execute(r, runs_dir, command)
        except Exception as exc:  # one bad run (e.g. a non-finite loss) must not end a 2-hour suite
            failed[k] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            print(f"    FAILED: {failed[k]} (its cells report the seed as missing; rerun to retry)", flush=True)
            continue
        records[k] = rec
        m = rec["metrics"]
        print(f"    {rec['status']} in {time.perf_counter() - t0:.0f} s: {m['median_translation_m']:.3f} m, "
              f"{m['median_rotation_deg']:.2f} deg", flush=True)
    for k, r in plan.items():  # finished runs of the cells not trained now
        if k not in records:
            rec = finished_record(r, runs_dir)
            if rec is not None:
                records[k] = rec

    used = {plan[k].data for k in records} | ({CELLS[c]["data"] for c in selected} if not args.report_only else set())
    refs = {d: references(ours_cfg[d], args.work, d) for d in sorted(used)}

    cells = cell_results(plan, records, seeds)
    ours = ours_cfg.get("real") or next(iter(ours_cfg.values()))
    counts = {s: sum(1 for k in records if records[k]["status"] == s and k in trained_order)
              for s in ("trained", "resumed", "reused")}
    results = {
        "suite": "paper_suite", "format": 1, "quick": args.quick, "command": command, "machine": machine(),
        "finished": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "json_path": os.path.relpath(f"{args.out}.json", REPO),
        "settings": {
            "preset": PRESET, "seeds": seeds, "epochs": epochs, "set": list(args.set_), "selected": selected,
            "googlenet": gnet, "common": COMMON,
            "ours": {"backbone": ours.model.backbone, "pretrained": ours.model.pretrained, "width": ours.data.width,
                     "height": ours.data.height, "batch_pairs": ours.optim.batch_pairs, "bf16": ours.runtime.bf16,
                     "lambda": [ours.loss.lambda_d, ours.loss.lambda_p, ours.loss.lambda_s]},
        },
        "data": data_info,
        "plan": {k: {"name": r.name, "cells": r.cells, "overrides": r.overrides, "data": r.data, "seed": r.seed,
                     "config": {"backbone": r.cfg.model.backbone, "pretrained": r.cfg.model.pretrained,
                                "width": r.cfg.data.width, "height": r.cfg.data.height, "epochs": r.cfg.optim.epochs,
                                "depth_fraction": r.cfg.data.depth_fraction, "strategy": r.cfg.loss.strategy}}
                 for k, r in plan.items()},
        "runs": records,
        "cells": cells,
        "references": refs,
        "counts": counts,
        "failed": {plan[k].name: e for k, e in failed.items()},
        "total_run_seconds": sum(r["wall_seconds"] or 0.0 for r in records.values()),
    }
    results["comparisons"] = comparisons(cells, refs)
    results["convergence"] = convergence(cells, refs)
    results["plots"] = make_plots(results, args.out)
    results["wall_seconds"] = time.perf_counter() - wall

    args.out.parent.mkdir(parents=True, exist_ok=True)
    json_path = Path(f"{args.out}.json")
    tmp = json_path.with_name(json_path.name + ".tmp")
    tmp.write_text(json.dumps(results, indent=2, default=str) + "\n")
    os.replace(tmp, json_path)
    rel_md = os.path.relpath(args.out, args.out.parent)
    md = report_md(results, rel_md, docs=False)
    Path(f"{args.out}.md").write_text(md)
    write_docs(args.docs, report_md(results, os.path.relpath(args.out, args.docs.parent), docs=True))
    print(md)
    print(f"wrote {json_path}, {args.out}.md, {args.docs} and plots in {args.out}/")
    if failed:
        print(f"{len(failed)} run(s) failed: " + "; ".join(f"{plan[k].name}: {e}" for k, e in failed.items()),
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
