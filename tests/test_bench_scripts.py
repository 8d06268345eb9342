"""Smoke tests of the benchmarks (benchmarks/bench_training.py, benchmarks/training/, views_cells, run_report, and
the harness benchmarks/common.py) with tiny settings on a synthetic scene: they run, write what they promise,
and their numbers are consistent with what they claim to measure."""

from __future__ import annotations

import json
import math
from pathlib import Path

import kornia
import numpy as np
import pytest
import torch

import benchmarks.bench_training as bt
from benchmarks.training import loops
from photoloc.data.cache import FrameStore
from photoloc.data.frames import FrameSettings
from photoloc.data.pairs import PairDataset
from photoloc.data.synth import SynthConfig, write_scene

TINY = ["--set", "model.backbone=resnet18", "--set", "model.pretrained=none", "--set", "data.width=64",
        "--set", "data.height=48", "--set", "optim.batch_pairs=2", "--threads", "1"]


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data")
    write_scene(root, "tiny", SynthConfig(width=128, height=96, sequences=3, frames=12), seed=3)
    return root


def _stores(root: Path, scene: str, cache: Path, width: int = 64, height: int = 48):
    store = FrameStore.open(root, scene, "train", FrameSettings(width, height), cache_dir=cache, progress=False)
    return store, PairDataset(store)


def test_peer_loader_gives_our_samples_on_a_registered_scene(tiny_root, tmp_path):
    store, ours = _stores(tiny_root, "tiny", tmp_path / "cache")
    peer = loops.PeerPairs(store.records, ours.pairs, store.calibration, 64, 48)
    assert len(peer) == len(ours)
    for k in (0, len(ours) - 1):
        a, b = ours[k], peer[k]
        assert set(a) == set(b)
        for key in a:
            assert a[key].shape == b[key].shape and a[key].dtype == b[key].dtype, key
        # same PIL bilinear resize of the same PNG, the same pose file
        torch.testing.assert_close(b["image_prev"], a["image_prev"], atol=1e-6, rtol=0)
        torch.testing.assert_close(b["image_cur"], a["image_cur"], atol=1e-6, rtol=0)
        for key in ("pose_prev", "pose_cur", "position_prev", "quaternion_cur", "K"):
            torch.testing.assert_close(b[key], a[key], atol=1e-5, rtol=0)
        assert int(b["index_prev"]) == int(a["index_prev"]) and int(b["index_cur"]) == int(a["index_cur"])
        # depth: nearest (peer) vs min-pool (ours) resizing of the same map: same range, mostly the same pixels
        da, db = a["depth_prev"], b["depth_prev"]
        close = ((da - db).abs() < 0.05) | (da == 0) | (db == 0)
        assert close.float().mean() > 0.9 and (db > 0).float().mean() > 0.5


@pytest.mark.real_data
def test_peer_loader_registration_matches_our_pose_on_real_frames(sample_root, tmp_path):
    store = FrameStore.open(sample_root, "redkitchen", "train", FrameSettings(80, 60), use_cache=False)
    pairs = [(0, 1)]
    naive = loops.PeerPairs(store.records, pairs, store.calibration, 80, 60, register=False)[0]
    registered = loops.PeerPairs(store.records, pairs, store.calibration, 80, 60, register=True)[0]
    ours = store.frame(0)
    # registered: the colour camera's pose, as our loader gives; naive: the depth camera's (25 mm apart)
    np.testing.assert_allclose(registered["pose_prev"].numpy(), ours.pose, atol=1e-5)
    gap = np.linalg.norm(naive["position_prev"].numpy() - ours.pose[:3, 3])
    assert 0.01 < gap < 0.05
    assert not torch.equal(naive["depth_prev"], registered["depth_prev"])


