"""The paper preset on Oxford RobotCar on the GPU (issue 13, Table 5): ResNet-50, 320x240, 12 images per step, trained
on 2014-05-14-13-59-05 and tested on 2014-05-14-13-53-47 (the LOOP), once with L_D only and once with
L_D + L_P + L_S, each stopped after --minutes of training (or at the end of the 50-epoch schedule).

    PHOTOLOC_ROBOTCAR=/data/robotcar .venv/bin/python -m benchmarks.gpu_robotcar --minutes 30
    .venv/bin/python -m benchmarks.gpu_robotcar --synthetic --minutes 2      # no data: two rendered traversals
    .venv/bin/python -m benchmarks.gpu_robotcar --synthetic --allow-cpu --minutes 0.2 --set ...  # check it

ROOT holds the traversals as downloaded plus the SDK's models/ and extrinsics/ (docs/robotcar.md). Frames are
prepared once into the frame cache (demosaic, undistort, INS poses, LIDAR depth < 20 m). Each variant runs
photoloc.train.train (no selection on the test traversal: the last checkpoint is evaluated) and the script writes
benchmarks/results/gpu_robotcar.{json,md}: median translation (m) / rotation (deg) per variant, images/s, the
depth density of the training frames. The paper's Table 5: PoseNet 25.59 m / 15.96 deg, ours L_D 22.09 / 10.60,
ours L_D + L_P + L_S 16.28 / 7.17. Without CUDA it refuses unless --allow-cpu; without data it stops with a
DataError naming what is missing.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from benchmarks.common import command_line, git_commit, machine, read_log, run, write_results
from benchmarks.gpu_training_speed import pick_device
from photoloc.errors import ConfigError, DataError

TRAIN, TEST = "2014-05-14-13-59-05", "2014-05-14-13-53-47"
VARIANTS = {"LD": ["loss.lambda_p=0", "loss.lambda_s=0"], "full": []}
PAPER = {"PoseNet": (25.59, 15.96), "LD": (22.09, 10.60), "full": (16.28, 7.17)}


def default_root() -> Path | None:
    env = os.environ.get("PHOTOLOC_ROBOTCAR")
    return Path(env) if env else None


def synthetic_root(tmp: Path) -> tuple[Path, str, str]:
    """Two synthetic traversals of one street (photoloc.data.synth.robotcar), train and test, 320x240."""
    from photoloc.data.synth.robotcar import RobotCarSynthConfig, write_robotcar

    cfg = RobotCarSynthConfig(width=320, height=240, frames=160)
    write_robotcar(tmp, "synth-train", cfg, seed=0, start=0.0)
    write_robotcar(tmp, "synth-test", cfg, seed=0, start=40.0)
    return tmp, "synth-train", "synth-test"


def markdown(result: dict) -> str:
    lines = [
        "# gpu_robotcar: the paper preset on Oxford RobotCar (Table 5)",
        "",
        f"- command: `{result['command']}`",
        f"- device: {result['machine'].get('gpu', 'CPU (no CUDA: --allow-cpu)')}; data: {result['data']} "
        f"(train {result['train']}, test {result['test']}); {result['minutes']} min of training per variant",
        "",
        "| variant | test median m | test median deg | frames | steps | images/s | paper (m, deg) |",
        "|---|---:|---:|---:|---:|---:|---|",
    ]
    for name, v in result["variants"].items():
        e = v["test_error"]
        lines.append(
            f"| {name} | {e['median_translation_m']:.2f} | {e['median_rotation_deg']:.2f} | {e['frames']} | "
            f"{v['global_step']} | {v['images_per_s']:.1f} | {PAPER[name][0]}, {PAPER[name][1]} |"
        )
    lines += ["", f"PoseNet in the paper: {PAPER['PoseNet'][0]} m, {PAPER['PoseNet'][1]} deg."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=default_root(), help="RobotCar root (default $PHOTOLOC_ROBOTCAR)")
    p.add_argument("--train", default=TRAIN, help=f"training traversal(s), comma-separated (default {TRAIN})")
    p.add_argument("--test", default=TEST, help=f"test traversal (default {TEST})")
    p.add_argument("--synthetic", action="store_true", help="two rendered traversals instead of the real data")
    p.add_argument("--variants", default="LD,full", help="comma-separated subset of LD, full")
    p.add_argument("--minutes", type=float, default=30.0, help="training time budget per variant (default 30)")
    p.add_argument("--workers", type=int, default=min(8, os.cpu_count() or 1), help="DataLoader workers")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="TrainConfig override (repeatable)")
    p.add_argument("--allow-cpu", action="store_true", help="run on the CPU when CUDA is absent (to check the script)")
    p.add_argument("--run-dir", type=Path, default=None, help="keep the run folders here (default: temporary)")
    p.add_argument("--cache-dir", type=Path, default=None, help="frame cache dir (default photoloc's)")
    p.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results")
    args = p.parse_args(argv)
    if not args.minutes > 0:
        raise ConfigError(f"--minutes must be > 0, got {args.minutes}")
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = [v for v in variants if v not in VARIANTS]
    if bad or not variants:
        raise ConfigError(f"--variants must name LD and/or full, got {args.variants!r}")
    if not args.synthetic:
        if args.root is None:
            raise DataError(
                "no RobotCar root: pass --root ROOT or set PHOTOLOC_ROBOTCAR (docs/robotcar.md), or --synthetic"
            )
        for name in [*args.train.split(","), args.test]:
            if not (args.root / name / "gps" / "ins.csv").is_file():
                raise DataError(f"traversal {name} not found (needs {name}/gps/ins.csv; docs/robotcar.md)", args.root)
    device = pick_device(args.allow_cpu)
    from photoloc.checkpoint import Checkpoint
    from photoloc.data.pairs import PairDataset
    from photoloc.data.robotcar import depth_stats
    from photoloc.evaluate import pose_metrics
    from photoloc.train import open_store, predict_store, resolve_config, train

    command = command_line(__spec__.name, argv)
    started = time.perf_counter()
    result = {
        "benchmark": "gpu_robotcar",
        "command": command,
        "machine": machine(),
        "git_commit": git_commit(),
        "device": str(device),
        "minutes": args.minutes,
        "variants": {},
    }
    with tempfile.TemporaryDirectory(prefix="gpu_robotcar-") as tmp:
        if args.synthetic:
            root, train_names, test_names = synthetic_root(Path(tmp) / "data")
        else:
            root, train_names, test_names = args.root, args.train, args.test
        result.update(
            data=str(root) if not args.synthetic else "synthetic traversals", train=train_names, test=test_names
        )
        for name in variants:
            base = [
                f"data.root={root}",
                "data.dataset=robotcar",
                f"data.train_split={train_names}",
                f"data.val_split={test_names}",
                f"data.num_workers={args.workers}",
                f"runtime.device={device.type}",
                f"runtime.stop_after_minutes={args.minutes}",
                "runtime.progress=false",
                *VARIANTS[name],
            ]
            if args.cache_dir is not None:
                base.append(f"data.cache_dir={args.cache_dir}")
            cfg = resolve_config("paper", overrides=[*base, *args.set])
            run_dir = (args.run_dir or Path(tmp) / "runs") / name
            print(
                f"training {name} on {result['data']} for up to {args.minutes} min on {device} -> {run_dir}", flush=True
            )
            out = train(cfg, run_dir)
            if out.get("stopped"):
                model = Checkpoint.read(run_dir / "checkpoints" / "last.pt").build_model().to(device)
                pred = predict_store(model, open_store(cfg, cfg.data.val_split), device, bf16=cfg.runtime.bf16)
                error = pose_metrics(*pred.errors())
            else:
                error = {
                    k: out[k]
                    for k in (
                        "frames",
                        "median_translation_m",
                        "median_rotation_deg",
                        "mean_translation_m",
                        "mean_rotation_deg",
                    )
                }
            logged = [float(r["images_per_s"]) for r in read_log(run_dir, "log.csv")]
            steps = int(read_log(run_dir, "log.csv")[-1]["step"]) if logged else 0
            result["variants"][name] = {
                "test_error": error,
                "global_step": steps,
                "stopped": bool(out.get("stopped")),
                "images_per_s": sorted(logged)[len(logged) // 2] if logged else float("nan"),
                "set": [*VARIANTS[name], *args.set],
            }
        store = open_store(cfg, cfg.data.train_split, progress=False)
        result["train_frames"] = len(store)
        result["train_pairs"] = len(PairDataset(store, gap=cfg.data.gap))
        result["train_depth"] = depth_stats(store) if len(store) <= 2000 else "not computed (> 2000 frames)"
    result["seconds"] = time.perf_counter() - started
    write_results(args.out, "gpu_robotcar", result, markdown(result))
    return 0


if __name__ == "__main__":
    run(main)
