"""Start-up: building the parser (`photoloc --help`, `photoloc CMD --help`) loads no heavy library, and
`photoloc localize --map` with its engine in the cache loads only what the map localizer needs (no torch, no
training stack): each checked in a fresh interpreter through `python -X importtime`, which lists every module
a process imports."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
#: what no parser may load (numpy included: --help needs none of it)
HEAVY = ("torch", "kornia", "cv2", "onnxruntime", "matplotlib", "fastapi", "uvicorn", "evo", "rosbags", "scipy",
         "skimage", "timm", "torchvision", "omegaconf", "numpy", "PIL", "poselib", "tensorboard", "onnx")
#: what `localize --map` with a warm engine cache must not load: the training stack and torch
NOT_FOR_MAP_LOCALIZE = ("torch", "kornia", "timm", "torchvision", "omegaconf", "scipy", "matplotlib", "fastapi",
                        "uvicorn", "tensorboard", "onnx", "onnxscript", "photoloc.train", "photoloc.losses",
                        "photoloc.config", "photoloc.models", "photoloc.export", "photoloc.maploc.refine",
                        "photoloc.maploc.tracker")


def imported(args: list[str], env: dict[str, str] | None = None, timeout: float = 300) -> tuple[set[str], str]:
    """(the top-level and dotted names of every module `python -X importtime -m photoloc ARGS` imported, stdout)."""
    run_env = {**os.environ, "PYTHONPATH": str(REPO), **(env or {})}
    proc = subprocess.run([sys.executable, "-X", "importtime", "-m", "photoloc", *args], capture_output=True,
                          text=True, cwd=REPO, env=run_env, timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-2000:]
    names = {line.rsplit("|", 1)[1].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")}
    return names, proc.stdout


def loaded(names: set[str], modules: tuple[str, ...]) -> list[str]:
    return sorted(m for m in modules if m in names)


@pytest.mark.parametrize("args", [["--help"], ["localize", "--help"], ["track", "--help"], ["eval", "--help"],
                                  ["map", "build", "--help"], ["serve", "--help"], ["train", "--help"],
                                  ["info", "--help"], ["import", "--help"], ["export", "--help"],
                                  ["synth", "--help"], ["demo", "--help"]])
def test_the_parser_loads_nothing_heavy(args):
    names, out = imported(args)
    assert "usage: photoloc" in out
    assert "photoloc.cli" in names and "photoloc.choices" in names  # the list of modules is really read
    assert loaded(names, HEAVY) == [], f"`photoloc {' '.join(args)}` imported heavy modules"


def test_the_choices_are_the_ones_the_modules_use():
    """One place for each list: the heavy modules hold the very objects of photoloc.choices."""
    from photoloc import choices, config, export, models
    from photoloc.data import formats
    from photoloc.maploc import localizer, map, tracker

    assert export.ENGINES is choices.ENGINES and export.PRECISIONS is choices.PRECISIONS
    assert models.BACKBONES is choices.BACKBONES and formats.FORMATS is choices.FORMATS
    assert config.DATASETS is choices.DATASETS and map.DESCRIPTOR_ENGINES is choices.DESCRIPTOR_ENGINES
    assert localizer.STAGES is choices.STAGES and localizer.REFINE_MODES is choices.REFINE_MODES
    assert (tracker.METHODS, tracker.MOTIONS, tracker.FEATURES) == (choices.METHODS, choices.MOTIONS,
                                                                   choices.FEATURES)


def test_tracker_options_default_to_the_tracker_config(monkeypatch):
    """The parser leaves the tracker's options unset; the tracker's own defaults apply, a given one overrides."""
    import photoloc.maploc.tracker as tracker_module
    from photoloc.cli import _tracker, build_parser
    from photoloc.maploc.tracker import TrackerConfig

    monkeypatch.setattr(tracker_module, "Tracker", lambda localizer, cfg: cfg)  # the config is under test
    args = build_parser().parse_args(["track", "x", "--map", "m"])
    assert _tracker(args, None) == TrackerConfig()
    args = build_parser().parse_args(["track", "x", "--map", "m", "--anchor-every", "3", "--method", "features"])
    cfg = _tracker(args, None)
    assert (cfg.anchor_every, cfg.method, cfg.keyframes) == (3, "features", TrackerConfig().keyframes)
    assert TrackerConfig().asynchronous and cfg.asynchronous  # the anchor beside the flow by default
    args = build_parser().parse_args(["track", "x", "--map", "m", "--in-line-anchor"])
    assert _tracker(args, None).asynchronous is False


def test_descriptor_images_are_prepared_as_export_prepares_them():
    """DescriptorModel's torch-free preparation equals photoloc.export.prepare_images bit for bit."""
    from photoloc.export import prepare_images
    from photoloc.maploc.map import _prepare

    rng = np.random.default_rng(0)
    for shape, size in (((120, 160, 3), (64, 48)), ((48, 64, 3), (64, 48)), ((31, 45, 3), (64, 48))):
        images = rng.integers(0, 256, (2, *shape), dtype=np.uint8)
        assert np.array_equal(_prepare(images, size), prepare_images(images, size[1], size[0]).numpy())