def test_peer_variants_run_the_peers_ssim_through_the_loss_config(tiny_root, tmp_path):
    # the peers' SSIM is a LossConfig setting (kornia window 11 on NCHW); ours keeps the preset's
    cfg = loops.preset_config("cpu", tiny_root, "tiny", [])
    variants = loops.preset_variants(False)[0]
    peer, ours = loops.loss_config(cfg, variants["peer"]), loops.loss_config(cfg, variants["ours"])
    assert (peer.ssim, peer.ssim_window) == ("kornia_nchw", 11) and ours == cfg.loss
    assert loops.loss_config(cfg, variants["ours, L_D only"]).lambda_s == 0
    store, pairs = _stores(tiny_root, "tiny", tmp_path / "cache")
    batch = next(iter(torch.utils.data.DataLoader(pairs, batch_size=2)))
    x, y = batch["image_prev"], batch["image_cur"]
    mask = torch.ones_like(batch["depth_prev"], dtype=torch.bool)
    from photoloc.losses import ssim_loss

    plain = ((1 - kornia.metrics.ssim(x, y, 11, max_val=1.0)) / 2).clamp(0, 1).mean()
    torch.testing.assert_close(ssim_loss(x, y, mask, peer.ssim, peer.ssim_window), plain, atol=1e-6, rtol=0)


@pytest.mark.parametrize("bf16", [True, False])
def test_variants_differ_from_ours_by_the_factors_they_name(bf16):
    variants, cumulative, leave_one_out = loops.preset_variants(bf16)
    ours = variants["ours"]
    assert ours.bf16 == bf16 and ours.cache and ours.channels_last and ours.our_ssim
    for factor, name in leave_one_out:
        v = variants[name]
        diff = [f for f in ("cache", "channels_last", "bf16", "our_ssim") if getattr(v, f) != getattr(ours, f)]
        assert len(diff) == 1, (name, diff)
    prev = variants["peer"]
    for factor, name in cumulative:
        v = variants[name]
        assert sum(getattr(v, f) != getattr(prev, f) for f in ("cache", "channels_last", "bf16", "our_ssim")) == 1
        prev = v
    assert prev == ours
    assert all(not v.bf16 for n, v in variants.items() if n.startswith("peer") and "bf16" not in n)


def test_bench_follows_the_presets_bf16_setting(tiny_root):
    assert loops.preset_config("paper", tiny_root, "tiny", []).runtime.bf16  # measured as runtime.bf16=true
    assert not loops.preset_config("cpu", tiny_root, "tiny", []).runtime.bf16
    assert not loops.preset_config("paper", tiny_root, "tiny", ["runtime.bf16=false"]).runtime.bf16


@pytest.mark.slow
def test_bench_training_quick_tiny_writes_consistent_results(tiny_root, tmp_path):
    out = tmp_path / "out"
    rc = bt.main(["--quick", "--root", str(tiny_root), "--scene", "tiny", *TINY, "--presets", "paper",
                  "--min-block-seconds", "0", "--timed-seconds", "1e6", "--max-repeats", "3",
                  "--memory-variants", "ours", "--scaling-frames", "8,16",
                  "--scaling-render", "64x48", "--cache-dir", str(tmp_path / "cache"), "--out", str(out)])
    assert rc == 0
    result = json.loads((out / "training_quick.json").read_text())
    assert (out / "training_quick.md").read_text().count("ours / peer") == 1
    p = result["presets"][0]
    assert set(p["rows"]) == set(loops.VARIANTS)
    assert p["timed_rounds"] == 3  # extended from --repeats 1 (quick) up to --max-repeats within --timed-seconds
    for name, row in p["rows"].items():
        assert row["images_per_s"] > 0 and row["timed_steps"] == 3 * p["block_steps"], name
        assert math.isclose(row["images_per_s"], p["images_per_step"] / row["step_s"])
        assert row["data_s"] <= row["step_s"]
    rows = p["rows"]
    assert math.isclose(p["ours_over_peer"], rows["ours"]["images_per_s"] / rows["peer"]["images_per_s"])
    assert math.isclose(float(np.prod([c["gain"] for c in p["cumulative"]])), p["ours_over_peer"], rel_tol=1e-9)
    assert p["loader"]["ours_frames_per_s"] > 0 and p["loader"]["peer_frames_per_s"] > 0
    assert 0 < p["geometry_terms"]["isolated_loss_s"]
    mem = result["memory"][0]
    assert mem["variant"] == "ours" and mem["peak_rss_mb"] >= mem["rss_before_first_step_mb"] > 100
    sc = result["scaling"]
    assert [r["frames"] for r in sc["rows"]] == [8, 16]
    for r in sc["rows"]:
        assert r["cache_mb"] * 1e6 >= r["frames"] * 64 * 48 * (3 + 2)  # uint8 RGB + uint16 depth per frame
        sequences = r["frames"] // 8
        assert r["pairs"] == r["frames"] - sequences and r["steps_per_epoch"] == r["pairs"] // 2
        assert r["epoch_extrapolated"] == (r["measured_steps"] < r["steps_per_epoch"])
    per_frame = [r["cache_bytes_per_frame"] for r in sc["rows"]]
    assert abs(per_frame[0] - per_frame[1]) / per_frame[1] < 0.1  # the cache grows linearly


