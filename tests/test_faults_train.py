"""Fault injection on real training processes (the CLI in subprocesses, real files): SIGKILL inside a
checkpoint write, SIGTERM mid-epoch, two processes on one run folder, a full disk, damaged checkpoints and
resume overrides. Every resumed run must end bit-identical to an uninterrupted one."""

from __future__ import annotations

import csv
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from photoloc.checkpoint import Checkpoint
from photoloc.cli import main
from photoloc.data.synth import SynthConfig, write_scene
from photoloc.errors import ConfigError

pytestmark = pytest.mark.slow  # real trainings in subprocesses: ~55 s of CPU in all

REPO = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
STEPS = 12  # 2 epochs x (2 training sequences x 13 pairs // 4 pairs per batch)


def _settings(data: Path, cache: Path) -> list[str]:
    return ["--preset", "paper", "--data", str(data), "--scene", "room", "data.width=64", "data.height=48",
            f"data.cache_dir={cache}", "model.backbone=resnet18", "model.pretrained=none", "optim.epochs=2",
            "optim.batch_pairs=4", "runtime.val_every=0", "runtime.progress=false", "runtime.threads=1",
            "runtime.log_every_steps=1", "data.val_split=''"]  # no validation: it would only cost time here


def _start(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "photoloc.cli", "train", *args], env=ENV, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _finish(proc: subprocess.Popen, timeout: float = 300) -> tuple[int, str]:
    out, err = proc.communicate(timeout=timeout)
    return proc.returncode, out + err


def _logged_steps(run: Path) -> list[int]:
    path = run / "log.csv"
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [int(r["step"]) for r in csv.DictReader(f) if r.get("step", "").isdigit()]


def _wait(condition, proc: subprocess.Popen, timeout: float = 240, poll: float = 0.005) -> None:
    end = time.monotonic() + timeout
    while not condition():
        if proc.poll() is not None:
            pytest.fail(f"the training ended (rc {proc.returncode}) before the fault could be injected: "
                        f"{proc.communicate()[1][-2000:]}")
        if time.monotonic() > end:
            proc.kill()
            pytest.fail("timed out waiting for the moment to inject the fault")
        time.sleep(poll)


