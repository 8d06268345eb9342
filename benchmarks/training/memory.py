"""Peak memory (RSS) of training steps, each variant in a fresh process: `measure_memory` starts
`python -m benchmarks.training.memory SPEC` (SPEC: JSON, see measure_memory), which builds the variant, runs a few
steps and prints "MEMORY <json>": RSS before the first step and the peak (/proc/self/status VmHWM)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import torch

from benchmarks.common import REPO
from benchmarks.training.loops import Runner, SharedModel, preset_config, preset_data, preset_variants, sample_order


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    return -1


def memory_child(spec: dict) -> dict:
    """Build one variant of one preset, run `steps` steps, report RSS before the first step and the peak (MB)."""
    if spec.get("threads"):
        torch.set_num_threads(spec["threads"])
    cfg = preset_config(spec["preset"], Path(spec["root"]), spec["scene"], spec["set"])
    variant = preset_variants(cfg.runtime.bf16)[0][spec["variant"]]
    data = preset_data(cfg, Path(spec["cache_dir"]) if spec.get("cache_dir") else None, spec["peer_register"])
    B = cfg.optim.batch_pairs
    order = sample_order(len(data.ours), (spec["steps"] + 1) * B, cfg.runtime.seed)
    shared = SharedModel(cfg, variant.channels_last, torch.device("cpu"), len(data.ours) // B)
    runner = Runner(variant, cfg, data, shared, order, spec["workers"], torch.device("cpu"))
    before = _status_kb("VmRSS")
    res = runner.block(spec["steps"])
    # VmHWM, not getrusage's ru_maxrss: that one survives execve, so it would report the parent's peak
    peak = _status_kb("VmHWM")
    return {"rss_before_first_step_mb": before / 1024, "peak_rss_mb": peak / 1024,
            "step_increase_mb": (peak - before) / 1024, "steps": spec["steps"], "step_s": res["wall_s"]}


def measure_memory(preset: str, variant: str, args, root: Path, scene: str) -> dict:
    spec = {"preset": preset, "variant": variant, "root": str(root), "scene": scene, "set": args.set,
            "workers": args.workers, "threads": args.threads, "peer_register": args.peer_register,
            "cache_dir": str(args.cache_dir) if args.cache_dir else None, "steps": 2}
    proc = subprocess.run([sys.executable, "-m", __spec__.name, json.dumps(spec)], cwd=REPO, capture_output=True,
                          text=True, timeout=1800)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("MEMORY ")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"memory child failed ({proc.returncode}): {proc.stderr[-2000:]}")
    return {"preset": preset, "variant": variant, **json.loads(lines[-1][len("MEMORY "):])}


def markdown(memory: list[dict]) -> list[str]:
    """The Markdown section of measure_memory results."""
    lines: list[str] = []
    lines += ["", "## peak memory (RSS) of a step, fresh process per variant", "",
              "| preset | variant | RSS before the first step (MB) | peak RSS (MB) | step increase (MB) |",
              "|---|---|---:|---:|---:|"]
    for r in memory:
        lines.append(f"| {r['preset']} | {r['variant']} | {r['rss_before_first_step_mb']:.0f} | "
                     f"{r['peak_rss_mb']:.0f} | {r['step_increase_mb']:.0f} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    """The child process: argv = [SPEC as JSON]."""
    args = sys.argv[1:] if argv is None else argv
    print("MEMORY " + json.dumps(memory_child(json.loads(args[0]))), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
