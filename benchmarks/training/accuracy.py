"""Accuracy of a speed setting: train the cpu preset twice per seed on the real sample, the setting on and off,
everything else equal, and report both test errors (median/mean, recall, validation history, time, images/s).

    .venv/bin/python -m benchmarks.training.accuracy --compare bf16   # bf16 autocast on vs off (~8-10 min per run)
    .venv/bin/python -m benchmarks.training.accuracy --compare ssim   # kornia SSIM window 7 vs avgpool3

Writes benchmarks/results/training_<kind>_accuracy.{json,md} (`_quick` with --quick). Run folders go to a
temporary folder unless --runs-dir DIR. Data: the real 7-Scenes sample, else a synthetic scene (said so).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from benchmarks.common import (
    comma_ints,
    command_line,
    default_root,
    git_commit,
    load_average,
    machine,
    read_log,
    run,
    write_results,
)
from benchmarks.training.loops import RESULTS, find_data, fmt, median
from photoloc.data.synth import SynthConfig
from photoloc.train import resolve_config, train

ACCURACY_MODES = {
    "bf16": [("bf16 autocast on", ["runtime.bf16=true"]), ("bf16 autocast off (fp32)", ["runtime.bf16=false"])],
    "ssim": [("kornia SSIM window 7", ["loss.ssim=kornia", "loss.ssim_window=7"]),
             ("3x3 box SSIM (avgpool3)", ["loss.ssim=avgpool3"])],
}


def _val_history(run: Path) -> list[dict]:
    return [{k: float(v) for k, v in row.items()} for row in read_log(run, "val.csv")]


def _median_images_per_s(run: Path) -> float:
    values = [float(row["images_per_s"]) for row in read_log(run, "log.csv")]
    return median(values[1:] or values) if values else float("nan")


def accuracy(args, kind: str, root: Path, scene: str, label: str, runs_dir: Path) -> dict:
    """Train the cpu preset once per setting of `kind` and seed, same seed and everything else; test errors."""
    results = []
    for seed in args.seeds:
        for name, extra in ACCURACY_MODES[kind]:
            cfg = resolve_config("cpu", overrides=[f"data.root={root}", f"data.scene={scene}", f"runtime.seed={seed}",
                                                   "runtime.progress=false", *args.set, *extra])
            if args.threads:
                cfg.runtime.threads = args.threads
            out = runs_dir / f"{kind}-{'-'.join(extra).replace('=', '_').replace('.', '_')}-seed{seed}"
            print(f"training cpu preset, {name}, seed {seed} -> {out}", flush=True)
            t0 = time.perf_counter()
            metrics = train(cfg, out)
            results.append({"setting": name, "overrides": extra, "seed": seed, "seconds": time.perf_counter() - t0,
                            "median_translation_m": metrics["median_translation_m"],
                            "median_rotation_deg": metrics["median_rotation_deg"],
                            "mean_translation_m": metrics["mean_translation_m"],
                            "mean_rotation_deg": metrics["mean_rotation_deg"], "recall": metrics["recall"],
                            "median_images_per_s": _median_images_per_s(out), "val_history": _val_history(out),
                            "config": {"epochs": cfg.optim.epochs, "backbone": cfg.model.backbone,
                                       "pretrained": cfg.model.pretrained, "bf16": cfg.runtime.bf16,
                                       "channels_last": cfg.runtime.channels_last, "ssim": cfg.loss.ssim,
                                       "ssim_window": cfg.loss.ssim_window, "size": [cfg.data.width, cfg.data.height],
                                       "val_split": cfg.data.val_split}})
    names = [n for n, _ in ACCURACY_MODES[kind]]
    diffs = []
    for seed in args.seeds:
        a, b = (next(r for r in results if r["seed"] == seed and r["setting"] == n) for n in names)
        diffs.append({"seed": seed, "delta_median_translation_mm": 1000 * (a["median_translation_m"]
                                                                         - b["median_translation_m"]),
                      "delta_median_rotation_deg": a["median_rotation_deg"] - b["median_rotation_deg"]})
    return {"kind": kind, "data": label, "runs_dir": str(runs_dir), "seeds": args.seeds, "runs": results,
            "differences_of": f"{names[0]} - {names[1]}", "differences": diffs}


def accuracy_markdown(result: dict) -> str:
    a = result["accuracy"]
    title = {"bf16": "bf16 autocast on vs off", "ssim": "SSIM: kornia window 7 vs 3x3 box (avgpool3)"}[a["kind"]]
    lines = [f"# benchmarks.training.accuracy --compare {a['kind']}: {title}, cpu preset, "
             "same seed", "",
             f"- command: `{result['command']}`",
             f"- machine: {result['machine']['cpu']}, {result['machine']['cores']} cores, torch "
             f"{result['machine']['torch']}, load average at start {result['machine']['load_average_at_start']}",
             f"- data: {a['data']}; test errors on the val split after the full schedule; took "
             f"{result['seconds'] / 60:.1f} min", "",
             "| setting | seed | median m | median deg | mean m | mean deg | train min | images/s |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in a["runs"]:
        lines.append(f"| {r['setting']} | {r['seed']} | {r['median_translation_m']:.3f} | "
                     f"{r['median_rotation_deg']:.2f} | "
                     f"{r['mean_translation_m']:.3f} | {r['mean_rotation_deg']:.2f} | {r['seconds'] / 60:.1f} | "
                     f"{fmt(r['median_images_per_s'], 1)} |")
    lines += ["", f"Differences ({a['differences_of']}, same seed):", ""]
    for d in a["differences"]:
        lines.append(f"- seed {d['seed']}: median translation {d['delta_median_translation_mm']:+.1f} mm, median "
                     f"rotation {d['delta_median_rotation_deg']:+.2f} deg")
    if len(a["seeds"]) == 1:
        lines += ["", "One seed: no spread is measured, so a difference here is one draw, not an effect."]
    return "\n".join(lines) + "\n"



def parse_args(argv: list[str] | None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--compare", action="append", choices=sorted(ACCURACY_MODES), default=None,
                   help="the setting to train on and off (repeatable; default bf16)")
    p.add_argument("--quick", action="store_true", help="tiny synthetic scene where the sample is absent; "
                   "writes training_<kind>_accuracy_quick.*")
    p.add_argument("--root", type=Path, default=default_root())
    p.add_argument("--scene", default="redkitchen")
    p.add_argument("--synthetic", action="store_true", help="use a synthetic scene even if the sample exists")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="TrainConfig override for every training (repeatable), e.g. model.backbone=resnet50")
    p.add_argument("--threads", type=int, default=0, help="runtime.threads of every training (0 = the preset's)")
    p.add_argument("--seeds", type=comma_ints, default=[0], help="seeds (default 0)")
    p.add_argument("--runs-dir", type=Path, default=None, help="keep the run folders here "
                   "(default: a temporary folder, deleted)")
    p.add_argument("--out", type=Path, default=RESULTS)
    args = p.parse_args(argv)
    args.compare = args.compare or ["bf16"]
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    started = time.perf_counter()
    command, info = command_line(__spec__.name, argv), machine()
    with tempfile.TemporaryDirectory(prefix="bench_training_accuracy-") as tmp_name:
        tmp = Path(tmp_name)
        root, scene, label = find_data(args.root, args.scene, args.synthetic, tmp,
                                       SynthConfig(sequences=3, frames=20 if args.quick else 60))
        for kind in args.compare:
            acc = accuracy(args, kind, root, scene, label, args.runs_dir or tmp / "runs")
            result = {"benchmark": "bench_training", "mode": f"{kind}_accuracy", "command": command,
                      "machine": info, "load_average_at_end": load_average(), "git_commit": git_commit(),
                      "seconds": time.perf_counter() - started, "accuracy": acc}
            write_results(args.out, f"training_{kind}_accuracy{'_quick' if args.quick else ''}", result,
                          accuracy_markdown(result))
    return 0


if __name__ == "__main__":
    run(main)
