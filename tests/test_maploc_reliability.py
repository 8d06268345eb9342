"""Issue 18: the map localizer is never confidently wrong and never deletes what is not its own. One test (or
more) per case of the issue; docs/reliability.md lists them."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from photoloc.cli import main
from photoloc.data.cache import FrameStore
from photoloc.data.files import recover_replaced, write_folder_atomic
from photoloc.data.frames import FrameSettings
from photoloc.data.sevenscenes import read_pose
from photoloc.errors import ConfigError, DataError
from photoloc.maploc import LocalizerConfig, Map, MapConfig, MapLocalizer, build_map
from photoloc.maploc.localizer import PnPEvidence, one_per_keypoint, solve_pnp
from photoloc.maploc.refine import RefineResult
from photoloc.poses import pose_error
from photoloc.testing import room_map

W, H = 320, 240


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> tuple[Path, FrameStore, Map]:
    """photoloc.testing.room_map: 8 frames per sequence at W x H."""
    return room_map(tmp_path_factory.mktemp("rel"), W, H, 8)


@pytest.fixture(scope="module")
def scene(room) -> tuple[Path, str]:
    return room[0], "room"


@pytest.fixture(scope="module")
def store(room) -> FrameStore:
    return room[1]


@pytest.fixture(scope="module")
def the_map(room) -> Map:
    return room[2]


@pytest.fixture(scope="module")
def localizer(the_map) -> MapLocalizer:
    """The default localizer (its descriptor network loads once for the module)."""
    return MapLocalizer(the_map)


@pytest.fixture(scope="module")
def test_store(scene, tmp_path_factory) -> FrameStore:
    root, name = scene
    return FrameStore.open(root, name, "test", FrameSettings(W, H), cache_dir=tmp_path_factory.mktemp("cache"),
                           progress=False)


def _project(world: np.ndarray, c2w: np.ndarray, K: np.ndarray) -> np.ndarray:
    w2c = np.linalg.inv(c2w)
    cam = world @ w2c[:3, :3].T + w2c[:3, 3]
    p = cam @ K.T
    return p[:, :2] / p[:, 2:]


K320 = np.array([[250.0, 0, 159.5], [0, 250.0, 119.5], [0, 0, 1]])


# --- 1. PnP: distinct keypoints, plausible depth ------------------------------------------------------------
def test_case01_pnp_counts_each_query_keypoint_once():
    """15 true correspondences and 4 keypoints repeated 6 times (one per keyframe): 39 'inliers' before, 19
    distinct now, below min_inliers 20 -> no pose."""
    rng = np.random.default_rng(0)
    c2w = np.eye(4)
    world = np.c_[rng.uniform(-1, 1, 19), rng.uniform(-0.7, 0.7, 19), rng.uniform(2, 4, 19)]
    uv = _project(world, c2w, K320)
    uv2 = np.concatenate([uv[:15], np.repeat(uv[15:], 6, axis=0)])
    xyz2 = np.concatenate([world[:15], np.repeat(world[15:], 6, axis=0)])
    assert len(one_per_keypoint(uv2, xyz2)) == 19
    pose, inliers = solve_pnp(uv2, xyz2, K320, (320, 240), min_inliers=20)
    assert pose is None and inliers.sum() <= 19
    # of a keypoint's several 3D candidates the one most others agree with is kept
    pts = np.array([[0, 0, 3.0], [5, 5, 5.0], [0.01, 0, 3.0], [0, 0.01, 3.0]])
    assert one_per_keypoint(np.zeros((4, 2)), pts).tolist() == [0]


def test_one_per_keypoint_keeps_the_candidate_most_others_agree_with_in_every_group():
    """The vectorised groups against the definition, one group at a time: of a 2D point's 3D candidates (input
    order) the first of those with the most candidates within agree_m; groups of 1 to 6, many points."""
    rng = np.random.default_rng(3)
    for _ in range(40):
        n = int(rng.integers(1, 400))
        uv = rng.integers(0, 30, (n, 2)).astype(float)
        xyz = rng.normal(0, 0.05, (n, 3))
        expected = []
        for key in np.unique(uv, axis=0):
            idx = np.flatnonzero((uv == key).all(axis=1))
            support = [(np.linalg.norm(xyz[idx] - xyz[i], axis=1) < 0.05).sum() for i in idx]
            expected.append(idx[int(np.argmax(support))])
        assert one_per_keypoint(uv, xyz).tolist() == sorted(expected)
    # one keypoint with 300 candidates (groups then go ~11 at a time), 40 with 2: candidate 1 of 2 far off the first
    uv = np.concatenate([np.zeros((300, 2)), np.repeat(np.arange(1, 41), 2)[:, None] * [1.0, 0.0]])
    xyz = np.concatenate([rng.normal(0, 0.001, (300, 3)) + [0, 0, 9.0], np.tile([[0, 0, 1.0], [0, 0, 1.02]], (40, 1))])
    xyz[0] = [5, 5, 5]  # the big group's first candidate agrees with none: its second is kept
    kept = one_per_keypoint(uv, xyz).tolist()
    assert kept[0] == 1 and kept[1:] == list(range(300, 380, 2))


def test_case01_pnp_inliers_at_implausible_depth_do_not_count():
    rng = np.random.default_rng(1)
    world = np.c_[rng.uniform(-1, 1, 40), rng.uniform(-0.7, 0.7, 40), rng.uniform(2, 4, 40)]
    uv = _project(world, np.eye(4), K320)
    pose, inliers = solve_pnp(uv, world, K320, (320, 240))
    assert pose is not None and inliers.sum() == 40
    pose, inliers = solve_pnp(uv, world, K320, (320, 240), depth_range=(10.0, 50.0))  # the map sees 10-50 m
    assert pose is None and inliers.sum() == 0


@pytest.mark.slow
def test_case01_more_candidates_never_give_a_confident_wrong_answer(localizer, store, test_store):
    """The probe's --retrieval-k 60 (every keyframe a candidate): every answer is right or unsure, on training
    frames between the keyframes (PnP answers them) and on the test sequence."""
    wide = MapLocalizer(localizer.map, None, LocalizerConfig(retrieval_k=60, refine="off"))
    queries = [store.frame(i) for i in (1, 3, 5)] + [test_store.frame(i) for i in (0, 4)]
    stages = []
    for frame in queries:
        result = wide.localize(frame.image, frame.K)
        t, r = pose_error(result.pose, frame.pose)
        assert result.unsure or (t < 0.10 and r < 10.0), (result.stage, result.confidence, t, r)
        assert 0.0 <= result.confidence <= 1.0
        stages.append(result.stage)
    assert "pnp" in stages  # not vacuous: PnP did answer


# --- 2. confidence ------------------------------------------------------------------------------------------
def test_case02_confidence_grows_with_the_evidence_and_is_zero_without():
    cfg = LocalizerConfig()
    assert cfg.confidence(None) == 0.0
    assert cfg.confidence(PnPEvidence(cfg.min_inliers - 1, 1.0, 0.1)) == 0.0
    few, many = cfg.confidence(PnPEvidence(20, 0.5, 0.4)), cfg.confidence(PnPEvidence(200, 0.5, 0.4))
    narrow, wide = cfg.confidence(PnPEvidence(60, 0.25, 0.4)), cfg.confidence(PnPEvidence(60, 0.9, 0.4))
    assert few < many and narrow < wide
    assert cfg.confidence(PnPEvidence(60, 0.5, 0.9)) < cfg.confidence(PnPEvidence(60, 0.5, 0.2))
    with pytest.raises(ConfigError, match="unsure_below"):
        LocalizerConfig(unsure_below=1.5)
    with pytest.raises(ConfigError, match="confidence_weights"):
        LocalizerConfig(confidence_weights=(1.0, 2.0))


def test_case02_black_query_is_unsure_with_confidence_zero(localizer):
    result = localizer.localize(np.zeros((H, W, 3), np.uint8))
    assert result.confidence == 0.0 and result.unsure and result.stage == "retrieval"


# --- 3. 4. 15. query intrinsics, aspect ratio, size ---------------------------------------------------------
@pytest.mark.parametrize("K, match", [
    ([[131.25, 0, -5000], [0, 131.25, 59.5], [0, 0, 1]], "outside the image"),
    ([[0.001, 0, 159.5], [0, 0.001, 119.5], [0, 0, 1]], "field of view"),
    ([[250, 3, 159.5], [0, 250, 119.5], [0, 0, 1]], "skew"),
    ([[250, 0, 159.5], [0, 250, 119.5], [0, 0, 2]], "last row"),
    ([[250, 0, 159.5], [0, 250, 119.5], [0, 1e-3, 1]], "last row"),
])
def test_case03_query_intrinsics_follow_the_camera_json_rules(localizer, K, match):
    with pytest.raises(DataError, match=match):
        localizer.localize(np.zeros((H, W, 3), np.uint8), np.array(K, float))


def test_case03_cli_intrinsics_checked(the_map, scene, capsys):
    root, name = scene
    image = next((root / name / "seq-02").glob("frame-000001.color.png"))
    assert main(["localize", "--map", str(the_map.path), "--intrinsics", "131.25", "131.25", "-5000", "59.5",
                 str(image)]) == 2
    assert "outside the image" in capsys.readouterr().err


def test_case04_other_aspect_ratio_refused_without_K(localizer):
    with pytest.raises(DataError, match=r"240x200 .*320x240"):
        localizer.localize(np.zeros((200, 240, 3), np.uint8))
    # the same aspect ratio at another size is the map's camera resized: fine
    assert localizer.localize(np.zeros((120, 160, 3), np.uint8)).unsure


def test_case15_big_query_with_K_is_downscaled_to_the_map(localizer):
    big = np.zeros((1500, 2000, 3), np.uint8)
    K = np.array([[1600.0, 0, 999.5], [0, 1600.0, 749.5], [0, 0, 1]])
    image, Kq, scale, _ = localizer.prepare_query(big, K)
    assert image.shape[1] == W and Kq[0, 0] == pytest.approx(1600 * W / 2000) and scale == pytest.approx(1.0)


# --- 5. 7. 14. map contents -------------------------------------------------------------------------------
def test_case05_absurd_pose_refused_on_read(tmp_path):
    path = tmp_path / "frame-000000.pose.txt"
    np.savetxt(path, np.array([[1, 0, 0, 1e12], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], float))
    with pytest.raises(DataError, match="beyond"):
        read_pose(path)


def _copy_map(the_map: Map, tmp_path: Path) -> Path:
    out = tmp_path / "copy.map"
    shutil.copytree(the_map.path, out)
    return out


@pytest.mark.parametrize("name, damage, match", [
    ("poses", lambda a: a.__setitem__((0, 0, 3), 1e30), "beyond"),
    ("kp_xyz", lambda a: a.__setitem__((0, 0), np.nan), "NaN"),
    ("global", lambda a: a.__setitem__((0, 0), np.inf), "NaN"),
    ("K", lambda a: a.__setitem__((0, 0, 0), np.nan), "NaN"),
])
def test_case05_map_open_refuses_nonfinite_and_absurd_arrays(the_map, tmp_path, name, damage, match):
    out = _copy_map(the_map, tmp_path)
    arr = np.load(out / f"{name}.npy")
    damage(arr)
    np.save(out / f"{name}.npy", arr)
    with pytest.raises(DataError, match=match) as info:
        Map.open(out)
    assert f"{name}.npy" in str(info.value)


def test_case07_no_3d_point_is_refused(scene, tmp_path):
    root, name = scene
    scene_copy = tmp_path / "data" / name
    shutil.copytree(root / name, scene_copy)
    for depth in scene_copy.glob("seq-01/*.depth.png"):
        cv2.imwrite(str(depth), np.zeros((H, W), np.uint16))
    frames = FrameStore.open(tmp_path / "data", name, "train", FrameSettings(W, H), cache_dir=tmp_path / "cache",
                             progress=False)
    with pytest.raises(DataError, match="no 3D point"):
        build_map(frames, tmp_path / "empty.map", MapConfig(every=4), progress=False)
    assert not (tmp_path / "empty.map").exists() and not list(tmp_path.glob(".empty.map*"))


@pytest.mark.parametrize("edit, match", [
    (lambda m: m.pop("descriptor"), "descriptor"),
    (lambda m: m.pop("settings"), "settings"),
    (lambda m: m["source"].__setitem__("size", [0, 0]), "source.size"),
    (lambda m: m["source"].__setitem__("K", [[0, 0, 0], [0, 0, 0], [0, 0, 0]]), "source.K"),
    (lambda m: m["descriptor"].__setitem__("kind", "magic"), "descriptor.kind"),
])
def test_case14_manifest_schema_checked(the_map, tmp_path, edit, match):
    out = _copy_map(the_map, tmp_path)
    manifest = json.loads((out / "manifest.json").read_text())
    edit(manifest)
    (out / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(DataError, match=match) as info:
        Map.open(out)
    assert "manifest.json" in str(info.value)


def test_case12_names_are_sequence_slash_frame(the_map):
    assert the_map.arrays["names"][0] == "seq-01/frame-000000"
    assert Path(the_map.manifest["source"]["scene_dir"]).is_absolute()


# --- 6. refinement that compared nothing ------------------------------------------------------------------
def test_case06_refinement_without_pixels_is_no_success(localizer, store, monkeypatch):
    always = MapLocalizer(localizer.map, None, LocalizerConfig(refine="always"))
    frame = store.frame(1)  # between two keyframes: PnP answers it, then the refinement runs

    def nothing(image, K, c2w, keyframes):  # what refine_pose returns when no keyframe pixel is valid
        return RefineResult(np.array(c2w), 0.0, 0.0, 0.0, 0, False, 0.0)

    monkeypatch.setattr(always, "refine", nothing)
    result = always.localize(frame.image, frame.K)
    assert result.stage == "pnp" and result.photometric_error is None
    assert "no pixels to compare" in result.note


# --- 8. 9. 10. never delete what is not the map's ---------------------------------------------------------
def test_case08_build_refuses_a_folder_with_another_programs_manifest(store, tmp_path):
    app = tmp_path / "webapp"
    app.mkdir()
    (app / "manifest.json").write_text(json.dumps({"name": "my web app", "version": 1}))
    (app / "index.html").write_text("<html></html>")
    with pytest.raises(DataError, match="not a photoloc map"):
        build_map(store, app, MapConfig(every=4), progress=False)
    assert sorted(p.name for p in app.iterdir()) == ["index.html", "manifest.json"]


def test_case09_map_with_other_files_is_never_replaced(the_map, store, tmp_path):
    """Issue 29 made this stricter: --overwrite no longer deletes files photoloc did not write."""
    out = _copy_map(the_map, tmp_path)
    (out / "notes.txt").write_text("mine")
    for overwrite in (False, True):
        with pytest.raises(DataError, match=r"files photoloc did not write \(notes.txt\)"):
            build_map(store, out, MapConfig(every=4), progress=False, overwrite=overwrite)
        assert (out / "notes.txt").read_text() == "mine"
    (out / "notes.txt").unlink()
    rebuilt = build_map(store, out, MapConfig(every=4), progress=False)
    assert len(rebuilt) == 2


def test_case09_case11_eval_report_next_to_the_map_with_stage_columns(the_map, scene, tmp_path, capsys):
    root, name = scene
    out = _copy_map(the_map, tmp_path)
    assert main(["eval", "--map", str(out), "--data", str(root), "--scene", name, "--refine", "off",
                 "--retrieval-k", "2"]) == 0
    report = tmp_path / "copy.map-eval-test"
    assert report.is_dir() and not (out / "eval-test").exists()
    header = (report / "predictions.csv").read_text().splitlines()[0].split(",")
    assert header[-4:] == ["stage", "confidence", "unsure", "inliers"]
    # a file as --out is refused before any query runs
    (tmp_path / "a-file").write_text("")
    assert main(["eval", "--map", str(out), "--data", str(root), "--scene", name,
                 "--out", str(tmp_path / "a-file")]) == 2
    assert "error" in capsys.readouterr().err


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_case10_a_replacement_killed_between_its_renames_is_finished(tmp_path):
    host = socket.gethostname()
    target = tmp_path / "scene"
    old = tmp_path / f".scene.old-{host}-{_dead_pid()}"
    old.mkdir()
    (old / "good.txt").write_text("the good one")
    recover_replaced(target)  # target missing: the old one comes back
    assert (target / "good.txt").read_text() == "the good one" and not old.exists()
    old.mkdir()
    (old / "stale.txt").write_text("replaced")
    write_folder_atomic(target, lambda tmp: (tmp / "new.txt").write_text("new"), "a test folder")
    assert not old.exists() and (target / "new.txt").is_file()  # target in place: the old one removed
    alive = tmp_path / f".scene.old-{host}-{os.getpid()}"
    alive.mkdir()
    recover_replaced(target)  # a live writer's folder is not touched
    assert alive.is_dir()


def test_case10_map_open_restores_a_hidden_map(the_map, tmp_path):
    out = tmp_path / "room.map"
    shutil.copytree(the_map.path, tmp_path / f".room.map.old-{socket.gethostname()}-{_dead_pid()}")
    assert len(Map.open(out)) == len(the_map)


# --- 13. 15. CLI and API ------------------------------------------------------------------------------------
def test_case13_ctrl_c_while_the_parser_is_built(monkeypatch, capsys):
    import photoloc.cli as cli

    def interrupted():
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", interrupted)
    assert cli.main(["localize", "x.png"]) == 130
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "interrupted" in err and "Traceback" not in err


def test_case15_small_ones(the_map, scene, capsys):
    root, name = scene
    image = next((root / name / "seq-02").glob("frame-000001.color.png"))
    assert main(["localize", "--map", str(the_map.path), "--prior-k", "-5", str(image)]) == 2
    assert "--prior-k" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="LocalizerConfig"):
        MapLocalizer(the_map, None, {"retrieval_k": 5})
    with pytest.raises(ConfigError, match="MapConfig"):
        build_map(None, "x", {"every": 2})
    with pytest.raises(ConfigError, match="features"):
        LocalizerConfig(features={"ratio": 0.8})


# --- 16. one checkpoint reader --------------------------------------------------------------------------
def test_case16_pretrained_checkpoint_goes_through_the_digest_check(tmp_path):
    from photoloc.checkpoint import Checkpoint, build_pretrained_regressor
    from photoloc.models import PoseRegressor

    model = PoseRegressor("efficientnet_lite0")
    path = tmp_path / "ck.pt"
    Checkpoint(model_config=model.config(), model_state=model.state_dict()).save(path)
    loaded = build_pretrained_regressor("efficientnet_lite0", str(path))
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in loaded.state_dict().items())
    assert loaded.pretrained == str(path)
    obj = torch.load(path, weights_only=True)
    first = next(iter(obj["model"]))
    obj["model"][first] = obj["model"][first] + 1  # changed bytes, digest kept
    torch.save(obj, path)
    with pytest.raises(ConfigError, match="damaged"):
        build_pretrained_regressor("efficientnet_lite0", str(path))
    with pytest.raises(ConfigError, match="Checkpoint.read"):
        PoseRegressor("efficientnet_lite0", pretrained=str(path))

