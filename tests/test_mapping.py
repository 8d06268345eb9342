"""photoloc.mapping: the Mapper on a small synthetic room whose trajectory returns to its start (exact ground
truth): ATE after SE(3) alignment, a loop found and accepted, the first pose at the identity, a black burst
relocalized, `photoloc map build --poses estimate` writing a map that MapLocalizer opens with trajectory.txt and
the report (and a segment that never joins as a map of its own; rebuilt in place), and bad input (no depth, zero
depth, a size change, bad settings)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from photoloc.cli import main
from photoloc.data.cache import FrameStore
from photoloc.data.frames import FrameSettings
from photoloc.data.synth import SynthConfig, SyntheticScene
from photoloc.data.synth.motion import loop_poses
from photoloc.data.tum import read_trajectory
from photoloc.errors import ConfigError, DataError
from photoloc.evaluate import trajectory_metrics
from photoloc.maploc import MapLocalizer
from photoloc.mapping import Mapper, MapperConfig
from photoloc.poses import pose_error

pytestmark = pytest.mark.slow  # a rendered room, mapped once through the CLI and 32 frames once more

W, H, N = 320, 240, 48


def _write_sequence(folder: Path, scene: SyntheticScene, poses: np.ndarray, rng, inverted: bool = False) -> None:
    """FOLDER/frame-NNNNNN.{color,depth,pose} of `scene` seen from `poses` (Kinect-like depth; inverted: 255 - the
    colours)."""
    folder.mkdir(parents=True)
    for i, pose in enumerate(poses):
        hits, rgb = scene._trace(pose)
        rgb = 255 - rgb if inverted else rgb
        depth = scene.config.kinect.apply(hits.depth, scene.layout.scene.incidence_cos(hits), rng)
        stem = folder / f"frame-{i:06d}"
        cv2.imwrite(f"{stem}.color.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(f"{stem}.depth.png", np.round(depth * 1000).astype(np.uint16))
        np.savetxt(f"{stem}.pose.txt", pose)


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> tuple[Path, np.ndarray]:
    """ROOT/loop in the 7-Scenes layout: N frames (Kinect-like depth) of a loop, seq-01 the training split."""
    from photoloc.data.camera import save_calibration

    scene = SyntheticScene(SynthConfig(width=W, height=H, kinect_depth=True), seed=0)
    root = tmp_path_factory.mktemp("mapping") / "data"
    folder = root / "loop"
    poses = loop_poses(scene.trajectories()[0][0], N)
    _write_sequence(folder / "seq-01", scene, poses, np.random.default_rng(0))
    (folder / "TrainSplit.txt").write_text("sequence1\n")
    (folder / "TestSplit.txt").write_text("sequence1\n")
    save_calibration(scene.calibration, folder)
    return root, poses


@pytest.fixture(scope="module")
def store(room, tmp_path_factory) -> FrameStore:
    return FrameStore.open(room[0], "loop", "train", FrameSettings(W, H), cache_dir=tmp_path_factory.mktemp("c"),
                           progress=False)


def frames_of(store: FrameStore) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    return [(f.image, f.depth, f.K) for f in (store.frame(i) for i in range(len(store)))]


def ate(poses: np.ndarray, gt: np.ndarray) -> float:
    t = np.arange(len(gt), dtype=np.float64)
    return trajectory_metrics(t, poses, t, gt, align=True)["ape_translation_m"]["rmse"]


@pytest.fixture(scope="module")
def mapped(room, tmp_path_factory) -> Path:
    """`photoloc map build --poses estimate` of the room -> the map folder."""
    root, _ = room
    out = tmp_path_factory.mktemp("maps") / "loop.map"
    cache = tmp_path_factory.mktemp("cache")
    old = os.environ.get("PHOTOLOC_CACHE")
    os.environ["PHOTOLOC_CACHE"] = str(cache)
    try:
        assert main(["map", "build", "--data", str(root), "--scene", "loop", "--poses", "estimate",
                     "--out", str(out)]) == 0
    finally:
        if old is None:
            del os.environ["PHOTOLOC_CACHE"]
        else:
            os.environ["PHOTOLOC_CACHE"] = old
    return out


def test_maps_a_loop_with_its_closure(mapped, room):
    _, gt = room
    r = json.loads((mapped / "mapping.json").read_text())
    assert r["frames"] == N and r["tracked_in_main"] == N and r["lost"] == 0 and not r["unjoined_segments"]
    assert r["loops"]["accepted"] >= 1 and r["edges"].get("loop", 0) >= 1, r["loops"]
    assert 4 <= r["keyframes"] < N
    times, poses = read_trajectory(mapped / "trajectory.txt")
    assert len(times) == N
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-6)  # the first camera at the origin
    err = ate(poses, gt)
    assert err < 0.01, err  # the loop is ~1.6 m long in a room ~3-4 m across
    ba = r["residuals"]["bundle_adjustment"]
    assert ba["points"] > 100 and ba["reprojection_rms_px_after"] <= ba["reprojection_rms_px_before"]
    assert r["residuals"]["tracking_pnp_px_median"] < 1.0
    assert set(r["seconds"]) >= {"front_end", "pose_graph", "bundle_adjustment", "total"}
    assert r["rolling_shutter"]["readout_s"] <= 0.005, r["rolling_shutter"]  # rendered with a global shutter
    assert (mapped / "mapping.md").read_text().startswith("# Mapping report")
    assert not r["intrinsics"]["suspect"], r["intrinsics"]  # the room's exact K (its few keyframes: not checked)
    assert "- intrinsics: the given fx fy cx cy" in (mapped / "mapping.md").read_text()
    assert (mapped / "trajectory.png").stat().st_size > 1000


def test_the_map_localizes(mapped, store):
    _, poses = read_trajectory(mapped / "trajectory.txt")
    loc = MapLocalizer(mapped)
    assert len(loc.map) == N
    report = json.loads((mapped / "mapping.json").read_text())
    assert loc.map.readout_s == report["rolling_shutter"]["readout_s"]  # the tracker unrolls with the estimate
    frame = store.frame(30)
    res = loc.localize(frame.image, frame.K)
    assert res.stage.startswith("pnp") and np.linalg.norm(res.pose[:3, 3] - poses[30][:3, 3]) < 0.02, res


def test_keyframes_keep_their_colour_image_only_for_the_photometric_edges(store, room):
    """By default a keyframe drops its RGB image once its global descriptor is computed (~0.9 MB each at 640x480:
    nothing reads it again); with photometric=True the edges' L_P + L_S need it, keep it, and refine every
    keyframe edge of the chain (their costs reported), the trajectory still right."""
    frames = frames_of(store)[:16]
    mapper = Mapper(MapperConfig(bundle_adjustment=False))
    plain = mapper.run(frames)
    assert len(mapper.keyframes) >= 2 and all(k.image is None for k in mapper.keyframes.values())
    mapper = Mapper(MapperConfig(bundle_adjustment=False, photometric=True))
    refined = mapper.run(frames)
    assert all(k.image is not None and k.image.shape == frames[0][0].shape for k in mapper.keyframes.values())
    report = refined.report["photometric"]
    assert report["edges"] == len(mapper.keyframes) - 1
    assert report["cost_after_mean"] <= report["cost_before_mean"]
    assert plain.tracked.all() and refined.tracked.all()
    assert ate(refined.poses, room[1][:16]) < 0.015


def test_a_black_burst_is_relocalized(store, room):
    frames = frames_of(store)[:32]
    for i in range(12, 15):
        frames[i] = (np.zeros_like(frames[i][0]), frames[i][1], frames[i][2])
    result = Mapper(MapperConfig(bundle_adjustment=False)).run(frames)
    lost = np.flatnonzero(~result.tracked)
    assert set(lost) == {12, 13, 14}, lost  # no pose guessed for a black frame
    assert result.report["relocalizations"] >= 1 and not result.report["unjoined_segments"]
    np.testing.assert_allclose(result.poses[0], np.eye(4), atol=1e-9)
    ok = result.tracked
    assert ate(result.poses[ok], room[1][:32][ok]) < 0.015


def test_frames_out_of_order_or_duplicated_are_relocalized_not_guessed(store, room):
    """A block of frames played backwards after a jump ahead, and repeated frames: every frame keeps a pose from
    tracking or relocalization against the keyframes so far, in one segment, as accurate as in order."""
    frames = frames_of(store)[:32]
    order = list(range(12)) + list(range(24, 16, -1)) + [16, 16, 16] + list(range(12, 16)) + list(range(24, 32))
    result = Mapper(MapperConfig(bundle_adjustment=False)).run([frames[i] for i in order])
    assert result.tracked.all() and not result.report["unjoined_segments"], result.report["segments"]
    gt = room[1][:32][order]
    assert ate(result.poses, gt) < 0.015
    dup = [k for k, i in enumerate(order) if i == 16]
    t, r = pose_error(result.poses[dup[0]], result.poses[dup[-1]])
    assert t < 0.005 and r < 0.5  # the same frame, the same pose


def test_a_fast_camera_over_repeated_texture_is_not_locked_onto_the_next_brick():
    """A synthetic loop in 30 frames (~8 cm / 6 deg a frame, brick walls): KLT started at the last positions locks
    onto the next period of the texture everywhere at once, and its PnP accepts a pose 21 cm off (the map ended at
    7 cm ATE); retried from the constant-velocity prediction where it strays from it, the frames stay right."""
    from benchmarks.common import mapping_synthetic

    data = mapping_synthetic(30, (640, 480), seed=1)
    result = Mapper().run(data["frames"], times=data["times"])
    assert result.tracked.all() and result.report["flow_retried"] >= 1
    t = data["times"]
    assert trajectory_metrics(t, result.poses, t, data["gt"], align=True)["ape_translation_m"]["rmse"] < 0.005


def test_an_edge_that_contradicts_the_chain_is_dropped(store, room, monkeypatch):
    """A wrong PnP between keyframes (here: every local edge moved 0.5 m, as repeated texture can do) must not pull
    the graph: such edges disagree with the front end's chain and are dropped, the trajectory stays right; with
    the check made blind (a bound of 10 m) the same edges wreck it."""
    import photoloc.mapping.mapper as mapper_module

    frames = frames_of(store)[:32]
    real, inside = mapper_module.relative_pose, {"local": False}

    def wrong(*args, **kwargs):
        rel = real(*args, **kwargs)
        if inside["local"] and rel.T is not None:
            T = rel.T.copy()
            T[0, 3] += 0.5
            rel = rel._replace(T=T)
        return rel

    original = Mapper._local_edges

    def local_edges(self, new, parent):
        inside["local"] = True
        try:
            return original(self, new, parent)
        finally:
            inside["local"] = False

    monkeypatch.setattr(mapper_module, "relative_pose", wrong)
    monkeypatch.setattr(Mapper, "_local_edges", local_edges)
    checked = Mapper(MapperConfig(bundle_adjustment=False)).run(frames)
    blind = Mapper(MapperConfig(bundle_adjustment=False, edge_max_jump_m=10.0, edge_max_jump_deg=90.0)).run(frames)
    gt = room[1][:32]
    assert checked.report["edges_rejected_jump"] > 0 and "local" not in checked.report["edges"]
    assert ate(checked.poses, gt) < 0.015, ate(checked.poses, gt)
    assert blind.report["edges_rejected_jump"] == 0 and ate(blind.poses, gt) > 0.05, ate(blind.poses, gt)


def test_a_loop_the_pose_graph_outvotes_is_kept_out_of_the_bundle_adjustment(store, room, monkeypatch):
    """A wrong loop closure inside the drift bound (here: the first accepted loop moved 0.4 m with its matches, as
    two look-alike places give; a synthetic room's 450 frames had three such, 0.85 m off): the robust pose graph
    outvotes it, then it is dropped before the bundle adjustment and the graph optimised again (3.6 mm when
    written); with the drop turned off the same loop's pixels drag the bundle adjustment (139 mm; the 450-frame
    room: 6 mm after the pose graph -> 41 cm)."""
    import photoloc.mapping.mapper as mapper_module

    real, inside, moved = mapper_module.relative_pose, {"loops": False}, []

    def wrong(*args, **kwargs):
        rel = real(*args, **kwargs)
        if inside["loops"] and rel.T is not None and not moved:
            T = rel.T.copy()
            T[0, 3] += 0.4  # and b's pixels where that pose sees a's points: a consistent, wrong match
            K, w2c = args[3], np.linalg.inv(T)
            cam = rel.xyz.astype(np.float64) @ w2c[:3, :3].T + w2c[:3, 3]
            uv = (cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]).astype(rel.uv.dtype)
            moved.append(1)
            rel = rel._replace(T=T, uv=uv)
        return rel

    original = Mapper._loops

    def loops(self, new):
        inside["loops"] = True
        try:
            return original(self, new)
        finally:
            inside["loops"] = False

    monkeypatch.setattr(mapper_module, "relative_pose", wrong)
    monkeypatch.setattr(Mapper, "_loops", loops)
    frames, gt = frames_of(store), room[1]
    checked = Mapper(MapperConfig(readout_s=0.0)).run(frames)
    assert moved and checked.report["edges_rejected_by_pose_graph"].get("loop", 0) >= 1, checked.report
    moved.clear()
    monkeypatch.setattr(Mapper, "_drop_contradicted", lambda self, poses: 0)
    blind = Mapper(MapperConfig(readout_s=0.0)).run(frames)
    assert moved and blind.report["edges_rejected_by_pose_graph"] == {}
    assert ate(checked.poses, gt) < 0.005 and ate(blind.poses, gt) > 3 * ate(checked.poses, gt), (
        ate(checked.poses, gt), ate(blind.poses, gt))


def test_bad_input(store):
    frames = frames_of(store)[:6]
    with pytest.raises(DataError, match="no depth"):
        Mapper().run([(rgb, None, K) for rgb, _, K in frames])
    with pytest.raises(DataError, match="could become a keyframe"):
        Mapper().run([(rgb, np.zeros_like(d), K) for rgb, d, K in frames])
    small = frames[:3] + [(frames[3][0][:120, :160], frames[3][1][:120, :160], frames[3][2])]
    with pytest.raises(DataError, match="differs from the first"):
        Mapper().run(small)
    with pytest.raises(DataError, match="does not match the image"):
        Mapper().run([(frames[0][0], frames[0][1][:10], frames[0][2])])
    with pytest.raises(ConfigError, match="min_inliers"):
        MapperConfig(min_inliers=2)
    with pytest.raises(ConfigError, match="depth_range"):
        MapperConfig(depth_range=(3.0, 1.0))
    with pytest.raises(ConfigError, match="readout_s"):
        MapperConfig(readout_s=-0.01)
    with pytest.raises(DataError, match="increasing timestamps"):
        Mapper().run(frames, times=np.zeros(len(frames)))


@pytest.fixture(scope="module")
def two_rooms(tmp_path_factory) -> tuple[Path, np.ndarray, np.ndarray]:
    """ROOT/tworooms: seq-01 24 frames of one room, seq-02 14 frames of another, its colours inverted (the
    synthetic rooms share their wall textures: look-alikes that geometry cannot refute; inverted, nothing matches),
    both in the training split -> (root, poses of seq-01, poses of seq-02)."""
    from photoloc.data.camera import save_calibration

    root = tmp_path_factory.mktemp("tworooms") / "data"
    folder = root / "tworooms"
    a = SyntheticScene(SynthConfig(width=W, height=H, kinect_depth=True), seed=0)
    b = SyntheticScene(SynthConfig(width=W, height=H, kinect_depth=True), seed=7)
    pa = loop_poses(a.trajectories()[0][0], N)[:24]
    pb = loop_poses(b.trajectories()[0][0], N)[:14]
    rng = np.random.default_rng(0)
    _write_sequence(folder / "seq-01", a, pa, rng)
    _write_sequence(folder / "seq-02", b, pb, rng, inverted=True)
    (folder / "TrainSplit.txt").write_text("sequence1\nsequence2\n")
    (folder / "TestSplit.txt").write_text("sequence1\n")
    save_calibration(a.calibration, folder)
    return root, pa, pb


def test_a_segment_that_never_joins_gets_its_own_map_and_a_mapped_map_is_rebuilt_in_place(two_rooms, tmp_path,
                                                                                           monkeypatch, capsys):
    """Two rooms in one recording: the second cannot be relocalized against the first nor joined by a loop, so it
    is a segment of its own: reported with its size, its trajectory in its own frame and its own map, which
    localizes its frames; the main map holds the first room only. The same command again replaces the mapped map
    (its trajectory, report and segment maps are photoloc's), so does a build from the recorded poses; a user's file
    in it is refused before any mapping."""
    root, pa, pb = two_rooms
    monkeypatch.setenv("PHOTOLOC_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "two.map"
    cmd = ["map", "build", "--data", str(root), "--scene", "tworooms", "--poses", "estimate", "--out", str(out)]
    assert main(cmd) == 0
    r = json.loads((out / "mapping.json").read_text())
    assert r["tracked_in_main"] == 24 and len(r["unjoined_segments"]) == 1, r["segments"]
    seg = r["unjoined_segments"][0]
    assert (seg["first_frame"], seg["last_frame"], seg["frames"]) == (24, 37, 14)
    assert seg["map"] == f"segment-{seg['segment']}"
    printed = capsys.readouterr().out
    assert "never joined the main one" in printed and f"its own map in segment-{seg['segment']}" in printed
    _, main_poses = read_trajectory(out / "trajectory.txt")
    assert len(main_poses) == 24 and ate(main_poses, pa) < 0.01
    _, seg_poses = read_trajectory(out / f"trajectory-segment-{seg['segment']}.txt")
    assert len(seg_poses) == 14 and ate(seg_poses, pb) < 0.01  # right in its own frame
    loc = MapLocalizer(out / seg["map"])
    assert len(loc.map) <= 14
    store = FrameStore.open(root, "tworooms", "train", FrameSettings(W, H), cache_dir=tmp_path / "c", progress=False)
    frame = store.frame(24 + 9)
    res = loc.localize(frame.image, frame.K)
    assert res.stage.startswith("pnp") and np.linalg.norm(res.pose[:3, 3] - seg_poses[9][:3, 3]) < 0.02, res
    assert MapLocalizer(out).localize(frame.image, frame.K).confidence < 0.5  # not a place of the main map

    assert main(cmd) == 0  # again: a mapped map is replaced, segment maps and all
    assert json.loads((out / "mapping.json").read_text())["unjoined_segments"][0]["map"] == seg["map"]
    assert main(cmd[:-4] + ["--out", str(out)]) == 0  # from the recorded poses: the mapped map is replaced too
    assert not (out / "trajectory.txt").exists() and not (out / seg["map"]).exists()
    assert len(MapLocalizer(out).map) > 24  # both rooms: the recorded poses put them side by side
    (out / "notes.txt").write_text("mine")
    capsys.readouterr()
    assert main(cmd) == 2
    err = capsys.readouterr()
    assert "notes.txt" in err.err and "refusing to replace it" in err.err and "mapping:" not in err.err + err.out
    assert (out / "notes.txt").read_text() == "mine"


def test_a_rolling_shutter_is_estimated_and_corrected():
    """A fast turn (up to ~100 deg/s) rendered row band by row band, the rows exposed over 30 ms (Kinect-like
    depth taken with them): the readout estimated from the bundle adjustment's residual is ~30 ms, and with it the
    trajectory is several times more accurate than mapped as a global shutter (44 -> 5 mm when written)."""
    import cv2 as _cv2

    scene = SyntheticScene(SynthConfig(width=W, height=H, kinect_depth=True), seed=0)
    start, readout, fps, n, bands = scene.trajectories()[0][0], 0.03, 30.0, 48, 16

    def pose(t: float) -> np.ndarray:
        yaw, pitch = np.radians(20) * np.sin(2 * np.pi * t / 1.6), np.radians(8) * np.sin(2 * np.pi * t / 1.1)
        T = np.eye(4)
        T[:3, :3] = _cv2.Rodrigues(np.array([0.0, yaw, 0.0]))[0] @ _cv2.Rodrigues(np.array([pitch, 0.0, 0.0]))[0]
        T[:3, 3] = [0.06 * np.sin(2 * np.pi * t / 1.6), 0.04 * np.sin(2 * np.pi * t / 1.1),
                    0.05 * (1 - np.cos(np.pi * t))]
        return start @ T

    rng = np.random.default_rng(0)
    frames, times = [], np.arange(n) / fps
    for t in times:
        rgb, depth = np.zeros((H, W, 3), np.uint8), np.zeros((H, W), np.float32)
        for b in range(bands):
            rows = slice(b * H // bands, (b + 1) * H // bands)
            hits, image = scene._trace(pose(t + readout * ((rows.start + rows.stop - 1) / 2 - (H - 1) / 2) / H))
            rgb[rows] = image[rows]
            depth[rows] = scene.config.kinect.apply(hits.depth, scene.layout.scene.incidence_cos(hits), rng)[rows]
        frames.append((rgb, depth, scene.K.copy()))
    gt = np.stack([pose(t) for t in times])
    errors = {}
    for setting in (0.0, None):
        result = Mapper(MapperConfig(readout_s=setting)).run(frames, times=times)
        assert result.tracked.all()
        errors[setting] = trajectory_metrics(times, result.poses, times, gt, align=True)["ape_translation_m"]["rmse"]
    shutter = result.report["rolling_shutter"]
    assert abs(shutter["readout_s"] - readout) < 0.005, shutter
    assert shutter["frames_resolved"] > n // 2
    assert errors[None] < 0.3 * errors[0.0] and errors[None] < 0.01, errors


def test_wrong_intrinsics_show_as_residuals(store):
    frames = frames_of(store)[:16]
    right = Mapper(MapperConfig(loops=False)).run(frames).report["residuals"]
    wrong_K = frames[0][2] @ np.diag([1.15, 1.15, 1.0])  # focal length 15 % too long
    wrong = Mapper(MapperConfig(loops=False)).run([(rgb, d, wrong_K) for rgb, d, _ in frames]).report["residuals"]
    summary = [(r["edge_depth_relative_median"], r["tracking_pnp_px_median"],
                r["bundle_adjustment"]["reprojection_rms_px_after"]) for r in (right, wrong)]
    # measured: depth disagreement 0.0024 -> 0.0039, tracking 0.18 -> 0.25 px: visible, not large (PnP absorbs much)
    assert wrong["edge_depth_relative_median"] > 1.4 * right["edge_depth_relative_median"], summary
    assert wrong["tracking_pnp_px_median"] > 1.2 * right["tracking_pnp_px_median"], summary


def test_the_intrinsics_check_flags_a_principal_point_off_and_points_back(store, monkeypatch):
    import photoloc.mapping.intrinsics as check

    frames = frames_of(store)[:32]
    K = frames[0][2]
    short = Mapper(MapperConfig(loops=False)).run(frames).report["intrinsics"]
    assert not short["checked"] and not short["suspect"] and short["keyframes"] < check.MIN_KEYFRAMES, short
    # this short loop's few keyframes: the bar is for clips whose noise could pass for a better K (8 px is far above it)
    monkeypatch.setattr(check, "MIN_KEYFRAMES", 4)
    right = Mapper(MapperConfig(loops=False)).run(frames).report["intrinsics"]
    off = K.copy()
    off[1, 2] += 8.0  # 8 px at 320x240 (the TUM sample's ROS default is ~16 px off at 640x480)
    wrong = Mapper(MapperConfig(loops=False)).run([(rgb, d, off) for rgb, d, _ in frames]).report["intrinsics"]
    summary = {k: (v["best"], v["rms_given"], v["rms_best"], v["suspect"]) for k, v in (("right", right),
                                                                                          ("wrong", wrong))}
    assert not right["suspect"] and abs(right["best"][3] - K[1, 2]) < 1.5, summary
    assert wrong["suspect"] and wrong["given"][3] == off[1, 2], summary
    # measured: right 0.175 -> 0.174 px at cy 120.3 (truth 119.5), not suspect; wrong 0.196 -> 0.181 px at 119.4
    assert abs(wrong["best"][3] - K[1, 2]) < 0.5 * 8.0, summary  # at least half way back to the truth
    assert Mapper(MapperConfig(loops=False, check_intrinsics=False)).run(frames[:8]).report["intrinsics"] is None


def test_cli_map_build_says_when_the_intrinsics_look_off(room, tmp_path, monkeypatch, capsys):
    """`map build --poses estimate` of the loop with its camera.json's principal point 8 px off: the command line
    and mapping.md name the intrinsics that fit better and the setting to try; nothing else changes."""
    import dataclasses
    import shutil

    import photoloc.mapping.intrinsics as check
    from photoloc.data.camera import load_calibration, save_calibration

    root = tmp_path / "data"
    shutil.copytree(room[0], root)
    cal = load_calibration(root / "loop")
    off = dataclasses.replace(cal.color, cy=cal.color.cy + 8.0)
    save_calibration(dataclasses.replace(cal, color=off, depth=off if cal.depth_registered else cal.depth),
                     root / "loop")
    monkeypatch.setattr(check, "MIN_KEYFRAMES", 4)  # the loop's few keyframes (the bar is for noise; 8 px is not)
    monkeypatch.setenv("PHOTOLOC_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "off.map"
    assert main(["map", "build", "--data", str(root), "--scene", "loop", "--poses", "estimate", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "intrinsics: the bundle adjustment fits fx fy cx cy" in printed and "may be off" in printed, printed
    r = json.loads((out / "mapping.json").read_text())
    assert r["intrinsics"]["suspect"] and r["intrinsics"]["given"][3] == cal.color.cy + 8.0, r["intrinsics"]
    assert abs(r["intrinsics"]["best"][3] - cal.color.cy) < 4.0, r["intrinsics"]  # at least half way back
    assert "may be off" in (out / "mapping.md").read_text()


def test_cli_tum_recording_without_poses(tum_sample, tmp_path, monkeypatch):
    """The first 20 frames of the real fr1/rpy sample as a TUM folder with no groundtruth.txt: mapped from nothing
    but colour, depth and the calibration; compared with the mocap poses only here."""
    monkeypatch.setenv("PHOTOLOC_CACHE", str(tmp_path / "cache"))
    rec = tmp_path / "rpy"
    rec.mkdir()
    for name in ("rgb", "depth"):
        (rec / name).symlink_to(tum_sample / name)
        lines = (tum_sample / f"{name}.txt").read_text().splitlines()
        data = [ln for ln in lines if ln.strip() and not ln.startswith("#")]
        (rec / f"{name}.txt").write_text("\n".join(data[:20]) + "\n")
    out = tmp_path / "rpy.map"
    assert main(["map", "build", "--data", str(rec), "--dataset", "tum", "--poses", "estimate", "--out", str(out)]) == 0
    times, poses = read_trajectory(out / "trajectory.txt")
    assert len(times) == 20
    ref_t, ref_poses = read_trajectory(tum_sample / "groundtruth.txt")
    m = trajectory_metrics(times, poses, ref_t, ref_poses, align=True)
    assert m["pairs"] == 20 and m["ape_translation_m"]["rmse"] < 0.05, m["ape_translation_m"]
    assert len(MapLocalizer(out).map) == 20


def test_keyframe_corners_ignore_an_undistorted_images_black_border(store):
    """An undistorted image has a black border (no depth there); the corners' quality bar is relative to the
    strongest corner, and the border's edge was the strongest: most real corners fell below it (TUM fr1 undistorted,
    a blurred frame: 94 of 500). Corners are found 3 px or more inside the valid depth, as many as without it."""
    from photoloc.maploc.features import FeatureConfig
    from photoloc.mapping.frontend import make_keyframe

    f = store.frame(3)
    soft = (120 + (f.image.astype(np.float32) - 120) * 0.15).astype(np.uint8)  # a blurred, low-contrast view
    image, depth = soft.copy(), f.depth.copy()
    image[:, :10], image[-10:], depth[:, :10], depth[-10:] = 0, 0, 0.0, 0.0
    cfg = FeatureConfig(max_keypoints=500)
    kf = make_keyframe(0, 3, 0, image, depth, f.K, cfg, 300, 21, 3)
    reference = make_keyframe(0, 3, 0, soft, f.depth, f.K, cfg, 300, 21, 3)  # the same view without the border
    inside = reference.corners[(reference.corners[:, 0] >= 13) & (reference.corners[:, 1] <= H - 14)]
    plain = cv2.goodFeaturesToTrack(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), maxCorners=300, qualityLevel=0.005,
                                    minDistance=8, blockSize=5)
    assert len(plain) < 0.5 * len(inside), "the border does not dominate the corners: the case is not built"
    assert len(kf.corners) >= 0.8 * len(inside)
    assert kf.corners[:, 0].min() >= 13 and kf.corners[:, 1].max() <= H - 14


def test_cli_map_build_estimates_the_readout_for_recorded_poses(tum_sample, tmp_path, monkeypatch, capsys):
    """`map build --readout estimate` with the recording's own (motion-capture) poses: the frames are mapped once for
    their camera's readout (a Kinect v1 rolling shutter: 22 ms on the whole 4 s sample), which the map keeps for the
    tracker; its keyframes keep the recorded poses."""
    monkeypatch.setenv("PHOTOLOC_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "rpy.map"
    assert main(["map", "build", "--data", str(tum_sample), "--dataset", "tum", "--split", "all", "--readout",
                 "estimate", "--out", str(out)]) == 0
    assert "rolling shutter: readout" in capsys.readouterr().out
    the_map = MapLocalizer(out).map
    assert 0.015 <= the_map.readout_s <= 0.035, the_map.readout_s
    _, ref_poses = read_trajectory(tum_sample / "groundtruth.txt")
    first = the_map.poses()[0]
    assert min(float(pose_error(first, p)[0]) for p in ref_poses) < 0.01  # a recorded pose, not an estimated one


def test_a_plain_wall_is_tracked_by_the_direct_step_in_one_segment():
    """24 frames of a synthetic room turning past a nearly bare wall (20-40 SIFT keypoints a view, grey std ~9):
    KLT + PnP fails there and so does SIFT relocalization, so without the direct step the stretch is lost and
    the recording falls apart into segments; with it (L_P + L_S against the last keyframe through its depth,
    checked by the frame's own depth and the grey levels' correlation) every frame keeps a pose in one segment.
    Two black frames in the stretch are not given one (their grey levels do not correlate)."""
    scene = SyntheticScene(SynthConfig(width=640, height=480, kinect_depth=True), seed=4)
    gt = loop_poses(scene.trajectories()[0][0], 120, radius=0.4, yaw_deg=30.0)[26:50]
    rng = np.random.default_rng(0)
    frames = []
    for pose in gt:
        hits, rgb = scene._trace(pose)
        frames.append((rgb, scene.config.kinect.apply(hits.depth, scene.layout.scene.incidence_cos(hits), rng)
                       .astype(np.float32), scene.K.copy()))
    cfg = MapperConfig(bundle_adjustment=False)
    without = Mapper(MapperConfig(bundle_adjustment=False, direct=False)).run(frames)
    assert without.report["unjoined_segments"] and (~without.tracked).sum() >= 5  # the stretch is hard
    result = Mapper().run(frames)  # with the bundle adjustment: a direct keyframe's edge has no points, a pose factor
    assert result.tracked.all() and not result.report["unjoined_segments"], result.report["segments"]
    assert result.report["frames_by_method"].get("direct", 0) >= 3 and result.report["direct"]["frames"] >= 3
    assert result.report["edges"].get("direct", 0) >= 1 and result.report["residuals"]["bundle_adjustment"]
    assert ate(result.poses, gt) < 0.003
    black = list(frames)
    for i in (14, 15):
        black[i] = (np.zeros_like(frames[i][0]), frames[i][1], frames[i][2])
    result = Mapper(cfg).run(black)
    assert not result.tracked[[14, 15]].any()
    ok = result.tracked
    assert ok.sum() >= 20 and not result.report["unjoined_segments"], result.report["segments"]
    assert ate(result.poses[ok], gt[ok]) < 0.003


def test_the_direct_steps_alignment_and_agreement(store, room):
    """frontend.align (L_P + L_S through the keyframe's depth) recovers a frame's pose from a start 2 cm / 1 deg off;
    frontend.agreement scores the true pose near-perfect, a pose 5 cm off worse in depth, a black frame without
    grey-level correlation and an inverted one anti-correlated."""
    from photoloc.mapping.frontend import agreement, align, make_keyframe

    frames, gt = frames_of(store), room[1]
    (rgb0, depth0, K), (rgb2, depth2, _) = frames[0], frames[2]
    key = make_keyframe(0, 0, 0, rgb0, depth0, K, MapperConfig().features, 200, 21, 3)
    true = np.linalg.inv(gt[0]) @ gt[2]
    off = true.copy()
    off[:3, 3] += [0.02, 0.0, 0.0]
    off[:3, :3] = cv2.Rodrigues(np.array([0.0, np.radians(1.0), 0.0]))[0] @ off[:3, :3]
    res = align(key, rgb2, off)
    t, r = pose_error(res.c2w, true)
    assert t < 0.005 and r < 0.3 and res.cost < res.cost_init
    grey2 = cv2.cvtColor(rgb2, cv2.COLOR_RGB2GRAY)
    good = agreement(key, grey2, depth2, K, true)
    assert good.overlap > 0.8 and good.depth_error < 0.01 and good.ncc > 0.9
    shifted = true.copy()
    shifted[:3, 3] += [0.0, 0.0, 0.05]
    assert agreement(key, grey2, depth2, K, shifted).depth_error > 3 * good.depth_error
    assert abs(agreement(key, np.zeros_like(grey2), depth2, K, true).ncc) < 1e-6
    assert agreement(key, 255 - grey2, depth2, K, true).ncc < -0.9


def test_the_bundle_adjustment_carries_a_keyframe_joined_by_an_edge_without_points():
    """Keyframe 1 starts 2 cm off and its points (seen by keyframe 0, depth in both) pull it back; keyframe 2, joined
    to it only by a direct edge (no correspondences: the Mapper's direct step), follows it as a pose factor
    (`between`); left out, keyframe 2 stays where it started."""
    from photoloc.mapping.frontend import Edge, Keyframe
    from photoloc.mapping.graph import bundle_adjust

    rng = np.random.default_rng(0)
    K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    truth = [np.eye(4), np.eye(4), np.eye(4)]
    truth[1][:3, 3], truth[2][:3, 3] = [0.1, 0.0, 0.0], [0.2, 0.0, 0.02]
    xyz0 = np.c_[rng.uniform(-1, 1, 200), rng.uniform(-0.7, 0.7, 200), rng.uniform(2, 3, 200)]

    def seen(c2w):
        cam = (xyz0 - c2w[:3, 3]) @ c2w[:3, :3]
        return cam[:, :2] / cam[:, 2:] * 525.0 + K[:2, 2], cam[:, 2]

    def keyframe(k, c2w):
        uv, z = seen(c2w)
        depth = np.zeros((480, 640), np.float32)
        depth[np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)] = z
        return Keyframe(k, k, 0, None, np.zeros((480, 640), np.uint8), depth, K, *(np.zeros((0, 2)),) * 2,
                        np.zeros((0, 3)), np.zeros((0, 2)), np.zeros((0, 3)))

    keyframes = {k: keyframe(k, truth[k]) for k in range(3)}
    uv0, _ = seen(truth[0])
    uv1, _ = seen(truth[1])
    empty = np.zeros((0, 2))
    edges = [Edge(0, 1, truth[1], "track", 200, 1.0, uv0, xyz0, uv1),
             Edge(1, 2, np.linalg.inv(truth[1]) @ truth[2], "direct", 0, 0.0, empty, np.zeros((0, 3)), empty)]
    start = {k: T.copy() for k, T in enumerate(truth)}
    for k in (1, 2):
        start[k][:3, 3] += [0.0, 0.02, 0.0]
    carried, _ = bundle_adjust(start, keyframes, edges, [0], max_points_per_edge=200, between=(0.01, 0.01))
    left, _ = bundle_adjust(start, keyframes, edges, [0], max_points_per_edge=200)
    assert pose_error(carried[1], truth[1])[0] < 0.002 and pose_error(left[1], truth[1])[0] < 0.002
    assert pose_error(carried[2], truth[2])[0] < 0.002
    assert pose_error(left[2], truth[2])[0] > 0.015
