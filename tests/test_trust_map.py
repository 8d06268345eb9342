"""Issue 29, map integrity: every open verifies the arrays, the frame cache's arrays too, manifests of bounded size
and depth, --overwrite only on what photoloc wrote. docs/reliability.md lists the cases."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

import photoloc.data.files as files
from photoloc.cli import main
from photoloc.data.cache import FrameStore
from photoloc.data.files import read_json
from photoloc.data.frames import FrameSettings
from photoloc.errors import DataError
from photoloc.maploc import Map, MapConfig, build_map
from photoloc.maploc.map import check_map_target
from photoloc.testing import room_map

W, H = 160, 120


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> tuple[Path, FrameStore, Map]:
    """photoloc.testing.room_map: 6 frames per sequence at W x H."""
    return room_map(tmp_path_factory.mktemp("trust"), W, H, 6)


@pytest.fixture(scope="module")
def scene(room) -> tuple[Path, str]:
    return room[0], "room"


@pytest.fixture(scope="module")
def store(room) -> FrameStore:
    return room[1]


@pytest.fixture(scope="module")
def the_map(room) -> Map:
    return room[2]


def _copy(the_map: Map, tmp_path: Path) -> Path:
    out = tmp_path / "copy.map"
    shutil.copytree(the_map.path, out)
    return out


def test_edited_map_array_is_refused_by_every_open_naming_it(the_map, tmp_path, capsys):
    out = _copy(the_map, tmp_path)
    np.save(out / "kp_xyz.npy", np.load(out / "kp_xyz.npy") + 0.5)  # same shape and dtype, other values
    with pytest.raises(DataError, match=r"kp_xyz\.npy: map array kp_xyz does not match its SHA-256"):
        Map.open(out)
    assert main(["map", "info", str(out)]) == 2
    assert "kp_xyz.npy: map array kp_xyz does not match its SHA-256" in capsys.readouterr().err
    from photoloc.maploc.localizer import MapLocalizer  # what localize, track and serve open the map through

    with pytest.raises(DataError, match="kp_xyz"):
        MapLocalizer(out)
    from photoloc.serve.app import ServeOptions
    from photoloc.serve.server import _check_loads

    with pytest.raises(DataError, match="kp_xyz"):
        _check_loads(ServeOptions(map=str(out)))
    assert main(["map", "info", str(the_map.path)]) == 0


def test_each_unchanged_file_is_hashed_once_per_process(the_map, tmp_path, monkeypatch):
    out = _copy(the_map, tmp_path)
    calls = []
    real = files.file_sha256
    monkeypatch.setattr(files, "file_sha256", lambda p: calls.append(Path(p).name) or real(p))
    Map.open(out)
    first = len(calls)
    assert first == len(the_map.arrays)
    Map.open(out)
    assert len(calls) == first  # unchanged: not hashed again
    np.save(out / "poses.npy", np.load(out / "poses.npy") * 1.0)  # rewritten (new mtime), same bytes
    Map.open(out)
    assert calls[first:] == ["poses.npy"]


def test_edited_frame_cache_array_is_detected_and_rebuilt(scene, tmp_path):
    root, name = scene
    first = FrameStore.open(root, name, "train", FrameSettings(W, H), cache_dir=tmp_path, progress=False)
    truth = first.poses()
    poses = np.load(first.cache_path / "poses.npy")
    poses[:, 0, 3] += 0.5  # a same-size edit: shapes and finiteness pass
    np.save(first.cache_path / "poses.npy", poses)
    with pytest.warns(UserWarning, match=r"poses\.npy: frame cache array does not match its SHA-256"):
        again = FrameStore.open(root, name, "train", FrameSettings(W, H), cache_dir=tmp_path, progress=False)
    np.testing.assert_array_equal(again.poses(), truth)


def test_deep_or_huge_manifests_are_refused_clearly(the_map, tmp_path):
    out = _copy(the_map, tmp_path)
    (out / "manifest.json").write_text('{"format": "photoloc-map", "x": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(DataError, match=r"manifest\.json: map manifest is nested too deep"):
        Map.open(out)
    with pytest.raises(DataError, match="not a photoloc map's"):  # build's target check reads it the same way
        check_map_target(out, overwrite=True)
    (out / "manifest.json").write_text('{"format": "photoloc-map", "x": ' + "[" * 40 + "]" * 40 + "}")
    with pytest.raises(DataError, match="nested 41 levels deep, more than the 32"):
        Map.open(out)
    big = tmp_path / "big.json"
    big.write_text(json.dumps({"a": "x" * 2000}))
    with pytest.raises(DataError, match=r"big\.json: manifest is 2.0 kB, more than the 1.0 kB accepted"):
        read_json(big, "manifest", max_bytes=1000)
    cache = tmp_path / "cache-entry"
    cache.mkdir()
    (cache / "manifest.json").write_text("[" * 100_000)
    assert not FrameStore._valid_entry(FrameStore.__new__(FrameStore), cache, "key")  # rebuilt, not a traceback


def test_overwrite_replaces_only_what_photoloc_wrote(the_map, store, tmp_path):
    out = _copy(the_map, tmp_path)
    (out / "index.html").write_text("<html>mine</html>")
    for overwrite in (False, True):
        with pytest.raises(DataError, match=r"files photoloc did not write \(index\.html\).*even with --overwrite"):
            build_map(store, out, MapConfig(every=3), progress=False, overwrite=overwrite)
    assert (out / "index.html").read_text() == "<html>mine</html>" and (out / "kp_xyz.npy").is_file()
    (out / "index.html").unlink()
    fake = tmp_path / "fake.map"  # a manifest that claims to be a map, with a user's file named like an array
    fake.mkdir()
    (fake / "manifest.json").write_text(json.dumps({"format": "photoloc-map", "sha256": {"K": "0" * 64}}))
    np.save(fake / "K.npy", np.eye(3))
    with pytest.raises(DataError, match=r"K\.npy do not match their SHA-256.*--overwrite"):
        build_map(store, fake, MapConfig(every=3), progress=False)
    assert (fake / "K.npy").is_file()
    np.save(out / "poses.npy", np.load(out / "poses.npy") + 1.0)  # an edited map: only with --overwrite
    with pytest.raises(DataError, match=r"poses\.npy do not match their SHA-256.*give --overwrite"):
        build_map(store, out, MapConfig(every=3), progress=False)
    assert len(build_map(store, out, MapConfig(every=3), progress=False, overwrite=True)) == 2
    assert len(build_map(store, out, MapConfig(every=2), progress=False)) == 3  # an intact map: rebuilt as before


def test_track_errors_name_the_frames_own_index_and_file(the_map, store, tmp_path, capsys):
    import cv2

    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(3):
        cv2.imwrite(str(frames / f"{i:04d}.png"), cv2.cvtColor(store.image(i), cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(frames / "0003.png"), np.zeros((60, 80, 3), np.uint8))  # another size: refused by the tracker
    cv2.imwrite(str(frames / "0004.png"), cv2.cvtColor(store.image(3), cv2.COLOR_RGB2BGR))
    assert main(["track", str(frames), "--map", str(the_map.path)]) == 2
    captured = capsys.readouterr()
    assert f"{frames / '0003.png'} (frame 3 of frames):" in captured.err
    assert len(captured.out.splitlines()) == 4  # the other frames are answered
