"""photoloc.maploc.calibration (issue 29): a query's intrinsics checked against the map, the localizer's and
the tracker's answers with a wrong calibration, and `photoloc calibrate` recovering a known camera."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from photoloc.cli import main
from photoloc.data.cache import FrameStore
from photoloc.data.frames import FrameSettings
from photoloc.data.synth import SynthConfig, write_scene
from photoloc.errors import ConfigError, DataError
from photoloc.maploc import LocalizerConfig, MapConfig, MapLocalizer, build_map
from photoloc.maploc.calibration import CalibrationConfig, calibrate, check_intrinsics, check_views
from photoloc.maploc.tracker import Tracker, TrackerConfig

K_TRUE = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
SIZE = (640, 480)


def view(rng: np.random.Generator, n: int = 150, noise_px: float = 0.7) -> tuple[np.ndarray, np.ndarray]:
    """n map points 1-4 m in front of a random camera seen through K_TRUE, pixels with Gaussian noise."""
    uv = rng.uniform([0, 0], SIZE, (n, 2))
    z = rng.uniform(1.0, 4.0, n)
    cam = np.c_[(uv[:, 0] - K_TRUE[0, 2]) / K_TRUE[0, 0] * z, (uv[:, 1] - K_TRUE[1, 2]) / K_TRUE[1, 1] * z, z]
    R, t = cv2.Rodrigues(rng.normal(0, 0.4, 3))[0], rng.normal(0, 1.0, 3)
    world = (cam - t) @ R  # world = R^T (cam - t)
    return (uv + rng.normal(0, noise_px, uv.shape)).astype(np.float32), world.astype(np.float32)


def given(focal: float = 1.0, pp: float = 0.0) -> np.ndarray:
    K = K_TRUE.copy()
    K[:2, :2] *= focal
    K[:2, 2] += pp
    return K


def test_a_wrong_focal_or_principal_point_is_flagged_the_right_one_is_not():
    rng = np.random.default_rng(0)
    for _ in range(20):
        p2, p3 = view(rng)
        right = check_intrinsics(p2, p3, K_TRUE, SIZE)
        assert right.verdict == "ok" and right.reason == "", right
        assert abs(right.ratio - 1) < 0.02 and right.residual_estimated <= right.residual_given + 1e-6
    for focal, pp, what in ((0.9, 0, "focal"), (1.1, 0, "focal"), (0.75, 0, "focal"), (1.0, 100, "principal point")):
        p2, p3 = view(rng)
        check = check_intrinsics(p2, p3, given(focal, pp), SIZE)
        assert check.disagrees and what in check.reason and check.reason.startswith("intrinsics disagree with the map")
        assert check.residual_estimated < check.residual_given
        if what == "focal":
            assert abs(check.fy - 525.0) < 10 and f"{525 * focal:.0f} given" in check.reason
        else:
            assert abs(check.cx - 319.5) < 10 and abs(check.cy - 239.5) < 10


def test_too_few_points_or_degenerate_ones_are_unknown_not_flagged():
    rng = np.random.default_rng(1)
    p2, p3 = view(rng, n=12)
    few = check_intrinsics(p2, p3, given(0.8), SIZE)
    assert few.verdict == "unknown" and "too few" in few.reason
    json.dumps(few.to_dict(), allow_nan=False)  # no NaN in the JSON answer
    flat = np.zeros((40, 3), np.float32)  # every point the same: nothing to estimate
    assert check_intrinsics(np.full((40, 2), 100, np.float32), flat, K_TRUE, SIZE).verdict == "unknown"
    with pytest.raises(DataError, match="pixels for"):
        check_intrinsics(p2[:5], p3, K_TRUE, SIZE)
    with pytest.raises(ConfigError, match="f_max"):
        CalibrationConfig(f_max=0)
    with pytest.raises(ConfigError, match="check_intrinsics"):
        LocalizerConfig(check_intrinsics="yes")
    with pytest.raises(ConfigError, match="intrinsics_confidence"):
        LocalizerConfig(intrinsics_confidence=0.95)


def pnp_pose(p2: np.ndarray, p3: np.ndarray, K: np.ndarray) -> np.ndarray:
    _, rvec, tvec = cv2.solvePnP(p3, p2, K, None, flags=cv2.SOLVEPNP_SQPNP)
    R, c2w = cv2.Rodrigues(rvec)[0], np.eye(4)
    c2w[:3, :3], c2w[:3, 3] = R.T, -R.T @ tvec.ravel()
    return c2w


def test_calibrate_pools_views_and_recovers_a_known_camera():
    rng = np.random.default_rng(2)
    start = given(0.8, 60)
    views = [(p2, p3, pnp_pose(p2, p3, start)) for p2, p3 in (view(rng, n=80, noise_px=1.0) for _ in range(4))]
    K, sd, rms, used = calibrate(views, start, SIZE)
    assert used == 4 and rms < 2.0
    assert abs(K[0, 0] - 525) < 5 and abs(K[1, 1] - 525) < 5 and abs(K[0, 2] - 319.5) < 5 and abs(K[1, 2] - 239.5) < 5
    assert np.all(sd[1:] < 3)
    with pytest.raises(DataError, match="no frame has"):
        calibrate([(*view(rng, n=10), np.eye(4))], K_TRUE, SIZE)
    pooled = check_views(views, start, SIZE)  # the pooled check: the start is far off
    assert pooled.disagrees and "focal" in pooled.reason and "principal point" in pooled.reason


# --- against a map: a synthetic room, every second frame a keyframe, the others the queries ---------------
W, H = 320, 240
slow = pytest.mark.slow  # a synthetic scene and its map (~20 s here, minutes under load)


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> tuple[MapLocalizer, FrameStore, Path]:
    root = tmp_path_factory.mktemp("calib") / "data"
    write_scene(root, "room", SynthConfig(width=W, height=H, sequences=2, frames=16, test_sequences=(2,)), seed=0)
    frames = FrameStore.open(root, "room", "train", FrameSettings(W, H), cache_dir=tmp_path_factory.mktemp("cache"),
                             progress=False)
    the_map = build_map(frames, tmp_path_factory.mktemp("map") / "room.map", MapConfig(every=2), progress=False)
    return MapLocalizer(the_map), frames, root


def scaled(K: np.ndarray, focal: float = 1.0, pp: float = 0.0) -> np.ndarray:
    out = np.array(K, np.float64)
    out[:2, :2] *= focal
    out[:2, 2] += pp
    return out


@slow
def test_the_localizer_marks_an_answer_unsure_when_the_intrinsics_disagree(room):
    localizer, frames, _ = room
    cfg = localizer.cfg
    for i in (1, 7, 13):
        frame = frames.frame(i)
        right = localizer.localize(frame.image, frame.K)
        assert right.stage == "pnp" and not right.unsure and right.intrinsics.verdict == "ok", right.note
        assert "intrinsics" not in right.note and right.to_dict()["intrinsics"]["verdict"] == "ok"
        for focal, pp in ((0.9, 0.0), (1.1, 0.0), (1.0, 50.0)):  # 50 px at 320 px = 100 px at 640
            wrong = localizer.localize(frame.image, scaled(frame.K, focal, pp))
            assert wrong.stage == "pnp" and wrong.unsure and wrong.confidence <= cfg.intrinsics_confidence
            assert wrong.note.startswith("intrinsics disagree with the map"), (focal, pp, wrong.note)
    off = MapLocalizer(localizer.map, None, LocalizerConfig(check_intrinsics=False))
    frame = frames.frame(9)
    unchecked = off.localize(frame.image, scaled(frame.K, 0.9))
    assert unchecked.intrinsics is None and "not the map's camera" in unchecked.note  # no check; still not ours
    trusted = MapLocalizer(localizer.map, None, LocalizerConfig(check_intrinsics=False, trust_intrinsics=True))
    assert trusted.localize(frame.image, scaled(frame.K, 0.9)).note == ""  # the two switches


@slow
def test_another_cameras_intrinsics_are_unsure_until_trusted(room):
    localizer, frames, _ = room
    frame = frames.frame(7)
    gt = frames.poses()[7]
    near = localizer.localize(frame.image, scaled(frame.K, 1.004))  # within FOREIGN_K_TOLERANCE: the map's camera
    assert near.stage == "pnp" and not near.unsure and localizer.prepare_query(frame.image, scaled(frame.K, 1.004)
                                                                               ).foreign == ""
    big = np.ascontiguousarray(np.repeat(np.repeat(frame.image, 2, axis=0), 2, axis=1))  # 2x: the map's K, scaled
    K2 = frame.K.copy()
    K2[:2, :2] *= 2
    K2[:2, 2] = (K2[:2, 2] + 0.5) * 2 - 0.5
    assert localizer.prepare_query(big, K2).foreign == ""
    # a 3 % focal error: below what the check flags (rel_focal 5 %), yet not the map's camera -> unsure, and why
    off = localizer.localize(frame.image, scaled(frame.K, 1.03))
    assert off.stage == "pnp" and off.unsure and off.confidence <= localizer.cfg.intrinsics_confidence
    assert "not the map's camera" in off.note and "--trust-intrinsics" in off.note, off.note
    # another camera, rightly calibrated (a crop: the principal point moves): unsure by default, sure when trusted
    crop = np.ascontiguousarray(frame.image[20:, 30:])
    Kc = frame.K.copy()
    Kc[0, 2] -= 30
    Kc[1, 2] -= 20
    unsure = localizer.localize(crop, Kc)
    assert unsure.stage == "pnp" and unsure.unsure and "not the map's camera" in unsure.note
    trusting = MapLocalizer(localizer.map, None, LocalizerConfig(trust_intrinsics=True))
    sure = trusting.localize(crop, Kc)
    assert sure.stage == "pnp" and not sure.unsure and sure.note == "", sure.note
    assert np.linalg.norm(sure.pose[:3, 3] - gt[:3, 3]) < 0.05
    with pytest.raises(ConfigError, match="trust_intrinsics"):
        LocalizerConfig(trust_intrinsics="yes")


@slow
def test_an_anchor_computed_under_other_intrinsics_is_dropped(room):
    """The stream's intrinsics change while an anchor computed under the old ones is on its way: it is dropped when
    it arrives (its check speaks of the old K), so the first frame with the right K is not called wrong."""
    localizer, frames, _ = room
    tracker = Tracker(localizer, TrackerConfig(anchor_every=1))
    wrong = scaled(frames.frame(0).K, 0.9)
    for i in range(4):
        tracker.track(frames.frame(i).image, i / 30, wrong)
    assert tracker._anchor.busy and tracker._anchor.wait(60)  # an anchor under the wrong K, finished, not yet applied
    other = tracker.track(frames.frame(4).image, 4 / 30, frames.frame(4).K)
    assert other.state != "lost" and "intrinsics" not in other.note, other.note
    assert "dropped" in other.note, other.note
    tracker.close()


@slow
def test_the_tracker_says_so_once_and_stops_claiming_tracking(room):
    localizer, frames, _ = room
    tracker = Tracker(localizer)
    K = scaled(frames.frame(0).K, 0.9)
    results = [tracker.track(frames.frame(i).image, i / 30, K) for i in range(len(frames))]
    assert all(r.state == "lost" and r.confidence == 0.0 for r in results), [r.state for r in results]
    full = [r for r in results if "estimated" in r.note]
    assert len(full) == 1 and results[0] is full[0]  # said once (the first frame's relocalization found it)
    assert full[0].note.startswith("intrinsics disagree with the map: focal")
    assert all(r.note == "intrinsics disagree with the map (frame 0): not tracked" for r in results[1:])
    other = tracker.track(frames.frame(len(frames) - 1).image, 2.0, frames.frame(0).K)  # the right K: checked afresh
    assert other.state != "lost" and "intrinsics" not in other.note
    tracker.reset()  # the right camera: tracked as before
    right = [tracker.track(frames.frame(i).image, i / 30, frames.frame(i).K) for i in range(len(frames))]
    assert sum(r.state == "tracking" for r in right) >= len(frames) - 2 and not any("intrinsics" in r.note
                                                                                      for r in right)


def there_and_back(n: int, times: int) -> list[int]:
    """Frame indices 0..n-1, then back to 0, `times` legs: a longer stream from a short sequence."""
    leg, back = list(range(n)), list(range(n - 2, 0, -1))
    return (leg + back) * (times // 2) + (leg if times % 2 else [])


@pytest.fixture
def pools(monkeypatch) -> list[tuple[int, str]]:
    """The tracker's pooled checks, recorded: (views in the pool, verdict) each."""
    import photoloc.maploc.tracker as tracker_module

    seen, real = [], tracker_module.check_views

    def recorded(views, *args, **kwargs):
        check = real(views, *args, **kwargs)
        seen.append((len(views), check.verdict))
        return check

    monkeypatch.setattr(tracker_module, "check_views", recorded)
    return seen


