"""Issue 29, the readers keep docs' promises: absurd translations refused by one shared check, the depth unit
checked by the warp where poses exist (else the range, and `photoloc info` says which), list-file paths inside
the recording, numeric frame names in time order, rgb.txt lines with an extra field refused; and the small CLI
cases (--trajectory folder, --fps, an RVL depth topic). docs/reliability.md lists the cases."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from photoloc.cli import main
from photoloc.data.camera import MAX_TRANSLATION_M
from photoloc.data.depthunit import check_depth_unit
from photoloc.data.recording import Recording, RecordingSettings, open_recordings
from photoloc.data.synth import SynthConfig, write_scene
from photoloc.data.tum import read_trajectory, read_tum_recording
from photoloc.errors import ConfigError, DataError

W, H, N = 160, 120, 12
BEYOND = f"is beyond {MAX_TRANSLATION_M:g} m"


@pytest.fixture(scope="module")
def synth(tmp_path_factory) -> Path:
    """A rendered 7-Scenes-layout scene (textured, moving camera, depth in mm): the source of TUM recordings."""
    root = tmp_path_factory.mktemp("trust-readers")
    write_scene(root, "room", SynthConfig(width=W, height=H, sequences=2, frames=N, test_sequences=(2,)), seed=0)
    return root / "room"


def tum_from_synth(synth: Path, out: Path, units_per_m: float = 5000.0, still: bool = False) -> Path:
    """synth's seq-01 as a TUM-layout recording: depth PNGs in `units_per_m`, camera.json, groundtruth.txt (every
    pose the first one with `still`)."""
    (out / "rgb").mkdir(parents=True)
    (out / "depth").mkdir()
    shutil.copy(synth / "camera.json", out / "camera.json")
    rgb, dep, gt = [], [], []
    for i in range(N):
        t = 10.0 + i / 30
        src = synth / "seq-01" / f"frame-{i:06d}"
        shutil.copy(f"{src}.color.png", out / "rgb" / f"{t:.6f}.png")
        mm = cv2.imread(f"{src}.depth.png", cv2.IMREAD_UNCHANGED).astype(np.float64)
        cv2.imwrite(str(out / "depth" / f"{t:.6f}.png"), np.round(mm * units_per_m / 1000).astype(np.uint16))
        pose = np.loadtxt(synth / "seq-01" / f"frame-{0 if still else i:06d}.pose.txt")
        q = Rotation.from_matrix(pose[:3, :3]).as_quat()  # x y z w
        rgb.append(f"{t:.6f} rgb/{t:.6f}.png")
        dep.append(f"{t:.6f} depth/{t:.6f}.png")
        gt.append(f"{t:.6f} " + " ".join(f"{v:.7f}" for v in [*pose[:3, 3], *q]))
    for name, lines in (("rgb.txt", rgb), ("depth.txt", dep), ("groundtruth.txt", gt)):
        (out / name).write_text("\n".join(lines) + "\n")
    return out


def _store(folder: Path, **settings):
    options = RecordingSettings(**{"check_depth": False, **settings})
    rec = read_tum_recording(folder, options)
    return open_recordings([rec], "all", options, use_cache=False, progress=False), rec


# --- absurd translations: one check -------------------------------------------------------------------------
def test_absurd_translations_are_refused_by_every_reader_in_one_check(synth, tmp_path):
    rec = tum_from_synth(synth, tmp_path / "tum")
    lines = (rec / "groundtruth.txt").read_text().splitlines()
    fields = lines[3].split()
    fields[1] = "1e9"
    (rec / "groundtruth.txt").write_text("\n".join(lines[:3] + [" ".join(fields)] + lines[4:]) + "\n")
    with pytest.raises(DataError, match=rf"groundtruth\.txt: line 4: pose translation .*{BEYOND}"):
        read_trajectory(rec / "groundtruth.txt")
    with pytest.raises(DataError, match=BEYOND):
        read_tum_recording(rec)
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[2, 1, 3] = -2e5  # any reader's Recording (ROS bags, ScanNet, nerfstudio) is checked on construction
    from photoloc.data.camera import Intrinsics

    with pytest.raises(DataError, match=rf"poses\.txt: bag: frame 2 \(c\.png\): pose translation .*{BEYOND}"):
        Recording("bag", tmp_path, [Path("a.png"), Path("b.png"), Path("c.png")], [Path("d")] * 3, np.arange(3.0),
                  poses, Intrinsics(100, 100, 50, 50, 100, 100), 1e-3, tmp_path / "poses.txt")
    ns = tmp_path / "ns"
    ns.mkdir()
    matrix = np.eye(4)
    matrix[0, 3] = 1e9
    (ns / "transforms.json").write_text(json.dumps({"fl_x": 100, "fl_y": 100, "cx": 50, "cy": 50, "w": 100, "h": 100,
                                                   "frames": [{"file_path": "a.png", "depth_file_path": "a.d.png",
                                                               "transform_matrix": matrix.tolist()}]}))
    from photoloc.data.nerfstudio import read_transforms

    with pytest.raises(DataError, match=rf"transforms\.json: frames\[0\] transform_matrix translation .*{BEYOND}"):
        read_transforms(ns)


# --- the depth unit -----------------------------------------------------------------------------------------
def test_depth_unit_is_checked_by_the_warp_where_poses_exist(synth, tmp_path):
    rec = tum_from_synth(synth, tmp_path / "tum")  # 5000 units per metre, as TUM
    store, r = _store(rec)
    right = check_depth_unit(store, r)
    assert right.method == "warp" and right.ok and len(right.pairs) >= 2, right.message
    assert right.losses[1.0] < 0.9 * min(right.losses[5.0], right.losses[0.2])
    for wrong in (1000, 25000):  # read 5x too far, then 5x too near: both inside the plausible range
        store, r = _store(rec, depth_factor=wrong)
        check = check_depth_unit(store, r)
        assert check.method == "warp" and not check.ok and check.better_factor == pytest.approx(5000), check.message
    options = RecordingSettings(depth_factor=1000)
    with pytest.raises(DataError, match=r"depth_factor 5000 fits; the depth unit check \(warp\) of tum failed.*"
                                        r"set data.recording.depth_factor=5000"):
        open_recordings([read_tum_recording(rec, options)], "all", options, use_cache=False, progress=False)


def test_depth_unit_falls_back_to_the_range_without_parallax_and_info_says_which(synth, tmp_path, capsys):
    still = tum_from_synth(synth, tmp_path / "still", still=True)  # one pose for every frame: no pair to warp
    store, r = _store(still)
    check = check_depth_unit(store, r)
    assert check.method == "range" and check.ok and "no poses with parallax" in check.message
    store, r = _store(still, depth_factor=100)  # 50x too far: the range catches it
    assert not check_depth_unit(store, r).ok
    moving = tum_from_synth(synth, tmp_path / "moving")
    assert main(["info", "--data", str(still), "--dataset", "tum"]) == 0
    assert "unit check: ok (range: median depth" in capsys.readouterr().out
    poseless = tmp_path / "posesless"
    shutil.copytree(still, poseless)
    (poseless / "groundtruth.txt").unlink()  # read without poses (identity placeholders)
    assert main(["info", "--data", str(poseless), "--dataset", "tum"]) == 0
    assert "(no poses: range check))" in capsys.readouterr().out
    assert main(["info", "--data", str(moving), "--dataset", "tum"]) == 0
    assert "unit check: ok (warp: L_P over" in capsys.readouterr().out
    assert main(["info", "--data", str(moving), "--dataset", "tum", "data.recording.depth_factor=1000"]) == 0
    out = capsys.readouterr().out
    assert "unit check: FAILED (warp: " in out and "depth_factor 5000 fits" in out


def test_the_shared_tum_sample_read_in_millimetres_is_refused(tum_sample, capsys):
    options = RecordingSettings(depth_factor=1000)
    rec = read_tum_recording(tum_sample, options)
    with pytest.raises(DataError, match=r"depth_factor 5000 fits; the depth unit check \(warp\)"):
        open_recordings([rec], "all", options, use_cache=False, progress=False)
    assert main(["info", "--data", str(tum_sample), "--dataset", "tum", "data.recording.depth_factor=1000"]) == 0
    out = capsys.readouterr().out
    assert "unit check: FAILED (warp:" in out and "unit check: ok" not in out


# --- list files -----------------------------------------------------------------------------------------------
def test_list_file_paths_stay_inside_the_recording(synth, tmp_path):
    rec = tum_from_synth(synth, tmp_path / "tum")
    shutil.copy(rec / "rgb" / sorted(p.name for p in (rec / "rgb").iterdir())[0], tmp_path / "elsewhere.png")
    lines = (rec / "rgb.txt").read_text().splitlines()
    good = list(lines)
    for name in ("../elsewhere.png", str(tmp_path / "elsewhere.png")):
        lines[2] = f"{lines[2].split()[0]} {name}"
        (rec / "rgb.txt").write_text("\n".join(lines) + "\n")
        with pytest.raises(DataError, match=rf"rgb\.txt: listed file '{name}' is outside the recording's folder.*"
                                            "allow_outside=true"):
            read_tum_recording(rec)
    allowed = read_tum_recording(rec, RecordingSettings(allow_outside=True))
    assert (tmp_path / "elsewhere.png") in allowed.color_paths
    lines = list(good)
    lines[1] = lines[1] + " extra"
    (rec / "rgb.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=r"rgb\.txt: line 2: expected 'timestamp filename' \(3 fields\)"):
        read_tum_recording(rec)
    ns = tmp_path / "ns"
    ns.mkdir()
    (ns / "transforms.json").write_text(json.dumps({"fl_x": 100, "fl_y": 100, "cx": 50, "cy": 50, "w": 100, "h": 100,
                                                   "frames": [{"file_path": "../../etc/passwd",
                                                               "depth_file_path": "d.png",
                                                               "transform_matrix": np.eye(4).tolist()}]}))
    from photoloc.data.nerfstudio import read_transforms

    with pytest.raises(DataError, match=r"frames\[0\] file_path '../../etc/passwd' is outside"):
        read_transforms(ns)
    (ns / "transforms.json").write_text("[" * 100_000)
    with pytest.raises(DataError, match="nested too deep"):
        read_transforms(ns)


# --- folders of frames, the small CLI cases ---------------------------------------------------------------------
def test_numeric_frame_names_are_sorted_as_numbers(tmp_path):
    from photoloc.maploc.stream import folder_frames

    times = [95.0 + 0.2 * i for i in range(30)]  # 95.0 ... 100.8: string order would start at 100.0
    image = np.zeros((8, 8, 3), np.uint8)
    for t in times:
        cv2.imwrite(str(tmp_path / f"{t:.1f}.png"), image)
    frames = list(folder_frames(tmp_path))
    assert [f.timestamp for f in frames] == pytest.approx(times)
    assert Path(frames[0].name).name == "95.0.png" and Path(frames[-1].name).name == "100.8.png"


def test_track_checks_trajectory_folder_and_fps_before_anything(tmp_path, capsys):
    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "0001.png"), np.zeros((8, 8, 3), np.uint8))
    missing_map = str(tmp_path / "no.map")  # the map would fail later: these errors come first
    assert main(["track", str(frames), "--map", missing_map, "--trajectory", str(tmp_path / "nope" / "t.txt")]) == 2
    captured = capsys.readouterr()
    assert "--trajectory: the folder" in captured.err and "does not exist" in captured.err and not captured.out
    for fps in ("nan", "-30", "0", "inf"):
        assert main(["track", str(frames), "--map", missing_map, "--fps", fps]) == 2
        err = capsys.readouterr().err
        assert "--fps: must be a positive number" in err and "no.map" not in err, fps
    from photoloc.maploc.stream import check_fps, open_source

    with pytest.raises(ConfigError, match="--fps"):
        open_source(frames, float("nan"))
    check_fps(None)
    check_fps(30)


def test_an_rvl_depth_topic_is_named_as_an_unsupported_depth_format(tmp_path):
    from photoloc.config import DataConfig
    from photoloc.data.formats import open_dataset
    from photoloc.testing import write_bag

    K = np.array([[150.0, 0, 79.5], [0, 152.0, 59.5], [0, 0, 1]])
    n = 4
    images = [np.full((H, W, 3), 30 * i, np.uint8) for i in range(n)]
    depths = [np.full((H, W), 1.5) for _ in range(n)]
    poses = np.tile(np.eye(4), (n, 1, 1))
    for fmt in ("16UC1; compressedDepth rvl", "rvl"):
        bag = write_bag(tmp_path / f"rvl{len(fmt)}.bag", images, depths, poses, K, 1.7e9 + np.arange(n) / 30,
                        depth=fmt)
        cfg = DataConfig(root=str(bag), dataset="rosbag", width=W, height=H, use_cache=False)
        with pytest.raises(DataError, match=r"compressed depth of format .*rvl' is not supported \(RVL-compressed "
                                            r"depth, an unsupported depth format"):
            open_dataset(cfg, "all", progress=False)
