"""The paper-reproduction suite (issue 5): Tables 2-5 of Tian, Nie, Shen 2019, the convergence claim and the
reference rows, on the data we have, over several seeds; JSON + Markdown + docs/results.md.

    .venv/bin/python -m benchmarks.paper_suite                    # every cell, 3 seeds (the lead's run)
    .venv/bin/python -m benchmarks.paper_suite --plan             # list the cells and unique runs, train nothing
    .venv/bin/python -m benchmarks.paper_suite --quick            # toy size, 2 seeds, 1 epoch (smoke test)
    .venv/bin/python -m benchmarks.paper_suite --only 't2_*' --seeds 3
    .venv/bin/python -m benchmarks.paper_suite --report-only      # rebuild the reports from finished runs

The pipeline: data sets (benchmarks.paper_data) -> the plan, cells x seeds as unique runs (the cells and their
settings: benchmarks.paper_settings, the one place to size the budget) -> train, resume or reuse each run
(benchmarks.experiments: run identity, reuse, resume) -> per-cell summaries over seeds, comparisons with the
no-difference rule, convergence -> the report (benchmarks.paper_report). Cells that name the same resolved config
share its runs (Table 3's 100 % depth and Table 4's self-supervised column ARE Table 2's "ours, full loss" runs).

"Ours" is PRESETS[PRESET]'s network and resolution, read at run time; "PoseNet" is GoogLeNet at the same
resolution and optimiser settings (ImageNet weights when torchvision's file is in the torch hub cache, else
trained from scratch: recorded in the JSON). A difference between two cells no larger than the larger of their
two min-max ranges over seeds is reported as "no difference".

Outputs: <out>.json (every run and cell), <out>.md (the tables), <out>/ (convergence plot, trajectory plots of a
representative seed) and --docs (default docs/results.md; with --quick <out>/results.md), whose conclusion
section (between the CONCLUSION markers) is written by hand and kept as it is by every regeneration.
"""

from __future__ import annotations

import argparse
import fnmatch
import os
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from benchmarks.common import REPO, command_line, machine
from benchmarks.experiments import (
    METRICS,
    Run,
    aggregate,
    compare,
    curve_summary,
    epochs_to_reach,
    execute,
    finished_record,
    plan_runs,
    run_state,
)
from benchmarks.paper_data import data_overrides, describe_data, googlenet_weights, prepare_data, references
from benchmarks.paper_report import make_plots, write_reports
from benchmarks.paper_settings import (
    CELL_TITLES,
    CELLS,
    COMMON,
    COMPARISONS,
    CONVERGENCE,
    EPOCHS,
    LOSSES,
    NETWORKS,
    PAPER,
    PRESET,
    QUICK,
    SEEDS,
)
from photoloc.errors import ConfigError, DataError


# --- the plan ---------------------------------------------------------------------------------------
def cell_overrides(cell: str, seed: int, data_overrides: list[str], epochs: int, extra: list[str],
                   googlenet: str) -> list[str]:
    """A cell's training overrides: data <- COMMON <- epochs <- network <- loss <- cell extras <- --set <- seed."""
    spec = CELLS[cell]
    net = [o.format(googlenet=googlenet) for o in NETWORKS[spec["network"]]]
    return [*data_overrides, *COMMON, f"optim.epochs={epochs}", *net, *LOSSES[spec["loss"]], *spec["extra"],
            *extra, f"runtime.seed={seed}"]


def build_plan(cells: list[str], seeds: list[int], data_overrides: dict[str, list[str]], epochs: dict[str, int],
               extra: list[str], googlenet: str) -> dict[str, Run]:
    """Unique runs (by key) of `cells` x `seeds`, each listing the cells it serves, in the order first met."""
    requests = []
    for cell in cells:
        data = CELLS[cell]["data"]
        for seed in seeds:
            overrides = cell_overrides(cell, seed, data_overrides[data], epochs[data], extra, googlenet)
            requests.append((cell, data, seed, overrides))
    return plan_runs(requests, PRESET)


def select_cells(patterns: list[str] | None) -> list[str]:
    """Cells matching any of the shell patterns (cell ids or table names: 't2_*', 'table5', 'reference')."""
    if not patterns:
        return list(CELLS)
    chosen = [c for c in CELLS if any(fnmatch.fnmatch(c, p) or fnmatch.fnmatch(CELLS[c]["table"], p)
                                      for p in patterns)]
    if not chosen:
        raise ConfigError(f"--only {' '.join(patterns)}: matches no cell; cells: {', '.join(CELLS)}")
    return chosen


# --- training -----------------------------------------------------------------------------------------
def train_runs(plan: dict[str, Run], keys: list[str], runs_dir: Path, command: str) -> tuple[dict, dict]:
    """Train, resume or reuse the runs `keys` of the plan, then collect every other finished run of the plan:
    (records by key, failures by key). One failing run is reported and the suite goes on."""
    records: dict[str, dict] = {}
    failed: dict[str, str] = {}
    for i, k in enumerate(keys, 1):
        r = plan[k]
        t0 = time.perf_counter()
        print(f"[{i}/{len(keys)}] {r.name} ({', '.join(r.cells)}) ...", flush=True)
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
    return records, failed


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
    command = command_line("benchmarks.paper_suite", argv).replace(str(REPO) + "/", "")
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
    trained_order = [] if args.report_only else to_train
    records, failed = train_runs(plan, trained_order, runs_dir, command)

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

    write_reports(results, args.out, args.docs)
    if failed:
        print(f"{len(failed)} run(s) failed: " + "; ".join(f"{plan[k].name}: {e}" for k, e in failed.items()),
              file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
