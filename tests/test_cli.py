"""The command line end to end: synth -> train -> eval -> localize -> export, and clear errors."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from photoloc.cli import main


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny synthetic scene and a 1-epoch run on it, made through the CLI."""
    base = tmp_path_factory.mktemp("cli")
    data = base / "data"
    assert main(["synth", str(data), "--scene", "tiny", "--seed", "1", "--width", "128", "--height", "96",
                 "--sequences", "3", "--frames", "16"]) == 0
    run = base / "run"
    code = main(["train", "--data", str(data), "--scene", "tiny", "--preset", "paper", "--out", str(run),
                 "data.width=64", "data.height=48", f"data.cache_dir={base / 'cache'}", "model.backbone=resnet18",
                 "model.pretrained=none", "optim.epochs=1", "optim.batch_pairs=4", "runtime.progress=false",
                 "runtime.threads=1"])
    assert code == 0
    return base, data, run


def test_train_writes_a_complete_run(trained):
    _, _, run = trained
    for name in ("config.yaml", "log.csv", "checkpoints/final.pt", "checkpoints/last.pt", "eval/metrics.json",
                 "eval/predictions.csv", "eval/error_cdf.png", "eval/trajectory_seq-03.png"):
        assert (run / name).is_file(), name
    assert any((run / "tensorboard").iterdir())


def test_eval_writes_metrics_for_a_split(trained, capsys):
    _, _, run = trained
    assert main(["eval", "--run", str(run), "--split", "train"]) == 0
    metrics = json.loads((run / "eval-train" / "metrics.json").read_text())
    assert metrics["frames"] == 32 and metrics["split"] == "train"
    for key in ("median_translation_m", "median_rotation_deg", "mean_translation_m", "mean_rotation_deg"):
        assert np.isfinite(metrics[key])
    assert set(metrics["recall"]) == {"2cm_2deg", "5cm_5deg", "10cm_10deg", "25cm_10deg", "50cm_10deg"}
    assert "| all | 32 |" in capsys.readouterr().out


def test_localize_prints_json_lines(trained, capsys):
    _, data, run = trained
    images = sorted((data / "tiny" / "seq-03").glob("*.color.png"))[:3]
    assert main(["localize", "--checkpoint", str(run / "checkpoints" / "final.pt"), "--engine", "eager",
                 *map(str, images)]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(rows) == 3 and rows[0]["image"] == str(images[0])
    for row in rows:
        q = np.array(row["quaternion"])
        assert abs(np.linalg.norm(q) - 1) < 1e-5 and q[0] >= 0
        pose = np.array(row["pose"])
        assert pose.shape == (4, 4) and np.allclose(pose[:3, 3], row["position"], atol=1e-6)


def test_export_onnx_from_the_cli(trained):
    base, _, run = trained
    out = base / "model.onnx"
    assert main(["export", "--checkpoint", str(run / "checkpoints" / "final.pt"), "--out", str(out)]) == 0
    assert out.is_file() and out.stat().st_size > 1e6


def test_errors_are_one_clear_line(trained, tmp_path, capsys):
    base, data, run = trained
    bad = tmp_path / "broken.pt"
    bad.write_bytes(b"garbage")
    assert main(["eval", "--checkpoint", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "broken.pt" in err and "Traceback" not in err
    assert main(["train", "--data", str(data), "--scene", "tiny", "--out", str(tmp_path / "r"),
                 "optim.epochs=-1"]) == 2
    assert "optim.epochs" in capsys.readouterr().err
    assert main(["train", "--data", str(tmp_path / "nowhere"), "--scene", "tiny", "--out", str(tmp_path / "r2"),
                 "optim.epochs=1"]) == 2
    assert "nowhere" in capsys.readouterr().err


def test_overrides_may_stand_among_the_options(capsys):
    assert main(["train", "optim.epochs=3", "--preset", "paper", "loss.lambda_p=0.5", "--print-config"]) == 0
    out = capsys.readouterr().out
    assert "epochs: 3" in out and "lambda_p: 0.5" in out
    with pytest.raises(SystemExit):
        main(["train", "--preset", "paper", "--no-such-flag"])


def test_the_installed_entry_point_runs():
    exe = shutil.which("photoloc") or str(Path(sys.executable).with_name("photoloc"))
    proc = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0
    for command in ("synth", "train", "eval", "localize", "export", "demo"):
        assert command in proc.stdout


@pytest.mark.slow
def test_demo_quick_end_to_end(tmp_path, capsys, monkeypatch):
    """The README's first command at toy size: synthesise, train the cpu preset, evaluate, build the map and
    localize against it, print both tables."""
    monkeypatch.setenv("PHOTOLOC_CACHE", str(tmp_path / "cache"))
    assert main(["demo", "--quick", "--out", str(tmp_path / "demo"), "runtime.threads=1"]) == 0
    out = capsys.readouterr().out
    assert "| all |" in out and "error_cdf.png" in out
    metrics = json.loads((tmp_path / "demo" / "run" / "eval" / "metrics.json").read_text())
    assert metrics["frames"] == 30 and np.isfinite(metrics["median_translation_m"])
    # the map localizer's table beside the regressor's
    assert "the map localizer" in out and "stages:" in out
    map_metrics = json.loads((tmp_path / "demo" / "run" / "eval-map" / "metrics.json").read_text())
    assert map_metrics["frames"] == 30 and sum(map_metrics["stages"].values()) == 30
    # the tracker's row after the per-frame one (each test sequence in order)
    assert "the tracker" in out and "frames/s" in out
    track_metrics = json.loads((tmp_path / "demo" / "run" / "eval-track" / "metrics.json").read_text())
    assert track_metrics["frames"] == 30 and abs(sum(track_metrics["states"].values()) - 1) < 1e-9
    assert np.isfinite(map_metrics["median_translation_m"])
    # the path from a raw recording: the first training sequence mapped without its pose files
    assert "without poses" in out and "ATE RMSE" in out
    assert (tmp_path / "demo" / "run" / "map-estimated" / "trajectory.txt").is_file()
    assert (tmp_path / "demo" / "run" / "map-estimated" / "manifest.json").is_file()