@slow
def test_a_wrong_calibration_stays_refused_over_a_long_stream(room, pools):
    """A focal 10 % off, 3 legs of the sequence in line: every full pool of views after the verdict disagrees too,
    so the verdict is never withdrawn and no frame claims tracking."""
    localizer, frames, _ = room
    tracker = Tracker(localizer, TrackerConfig(asynchronous=False))
    K = scaled(frames.frame(0).K, 0.9)
    results = [tracker.track(frames.frame(i).image, k / 30, K) for k, i in enumerate(there_and_back(len(frames), 3))]
    assert all(r.state == "lost" and r.confidence == 0.0 for r in results), [(r.state, r.note) for r in results]
    assert not any("agree with the map again" in r.note for r in results)
    full = [verdict for n, verdict in pools if n == 6]
    assert len(full) >= 3 and set(full) == {"disagree"}, pools  # rechecked on fresh pools, never agreeing


@slow
def test_a_verdict_later_views_contradict_is_withdrawn(room, pools, monkeypatch):
    """One view that disagrees (the first relocalization's check, made to say so here, as a view skewed by a rolling
    shutter under fast rotation does: docs/maploc.md) with the right intrinsics: the frames
    after it are not claimed until a full pool of 6 later views agrees, then the stream is tracked again; before,
    the verdict held for good and the stream was lost to its end."""
    import dataclasses

    localizer, frames, _ = room
    real, calls = localizer.localize, []

    def first_disagrees(image, K=None, features=None, **options):
        result = real(image, K, features, **options)
        if not calls:
            result = dataclasses.replace(result, intrinsics=dataclasses.replace(
                result.intrinsics, verdict="disagree", reason="intrinsics disagree with the map: made up by the test"))
        calls.append(result)
        return result

    monkeypatch.setattr(localizer, "localize", first_disagrees)
    tracker = Tracker(localizer, TrackerConfig(asynchronous=False))
    order = there_and_back(len(frames), 3)
    results = [tracker.track(frames.frame(i).image, k / 30, frames.frame(i).K) for k, i in enumerate(order)]
    assert results[0].state == "lost" and results[0].note.endswith("made up by the test")
    back = [k for k, r in enumerate(results) if "agree with the map again" in r.note]
    assert len(back) == 1 and back[0] <= 25, [(r.state, r.note) for r in results]
    assert all(r.state == "lost" for r in results[:back[0]])
    after = results[back[0]:]
    assert sum(r.state == "tracking" for r in after) >= len(after) - 2, [(r.state, r.note) for r in after]
    errors = [np.linalg.norm(r.pose[:3, 3] - frames.frame(i).pose[:3, 3]) for r, i in zip(after, order[back[0]:])]
    assert np.median(errors) < 0.01, errors
    assert [n for n, verdict in pools if verdict == "ok"][0] == 6  # the withdrawal needed a full pool


