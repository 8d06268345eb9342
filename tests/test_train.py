"""Training: a tiny run learns, resume is exact, DDP with 2 CPU processes, settings and checkpoints."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from photoloc.checkpoint import Checkpoint
from photoloc.data.synth import SynthConfig, write_scene
from photoloc.errors import ConfigError
from photoloc.train import PRESETS, resolve_config, resume_run, train

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data")
    write_scene(root, "tiny", SynthConfig(width=128, height=96, sequences=3, frames=24), seed=3)
    return root


def tiny_overrides(root: Path, cache: Path, **extra) -> list[str]:
    settings = {
        "data.root": root, "data.scene": "tiny", "data.width": 64, "data.height": 48, "data.cache_dir": cache,
        "model.backbone": "resnet18", "model.pretrained": "none", "optim.epochs": 2, "optim.batch_pairs": 4,
        "runtime.val_every": 0, "runtime.progress": False, "runtime.threads": 1, "runtime.log_every_steps": 1,
    }
    settings.update(extra)
    return [f"{k}={v}" for k, v in settings.items()]


def test_presets_resolve_to_the_paper_recipe():
    paper = resolve_config("paper")
    assert (paper.data.width, paper.data.height) == (320, 240)
    assert paper.model.backbone == "resnet50" and paper.model.pretrained == "imagenet"
    assert paper.optim.batch_pairs * 2 == 12 and paper.optim.epochs == 50
    assert (paper.optim.lr_backbone, paper.optim.lr_head) == (8e-4, 2e-4)
    assert (paper.optim.adam_beta1, paper.optim.adam_beta2, paper.optim.eps) == (0.9, 0.99, 1e-10)
    assert paper.optim.poly_power == 0.9
    assert (paper.loss.beta, paper.loss.lambda_d, paper.loss.lambda_p, paper.loss.lambda_s) == (3, 1, 0.01, 0.1)
    assert paper.loss.adaptive_threshold_px == 10 and paper.loss.strategy == "self_supervised"
    cpu = resolve_config("cpu")
    assert cpu.model.backbone == "efficientnet_lite0" and cpu.runtime.channels_last and cpu.model.center_positions
    assert set(PRESETS) >= {"paper", "cpu"}


@pytest.mark.parametrize("overrides, message", [
    (["optim.epochs=zero"], "optim.epochs"),
    (["optim.nonsense=1"], "nonsense"),
    (["loss.lambda_p=-1"], "lambda_p"),
    (["loss.strategy=magic"], "strategy"),
    (["data.depth_fraction=0"], "depth_fraction"),
    (["no_equals_sign"], "key=value"),
])
def test_bad_settings_name_the_setting(overrides, message):
    with pytest.raises(ConfigError, match=message):
        resolve_config("paper", overrides=overrides)


def test_bad_preset_and_config_file(tmp_path):
    with pytest.raises(ConfigError, match="unknown preset"):
        resolve_config("fastest")
    with pytest.raises(ConfigError, match="not found"):
        resolve_config("paper", config_file=tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("optim:\n  epochs: [1, 2]\n")
    with pytest.raises(ConfigError, match="epochs"):
        resolve_config("paper", config_file=bad)


def test_config_file_then_overrides(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("optim:\n  epochs: 7\nloss:\n  lambda_p: 0.5\n")
    cfg = resolve_config("paper", config_file=f, overrides=["loss.lambda_p=0.25"])
    assert cfg.optim.epochs == 7 and cfg.loss.lambda_p == 0.25


def _pose_errors(model, store):
    from photoloc.train import predict_store

    t, r = predict_store(model, store, torch.device("cpu")).errors()
    return float(np.median(t)), float(np.median(r))


def test_tiny_run_lowers_loss_and_pose_error(tiny_scene, tmp_path):
    import csv

    from photoloc.train import open_store

    cfg = resolve_config("paper", overrides=tiny_overrides(tiny_scene, tmp_path / "cache", **{
        "optim.epochs": 8, "optim.lr_backbone": 1e-3, "optim.lr_head": 1e-3, "data.val_split": "train"}))
    metrics = train(cfg, tmp_path / "run")
    rows = list(csv.DictReader(open(tmp_path / "run" / "log.csv")))
    first = np.mean([float(r["L_D"]) for r in rows if r["epoch"] == "0"])
    last = np.mean([float(r["L_D"]) for r in rows if r["epoch"] == str(cfg.optim.epochs - 1)])
    assert last < 0.6 * first, (first, last)
    # pose error on the frames it trained on: far below an untrained network's
    untrained = Checkpoint.read(tmp_path / "run" / "checkpoints" / "final.pt").build_model()
    torch.manual_seed(0)
    fresh = type(untrained).from_config(untrained.config(), load_pretrained=False)
    store = open_store(cfg, "train")
    t0, _ = _pose_errors(fresh, store)
    assert metrics["median_translation_m"] < 0.5 * t0, (metrics["median_translation_m"], t0)
    for name in ("metrics.json", "predictions.csv", "error_cdf.png"):
        assert (tmp_path / "run" / "eval" / name).is_file()
    for key in ("L_D", "L_P", "L_S", "total", "lr_backbone", "lr_head", "images_per_s"):
        assert key in rows[0]


def test_resume_after_interruption_gives_the_same_weights(tiny_scene, tmp_path):
    base = tiny_overrides(tiny_scene, tmp_path / "cache", **{"runtime.checkpoint_every_steps": 3})
    straight = resolve_config("paper", overrides=base)
    train(straight, tmp_path / "straight")
    # stopped twice mid-epoch (11 steps per epoch: after step 5, then after step 13) and resumed each time
    interrupted = resolve_config("paper", overrides=base + ["runtime.stop_after_steps=5"])
    out = train(interrupted, tmp_path / "resumed")
    assert out["stopped"]
    ckpt = Checkpoint.read(tmp_path / "resumed" / "checkpoints" / "last.pt")
    assert (ckpt.epoch, ckpt.step_in_epoch, ckpt.global_step) == (0, 5, 5)
    assert resume_run(tmp_path / "resumed", ["runtime.stop_after_steps=8"])["stopped"]
    ckpt = Checkpoint.read(tmp_path / "resumed" / "checkpoints" / "last.pt")
    assert (ckpt.epoch, ckpt.step_in_epoch, ckpt.global_step) == (1, 2, 13)
    resume_run(tmp_path / "resumed", ["runtime.stop_after_steps=0"])
    a = torch.load(tmp_path / "straight" / "checkpoints" / "final.pt", weights_only=True)
    b = torch.load(tmp_path / "resumed" / "checkpoints" / "final.pt", weights_only=True)
    assert a["global_step"] == b["global_step"]
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    assert a["optimizer"]["state"].keys() == b["optimizer"]["state"].keys()


def test_resume_refuses_other_settings_and_finished_runs(tiny_scene, tmp_path):
    cfg = resolve_config("paper", overrides=tiny_overrides(tiny_scene, tmp_path / "cache", **{"optim.epochs": 1}))
    train(cfg, tmp_path / "run")
    with pytest.raises(ConfigError, match="runtime"):
        resume_run(tmp_path / "run", ["optim.epochs=3"])
    with pytest.raises(ConfigError, match="already finished"):
        resume_run(tmp_path / "run")
    with pytest.raises(ConfigError, match="already exists"):
        train(cfg, tmp_path / "run")
    with pytest.raises(ConfigError, match="not a photoloc run"):
        resume_run(tmp_path / "nothing")


def test_resume_of_a_run_saved_before_a_setting_existed(tiny_scene, tmp_path):
    """A run written by a photoloc that lacked a setting (here data.views_sources, added by issue 10) resumes:
    settings are compared key by key, the missing one taking its default; a changed one is still refused."""
    import yaml

    from photoloc.checkpoint import payload_digest

    cfg = resolve_config("paper", overrides=tiny_overrides(tiny_scene, tmp_path / "cache",
                                                           **{"runtime.stop_after_steps": 2}))
    assert train(cfg, tmp_path / "run")["stopped"]
    last = tmp_path / "run" / "checkpoints" / "last.pt"
    raw = torch.load(last, weights_only=True)
    del raw["config"]["data"]["views_sources"]
    raw["config_digest"] = "digest of the older, smaller config"
    raw["digest"] = payload_digest({k: v for k, v in raw.items() if k != "digest"})
    torch.save(raw, last)
    saved = yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())
    del saved["data"]["views_sources"]
    (tmp_path / "run" / "config.yaml").write_text(yaml.safe_dump(saved))
    with pytest.raises(ConfigError, match="optim.lr_head"):
        resume_run(tmp_path / "run", ["optim.lr_head=0.001"])
    metrics = resume_run(tmp_path / "run", ["runtime.stop_after_steps=0"])
    assert not metrics.get("stopped") and (tmp_path / "run" / "checkpoints" / "final.pt").is_file()


def test_checkpoints_load_weights_only_and_bad_files_are_clear(tiny_scene, tmp_path):
    cfg = resolve_config("paper", overrides=tiny_overrides(tiny_scene, tmp_path / "cache", **{"optim.epochs": 1}))
    train(cfg, tmp_path / "run")
    ckpt = torch.load(tmp_path / "run" / "checkpoints" / "final.pt", weights_only=True)
    for key in ("model", "optimizer", "scheduler", "epoch", "rng", "config", "model_config"):
        assert key in ckpt
    assert ckpt["config"]["loss"]["lambda_p"] == 0.01
    model = Checkpoint.read(tmp_path / "run" / "checkpoints" / "final.pt").build_model()
    assert model.backbone_name == "resnet18"
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ConfigError, match="bad.pt"):
        Checkpoint.read(bad)
    torch.save({"weights": torch.zeros(3)}, tmp_path / "foreign.pt")
    with pytest.raises(ConfigError, match="not a photoloc checkpoint"):
        Checkpoint.read(tmp_path / "foreign.pt")


def test_loss_terms_can_be_switched_off(tiny_scene, tmp_path):
    import csv

    cfg = resolve_config("paper", overrides=tiny_overrides(tiny_scene, tmp_path / "cache", **{
        "optim.epochs": 1, "loss.lambda_p": 0, "loss.lambda_s": 0}))
    train(cfg, tmp_path / "run")
    rows = list(csv.DictReader(open(tmp_path / "run" / "log.csv")))
    assert "L_P" not in rows[0] and "L_D" in rows[0]
    assert all(abs(float(r["total"]) - float(r["L_D"])) < 1e-5 for r in rows)


@pytest.mark.slow
def test_ddp_two_cpu_processes(tiny_scene, tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
           "-m", "photoloc.cli", "train", "--preset", "paper", "--out", str(tmp_path / "ddp"),
           *tiny_overrides(tiny_scene, tmp_path / "cache", **{"optim.epochs": 2, "optim.batch_pairs": 2})]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ckpt = Checkpoint.read(tmp_path / "ddp" / "checkpoints" / "final.pt")
    # 2 processes share the 46 training pairs: each epoch has len(sampler) // batch steps of 2 x 2 pairs
    pairs = 2 * (24 - 1)
    assert ckpt.global_step == 2 * ((pairs // 2) // 2)
    assert all(torch.isfinite(v).all() for v in ckpt.model_state.values() if v.is_floating_point())
    assert (tmp_path / "ddp" / "log.csv").is_file() and (tmp_path / "ddp" / "eval" / "metrics.json").is_file()


@pytest.mark.slow
def test_bf16_on_a_cpu_without_native_bf16_warns_once(tiny_scene, tmp_path, monkeypatch):
    """runtime.bf16=true where bf16 is emulated (forced: PHOTOLOC_CPU_FEATURES=avx2) trains, with one warning."""
    monkeypatch.setenv("PHOTOLOC_CPU_FEATURES", "avx2")
    cfg = resolve_config("paper", overrides=tiny_overrides(tiny_scene, tmp_path / "cache", **{
        "runtime.bf16": True, "runtime.stop_after_steps": 2}))
    import warnings

    caught = []  # warnings.warn itself is recorded: Python's once-per-location registry hides a repeat of the
    real_warn = warnings.warn  # same warning that an earlier test of the session emitted, even under pytest.warns

    def record(message, *args, **kwargs):
        caught.append(str(message))
        return real_warn(message, *args, **kwargs)

    monkeypatch.setattr(warnings, "warn", record)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # recorded above: not shown again in the session's warnings summary
        assert train(cfg, tmp_path / "run")["stopped"]
    assert sum("without native bf16" in m for m in caught) == 1, caught