def test_views_cells_trains_missing_cells_then_reuses_them(tiny_root, tmp_path):
    """benchmarks.views_cells: every cell trained once (the cpu preset's views + augmentation switched as named),
    compared with the suite's rule, and a second call reuses the runs by their config key."""
    from benchmarks import views_cells

    args = ["--runs", str(tmp_path / "runs"), "--data", str(tiny_root), "--scene", "tiny", "--epochs", "1",
            "--seeds", "0", "--set", "data.width=64", "--set", "data.height=48", "--set", "optim.batch_pairs=4",
            "--set", "runtime.threads=1", "--set", f"data.cache_dir={tmp_path / 'cache'}", "--out", str(tmp_path)]
    assert views_cells.main(args) == 0
    first = json.loads((tmp_path / "views_cells.json").read_text())
    runs = sorted((tmp_path / "runs").iterdir())
    assert len(runs) == len(views_cells.CELLS) == 4
    for cell in views_cells.CELLS:
        c = first["cells"][cell]
        assert c["seeds"] == [0] and c["median_translation_m"]["n"] == 1
        cfg = (Path(c["runs"][0]) / "config.yaml").read_text()
        assert "views_share: 0.5" in cfg  # every cell trains with views
        assert ("color_jitter: 0.3" in cfg) == ("aug" in cell) and ("lambda_p: 0.0\n" in cfg) == cell.endswith("LD")
    assert first["cells"]["none_full"]["median_translation_m"]["n"] == 3  # the paper suite's cells, read
    verdicts = {(c["a"], c["b"], c["metric"]): c["verdict"] for c in first["comparisons"]}
    assert verdicts[("views_aug_full", "views_aug_LD", "median_translation_m")] == "one seed: no spread"
    assert views_cells.main([*args, "--no-train"]) == 0
    second = json.loads((tmp_path / "views_cells.json").read_text())
    assert sorted((tmp_path / "runs").iterdir()) == runs
    for cell in views_cells.CELLS:
        assert second["cells"][cell]["median_translation_m"] == first["cells"][cell]["median_translation_m"]
    # benchmarks.run_report on one of them: the rebuilt command resolves to the same result-shaping settings
    import shlex

    from benchmarks import run_report
    from photoloc.config import changed_settings, load_run_config, resolve_config

    run_dir = Path(first["cells"]["views_LD"]["runs"][0])
    assert run_report.main(["--run", str(run_dir), "--stem", "r", "--preset", "cpu", "--out", str(tmp_path)]) == 0
    rep = json.loads((tmp_path / "r.json").read_text())
    words = shlex.split(rep["train_command"])
    assert words[:4] == ["photoloc", "train", "--preset", "cpu"] and "loss.lambda_p=0.0" in words
    again = resolve_config("cpu", overrides=[f"data.root={words[5]}", f"data.scene={words[7]}", *words[10:]])
    assert changed_settings(load_run_config(run_dir / "config.yaml"), again) == {}
    assert rep["test"]["frames"] == 12 and rep["images_per_s_median"] > 0