@slow
def test_cli_calibrate_recovers_the_camera_and_writes_camera_json(room, tmp_path, capsys):
    localizer, frames, _ = room
    paths = []
    for i in (1, 5, 9, 13):
        paths.append(tmp_path / f"q{i}.png")
        Image.fromarray(frames.frame(i).image).save(paths[-1])
    K = frames.frame(1).K
    wrong = scaled(K, 0.85, 20)
    out = tmp_path / "cam" / "camera.json"
    assert main(["calibrate", "--map", str(localizer.map.path), "--intrinsics", *map(str, (wrong[0, 0], wrong[1, 1],
                 wrong[0, 2], wrong[1, 2])), "--out", str(out), *map(str, paths)]) == 0
    printed = capsys.readouterr().out
    assert "--intrinsics" in printed and "wrote" in printed
    color = json.loads(out.read_text())["color"]
    assert abs(color["fx"] / K[0, 0] - 1) < 0.01 and abs(color["fy"] / K[1, 1] - 1) < 0.01
    assert abs(color["cx"] - K[0, 2]) < 2 and abs(color["cy"] - K[1, 2]) < 2
    assert (color["width"], color["height"]) == (W, H)
    assert main(["calibrate", "--map", str(localizer.map.path), "--out", str(out), str(paths[0])]) == 2  # exists
    assert "--overwrite" in capsys.readouterr().err
