"""Issue 10's table: what rendered novel views and augmentation give the regressor, 3 seeds per cell.

    .venv/bin/python -m benchmarks.views_cells --runs RUNS [--seeds 0,1,2] [--epochs 7] [--data ROOT] [--no-train]
                                                [--set key=value ...]   # appended to every cell (a smoke test)

Each cell is the `cpu` preset (which trains with views) at the paper suite's length (7 epochs, validation only
at the end), with colour/hue jitter + zoom-crops on or off (stated for every cell) and L_D only or the full loss;
seeds 0-2. Missing runs are trained (in this process, photoloc.train), finished ones reused by
their config key (benchmarks.experiments: a folder with another config is refused, never reused). The cells
without views are the paper suite's own (`t2_ours_LD`, `t2_ours_full` from benchmarks/results/paper_suite.json,
same preset, epochs and seeds), and image retrieval is its reference row. Differences use the suite's rule
(benchmarks.experiments.compare: within the larger min-max spread over seeds = no difference).

Writes benchmarks/results/views_cells.{json,md}.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from benchmarks.common import RESULTS, comma_ints, default_root, record, run, write_results
from benchmarks.experiments import METRICS, aggregate, compare, execute, finished_record, plan_runs
from photoloc.errors import DataError

COMMON = ["runtime.progress=false", "runtime.log_every_steps=5", "runtime.val_every=0"]
VIEWS = ["data.views_share=0.5"]
AUG = ["data.color_jitter=0.3", "data.jitter_hue=0.05", "data.crop_scale=1.15"]  # MapNet/AtLoc-like, PoseNet's crop
NO_AUG = ["data.color_jitter=0", "data.jitter_hue=0", "data.crop_scale=1"]
L_D = ["loss.lambda_p=0", "loss.lambda_s=0"]
#: cell -> (data, loss, overrides beyond the cpu preset)
CELLS = {
    "views_aug_full": ("views + jitter + crops", "L_D + L_P + L_S", VIEWS + AUG),
    "views_aug_LD": ("views + jitter + crops", "L_D", VIEWS + AUG + L_D),
    "views_full": ("views", "L_D + L_P + L_S", VIEWS + NO_AUG),
    "views_LD": ("views", "L_D", VIEWS + NO_AUG + L_D),
}
BASELINES = {"none_full": ("t2_ours_full", "real frames only", "L_D + L_P + L_S"),
             "none_LD": ("t2_ours_LD", "real frames only", "L_D")}
#: (a, b, question) pairs compared; `retrieval` is the reference row
QUESTIONS = [
    ("views_LD", "none_LD", "views, L_D only"), ("views_full", "none_full", "views, full loss"),
    ("views_aug_full", "views_full", "augmentation on top of views, full loss"),
    ("views_aug_LD", "views_LD", "augmentation on top of views, L_D only"),
    ("views_aug_full", "views_aug_LD", "the constraint, with views + augmentation"),
    ("views_full", "views_LD", "the constraint, with views"), ("none_full", "none_LD", "the constraint, real only"),
    ("views_full", "none_full", "the cpu preset (views, full loss) vs the paper suite's"),
    ("views_full", "retrieval", "the cpu preset vs image retrieval"),
    ("views_LD", "retrieval", "views, L_D only vs image retrieval"),
    ("views_aug_full", "retrieval", "views + augmentation, full loss vs image retrieval"),
]


def _suite() -> dict:
    path = RESULTS / "paper_suite.json"
    if not path.is_file():
        raise DataError("the paper suite's results are missing (run benchmarks.paper_suite first)", path)
    return json.loads(path.read_text())


def _fmt(agg: dict, digits: int) -> str:
    if not agg["n"]:
        return "-"
    return f"{agg['median']:.{digits}f} ({agg['min']:.{digits}f}-{agg['max']:.{digits}f})"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=Path, required=True, help="folder of the run folders (reused when present)")
    ap.add_argument("--data", type=Path, default=default_root(), help="the real 7-Scenes sample root")
    ap.add_argument("--scene", default="redkitchen")
    ap.add_argument("--seeds", type=comma_ints, default=[0, 1, 2])
    ap.add_argument("--epochs", type=int, default=7)
    ap.add_argument("--no-train", action="store_true", help="aggregate the finished runs only")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override for every cell")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    t0, info = time.perf_counter(), record("benchmarks.views_cells", argv)
    command = info["command"]
    data = [f"data.root={args.data}", f"data.scene={args.scene}"]
    requests = [(cell, "real", seed, [*data, *COMMON, f"optim.epochs={args.epochs}", *extra, *args.set,
                                       f"runtime.seed={seed}"])
                for cell, (_, _, extra) in CELLS.items() for seed in args.seeds]
    plan = plan_runs(requests, preset="cpu")
    records = {}
    for key, r in plan.items():
        rec = finished_record(r, args.runs) if args.no_train else execute(r, args.runs, command)
        if rec is not None:
            records[key] = rec
    suite = _suite()
    cells: dict[str, dict] = {}
    for cell, (what, loss, extra) in CELLS.items():
        recs = sorted((rec for rec in records.values() if cell in rec["cells"]), key=lambda rec: rec["seed"])
        cells[cell] = {"data": what, "loss": loss, "overrides": extra, "seeds": [rec["seed"] for rec in recs],
                       "runs": [rec["dir"] for rec in recs],
                       "per_seed": {rec["seed"]: rec["metrics"] for rec in recs},
                       **{m: aggregate([rec["metrics"][m] for rec in recs]) for m in METRICS}}
    for cell, (suite_cell, what, loss) in BASELINES.items():
        s = suite["cells"][suite_cell]
        cells[cell] = {"data": what, "loss": loss, "overrides": list(NO_AUG) + ["data.views_share=0"],
                       "seeds": s["seeds_done"], "source": f"paper_suite.json cells.{suite_cell}",
                       **{m: s[m] for m in METRICS}}
    ret = suite["references"]["real"]["rows"]["retrieval"]
    cells["retrieval"] = {"data": "nearest training image (retrieval)", "loss": "-", "seeds": [],
                          "source": "paper_suite.json references.real.rows.retrieval",
                          **{m: aggregate([ret[m]]) for m in METRICS}}
    comparisons = [{"a": a, "b": b, "question": q, "metric": m, **compare(cells[a][m], cells[b][m])}
                   for a, b, q in QUESTIONS for m in METRICS]
    result = {**info, "epochs": args.epochs,
              "seeds": args.seeds, "set": args.set, "cells": cells, "comparisons": comparisons,
              "wall_seconds": time.perf_counter() - t0}
    lines = ["# Novel views and augmentation: 3 seeds per cell (issue 10)", "",
             f"- every cell: `--preset cpu` (EfficientNet-Lite0 ImageNet, 160x120), {args.epochs} epochs, "
             f"`{' '.join(COMMON + args.set)}`; {args.data / args.scene}, test split",
             "- the real-frames-only cells are the paper suite's `t2_ours_*` (same preset without views and "
             "augmentation, same epochs and seeds); retrieval is its reference row", "",
             "| cell | data | loss | seeds | median translation m (min-max) | median rotation deg (min-max) |",
             "|---|---|---|---|---|---|"]
    for cell, c in cells.items():
        lines.append(f"| {cell} | {c['data']} | {c['loss']} | {','.join(map(str, c['seeds'])) or '-'} | "
                     f"{_fmt(c['median_translation_m'], 3)} | {_fmt(c['median_rotation_deg'], 2)} |")
    lines += ["", "Differences (the paper suite's rule: |a - b| within the larger min-max spread = no difference):", "",
              "| question | a | b | metric | a - b | spread | verdict |", "|---|---|---|---|---:|---:|---|"]
    for c in comparisons:
        diff = "-" if c["difference"] is None else f"{c['difference']:+.3f}"
        spread = "-" if c["spread"] is None else f"{c['spread']:.3f}"
        lines.append(f"| {c['question']} | {c['a']} | {c['b']} | {c['metric']} | {diff} | {spread} | {c['verdict']} |")
    write_results(args.out, "views_cells", result, "\n".join(lines))
    return 0


if __name__ == "__main__":
    run(main)
