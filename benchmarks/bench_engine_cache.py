"""`photoloc localize --checkpoint` first call vs second call with the engine cache (photoloc.enginecache):
the first builds the ONNX engine (export, for int8 also quantisation and its check) into a fresh cache, the
second finds it there. Wall time of the whole command (imports and model load included), each engine.

    python -m benchmarks.bench_engine_cache            # EfficientNet-Lite0 (ImageNet weights), 160x120
    python -m benchmarks.bench_engine_cache --quick    # ResNet-18, no weights, 64x64

The checkpoint is a model-only file of an untrained regressor (the pose does not matter here, the engine
build does); the images are frames of a synthetic scene.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.common import REPO, load_average, record, run, synth_room, write_results


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--engines", default="onnx,auto", help="comma-separated (default onnx,auto)")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", default=None, help="folder of the result files (default benchmarks/results)")
    args = p.parse_args(argv)
    import torch

    from photoloc.models import PoseRegressor

    info = record("benchmarks.bench_engine_cache", argv)
    backbone, pretrained, size = ("resnet18", "none", (64, 64)) if args.quick else ("efficientnet_lite0", "imagenet",
                                                                                     (120, 160))
    rows = []
    with tempfile.TemporaryDirectory(prefix="photoloc-bench-ec-") as tmp:
        tmp = Path(tmp)
        model = PoseRegressor(backbone, pretrained=pretrained, input_size=size)
        ckpt = tmp / "model.pt"
        torch.save({"model_config": model.config(), "model": model.state_dict()}, ckpt)
        synth_room(tmp / "data", "room", width=160, height=120, sequences=2, frames=8)
        images = sorted((tmp / "data" / "room" / "seq-01").glob("*.color.png"))
        for engine in args.engines.split(","):
            cache = tmp / f"cache-{engine}"
            env = {**os.environ, "PHOTOLOC_CACHE": str(cache), "PYTHONPATH": str(REPO)}
            cmd = [sys.executable, "-m", "photoloc.cli", "localize", "--checkpoint", str(ckpt), "--engine", engine,
                   "--calibration", *map(str, images), "--", str(images[0])]
            row = {"engine": engine}
            for call in ("first", "second"):
                t = time.perf_counter()
                out = subprocess.run(cmd, env=env, capture_output=True, text=True, cwd=REPO)
                row[f"{call}_s"] = round(time.perf_counter() - t, 1)
                if out.returncode != 0:
                    raise RuntimeError(f"{' '.join(cmd)} failed: {out.stderr[-2000:]}")
                row[f"{call}_engine"] = __import__("json").loads(out.stdout.splitlines()[0])["engine"]
            row["entries"] = sorted(f.name.split(".", 1)[1] for f in (cache / "engines").glob("*"))
            row["load_average"] = load_average()
            rows.append(row)
            print(row, flush=True)
    result = {**info, "backbone": backbone, "input_size": list(size), "rows": rows}
    table = "\n".join(f"| {r['engine']} | {r['first_s']} | {r['second_s']} | {r['first_engine']} / "
                      f"{r['second_engine']} | {', '.join(r['entries'])} |" for r in rows)
    md = f"""# Engine cache: `photoloc localize --checkpoint` first vs second call

Model: {backbone} ({pretrained} weights), {size[0]}x{size[1]},
one image, {len(images)} calibration images; a fresh cache folder per engine. Wall seconds of the whole
command (Python start, imports and model load included).

| engine | first call s | second call s | engine used (first / second) | cache entries |
|---|---|---|---|---|
{table}
"""
    write_results(args.out, "engine_cache_quick" if args.quick else "engine_cache", result, md)
    return 0


if __name__ == "__main__":
    run(main)
