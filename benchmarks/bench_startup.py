"""How long the command line takes to answer, as a user calls it (a fresh process each time, wall clock):
`photoloc --help`, `photoloc localize --map MAP IMAGE` (one image, the engine cache warm: the first call is a
warm-up that may build the descriptor engine) and `photoloc serve --map MAP` until GET /health answers (and
until its first POST /localize answer). Each figure: the median of --runs runs, min and max beside. Also the
engine cache's entry count after each localize run (a cache that misses grows by one entry per command) and
whether torch was imported (`python -X importtime`).

    python -m benchmarks.bench_startup                        # this tree, a synthetic room (photoloc synth)
    python -m benchmarks.bench_startup --baseline ../main     # and another checkout, same runs, interleaved

The map: `photoloc synth` (2 sequences x 40 frames, 640x480) + `photoloc map build` of the training sequence, in
a temporary folder; queries: frames of the test sequence. Each checkout gets its own PHOTOLOC_CACHE.
"""

from __future__ import annotations

import argparse
import os
import re
import resource
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import REPO, command_line, git_commit, load_average, machine, run, write_results


def _env(repo: Path, cache: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("PHOTOLOC_ENGINE_CACHE",)}
    return {**env, "PYTHONPATH": str(repo), "PHOTOLOC_CACHE": str(cache)}


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _photoloc(repo: Path, cache: Path, args: list[str], importtime: bool = False,
              timeout: float = 600) -> tuple[float, subprocess.CompletedProcess, float]:
    """(wall s, the process, its CPU s: user + system) of `python [-X importtime] -c 'photoloc.cli.main()' ARGS`
    with repo's photoloc."""
    flags = ["-X", "importtime"] if importtime else []
    cmd = [sys.executable, *flags, "-c", "import sys; from photoloc.cli import main; sys.exit(main())", *args]
    cpu = _children_cpu()
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=_env(repo, cache), cwd=repo, timeout=timeout)
    wall = time.perf_counter() - start
    cpu = _children_cpu() - cpu
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed ({proc.returncode}): {proc.stderr[-1500:]}")
    return wall, proc, cpu


