"""What verifying a map's arrays costs when it is opened (issue 29): Map.open with and without the SHA-256 check,
page cache warm and cold, each in a fresh process (the check is remembered per process), and the digests a cheaper
check could use (SHA-256, BLAKE2b, CRC-32) over the same files.

    python -m benchmarks.bench_map_integrity --map MAP [--repeats 5] [--out benchmarks/results]

Cold: every file of the map is dropped from the page cache first (posix_fadvise DONTNEED; only this map's files).
Writes map_integrity.json / .md.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import time
import zlib
from pathlib import Path

from benchmarks.common import REPO, record, run, write_results

_OPEN = """
import json, sys, time
t = time.perf_counter()
from photoloc.maploc.map import Map
imported = time.perf_counter()
m = Map.open(sys.argv[1], verify=sys.argv[2] == "1")
print(json.dumps({"open_s": time.perf_counter() - imported, "bytes": m.nbytes()}))
"""


def _drop_cache(folder: Path) -> None:
    for path in folder.iterdir():
        if path.is_file():
            fd = os.open(path, os.O_RDONLY)
            try:
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            finally:
                os.close(fd)


def _open_once(folder: Path, verify: bool, cold: bool) -> dict:
    if cold:
        _drop_cache(folder)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-c", _OPEN, str(folder), "1" if verify else "0"], capture_output=True,
                         text=True, env=env, check=True, cwd=REPO)
    return json.loads(out.stdout.strip().splitlines()[-1])


def _digest_s(files: list[Path], kind: str) -> float:
    started = time.perf_counter()
    for path in files:
        with open(path, "rb") as fh:
            if kind == "crc32":
                crc = 0
                for chunk in iter(lambda: fh.read(1 << 22), b""):
                    crc = zlib.crc32(chunk, crc)
            else:
                h = hashlib.new(kind)
                for chunk in iter(lambda: fh.read(1 << 22), b""):
                    h.update(chunk)
                h.hexdigest()
    return time.perf_counter() - started


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--map", required=True, help="a map folder (photoloc map build)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default=None, help="results folder (default benchmarks/results)")
    args = p.parse_args(argv)
    folder = Path(args.map)
    files = sorted(f for f in folder.iterdir() if f.suffix == ".npy")
    size = sum(f.stat().st_size for f in files)
    rows = {}
    for verify in (False, True):
        for cold in (False, True):
            if not cold:
                _open_once(folder, verify, False)  # warm the page cache
            times = [_open_once(folder, verify, cold)["open_s"] for _ in range(args.repeats)]
            rows[f"{'verify' if verify else 'no_verify'}_{'cold' if cold else 'warm'}"] = {
                "median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "runs": times}
    _open_once(folder, False, False)
    digests = {}
    for kind in ("sha256", "blake2b", "crc32"):
        times = [_digest_s(files, kind) for _ in range(args.repeats)]
        digests[kind] = {"median_s": statistics.median(times), "min_s": min(times),
                         "MB_per_s": size / 1e6 / statistics.median(times)}
    buffer = os.urandom(130_000_000)  # the issue's ~130 MB map, digested in memory (no file reading)
    in_memory = {}
    for kind in ("sha256", "blake2b", "crc32"):
        times = []
        for _ in range(args.repeats):
            started = time.perf_counter()
            zlib.crc32(buffer) if kind == "crc32" else hashlib.new(kind, buffer).hexdigest()
            times.append(time.perf_counter() - started)
        in_memory[kind] = {"median_s": statistics.median(times), "min_s": min(times)}
    del buffer
    manifest = json.loads((folder / "manifest.json").read_text())
    result = {**record(__spec__.name if __spec__ else "benchmarks.bench_map_integrity", argv),
              "map": str(folder.resolve()), "keyframes": manifest["counts"]["keyframes"],
              "points": manifest["counts"]["points"], "array_bytes": size, "open": rows, "digests_warm": digests,
              "digests_130MB_in_memory": in_memory}
    o = rows
    extra_warm = o["verify_warm"]["median_s"] - o["no_verify_warm"]["median_s"]
    extra_cold = o["verify_cold"]["median_s"] - o["no_verify_cold"]["median_s"]
    md = ["# Map integrity: the cost of verifying every array when a map is opened (issue 29)", "",
          f"Map: {folder.name}, {manifest['counts']['keyframes']} keyframes, {manifest['counts']['points']} 3D "
          f"points, {size / 1e6:.1f} MB of arrays.", "",
          f"Map.open in a fresh process (median of {args.repeats}; cold = this map's files dropped from the page "
          "cache first):", "",
          "| open | page cache | median s | min s | max s |", "|---|---|---:|---:|---:|"]
    for key, row in rows.items():
        what, cache = key.rsplit("_", 1)
        md.append(f"| {what.replace('_', ' ')} | {cache} | {row['median_s']:.3f} | {row['min_s']:.3f} | "
                  f"{row['max_s']:.3f} |")
    md += ["", f"The check adds {extra_warm:.3f} s warm and {extra_cold:.3f} s cold (medians).", "",
           "Digest of the same files, page cache warm:", "", "| digest | median s | MB/s |", "|---|---:|---:|"]
    for kind, row in digests.items():
        md.append(f"| {kind} | {row['median_s']:.3f} | {row['MB_per_s']:.0f} |")
    md += ["", f"Digest of a 130 MB buffer in memory (median / min of {args.repeats}):", "",
           "| digest | median s | min s |", "|---|---:|---:|"]
    for kind, row in in_memory.items():
        md.append(f"| {kind} | {row['median_s']:.3f} | {row['min_s']:.3f} |")
    sha, b2, crc = (digests[k]["median_s"] for k in ("sha256", "blake2b", "crc32"))
    md += ["", f"Chosen: SHA-256, already in every version-2 manifest (no format change, no new dependency). Here it "
           f"takes {sha / crc:.1f}x CRC-32's time and {sha / b2:.2f}x BLAKE2b's (this CPU has SHA extensions: "
           f"{'sha_ni' in Path('/proc/cpuinfo').read_text() if Path('/proc/cpuinfo').exists() else 'unknown'}); "
           f"CRC-32 would save at most {sha - crc:.3f} s of the warm open, and a cold open is bound by reading "
           "the files, which any digest must do."]
    write_results(Path(args.out) if args.out else None, "map_integrity", result, "\n".join(md))
    return 0


if __name__ == "__main__":
    run(main)