def _loss_rows(run: Path) -> list[tuple]:
    with open(run / "log.csv", newline="") as f:
        return [(r["epoch"], r["step"], r["total"], r["L_D"], r["L_P"], r["L_S"], r["lr_head"])
                for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> tuple[Path, Path]:
    base = tmp_path_factory.mktemp("faults")
    data, cache = base / "data", base / "cache"
    write_scene(data, "room", SynthConfig(width=80, height=60, sequences=3, frames=14, test_sequences=(3,)), seed=0)
    from photoloc.train import open_store, resolve_config

    cfg = resolve_config("paper", overrides=_settings(data, cache)[6:] + [f"data.root={data}", "data.scene=room"])
    open_store(cfg, "train", progress=False)  # the cache, built once here instead of by racing processes
    return data, cache


@pytest.fixture(scope="module")
def runs(scene, tmp_path_factory) -> dict:
    """An uninterrupted run and one that is SIGKILLed inside a checkpoint write, resumed, SIGTERMed mid-epoch,
    resumed to the end; a second process tries its folder while it trains."""
    data, cache = scene
    base = tmp_path_factory.mktemp("runs")
    straight, faulty = base / "straight", base / "faulty"
    result: dict = {"straight": straight, "faulty": faulty}
    ref = _start(*_settings(data, cache), "--out", str(straight))
    # frequent checkpoints, so that a kill can land inside a checkpoint write
    proc = _start(*_settings(data, cache), "--out", str(faulty), "runtime.checkpoint_every_steps=2")
    _wait(lambda: (faulty / "config.yaml").exists(), proc)
    result["second"] = _finish(_start(*_settings(data, cache), "--out", str(faulty)))

    def in_write() -> bool:
        ckpts = faulty / "checkpoints"
        return (ckpts / "last.pt").exists() and any(ckpts.glob(".last.pt.tmp-*"))

    _wait(lambda: len(_logged_steps(faulty)) >= 2 and in_write(), proc)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    result["killed_tmp"] = sorted(p.name for p in (faulty / "checkpoints").glob(".*.tmp-*"))
    result["killed_at"] = Checkpoint.read(faulty / "checkpoints" / "last.pt").global_step
    result["killed_logged"] = _logged_steps(faulty)
    copy = base / "killed-copy"  # for the refusal tests
    shutil.copytree(faulty, copy)
    result["copy"] = copy

    proc = _start("--resume", str(faulty))
    _wait(lambda: _logged_steps(faulty)[-1:] >= [result["killed_at"] + 3], proc)
    proc.send_signal(signal.SIGTERM)
    result["term"] = _finish(proc)
    result["term_at"] = Checkpoint.read(faulty / "checkpoints" / "last.pt").global_step
    result["resumed"] = _finish(_start("--resume", str(faulty)))
    result["ref"] = _finish(ref)
    return result


def test_kill_in_checkpoint_write_and_sigterm_mid_epoch_resume_bit_identical(runs):
    assert runs["ref"][0] == 0, runs["ref"][1][-3000:]
    assert runs["killed_tmp"], "the SIGKILL did not land inside a checkpoint write"
    assert 1 <= runs["killed_at"] < STEPS
    rc, text = runs["term"]
    assert rc == 128 + signal.SIGTERM, text[-3000:]
    assert "Traceback" not in text and f"photoloc train --resume {runs['faulty']}" in text
    assert runs["killed_at"] < runs["term_at"] < STEPS
    rc, text = runs["resumed"]
    assert rc == 0, text[-3000:]
    a = Checkpoint.read(runs["straight"] / "checkpoints" / "final.pt")
    b = Checkpoint.read(runs["faulty"] / "checkpoints" / "final.pt")
    assert a.global_step == b.global_step == STEPS and b.finished
    assert a.model_state.keys() == b.model_state.keys()
    for k, v in a.model_state.items():
        assert torch.equal(v, b.model_state[k]), k
    for k, v in a.optimizer_state["state"].items():
        assert all(torch.equal(v[n], b.optimizer_state["state"][k][n]) for n in v), k
    # no temporaries left; the logs continue exactly from each checkpoint: one row per step, the same losses
    assert not list((runs["faulty"] / "checkpoints").glob(".*.tmp-*"))
    assert _logged_steps(runs["faulty"]) == list(range(1, STEPS + 1))
    assert _loss_rows(runs["faulty"]) == _loss_rows(runs["straight"])


def test_a_second_process_on_a_training_run_folder_is_refused(runs):
    rc, text = runs["second"]
    assert rc == 2 and "another photoloc training" in text and "Traceback" not in text, text[-2000:]


def test_a_finished_run_folder_needs_overwrite(runs, scene, tmp_path, capsys):
    data, cache = scene
    run = tmp_path / "run"
    shutil.copytree(runs["straight"], run)
    assert main(["train", *_settings(data, cache), "--out", str(run)]) == 2
    assert "already exists" in capsys.readouterr().err and (run / "checkpoints" / "final.pt").exists()


def test_resume_refuses_result_changes_and_bad_settings(runs, capsys):
    run = runs["copy"]
    for override, message in [("runtime.seed=5", "runtime.seed"), ("runtime.bf16=true", "runtime.bf16"),
                              ("optim.epochs=3", "optim.epochs"), ("runtime.device=gpu", "runtime.device"),
                              ("runtime.threads=-3", "runtime.threads"), ("data=3", "data")]:
        assert main(["train", "--resume", str(run), override]) == 2, override
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (override, err)
    config = (run / "config.yaml").read_text()
    (run / "config.yaml").write_text(config.replace("lr_head: 0.0002", "lr_head: 0.001"))
    assert main(["train", "--resume", str(run)]) == 2
    assert "optim.lr_head: 0.0002 -> 0.001" in capsys.readouterr().err
    (run / "config.yaml").write_text(config.replace("optim:", "optim: [", 1))
    assert main(["train", "--resume", str(run)]) == 2
    assert "not valid YAML" in capsys.readouterr().err
    (run / "config.yaml").write_text(config)


def test_damaged_checkpoints_are_refused(runs, tmp_path, capsys):
    good = runs["straight"] / "checkpoints" / "last.pt"
    blob, original = good.read_bytes(), Checkpoint.read(good)
    refused = 0
    for i, offset in enumerate(range(len(blob) // 4, len(blob), len(blob) // 4)):
        flipped = bytearray(blob)
        flipped[offset] ^= 0x10
        path = tmp_path / f"flipped{i}.pt"
        path.write_bytes(bytes(flipped))
        try:
            ckpt = Checkpoint.read(path)
        except ConfigError as exc:
            assert f"flipped{i}.pt: " in str(exc) and ("damaged" in str(exc) or "not a readable" in str(exc))
            refused += 1
        else:  # a flip in the container's padding changes nothing; it must never change a value silently
            assert all(torch.equal(v, ckpt.model_state[k]) for k, v in original.model_state.items())
    assert refused >= 2
    (tmp_path / "half.pt").write_bytes(blob[: len(blob) // 2])
    with pytest.raises(ConfigError, match="half.pt: not a readable"):
        Checkpoint.read(tmp_path / "half.pt")
    # a 0-byte last.pt on resume
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    shutil.copy(runs["straight"] / "config.yaml", run / "config.yaml")
    (run / "checkpoints" / "last.pt").write_bytes(b"")
    assert main(["train", "--resume", str(run)]) == 2
    assert "last.pt: empty checkpoint file" in capsys.readouterr().err


def test_full_disk_keeps_the_last_good_checkpoint(runs, scene, tmp_path, capsys):
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("a small tmpfs needs root (the ENOSPC path is also covered by test_checkpoint.py)")
    data, cache = scene
    size = (runs["straight"] / "checkpoints" / "last.pt").stat().st_size
    disk = tmp_path / "disk"
    disk.mkdir()
    # room for one checkpoint, not for its replacement next to it
    if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={int(1.5 * size)}", "tmpfs", str(disk)]).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:  # in this process (a real training on a real full file system): one epoch, a checkpoint after step 3
        assert main(["train", *_settings(data, cache), "--out", str(disk / "run"), "optim.epochs=1",
                     "runtime.checkpoint_every_steps=3"]) == 2
        text = capsys.readouterr().err
        assert "no space left on the device" in text and "last.pt" in text and "MB needed" in text, text[-2000:]
        ckpt = Checkpoint.read(disk / "run" / "checkpoints" / "last.pt")  # the previous good state
        assert (ckpt.epoch, ckpt.step_in_epoch, ckpt.global_step) == (0, 3, 3)
        assert not [p for p in (disk / "run").rglob("*") if ".tmp-" in p.name]
    finally:
        subprocess.run(["umount", "-l", str(disk)])


def test_resume_before_the_first_checkpoint_starts_over_and_a_finished_run_stays(runs, capsys, tmp_path):
    run = tmp_path / "run"  # a run killed before its first checkpoint: config.yaml and a few log rows
    run.mkdir()
    shutil.copy(runs["straight"] / "config.yaml", run / "config.yaml")
    shutil.copy(runs["straight"] / "log.csv", run / "log.csv")
    assert main(["train", "--resume", str(run), "runtime.stop_after_steps=1"]) == 0
    assert "starting the run from its beginning" in capsys.readouterr().err
    assert Checkpoint.read(run / "checkpoints" / "last.pt").global_step == 1 and _logged_steps(run) == [1]
    (run / "checkpoints" / "last.pt").unlink()  # a finished run whose last.pt was removed (paper_suite does)
    shutil.copy(runs["straight"] / "checkpoints" / "final.pt", run / "checkpoints" / "final.pt")
    assert main(["train", "--resume", str(run)]) == 2
    assert "already finished" in capsys.readouterr().err