# --- the harness (benchmarks/common.py) -------------------------------------------------------------------------
def test_harness_writes_json_and_markdown_with_one_footer(tmp_path):
    """write_results: both files, the Markdown with exactly one machine + command footer (the CPU model of
    /proc/cpuinfo, the load average at start and end, the command and its commit) and the JSON with the same."""
    from benchmarks import common
    from photoloc.cpu import parse_cpuinfo

    result = {**common.record("benchmarks.bench_example", ["--quick", "--stem", "x"]), "rows": {"a": 1.5}}
    common.write_results(tmp_path / "out", "x", result, "# Example\n\n| a |\n|---|\n| 1.5 |\n")
    md = (tmp_path / "out" / "x.md").read_text()
    saved = json.loads((tmp_path / "out" / "x.json").read_text())
    assert md.startswith("# Example\n") and md.count("Machine: ") == 1 and md.count("Command: `") == 1
    assert saved["command"].endswith("-m benchmarks.bench_example --quick --stem x") and saved["command"] in md
    assert saved["rows"] == {"a": 1.5} and len(saved["machine"]["load_average_at_end"]) == 3
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        model = parse_cpuinfo(cpuinfo.read_text())[0]
        assert saved["machine"]["cpu"] == model and f"Machine: {model}," in md
    if saved["commit"]:
        assert f"(commit {saved['commit']})" in md


def test_harness_records_a_kernel_cap_the_run_had(tmp_path, monkeypatch):
    """A run under ONEDNN_MAX_CPU_ISA / OPENCV_CPU_DISABLE (an AVX2-only CPU rehearsed on an AVX-512 one) says so in
    its JSON and its footer; a run without them says nothing of caps."""
    from benchmarks import common

    for name in common.ISA_CAPS:
        monkeypatch.delenv(name, raising=False)
    assert "isa_caps" not in common.machine()
    monkeypatch.setenv("ONEDNN_MAX_CPU_ISA", "AVX2")
    result = common.record("benchmarks.bench_example")
    assert result["machine"]["isa_caps"] == {"ONEDNN_MAX_CPU_ISA": "AVX2"}
    common.write_results(tmp_path, "x", result, "# Example\n")
    assert "kernels capped: ONEDNN_MAX_CPU_ISA=AVX2" in (tmp_path / "x.md").read_text()


def test_harness_makes_a_synthetic_room_once_and_opens_its_stores(tmp_path):
    from benchmarks import common

    root = common.synth_room(tmp_path, "room", width=32, height=24, sequences=2, frames=4, test_sequences=(2,))
    listing = root / "room" / "TrainSplit.txt"
    stamp = listing.stat().st_mtime_ns
    assert common.synth_room(tmp_path, "room", width=64, height=48) == root  # there: reused, not rewritten
    assert listing.stat().st_mtime_ns == stamp
    train = common.open_store(root, "room", "train", 16, 12, use_cache=False)
    test = common.open_store(root, "room", "test", 16, 12, register_depth=False, use_cache=False)
    assert (len(train), len(test)) == (4, 4) and train.frame(0).image.shape == (12, 16, 3)
    assert not test.settings.register_depth


#: benchmarks that still import another one (none: what they share lives in benchmarks/common.py)
STILL_IMPORTING: set[str] = set()


def test_no_benchmark_imports_another():
    """A script with a __main__ (a benchmark) is imported by no other module of benchmarks/: what they share lives
    in benchmarks/common.py or the library."""
    import ast

    folder = Path(__file__).resolve().parents[1] / "benchmarks"
    scripts = {p.stem for p in folder.glob("*.py") if '__name__ == "__main__"' in p.read_text()}
    offenders = set()
    for path in [*folder.glob("*.py"), *folder.glob("training/*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            if any(n.split(".")[:1] == ["benchmarks"] and n.split(".")[1:2] and n.split(".")[1] in scripts
                   for n in names):
                offenders.add(path.stem)
    assert offenders <= STILL_IMPORTING, offenders - STILL_IMPORTING
