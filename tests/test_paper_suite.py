"""benchmarks/paper_suite.py and its pieces (experiments, paper_data, paper_report, paper_settings): aggregation
over seeds, the no-difference rule, convergence summaries, run identity and reuse, the docs conclusion kept across
regenerations, and the --quick suite end to end."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from omegaconf import OmegaConf

import benchmarks.experiments as ex
import benchmarks.paper_data as pdata
import benchmarks.paper_report as report
import benchmarks.paper_settings as settings
import benchmarks.paper_suite as ps
from photoloc.errors import ConfigError, DataError


# --- aggregation and the rule ------------------------------------------------------------------------
def test_aggregate_over_seeds():
    a = ex.aggregate([0.30, 0.20, 0.25])
    assert a["n"] == 3 and a["median"] == pytest.approx(0.25)
    assert (a["min"], a["max"]) == (pytest.approx(0.20), pytest.approx(0.30))
    assert a["range"] == pytest.approx(0.10)
    assert (a["q1"], a["q3"]) == (pytest.approx(0.225), pytest.approx(0.275))
    even = ex.aggregate([4.0, 1.0, 2.0, 3.0])
    assert even["median"] == pytest.approx(2.5) and even["range"] == pytest.approx(3.0)
    empty = ex.aggregate([])
    assert empty["n"] == 0 and empty["median"] is None
    with pytest.raises(DataError, match="non-finite"):
        ex.aggregate([0.2, float("nan")])


def test_no_difference_when_the_gap_is_within_the_larger_spread():
    a = ex.aggregate([0.20, 0.22, 0.30])  # median 0.22, range 0.10
    b = ex.aggregate([0.25, 0.26, 0.27])  # median 0.26, range 0.02
    r = ex.compare(a, b)
    assert r["difference"] == pytest.approx(-0.04) and r["spread"] == pytest.approx(0.10)
    assert r["verdict"] == "no difference"
    # the same gap with tight seeds is a difference; the sign says who is better
    tight_a, tight_b = ex.aggregate([0.21, 0.22, 0.23]), ex.aggregate([0.25, 0.26, 0.27])
    assert ex.compare(tight_a, tight_b)["verdict"] == "a better"
    assert ex.compare(tight_b, tight_a)["verdict"] == "b better"
    assert ex.compare(tight_a, tight_b)["relative"] == pytest.approx(-0.04 / 0.26)
    # a gap exactly equal to the spread is still "no difference"
    eq = ex.compare(ex.aggregate([1.0, 2.0]), ex.aggregate([3.0]))  # medians 1.5 vs 3, spread 1
    assert eq["verdict"] == "a better"
    assert ex.compare(ex.aggregate([1.0, 3.0]), ex.aggregate([4.0]))["verdict"] == "no difference"  # 2 vs 4, spread 2


def test_a_deterministic_reference_row_uses_the_trained_cells_spread():
    retrieval = ex.aggregate([0.19])
    ours = ex.aggregate([0.15, 0.17, 0.18])  # median 0.17, range 0.03: 0.02 better -> within spread
    assert ex.compare(ours, retrieval)["verdict"] == "no difference"
    ours_far = ex.aggregate([0.10, 0.11, 0.12])
    assert ex.compare(ours_far, retrieval)["verdict"] == "a better"
    one = ex.compare(ex.aggregate([0.1]), retrieval)
    assert one["verdict"] == "one seed: no spread" and one["difference"] == pytest.approx(-0.09)
    assert ex.compare(ex.aggregate([]), retrieval)["verdict"] == "missing"


def test_comparisons_use_cells_and_reference_rows():
    def cell(t, r):
        return {"median_translation_m": ex.aggregate(t), "median_rotation_deg": ex.aggregate(r)}
    cells = {"t2_ours_full": cell([0.20, 0.21, 0.22], [7.0, 7.5, 8.0]),
             "t2_ours_LD": cell([0.30, 0.31, 0.32], [7.2, 7.6, 7.9])}
    refs = {"real": {"rows": {"retrieval": {"median_translation_m": 0.19, "median_rotation_deg": 14.0}}}}
    out = {(c["a"], c["b"], c["metric"]): c for c in ps.comparisons(cells, refs)}
    assert out[("t2_ours_full", "t2_ours_LD", "median_translation_m")]["verdict"] == "a better"
    assert out[("t2_ours_full", "t2_ours_LD", "median_rotation_deg")]["verdict"] == "no difference"
    beat = out[("t2_ours_full", "ref:real:retrieval", "median_translation_m")]
    assert beat["verdict"] == "no difference" and beat["spread"] == pytest.approx(0.02)
    assert out[("t2_ours_full", "ref:real:retrieval", "median_rotation_deg")]["verdict"] == "a better"
    assert not any(c["table"] == "table5" for c in out.values())  # cells not run are left out


# --- convergence ----------------------------------------------------------------------------------------
def _curve(values):
    return [{"epoch": e, "median_translation_m": t, "median_rotation_deg": 10 * t} for e, t in enumerate(values, 1)]


def test_curve_summary_and_epochs_to_reach():
    s = ex.curve_summary([_curve([0.9, 0.5, 0.3]), _curve([0.8, 0.6, 0.2]), _curve([1.0, 0.4, 0.25, 0.1])])
    assert [r["epoch"] for r in s] == [1, 2, 3]  # epoch 4 is not in every seed
    assert s[1]["median_translation_m"] == {"median": pytest.approx(0.5), "min": pytest.approx(0.4),
                                            "max": pytest.approx(0.6)}
    assert ex.epochs_to_reach(s, "median_translation_m", 0.5) == 2
    assert ex.epochs_to_reach(s, "median_rotation_deg", 2.5) == 3
    assert ex.epochs_to_reach(s, "median_translation_m", 0.1) is None
    assert ex.curve_summary([]) == []


def test_convergence_targets_from_the_first_curve_and_retrieval():
    def cell(curves):
        return {"curve": ex.curve_summary(curves)}
    cells = {"t2_ours_LD": cell([_curve([0.9, 0.6, 0.5])] * 3), "t2_ours_full": cell([_curve([0.7, 0.45, 0.3])] * 3)}
    refs = {"real": {"rows": {"retrieval": {"median_translation_m": 0.4, "median_rotation_deg": 3.0}}}}
    c = ps.convergence(cells, refs)
    t = c["targets"]["median_translation_m"]
    assert t["final error of L_D"]["value"] == pytest.approx(0.5)
    assert t["final error of L_D"]["epochs"] == {"L_D": 3, "L_D + L_P + L_S": 2}
    assert t["retrieval"]["epochs"] == {"L_D": None, "L_D + L_P + L_S": 3}
    assert c["epochs_run"] == {"L_D": 3, "L_D + L_P + L_S": 3}
    only_full = ps.convergence({"t2_ours_full": cells["t2_ours_full"]}, refs)  # no L_D curve: no L_D target
    assert list(only_full["targets"]["median_translation_m"]) == ["retrieval"]
    assert ps.convergence({}, refs) == {}


def test_read_curve_keeps_the_last_row_of_a_repeated_epoch(tmp_path):
    (tmp_path / "val.csv").write_text(
        "epoch,step,median_translation_m,median_rotation_deg\n1,10,0.9,20\n2,20,0.8,18\n2,20,0.7,17\n3,30,0.6,15\n")
    assert ex.read_curve(tmp_path) == [
        {"epoch": 1, "median_translation_m": 0.9, "median_rotation_deg": 20.0},
        {"epoch": 2, "median_translation_m": 0.7, "median_rotation_deg": 17.0},
        {"epoch": 3, "median_translation_m": 0.6, "median_rotation_deg": 15.0}]
    assert ex.read_curve(tmp_path / "nothing") == []


def test_photometric_activity_from_the_log(tmp_path):
    (tmp_path / "log.csv").write_text("epoch,step,L_D,mask_fraction,L_P,L_S\n0,5,2.0,0.0,0.0,0.0\n"
                                      "0,10,1.5,0.0,0.0,0.0\n1,15,1.0,0.2,0.1,0.3\n1,20,0.9,0.4,0.1,0.1\n")
    a = ex.photometric_activity(tmp_path)
    assert a["mean_mask_fraction"] == pytest.approx(0.15) and a["steps_with_mask"] == pytest.approx(0.5)
    assert a["last_epoch_mean_mask_fraction"] == pytest.approx(0.3) and a["mean_L_S"] == pytest.approx(0.1)
    (tmp_path / "log.csv").write_text("epoch,step,L_D\n0,5,2.0\n")
    assert ex.photometric_activity(tmp_path) is None


def test_representative_seed_is_the_median_one():
    recs = [{"seed": s, "metrics": {"median_translation_m": t}} for s, t in ((0, 0.3), (1, 0.1), (2, 0.2))]
    assert ex.representative(recs)["seed"] == 2
    assert ex.representative(recs[:2])["seed"] == 1  # even: the lower middle


# --- identity, plan and reuse ------------------------------------------------------------------------
DATA = {"real": ["data.root=/data/real", "data.scene=redkitchen", "data.cache_dir=/tmp/c"],
        "outdoor": ["data.root=/data/o", "data.scene=street", "data.cache_dir=/tmp/c"]}


def test_identity_ignores_only_settings_that_cannot_change_the_result():
    from photoloc.train import resolve_config

    base = resolve_config("cpu", overrides=DATA["real"])
    key = ex.run_key(ex.identity(base))
    same = resolve_config("cpu", overrides=DATA["real"] + ["runtime.progress=false", "runtime.log_every_steps=3",
                                                           "data.cache_dir=/elsewhere", "runtime.threads=1"])
    assert ex.run_key(ex.identity(same)) == key
    for change in ("runtime.seed=1", "loss.lambda_p=0", "data.depth_fraction=0.2", "optim.epochs=2",
                   "runtime.val_every=1", "model.backbone=googlenet"):
        other = resolve_config("cpu", overrides=DATA["real"] + [change])
        assert ex.run_key(ex.identity(other)) != key, change


def test_plan_shares_runs_between_tables_and_never_duplicates_a_config():
    seeds = [0, 1, 2]
    plan = ps.build_plan(list(settings.CELLS), seeds, DATA, {"real": 2, "outdoor": 3}, [], "none")
    assert len(plan) == 11 * 3  # 13 cells, two of them the Table 2 "ours, full" config
    assert len({ex.run_key(r.ident) for r in plan.values()}) == len(plan)
    shared = [r for r in plan.values() if "t2_ours_full" in r.cells]
    assert len(shared) == 3 and all(r.cells == ["t2_ours_full", "t3_depth100", "t4_self_supervised"] for r in shared)
    by_cell = {c: [r for r in plan.values() if c in r.cells] for c in settings.CELLS}
    assert all(len(v) == 3 for v in by_cell.values())
    t5 = by_cell["t5_ours_full"][0].cfg
    assert t5.optim.epochs == 3 and t5.data.scene == "street"
    pn = by_cell["t2_posenet_LD"][0].cfg
    assert pn.model.backbone == "googlenet" and pn.model.pretrained == "none"
    assert pn.loss.lambda_p == 0 and pn.loss.lambda_s == 0
    beta = by_cell["ref_posenet_learned_beta"][0].cfg
    assert beta.loss.learn_beta and beta.loss.s_q_init == -3.0
    assert by_cell["t4_gt_current"][0].cfg.loss.strategy == "gt_current"
    assert by_cell["t3_depth20"][0].cfg.data.depth_fraction == 0.2
    assert by_cell["t2_ours_LD"][0].cfg.runtime.val_every == 1 and by_cell["t3_depth20"][0].cfg.runtime.val_every == 0
    from photoloc.train import PRESETS

    ours = by_cell["t2_ours_full"][0].cfg
    assert ours.model.backbone == PRESETS["cpu"]["model"]["backbone"]
    assert (ours.data.width, ours.data.height) == (PRESETS["cpu"]["data"]["width"], PRESETS["cpu"]["data"]["height"])


def test_select_cells_by_pattern_or_table():
    assert ps.select_cells(["t3_*"]) == ["t3_depth20", "t3_depth60", "t3_depth100"]
    assert ps.select_cells(["table5"]) == ["t5_posenet_LD", "t5_ours_LD", "t5_ours_full"]
    assert ps.select_cells(None) == list(settings.CELLS)
    with pytest.raises(ConfigError, match="matches no cell"):
        ps.select_cells(["table9"])


def _fake_run(run, root: Path, stage: str) -> Path:
    d = root / run.name
    (d / "checkpoints").mkdir(parents=True)
    OmegaConf.save(OmegaConf.structured(run.cfg), d / "config.yaml")
    if stage in ("partial", "finished"):
        (d / "checkpoints" / "last.pt").write_bytes(b"x")
    if stage == "finished":
        (d / "checkpoints" / "final.pt").write_bytes(b"x")
        (d / "eval").mkdir()
        (d / "eval" / "metrics.json").write_text("{}")
    return d


def test_run_state_finished_partial_stale_and_foreign(tmp_path):
    plan = ps.build_plan(["t2_ours_full", "t3_depth20"], [0], DATA, {"real": 1, "outdoor": 1}, [], "none")
    a, b = plan.values()
    assert ex.run_state(tmp_path / a.name, a.key) == "absent"
    d = _fake_run(a, tmp_path / "f", "finished")
    assert ex.run_state(d, a.key) == "finished"
    assert ex.run_state(_fake_run(a, tmp_path / "p", "partial"), a.key) == "partial"
    assert ex.run_state(_fake_run(a, tmp_path / "s", "config"), a.key) == "stale"
    (tmp_path / "empty" / a.name).mkdir(parents=True)
    assert ex.run_state(tmp_path / "empty" / a.name, a.key) == "stale"
    with pytest.raises(ConfigError, match="does not match"):  # another config under this name: never reused
        ex.run_state(d, b.key)


def test_write_docs_keeps_the_hand_written_conclusion(tmp_path):
    path = tmp_path / "results.md"
    report.write_docs(path, "# Results\n\nfirst numbers\n")
    text = path.read_text()
    assert settings.CONCLUSION_PLACEHOLDER in text
    assert text.index("first numbers") < text.index(settings.CONCLUSION_BEGIN)
    mine = "The constraint helps by 12 %.\n\nSecond paragraph."
    path.write_text(text.replace(settings.CONCLUSION_PLACEHOLDER, mine))
    report.write_docs(path, "# Results\n\nnew numbers\n")
    text = path.read_text()
    assert "new numbers" in text and "first numbers" not in text
    assert mine in text and settings.CONCLUSION_PLACEHOLDER not in text
    assert text.count(settings.CONCLUSION_BEGIN) == 1 and text.count(settings.CONCLUSION_END) == 1
    # sections other benchmarks keep after the conclusion survive a regeneration
    path.write_text(text + "\n## Map localizer\n\nits table\n")
    report.write_docs(path, "# Results\n\nthird numbers\n")
    text = path.read_text()
    assert "third numbers" in text and mine in text
    assert text.index(settings.CONCLUSION_END) < text.index("## Map localizer\n\nits table")


def test_bad_arguments_are_one_line_errors(tmp_path, capsys):
    assert ps.main(["--only", "nonsense", "--work", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "matches no cell" in capsys.readouterr().err
    assert ps.main(["--seeds", "0", "--quick", "--work", str(tmp_path)]) == 2
    assert "--seeds" in capsys.readouterr().err


# --- the --quick suite end to end ----------------------------------------------------------------------
@pytest.mark.slow
def test_quick_suite_end_to_end_then_reuses_every_run(tmp_path, monkeypatch):
    out, work, docs = tmp_path / "ps", tmp_path / "work", tmp_path / "results.md"
    args = ["--quick", "--out", str(out), "--work", str(work), "--docs", str(docs)]
    try:
        assert ps.main(args) == 0
        res = json.loads(Path(f"{out}.json").read_text())
        assert res["quick"] and len(res["runs"]) == 22 and res["counts"]["trained"] == 22
        assert set(res["cells"]) == set(settings.CELLS)
        for cell in res["cells"].values():
            assert cell["median_translation_m"]["n"] == 2 and not cell["seeds_missing"]
            assert np.isfinite(cell["median_rotation_deg"]["median"])
        assert res["cells"]["t3_depth100"]["runs"] == res["cells"]["t2_ours_full"]["runs"]
        assert {c["table"] for c in res["comparisons"]} == {"table2", "table3", "table4", "table5", "reference"}
        assert set(res["references"]) == {"real", "outdoor"}
        assert res["data"]["outdoor"]["depth_at_training_resolution"]["max_depth_m"] < 20.0
        assert res["settings"]["googlenet"]["pretrained"] in ("imagenet", "none")
        assert res["cells"]["t2_ours_full"]["curve"] and res["convergence"]["targets"]
        assert (out / "convergence.png").is_file() and res["plots"]["trajectories"]["t2_ours_full"]["files"]
        assert all(r["wall_seconds"] > 0 for r in res["runs"].values())
        assert not any((Path(r["dir"]) / "checkpoints" / "last.pt").exists() for r in res["runs"].values())
        md = Path(f"{out}.md").read_text()
        assert "QUICK MODE" in md and "Table 2" in md and "Comparisons" in md
        text = docs.read_text()
        assert "paper: full 7-Scenes RedKitchen" in text and settings.CONCLUSION_PLACEHOLDER in text
        docs.write_text(text.replace(settings.CONCLUSION_PLACEHOLDER, "hand-written conclusion"))

        # a second invocation trains nothing and keeps the conclusion
        import photoloc.train

        def no_training(*a, **k):
            raise AssertionError("a finished run was trained again")
        monkeypatch.setattr(photoloc.train, "train", no_training)
        monkeypatch.setattr(photoloc.train, "resume_run", no_training)
        assert ps.main(args) == 0
        again = json.loads(Path(f"{out}.json").read_text())
        assert again["counts"] == {"trained": 0, "resumed": 0, "reused": 22}
        key = "median_translation_m"
        assert again["cells"]["t2_ours_LD"][key] == res["cells"]["t2_ours_LD"][key]
        assert "hand-written conclusion" in docs.read_text()
    finally:
        shutil.rmtree(work, ignore_errors=True)  # ~70 MB of checkpoints per run


def test_synthetic_data_is_rendered_once(tmp_path):
    size = (settings.QUICK_SYNTH["outdoor"].width, settings.QUICK_SYNTH["outdoor"].height)
    first = pdata.prepare_data(True, tmp_path, {"outdoor"}, size)
    colour = sorted((Path(first["outdoor"]["root"]) / first["outdoor"]["scene"]).rglob("*.color.png"))[0]
    stamp = colour.stat().st_mtime_ns
    second = pdata.prepare_data(True, tmp_path, {"outdoor"}, size)
    assert second == first
    assert colour.stat().st_mtime_ns == stamp  # not rendered again (it would change the frame cache's key)
