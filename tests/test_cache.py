"""photoloc.data.cache.FrameStore: cached == uncached, invalidation, atomic builds, broken entries."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from test_sevenscenes import SCENE, make_scene

from photoloc.data.cache import CACHE_FORMAT_VERSION, FrameStore, default_cache_dir
from photoloc.data.camera import SEVEN_SCENES_CALIBRATION, Calibration, Intrinsics, save_calibration
from photoloc.data.frames import FrameSettings
from photoloc.data.sevenscenes import load_frame
from photoloc.errors import DataError

pytestmark = pytest.mark.real_data


@pytest.fixture
def scene_root(sample_root, tmp_path) -> Path:
    return make_scene(sample_root, tmp_path / "data", train=((1, 5),), test=((2, 3),))


def _entries(cache: Path) -> list[Path]:
    return sorted(p for p in cache.iterdir() if not p.name.startswith("."))


def _assert_same_frames(a: FrameStore, b: FrameStore) -> None:
    assert len(a) == len(b) and [r.name for r in a.records] == [r.name for r in b.records]
    for i in range(len(a)):
        fa, fb = a.frame(i), b.frame(i)
        for name in ("image", "depth", "pose", "K"):
            x, y = getattr(fa, name), getattr(fb, name)
            assert x.dtype == y.dtype and x.shape == y.shape
            np.testing.assert_array_equal(x, y, err_msg=name)


def test_round_trip_identical_to_uncached(scene_root, tmp_path):
    cache = tmp_path / "cache"
    for split in ("train", "all"):
        cached = FrameStore.open(scene_root, SCENE, split, cache_dir=cache, progress=False)
        plain = FrameStore.open(scene_root, SCENE, split, use_cache=False)
        assert cached.cache_path is not None and plain.cache_path is None
        _assert_same_frames(cached, plain)
    frame = cached.frame(-1)
    assert frame.image.shape == (240, 320, 3) and frame.depth.dtype == np.float32
    np.testing.assert_array_equal(frame.pose, load_frame(cached.records[-1]).pose)
    assert cached.arrays["images"].shape == (8, 240, 320, 3) and not cached.arrays["images"].flags.writeable
    manifest = json.loads((cached.cache_path / "manifest.json").read_text())
    assert manifest["format_version"] == CACHE_FORMAT_VERSION and len(manifest["frames"]) == 8
    with pytest.raises(IndexError):
        cached.frame(8)


def test_second_open_reuses_entry(scene_root, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    first = FrameStore.open(scene_root, SCENE, "train", cache_dir=cache, progress=False)
    mtime = (first.cache_path / "images.npy").stat().st_mtime_ns

    def no_decoding(*args, **kwargs):
        raise AssertionError("a valid cache entry must not be rebuilt")

    monkeypatch.setattr("photoloc.data.cache.load_frame", no_decoding)
    second = FrameStore.open(scene_root, SCENE, "train", cache_dir=cache, progress=False)
    assert second.cache_path == first.cache_path
    assert (second.cache_path / "images.npy").stat().st_mtime_ns == mtime
    _assert_same_frames(first, second)


def test_touching_a_source_file_rebuilds(scene_root, tmp_path):
    cache = tmp_path / "cache"
    old = FrameStore.open(scene_root, SCENE, "train", cache_dir=cache, progress=False)
    pose_path = old.records[2].pose_path
    st = pose_path.stat()
    os.utime(pose_path, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    new = FrameStore.open(scene_root, SCENE, "train", cache_dir=cache, progress=False)
    assert new.cache_path != old.cache_path and _entries(cache) == [new.cache_path]  # stale one pruned
    # A changed file's content shows up in the rebuilt cache.
    T = np.eye(4)
    T[:3, 3] = (1.0, 2.0, 3.0)
    np.savetxt(pose_path, T)
    newer = FrameStore.open(scene_root, SCENE, "train", cache_dir=cache, progress=False)
    np.testing.assert_allclose(newer.frame(2).pose, T @ np.linalg.inv(SEVEN_SCENES_CALIBRATION.depth_to_color))


def test_settings_and_calibration_are_part_of_the_key(scene_root, tmp_path):
    cache = tmp_path / "cache"
    a = FrameStore.open(scene_root, SCENE, "train", cache_dir=cache, progress=False)
    b = FrameStore.open(scene_root, SCENE, "train", FrameSettings(160, 120), cache_dir=cache, progress=False)
    c = FrameStore.open(scene_root, SCENE, "train", FrameSettings(register_depth=False), cache_dir=cache,
                        progress=False)
    assert len({a.cache_path, b.cache_path, c.cache_path}) == 3
    assert b.frame(0).image.shape == (120, 160, 3)
    np.testing.assert_array_equal(c.frame(0).pose, np.loadtxt(c.records[0].pose_path))
    assert len(_entries(cache)) == 3  # other settings are not stale: all kept
    cal = Calibration(Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480), SEVEN_SCENES_CALIBRATION.depth,
                      SEVEN_SCENES_CALIBRATION.depth_to_color)
    save_calibration(cal, scene_root / SCENE)
    d = FrameStore.open(scene_root, SCENE, "train", cache_dir=cache, progress=False)
    assert d.cache_path != a.cache_path
    np.testing.assert_allclose(d.frame(0).K, cal.color.scaled(320, 240).matrix())


def test_broken_entry_is_rebuilt(scene_root, tmp_path):
    cache = tmp_path / "cache"
    store = FrameStore.open(scene_root, SCENE, "train", cache_dir=cache, progress=False)
    expected = store.frame(3).image
    images = store.cache_path / "images.npy"
    images.write_bytes(images.read_bytes()[: images.stat().st_size // 2])  # truncated array
    again = FrameStore.open(scene_root, SCENE, "train", cache_dir=cache, progress=False)
    np.testing.assert_array_equal(again.frame(3).image, expected)
    (again.cache_path / "manifest.json").write_text(json.dumps({"key": "something else"}))
    third = FrameStore.open(scene_root, SCENE, "train", cache_dir=cache, progress=False)
    np.testing.assert_array_equal(third.frame(3).image, expected)


def test_killed_build_leaves_no_valid_entry(scene_root, tmp_path):
    """SIGKILL in the middle of a build: no entry appears, the next open builds one and removes the
    dead build's temporary folder."""
    cache = tmp_path / "cache"
    script = textwrap.dedent(f"""
        import os, signal
        import photoloc.data.cache as cache
        real, count = cache.load_frame, [0]
        def load_then_die(*args, **kwargs):
            count[0] += 1
            if count[0] == 3:
                os.kill(os.getpid(), signal.SIGKILL)
            return real(*args, **kwargs)
        cache.load_frame = load_then_die
        cache.FrameStore.open({str(scene_root)!r}, {SCENE!r}, "train", cache_dir={str(cache)!r},
                              progress=False, workers=1)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == -9, proc.stderr
    leftovers = list(cache.iterdir())
    assert leftovers and all(p.name.startswith(".") and ".tmp-" in p.name for p in leftovers)
    assert _entries(cache) == []
    store = FrameStore.open(scene_root, SCENE, "train", cache_dir=cache, progress=False)
    assert list(cache.iterdir()) == [store.cache_path]
    _assert_same_frames(store, FrameStore.open(scene_root, SCENE, "train", use_cache=False))


def test_error_during_build_names_file_and_leaves_nothing(scene_root, tmp_path):
    cache = tmp_path / "cache"
    bad = scene_root / SCENE / "seq-01" / "frame-000003.color.jpg"
    bad.write_bytes(b"garbage")
    with pytest.raises(DataError, match="corrupt") as info:
        FrameStore.open(scene_root, SCENE, "train", cache_dir=cache, progress=False)
    assert str(bad) in str(info.value)
    assert list(cache.iterdir()) == []


def test_pickle_does_not_copy_arrays(scene_root, tmp_path):
    store = FrameStore.open(scene_root, SCENE, "train", cache_dir=tmp_path / "cache", progress=False)
    store.frame(0)  # maps the arrays
    blob = pickle.dumps(store)
    assert len(blob) < 20_000  # the images alone are 5 x 230 kB
    clone = pickle.loads(blob)
    np.testing.assert_array_equal(clone.frame(4).depth, store.frame(4).depth)


def test_default_cache_dir(monkeypatch, tmp_path, scene_root):
    monkeypatch.setenv("PHOTOLOC_CACHE", str(tmp_path / "envcache"))
    assert default_cache_dir() == tmp_path / "envcache"
    store = FrameStore.open(scene_root, SCENE, "test", progress=False)
    assert store.cache_path.parent == tmp_path / "envcache"
    monkeypatch.delenv("PHOTOLOC_CACHE")
    assert default_cache_dir() == Path.home() / ".cache" / "photoloc"


def test_unwritable_cache_dir(scene_root, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(DataError, match="cannot write the frame cache") as info:
        FrameStore.open(scene_root, SCENE, "train", cache_dir=blocker / "cache", progress=False)
    assert str(blocker / "cache") in str(info.value)


# --- poses / positions / quaternions / image without decoding frames -------------------------------------
@pytest.mark.parametrize("register", [True, False])
def test_poses_match_frames_cached_and_uncached(scene_root, tmp_path, register):
    settings = FrameSettings(register_depth=register)
    cached = FrameStore.open(scene_root, SCENE, "all", settings, cache_dir=tmp_path / "cache", progress=False)
    plain = FrameStore.open(scene_root, SCENE, "all", settings, use_cache=False)
    for store in (cached, plain):
        poses, positions, quats = store.poses(), store.positions(), store.quaternions()
        assert poses.shape == (8, 4, 4) and positions.shape == (8, 3) and quats.shape == (8, 4)
        assert poses.dtype == positions.dtype == quats.dtype == np.float64
        for i in range(len(store)):
            frame = store.frame(i)
            np.testing.assert_array_equal(poses[i], frame.pose)
            np.testing.assert_array_equal(positions[i], frame.position)
            np.testing.assert_allclose(quats[i], frame.quaternion, atol=1e-15)
        assert np.all(quats[:, 0] >= 0)
        np.testing.assert_allclose(np.linalg.norm(quats, axis=1), 1.0, atol=1e-12)
        poses[0, 0, 3] = 99.0  # a copy: the store is not changed
        assert store.poses()[0, 0, 3] != 99.0
    raw = np.stack([np.loadtxt(r.pose_path) for r in plain.records])
    expected = raw @ np.linalg.inv(SEVEN_SCENES_CALIBRATION.depth_to_color) if register else raw
    np.testing.assert_allclose(plain.poses(), expected, atol=1e-12)
    # the colour camera's centre is |t(depth_to_color)| = 2.56 cm from the depth camera's
    offset = np.linalg.norm(plain.positions() - raw[:, :3, 3], axis=1)
    expected_offset = np.linalg.norm(SEVEN_SCENES_CALIBRATION.depth_to_color[:3, 3]) if register else 0.0
    np.testing.assert_allclose(offset, expected_offset, atol=1e-5)  # the sample's R are orthonormal to ~4e-4


def test_uncached_poses_and_image_decode_nothing_else(scene_root, monkeypatch):
    store = FrameStore.open(scene_root, SCENE, "train", use_cache=False)
    expected_image = store.frame(2).image

    def forbidden(*args, **kwargs):
        raise AssertionError("must not be decoded")

    monkeypatch.setattr("photoloc.data.cache.load_frame", forbidden)
    monkeypatch.setattr("photoloc.data.sevenscenes.read_depth_mm", forbidden)
    np.testing.assert_array_equal(store.image(2), expected_image)
    monkeypatch.setattr("photoloc.data.sevenscenes.read_color", forbidden)
    assert store.poses().shape == (5, 4, 4)
    with pytest.raises(IndexError):
        store.image(5)


def test_cached_image_and_bad_pose_file(scene_root, tmp_path):
    cached = FrameStore.open(scene_root, SCENE, "train", cache_dir=tmp_path / "cache", progress=False)
    np.testing.assert_array_equal(cached.image(-1), cached.frame(-1).image)
    bad = scene_root / SCENE / "seq-01" / "frame-000001.pose.txt"
    bad.write_text("1 0 0\n")
    with pytest.raises(DataError, match="pose") as info:
        FrameStore.open(scene_root, SCENE, "train", use_cache=False).poses()
    assert str(bad) in str(info.value)
