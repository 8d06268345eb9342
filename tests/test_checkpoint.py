"""photoloc.checkpoint (the one checkpoint object), photoloc.config (settings validated where declared, one
merge path) and photoloc.runfolder (lock, logs): fast checks on real files."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import pytest
import torch

from photoloc.checkpoint import CHECKPOINT_FORMAT, Checkpoint, write_atomic
from photoloc.config import config_digest, load_run_config, resolve_config
from photoloc.errors import ConfigError, DataError
from photoloc.models import PoseRegressor
from photoloc.runfolder import RunLock, RunLogs


@pytest.fixture(scope="module")
def checkpoint() -> Checkpoint:
    torch.manual_seed(0)
    cfg = resolve_config("paper", overrides=["data.width=96", "data.height=64", "data.register_depth=false",
                                             "model.backbone=resnet18", "data.root=/data", "data.scene=room"])
    model = PoseRegressor("resnet18", input_size=(64, 96))
    model.set_position_prior(torch.rand(10, 3) * 5)
    return Checkpoint(model_config=model.config(), model_state=model.state_dict(), config=cfg,
                      loss_state={}, optimizer_state={"state": {}, "param_groups": []}, scheduler_state={},
                      rng={"torch": torch.get_rng_state()}, epoch=2, step_in_epoch=3, global_step=21,
                      history=[{"epoch": 1, "step": 9, "median_translation_m": 0.5}])


def test_round_trip_keeps_everything_a_reader_needs(checkpoint, tmp_path):
    path = checkpoint.save(tmp_path / "ck.pt")
    raw = torch.load(path, weights_only=True)  # the format stays a weights_only dict
    assert raw["format"] == CHECKPOINT_FORMAT and len(raw["digest"]) == 64
    ckpt = Checkpoint.read(path)
    assert (ckpt.epoch, ckpt.step_in_epoch, ckpt.global_step) == (2, 3, 21) and ckpt.resumable
    assert ckpt.config == checkpoint.config and ckpt.config_digest == config_digest(checkpoint.config)
    settings = ckpt.frame_settings()
    assert (settings.width, settings.height, settings.register_depth) == (96, 64, False)
    assert torch.equal(ckpt.position_prior[0], checkpoint.model_state["position_mean"])
    model = ckpt.build_model()
    assert not model.training and model.input_size == (64, 96)
    for k, v in checkpoint.model_state.items():
        assert torch.equal(model.state_dict()[k], v)
    assert not list(tmp_path.glob(".*tmp*"))


def test_a_changed_value_is_detected_by_the_digest(checkpoint, tmp_path):
    raw = checkpoint.to_dict()
    raw["model"] = dict(raw["model"])
    raw["model"]["fc.bias"] = raw["model"]["fc.bias"].clone()
    raw["model"]["fc.bias"][7] += 1e-6
    torch.save(raw, tmp_path / "edited.pt")
    with pytest.raises(ConfigError, match="edited.pt: damaged checkpoint"):
        Checkpoint.read(tmp_path / "edited.pt")
    raw = checkpoint.to_dict()
    raw["global_step"] = 22
    torch.save(raw, tmp_path / "step.pt")
    with pytest.raises(ConfigError, match="step.pt: damaged checkpoint"):
        Checkpoint.read(tmp_path / "step.pt")
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(ConfigError, match="empty.pt: empty checkpoint file"):
        Checkpoint.read(tmp_path / "empty.pt")
    with pytest.raises(ConfigError, match="is a directory"):
        Checkpoint.read(tmp_path)


def test_model_only_files_read_without_training_state(tmp_path):
    model = PoseRegressor("resnet18")
    torch.save({"model_config": model.config(), "model": model.state_dict()}, tmp_path / "m.pt")
    ckpt = Checkpoint.read(tmp_path / "m.pt")
    assert not ckpt.resumable and ckpt.config is None and ckpt.format == "model-only"
    assert (ckpt.frame_settings().width, ckpt.frame_settings().height) == (320, 240)  # DataConfig's defaults


def test_a_full_disk_leaves_the_old_file_and_no_temporary(checkpoint, tmp_path):
    path = checkpoint.save(tmp_path / "last.pt")
    before = path.read_bytes()
    # the temporary file is /dev/full: every write fails with ENOSPC, as on a full disk
    tmp = tmp_path / f".last.pt.tmp-{os.getpid()}"
    tmp.symlink_to("/dev/full")
    with pytest.raises(DataError, match=r"last.pt: cannot write the checkpoint: no space left .* MB needed"):
        checkpoint.with_changes(global_step=30).save(path)
    assert not tmp.exists() and not tmp.is_symlink()
    assert path.read_bytes() == before and Checkpoint.read(path).global_step == 21
    tmp.symlink_to("/dev/full")
    with pytest.raises(DataError, match="no space left"):
        write_atomic(tmp_path / "last.pt", b"x" * 1000, what="checkpoint")
    assert not tmp.is_symlink()


def test_settings_are_checked_where_declared():
    for override, message in [("data=3", "replaces a whole section"), ("runtime.threads=-3", "runtime.threads"),
                              ("runtime.device=gpu", "runtime.device"), ("optim.adam_beta2=1.5", "adam_beta2"),
                              ("runtime.log_every_steps=0", "log_every_steps"), ("model.backbone=alexnet",
                                                                                   "model.backbone")]:
        with pytest.raises(ConfigError, match=message):
            resolve_config("paper", overrides=[override])


def test_malformed_yaml_names_the_file(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("optim: [\n  epochs: 3\n")
    with pytest.raises(ConfigError, match="bad.yaml: not valid YAML"):
        resolve_config("paper", config_file=bad)
    listed = tmp_path / "list.yaml"
    listed.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="list.yaml: a config file must be a mapping"):
        load_run_config(listed)


def test_logs_continue_from_a_step_and_refuse_other_columns(tmp_path):
    logs = RunLogs(tmp_path, enabled=True, tensorboard=False)
    for step in range(1, 6):
        logs.step({"epoch": 0, "step": step, "total": 1.0 / step})
    logs.continue_from(3)
    logs.step({"epoch": 0, "step": 4, "total": 0.2})
    with open(tmp_path / "log.csv", newline="") as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [1, 2, 3, 4]
    with pytest.raises(DataError, match="log.csv: its columns"):
        logs.step({"epoch": 0, "step": 5, "total": 0.2, "L_P": 0.1})


def test_the_run_lock_is_exclusive_and_released(tmp_path):
    first = RunLock(tmp_path).acquire()
    with pytest.raises(ConfigError, match=f"another photoloc training \\(pid {os.getpid()}\\)"):
        RunLock(tmp_path).acquire()  # flock locks are per open file: a second open in one process conflicts too
    first.release()
    with RunLock(tmp_path):
        pass
    assert Path(tmp_path / ".lock").exists()


def test_a_log_write_on_a_full_disk_is_a_clear_error(tmp_path):
    (tmp_path / "log.csv").symlink_to("/dev/full")  # every write fails with ENOSPC
    logs = RunLogs(tmp_path, enabled=True, tensorboard=False)
    with pytest.raises(DataError, match="log.csv: cannot write the log.csv: no space left"):
        logs.step({"epoch": 0, "step": 1, "total": 1.0})
