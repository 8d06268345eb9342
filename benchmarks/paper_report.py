"""The paper suite's report: the tables beside the paper's numbers, comparisons, convergence, settings, plots,
and docs/results.md with its hand-written conclusion kept verbatim."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from benchmarks.experiments import METRICS, representative
from benchmarks.paper_settings import (
    CELL_TITLES,
    CELLS,
    CONCLUSION_BEGIN,
    CONCLUSION_END,
    CONCLUSION_PLACEHOLDER,
    CONVERGENCE,
    PAPER,
    PAPER_SOURCE,
    REFERENCE_BASELINES,
    REFERENCE_TITLES,
    TABLE_TITLES,
    TRAJECTORY_CELLS,
)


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


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_reports(results: dict, out: Path, docs: Path) -> None:
    """<out>.json, <out>.md (plots in <out>/) and the docs report, each written atomically; the table on stdout."""
    json_path, md_path = Path(f"{out}.json"), Path(f"{out}.md")
    _write_atomic(json_path, json.dumps(results, indent=2, default=str) + "\n")
    md = report_md(results, os.path.relpath(out, out.parent), docs=False)
    _write_atomic(md_path, md)
    write_docs(docs, report_md(results, os.path.relpath(out, docs.parent), docs=True))
    print(md)
    print(f"wrote {json_path}, {md_path}, {docs} and plots in {out}/")


def write_docs(path: Path, body: str) -> None:
    """Write the docs report, keeping the hand-written conclusion section of an existing file verbatim, and the
    sections other benchmarks keep after it (the map localizer, novel views) as they are."""
    conclusion, after = CONCLUSION_PLACEHOLDER, ""
    if path.is_file():
        old = path.read_text()
        i, j = old.find(CONCLUSION_BEGIN), old.find(CONCLUSION_END)
        if i >= 0 and j > i:
            conclusion = old[i + len(CONCLUSION_BEGIN):j].strip("\n")
            after = old[j + len(CONCLUSION_END):].strip("\n")
    text = (body.rstrip("\n") + "\n\n## Conclusion\n\n" + CONCLUSION_BEGIN + "\n" + conclusion + "\n"
            + CONCLUSION_END + "\n" + ("\n" + after + "\n" if after else ""))
    _write_atomic(path, text)


