"""The paper suite's data sets (the real sample; synthetic scenes rendered once at the training resolution),
their facts, and the reference rows that need no training (photoloc.baselines), cached."""

from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

from benchmarks.experiments import run_key
from benchmarks.paper_settings import OUTDOOR_SYNTH, QUICK, QUICK_SYNTH, REFERENCE_BASELINES, SYNTH_SEED
from photoloc.errors import DataError


def googlenet_weights() -> dict:
    """Whether torchvision's ImageNet GoogLeNet weights are in the torch hub cache (nothing is downloaded)."""
    import torch
    import torchvision.models as tvm

    path = Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(tvm.GoogLeNet_Weights.IMAGENET1K_V1.url)
    cached = path.is_file()
    return {"imagenet_weights_cached": cached, "checked_path": str(path),
            "pretrained": "imagenet" if cached else "none"}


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