def _entries(cache: Path) -> int:
    folder = cache / "engines"
    return len([p for p in folder.glob("*.json") if re.fullmatch(r"[0-9a-f]{32}\.json", p.name)]) \
        if folder.is_dir() else 0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _process_cpu(pid: int) -> float:
    """CPU seconds (user + system) a running process has used so far (/proc/PID/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _serve(repo: Path, cache: Path, the_map: Path, image: bytes, timeout: float = 300) -> tuple[float, ...]:
    """(s until GET /health answers 200, s until the first POST /localize answered, both from the process start;
    the server's CPU s at those two moments)."""
    import httpx

    port = _free_port()
    cmd = [sys.executable, "-c", "import sys; from photoloc.cli import main; sys.exit(main())", "serve", "--map",
           str(the_map), "--port", str(port), "--log-level", "warning"]
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, env=_env(repo, cache), cwd=repo, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    url = f"http://127.0.0.1:{port}"
    try:
        ready = None
        while ready is None:
            if proc.poll() is not None:
                raise RuntimeError(f"serve exited ({proc.returncode}): {proc.stderr.read()[-1500:]}")
            if time.perf_counter() - start > timeout:
                raise RuntimeError("serve did not answer /health")
            try:
                if httpx.get(url + "/health", timeout=2).status_code == 200:
                    ready, ready_cpu = time.perf_counter() - start, _process_cpu(proc.pid)
            except httpx.HTTPError:
                time.sleep(0.02)
        answer = httpx.post(url + "/localize", content=image, headers={"content-type": "image/png"}, timeout=timeout)
        if answer.status_code != 200:
            raise RuntimeError(f"/localize answered {answer.status_code}: {answer.text[:300]}")
        return ready, time.perf_counter() - start, ready_cpu, _process_cpu(proc.pid)
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _summary(values: list[float]) -> dict:
    return {"median_s": round(statistics.median(values), 3), "min_s": round(min(values), 3),
            "max_s": round(max(values), 3), "runs": [round(v, 3) for v in values]}


def warm_up(name: str, repo: Path, cache: Path, the_map: Path, image: Path) -> dict:
    """One checkout's record, after its first localize (a warm-up: it may build the descriptor engine)."""
    first = _photoloc(repo, cache, ["localize", "--map", str(the_map), str(image)])[0]
    return {"name": name, "repo": str(repo), "commit": git_commit_of(repo), "cache": str(cache),
            "warmup_localize_s": round(first, 3), "help": [], "localize": [], "entries": [_entries(cache)],
            "torch_in_localize": None, "serve_ready": [], "serve_first_answer": [], "help_cpu": [],
            "localize_cpu": [], "serve_ready_cpu": [], "serve_first_answer_cpu": []}


def git_commit_of(repo: Path) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=30)
    except OSError:
        return None
    return out.stdout.strip() or None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", type=int, default=5, help="runs of each figure (default 5)")
    p.add_argument("--baseline", help="another checkout of photoloc (its repository root) measured the same way")
    p.add_argument("--baseline-runs", type=int, default=3, help="localize runs of the baseline (default 3: slow)")
    p.add_argument("--work", help="folder for the scene, the map and the caches (default: a temporary one)")
    p.add_argument("--out", default=str(REPO / "benchmarks" / "results"))
    p.add_argument("--stem", default="startup")
    args = p.parse_args(argv)
    tmp = tempfile.TemporaryDirectory(prefix="photoloc-startup-") if not args.work else None
    work = Path(args.work or tmp.name)
    work.mkdir(parents=True, exist_ok=True)
    load_before = load_average()
    data, the_map = work / "data", work / "room.map"
    if not the_map.is_dir():
        _photoloc(REPO, work / "cache-build", ["synth", str(data), "--scene", "room", "--sequences", "2", "--frames",
                                               "40", "--test-sequences", "2", "--overwrite"])
        _photoloc(REPO, work / "cache-build", ["map", "build", "--data", str(data), "--scene", "room", "--out",
                                               str(the_map), "--overwrite"])
    images = sorted((data / "room" / "seq-02").glob("*.color.png"))[::8]
    checkouts = [("this tree", REPO, work / "cache-tree")]
    if args.baseline:
        checkouts.append(("baseline", Path(args.baseline).resolve(), work / "cache-baseline"))
    results = {name: warm_up(name, repo, cache, the_map, images[0]) for name, repo, cache in checkouts}
    for k in range(args.runs):  # interleaved, so a change of the machine's load hits both alike
        for name, repo, cache in checkouts:
            r = results[name]
            wall, _, cpu = _photoloc(repo, cache, ["--help"])
            r["help"].append(wall)
            r["help_cpu"].append(cpu)
            if name == "this tree" or k < args.baseline_runs:
                image = images[k % len(images)]
                wall, _, cpu = _photoloc(repo, cache, ["localize", "--map", str(the_map), str(image)])
                r["localize"].append(wall)
                r["localize_cpu"].append(cpu)
                r["entries"].append(_entries(cache))
                ready, answer, ready_cpu, answer_cpu = _serve(repo, cache, the_map, image.read_bytes())
                r["serve_ready"].append(ready)
                r["serve_first_answer"].append(answer)
                r["serve_ready_cpu"].append(ready_cpu)
                r["serve_first_answer_cpu"].append(answer_cpu)
    for name, repo, cache in checkouts:
        _, proc, _ = _photoloc(repo, cache, ["localize", "--map", str(the_map), str(images[0])], importtime=True)
        names = {ln.rsplit("|", 1)[1].strip() for ln in proc.stderr.splitlines() if ln.startswith("import time:")}
        results[name]["torch_in_localize"] = "torch" in names
        results[name]["entries"].append(_entries(cache))
        for key in ("help", "localize", "serve_ready", "serve_first_answer"):
            results[name][key] = _summary(results[name][key])
            results[name][key + "_cpu"] = _summary(results[name][key + "_cpu"])
    result = {"benchmark": "startup", "command": command_line("benchmarks.bench_startup", argv),
              "machine": machine(), "commit": git_commit(), "load_average_before": load_before,
              "load_average_after": load_average(), "runs": args.runs, "results": results,
              "targets": {"help_s": 0.3, "localize_map_s": 1.5, "serve_ready_s": 3.0}}
    cpu = result["machine"].get("cpu", "?")
    rows = ["| checkout | `photoloc --help` | `localize --map` (1 image, warm cache) | `serve` ready (/health) | "
            "serve first answer | cache entries (after warm-up, each run) | torch imported by localize |",
            "|---|---|---|---|---|---|---|"]

    def cell(s: dict) -> str:
        return f"{s['median_s']:.2f} s ({s['min_s']:.2f}-{s['max_s']:.2f})"
    for name, r in results.items():
        rows.append(f"| {name} | {cell(r['help'])} | {cell(r['localize'])} | {cell(r['serve_ready'])} | "
                    f"{cell(r['serve_first_answer'])} | {', '.join(map(str, r['entries']))} | "
                    f"{'yes' if r['torch_in_localize'] else 'no'} |")
    cpu_rows = ["| checkout | `photoloc --help` | `localize --map` | `serve` until ready | `serve` until its first "
                "answer |",
                "|---|---|---|---|---|"]
    for name, r in results.items():
        cpu_rows.append(f"| {name} | {cell(r['help_cpu'])} | {cell(r['localize_cpu'])} | "
                        f"{cell(r['serve_ready_cpu'])} | {cell(r['serve_first_answer_cpu'])} |")
    markdown = "\n".join([
        "# Start-up times (`photoloc --help`, `localize --map`, `serve`)", "",
        f"Machine: {cpu}, {result['machine'].get('cores', '?')} cores; load average before {load_before}, after "
        f"{result['load_average_after']} (the machine is shared with other sessions: figures are medians of "
        f"{args.runs} runs, baseline localize/serve {min(args.runs, args.baseline_runs)}, min-max beside).",
        f"Commit: {result['commit']}. Command: `{result['command']}`.", "",
        "Wall clock of a fresh process each run; the map is a synthetic room (`photoloc synth`, 640x480, 40 "
        "keyframes); the first `localize --map` of each checkout (a warm-up, not counted) builds the descriptor "
        "engine if its cache lacks it: "
        + ", ".join(f"{n} {r['warmup_localize_s']:.1f} s" for n, r in results.items()) + ".", "",
        *rows, "",
        "CPU seconds (user + system) of the same processes: what the command costs, whatever the machine's load "
        "(on 2 idle cores the wall time is about this, less what runs on both cores at once):", "",
        *cpu_rows, "",
        "Targets (issue 27): `--help` <= 0.3 s, `localize --map` <= 1.5 s, `serve` ready <= 3 s.",
    ])
    write_results(Path(args.out), args.stem, result, markdown)
    if tmp is not None:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    run(main)