@pytest.fixture(scope="module")
def small_map(tmp_path_factory):
    """A map of a small synthetic room, its descriptor engine built (and cached) by the map build: the build is
    the first command to use the engine."""
    from photoloc.data.cache import FrameStore
    from photoloc.data.frames import FrameSettings
    from photoloc.data.synth import SynthConfig, write_scene
    from photoloc.maploc.map import MapConfig, build_map

    root = tmp_path_factory.mktemp("startup") / "data"
    write_scene(root, "room", SynthConfig(width=160, height=120, sequences=2, frames=10, test_sequences=(2,)), seed=0)
    cache = tmp_path_factory.mktemp("startup-cache")
    old = {k: os.environ.get(k) for k in ("PHOTOLOC_CACHE", "PHOTOLOC_ENGINE_CACHE")}
    os.environ["PHOTOLOC_CACHE"], os.environ["PHOTOLOC_ENGINE_CACHE"] = str(cache), "1"
    try:
        store = FrameStore.open(root, "room", "train", FrameSettings(160, 120), cache_dir=cache / "frames",
                                progress=False)
        the_map = build_map(store, root.parent / "room.map", MapConfig(descriptor_size=(64, 48)), progress=False)
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    return the_map, root / "room" / "seq-02" / "frame-000003.color.png", cache


def test_localize_map_with_a_warm_cache_loads_no_torch_and_exports_nothing(small_map):
    """The second command on the same descriptor (after the map build) finds its engine by the weights file's
    SHA-256: no export (the cache keeps its one entry), no torch, no training stack; the pose is the same as
    the in-process localizer's."""
    from photoloc import enginecache
    from photoloc.maploc.localizer import LocalizerConfig, MapLocalizer

    the_map, image, cache = small_map
    env = {"PHOTOLOC_CACHE": str(cache), "PHOTOLOC_ENGINE_CACHE": "1"}
    folder = cache / "engines"
    before = sorted(p.name for p in folder.iterdir())
    assert len(enginecache.entries(folder)) == 1
    names, out = imported(["localize", "--map", str(the_map.path), str(image)], env)
    assert sorted(p.name for p in folder.iterdir()) == before  # nothing exported, nothing added
    assert loaded(names, NOT_FOR_MAP_LOCALIZE) == [], "localize --map imported what it does not need"
    assert {"onnxruntime", "cv2", "poselib", "photoloc.maploc.localizer"} <= names
    row = json.loads(out.splitlines()[0])
    from photoloc.data.images import read_color

    os.environ["PHOTOLOC_CACHE"], os.environ["PHOTOLOC_ENGINE_CACHE"] = str(cache), "1"
    try:
        localizer = MapLocalizer(the_map, None, LocalizerConfig(prior_k=0))
        expected = localizer.localize(read_color(image))
    finally:
        os.environ.pop("PHOTOLOC_CACHE")
        os.environ["PHOTOLOC_ENGINE_CACHE"] = "0"
    assert row["stage"] == expected.stage and np.allclose(row["pose"], expected.pose, atol=1e-9)


def test_track_with_a_warm_cache_loads_no_torch(small_map, tmp_path):
    """`photoloc track --map MAP FOLDER`: the tracker over the map localizer, no torch and no training stack."""
    import shutil

    the_map, image, cache = small_map
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(3):
        shutil.copy(image.with_name(f"frame-{k:06d}.color.png"), folder)
    names, out = imported(["track", "--map", str(the_map.path), str(folder)],
                          {"PHOTOLOC_CACHE": str(cache), "PHOTOLOC_ENGINE_CACHE": "1"})
    assert len(out.splitlines()) == 3 and "photoloc.maploc.tracker" in names
    training = ("torch", "kornia", "timm", "torchvision", "omegaconf", "tensorboard", "photoloc.train",
                "photoloc.losses", "photoloc.config", "photoloc.export")
    assert loaded(names, training) == [], "track imported what it does not need"
