"""Oxford RobotCar (issue 13): the reader on a synthetic traversal in the dataset's exact layout reproduces the
generator's camera poses and puts the LIDAR depth on the rendered surfaces; it feeds the same FrameStore /
PairDataset path and `photoloc train/eval`; bad input gives DataErrors naming the file or skip counts."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from photoloc.data.frames import FrameSettings
from photoloc.data.pairs import PairDataset
from photoloc.data.robotcar import (
    BAYER_TO_RGB,
    RobotCarSettings,
    open_robotcar,
    prepare_image,
    read_vo,
    se3_from_xyzrpy,
    xyzrpy_from_se3,
)
from photoloc.data.synth.robotcar import (
    NED_FROM_SYNTH,
    RobotCarSynth,
    RobotCarSynthConfig,
    footprint_depth_range,
    read_truth,
    surface_distance,
    write_robotcar,
)
from photoloc.errors import ConfigError, DataError

CFG = RobotCarSynthConfig(width=160, height=120, frames=24, ldmrs=True)
NAME, OTHER = "2014-05-14-13-59-05", "2014-05-14-13-53-47"


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("robotcar")
    write_robotcar(root, NAME, CFG, seed=0, start=20.0)
    write_robotcar(root, OTHER, RobotCarSynthConfig(width=160, height=120, frames=12), seed=0, start=28.0)
    return root


def _open(root: Path, names=(NAME,), size=(160, 120), **options) -> object:
    return open_robotcar(
        root, list(names), FrameSettings(*size), RobotCarSettings(**options), use_cache=False, progress=False
    )


def _copy(root: Path, tmp_path: Path) -> Path:
    new = tmp_path / "copy"
    for name in (NAME, "models", "extrinsics"):
        shutil.copytree(root / name, new / name)
    return new


def _pose_errors(store, traversal: Path) -> tuple[np.ndarray, np.ndarray]:
    truth = read_truth(traversal)
    T = truth["camera_poses_ned"].copy()
    T[:, :3, 3] -= store.traversals[traversal.name].origin
    P = store.poses()[[k for k, r in enumerate(store.records) if r.sequence == traversal.name]]
    dt = np.linalg.norm(P[:, :3, 3] - T[:, :3, 3], axis=1)
    dr = np.degrees((Rotation.from_matrix(P[:, :3, :3]).inv() * Rotation.from_matrix(T[:, :3, :3])).magnitude())
    return dt, dr


# --- conventions --------------------------------------------------------------------------------------------
def test_xyzrpy_is_the_sdks_rz_ry_rx():
    x, y, z, r, p, w = 1.0, -2.0, 0.5, 0.3, -0.2, 1.1
    Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rz = np.array([[np.cos(w), -np.sin(w), 0], [np.sin(w), np.cos(w), 0], [0, 0, 1]])
    T = se3_from_xyzrpy([x, y, z, r, p, w])
    np.testing.assert_allclose(T[:3, :3], Rz @ Ry @ Rx, atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [x, y, z])
    np.testing.assert_allclose(xyzrpy_from_se3(T), [x, y, z, r, p, w], atol=1e-12)


def test_demosaicing_uses_the_stereo_cameras_gbrg_pattern():
    rng = np.random.default_rng(0)
    rgb = cv2.GaussianBlur((rng.random((96, 128, 3)) * 255).astype(np.uint8), (0, 0), 2.0)
    mosaic = {"GBRG": (1, 2, 0, 1), "RGGB": (0, 1, 1, 2), "GRBG": (1, 0, 2, 1), "BGGR": (2, 1, 1, 0)}
    errors = {}
    for name, (a, b, c, d) in mosaic.items():
        m = np.empty((96, 128), np.uint8)
        m[0::2, 0::2], m[0::2, 1::2], m[1::2, 0::2], m[1::2, 1::2] = (
            rgb[0::2, 0::2, a],
            rgb[0::2, 1::2, b],
            rgb[1::2, 0::2, c],
            rgb[1::2, 1::2, d],
        )
        errors[name] = np.abs(cv2.cvtColor(m, BAYER_TO_RGB)[4:-4, 4:-4].astype(int) - rgb[4:-4, 4:-4]).mean()
    assert errors["GBRG"] < 1.5 and min(v for k, v in errors.items() if k != "GBRG") > 3 * errors["GBRG"], errors


# --- the reader on the synthetic traversal -------------------------------------------------------------------
def test_reader_reproduces_the_synthetic_camera_poses(root):
    store = _open(root)
    assert len(store) == CFG.frames and store.summary[0]["images_outside_ins"] == 0
    dt, dr = _pose_errors(store, root / NAME)
    assert dt.max() < 1e-3 and dr.max() < 0.01, (dt.max(), dr.max())
    # the camera moved (so the check is not trivial) and the frame is local: metres, not UTM
    assert np.linalg.norm(store.positions()[-1] - store.positions()[0]) > 5.0
    assert np.abs(store.positions()).max() < 100.0


def _depth_agreement(store, root: Path, synth: RobotCarSynth, frames) -> tuple[float, float, list[float]]:
    """Share of depth pixels within 2 cm of the surfaces rendered in their pixel's footprint; mean density."""
    tr = store.traversals[NAME]
    ok = n = 0
    dens = []
    for i in frames:
        f = store.frame(i)
        pose = f.pose.copy()
        pose[:3, 3] += tr.origin
        lo, hi = footprint_depth_range(synth.scene, np.linalg.inv(NED_FROM_SYNTH) @ pose, f.K, *f.depth.shape[::-1])
        m = f.depth > 0
        d = f.depth[m]
        ok += int(((lo[m] > 0) & (d >= lo[m] - 0.02) & (d <= hi[m] + 0.02)).sum())
        n += int(m.sum())
        dens.append(float(m.mean()))
    return ok / max(n, 1), float(np.mean(dens)), dens


def test_lidar_points_lie_on_the_scene_surfaces(root):
    """The reader's alignment (INS interpolation at each scan's time, extrinsics, camera pose): every accumulated
    LIDAR point, in the camera frame and taken back to the synth world with the generator's pose, lies on a
    surface of the street."""
    synth = RobotCarSynth(CFG, 0, 20.0)
    store = _open(root)
    truth = read_truth(root / NAME)
    for i in (0, 12, 23):
        pts = store.traversals[NAME].camera_points(i)[::7]
        pose = np.linalg.inv(NED_FROM_SYNTH) @ truth["camera_poses_ned"][i]
        d = surface_distance(synth.scene, pts @ pose[:3, :3].T + pose[:3, 3])
        assert len(pts) > 2000 and np.mean(d < 0.02) >= 0.999 and np.median(d) < 0.002, (i, np.percentile(d, 99))


def test_lidar_depth_lands_on_the_rendered_surfaces(root):
    """Per depth pixel: within 2 cm of the surfaces the camera sees in that pixel's footprint. The push-broom
    scanner never measures faces that look along the road (the front of a tree canopy), so points behind them
    show through: ~90-95 % here (benchmarks/results/robotcar.md), not more."""
    synth = RobotCarSynth(CFG, 0, 20.0)
    store = _open(root, size=(80, 60))
    agree, density, dens = _depth_agreement(store, root, synth, range(0, CFG.frames, 6))
    assert agree >= 0.85, agree
    assert min(dens) > 0.02, dens
    depth = np.concatenate([store.frame(i).depth.ravel() for i in range(0, CFG.frames, 4)])
    assert 0 < depth[depth > 0].min() and depth.max() < 20.0
    # a shorter window (less parallax between scanner and camera) puts more of the depth on visible surfaces
    short, _, _ = _depth_agreement(_open(root, size=(80, 60), ahead_m=8.0), root, synth, range(0, CFG.frames, 6))
    assert short > agree
    # both lidars: the LD-MRS adds points, and they land on the surfaces too
    both = _open(root, size=(80, 60), lidar="lms_front,ldmrs")
    agree2, density2, _ = _depth_agreement(both, root, synth, range(0, CFG.frames, 12))
    assert agree2 >= 0.85 and density2 > density * 0.99
    ld = _open(root, size=(80, 60), lidar="ldmrs")
    assert (ld.frame(0).depth > 0).sum() > 0


def test_vo_placed_scans_agree_with_ins_placed_ones(root):
    ins, vo = _open(root, size=(80, 60)), _open(root, size=(80, 60), lidar_poses="vo")
    assert read_vo(root / NAME / "vo" / "vo.csv").times.size > 10
    a, b = ins.frame(3).depth, vo.frame(3).depth
    both = (a > 0) & (b > 0)
    assert both.sum() > 0.8 * (a > 0).sum()
    assert np.median(np.abs(a[both] - b[both])) < 0.005
    np.testing.assert_array_equal(ins.poses(), vo.poses())  # camera poses always come from the INS


def test_undistorted_image_matches_the_pinhole_render(root):
    synth = RobotCarSynth(CFG, 0, 20.0)
    store = _open(root)
    truth = read_truth(root / NAME)
    i = 10
    pinhole, _ = synth.scene.render(np.linalg.inv(NED_FROM_SYNTH) @ truth["camera_poses_ned"][i])
    ours = store.image(i)
    raw = cv2.imread(str(store.records[i].color_path), cv2.IMREAD_UNCHANGED)
    distorted = cv2.cvtColor(raw, BAYER_TO_RGB)

    def err(a, b, margin=8):  # after a blur: the geometry counts, not the demosaicing's loss of texture detail
        a, b = (cv2.GaussianBlur(x.astype(np.float32), (0, 0), 1.5) for x in (a, b))
        return float(np.abs(a - b)[margin:-margin, margin:-margin].mean())

    assert err(ours, pinhole) < 0.65 * err(distorted, pinhole) and err(ours, pinhole) < 3.5
    # a smaller training size: the shrunk-then-undistorted image matches the shrunk render
    small = _open(root, size=(80, 60)).image(i)
    assert err(small, cv2.resize(pinhole, (80, 60), interpolation=cv2.INTER_AREA), 4) < 2.5


def test_cached_store_and_pairs_follow_the_7scenes_path(root, tmp_path):
    cached = open_robotcar(root, [NAME], FrameSettings(80, 60), cache_dir=tmp_path / "cache", progress=False)
    plain = _open(root, size=(80, 60))
    assert cached.cache_path is not None
    for i in (0, 7):
        a, b = cached.frame(i), plain.frame(i)
        np.testing.assert_array_equal(a.image, b.image)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_allclose(a.pose, b.pose)
    pairs = PairDataset(cached, gap=2)
    assert len(pairs) == CFG.frames - 2
    s = pairs[0]
    assert s["image_prev"].shape == (3, 60, 80) and s["depth_prev"].shape == (1, 60, 80)
    assert (s["depth_prev"] > 0).float().mean() > 0.02
    # reopening hits the same cache entry
    again = open_robotcar(root, [NAME], FrameSettings(80, 60), cache_dir=tmp_path / "cache", progress=False)
    assert again.cache_path == cached.cache_path


def test_subsampling_by_distance_and_stride(root):
    full = _open(root)
    steps = np.linalg.norm(np.diff(full.positions(), axis=0), axis=1)
    by_m = _open(root, step_m=1.0)
    kept = by_m.positions()
    assert np.all(np.linalg.norm(np.diff(kept, axis=0), axis=1) >= 1.0)
    assert len(by_m) < len(full) and len(by_m) >= int(steps.sum() / (1.0 + steps.max())) - 1
    assert by_m.summary[0]["images_subsampled_away"] == len(full) - len(by_m)
    strided = _open(root, stride=3)
    np.testing.assert_allclose(strided.positions(), full.positions()[::3])
    assert [r.frame for r in strided.records] == list(range(len(strided)))  # pairs: consecutive kept images


def test_two_traversals_share_one_world_frame(root):
    both = _open(root, names=(NAME, OTHER))
    assert [len(both.traversals[n].times) for n in (NAME, OTHER)] == [24, 12]
    dt, _ = _pose_errors(both, root / OTHER)  # the second traversal in the first one's frame
    assert dt.max() < 1e-3
    test_only = open_robotcar(
        root, [OTHER], FrameSettings(160, 120), origin_traversal=NAME, use_cache=False, progress=False
    )
    np.testing.assert_allclose(test_only.poses(), both.poses()[24:])


# --- bad input ---------------------------------------------------------------------------------------------
def test_missing_ins_or_extrinsics_are_errors_naming_the_file(root, tmp_path):
    new = _copy(root, tmp_path)
    (new / "extrinsics" / "lms_front.txt").unlink()
    with pytest.raises(DataError, match="lms_front.txt: extrinsics file"):
        _open(new)
    (new / NAME / "gps" / "ins.csv").unlink()
    with pytest.raises(DataError, match=r"ins\.csv: INS file .* not found"):
        _open(new)
    with pytest.raises(DataError, match="traversal folder not found"):
        _open(root, names=("2099-01-01-00-00-00",))


def test_images_outside_the_ins_range_are_skipped_and_counted(root, tmp_path):
    new = _copy(root, tmp_path)
    ins = new / NAME / "gps" / "ins.csv"
    lines = ins.read_text().splitlines()
    times = sorted(int(p.stem) for p in (new / NAME / "stereo" / "centre").glob("*.png"))
    cut = (times[19] + times[20]) // 2  # the INS ends between images 19 and 20 (50 Hz: a row after 19)
    keep = [ln for ln in lines[1:] if int(ln.split(",")[0]) <= cut]
    ins.write_text("\n".join([lines[0]] + keep) + "\n")
    store = _open(new)
    assert len(store) == 20 and store.summary[0]["images_outside_ins"] == 4
    keep = [ln for ln in lines[1:] if int(ln.split(",")[0]) > times[-1]]
    ins.write_text("\n".join([lines[0]] + keep) + "\n")
    with pytest.raises(DataError, match="ins.csv: no image timestamp within the INS range"):
        _open(new)


def test_an_image_that_is_not_raw_bayer_is_an_error_naming_it(root, tmp_path):
    new = _copy(root, tmp_path)
    path = sorted((new / NAME / "stereo" / "centre").glob("*.png"))[5]
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(path), cv2.cvtColor(raw, BAYER_TO_RGB))  # a demosaiced image where the raw one belongs
    store = _open(new)
    with pytest.raises(DataError, match=rf"{path.name}: not a raw Bayer image \(3 channels"):
        store.frame(5)
    path.write_bytes(b"not a png")
    with pytest.raises(DataError, match=rf"{path.name}: corrupt or unreadable image"):
        store.image(5)


def test_corrupt_scans_are_skipped_and_counted(root, tmp_path):
    new = _copy(root, tmp_path)
    scans = sorted((new / NAME / "lms_front").glob("*.bin"))
    for p in scans[40:43]:
        p.write_bytes(p.read_bytes()[:-5])  # truncated: not float64 triples
    store = _open(new, size=(80, 60))
    assert store.summary[0]["lms_front_corrupt"] == 3
    assert (store.frame(0).depth > 0).sum() > 0


def test_bad_settings_and_lut_size(root, tmp_path):
    with pytest.raises(ConfigError, match="lidar"):
        _open(root, lidar="velodyne")
    with pytest.raises(ConfigError, match="lidar_poses"):
        _open(root, lidar_poses="gps")
    new = _copy(root, tmp_path)
    lut = new / "models" / "stereo_narrow_left_distortion_lut.bin"
    lut.write_bytes(lut.read_bytes()[:-16])
    with pytest.raises(DataError, match="distortion_lut.bin: undistortion LUT has"):
        _open(new)


def test_prepare_image_at_the_native_size_is_the_lut_lookup():
    rng = np.random.default_rng(1)
    raw = (rng.random((48, 64)) * 255).astype(np.uint8)
    from photoloc.data.camera import Intrinsics
    from photoloc.data.robotcar import CameraModel

    u, v = np.meshgrid(np.arange(64, dtype=np.float32), np.arange(48, dtype=np.float32))
    model = CameraModel(Intrinsics(50, 50, 31.5, 23.5, 64, 48), np.eye(4), u + 2.0, v + 1.0)  # a shift
    out = prepare_image(raw, model, 64, 48)
    rgb = cv2.cvtColor(raw, BAYER_TO_RGB)
    np.testing.assert_array_equal(out[:-1, :-2], rgb[1:, 2:])
    assert (out[-1] == 0).all()  # outside the distorted image: black, as the SDK's map_coordinates


# --- train / eval --------------------------------------------------------------------------------------------
def test_photoloc_train_and_eval_on_robotcar(root, tmp_path):
    from photoloc.cli import main

    run = tmp_path / "run"
    args = [
        "train",
        "--data",
        str(root),
        "--dataset",
        "robotcar",
        "--preset",
        "paper",
        "--out",
        str(run),
        f"data.train_split={NAME}",
        f"data.val_split={OTHER}",
        "data.width=64",
        "data.height=48",
        f"data.cache_dir={tmp_path / 'cache'}",
        "data.robotcar.stride=2",
        "model.backbone=resnet18",
        "model.pretrained=none",
        "optim.epochs=1",
        "optim.batch_pairs=4",
        "runtime.val_every=0",
        "runtime.progress=false",
        "runtime.threads=1",
    ]
    assert main(args) == 0
    import json

    metrics = json.loads((run / "eval" / "metrics.json").read_text())
    assert metrics["frames"] == 6  # 12 test images, every 2nd
    assert main(["eval", "--run", str(run), "--split", "train"]) == 0
    assert json.loads((run / "eval-train" / "metrics.json").read_text())["frames"] == 12
    with pytest.raises(ConfigError, match="data.dataset"):
        from photoloc.train import resolve_config

        resolve_config("paper", overrides=["data.dataset=kitti"])


def test_the_cpu_preset_trains_on_robotcar_with_views_from_lidar_depth(root, tmp_path, capsys):
    """The cpu preset renders novel views (data.views_share=0.5) from whatever depth the frames have: on a
    traversal that is sparse LIDAR, so training says how much of each view a source saw (the rest is inpainted),
    and the run trains and evaluates."""
    import re

    from photoloc.cli import main

    run = tmp_path / "run"
    assert main(["train", "--data", str(root), "--dataset", "robotcar", "--preset", "cpu", "--out", str(run),
                 f"data.train_split={NAME}", f"data.val_split={OTHER}", "data.width=64", "data.height=48",
                 f"data.cache_dir={tmp_path / 'cache'}", "optim.epochs=1", "optim.batch_pairs=4",
                 "runtime.val_every=0", "runtime.progress=false", "runtime.threads=1"]) == 0
    out = capsys.readouterr().out
    seen = re.search(r"novel views: (\d+) pairs, rendered in [\d.]+ s; median (\d+) % of a view's pixels seen", out)
    assert seen, out
    assert int(seen.group(1)) == 23 and 5 <= int(seen.group(2)) <= 95  # 24 frames -> 23 pairs; partly seen
    assert json.loads((run / "eval" / "metrics.json").read_text())["frames"] == 12  # the other traversal


def test_ins_columns_by_name_else_by_the_sdks_positions(root, tmp_path):
    from photoloc.data.robotcar import read_ins

    src = root / NAME / "gps" / "ins.csv"
    ref = read_ins(src)
    lines = src.read_text().splitlines()
    renamed = tmp_path / "ins.csv"
    renamed.write_text("\n".join([",".join(f"c{k}" for k in range(15))] + lines[1:]) + "\n")
    np.testing.assert_array_equal(read_ins(renamed).poses, ref.poses)
    short = tmp_path / "short.csv"
    short.write_text("a,b,c\n1,2,3\n4,5,6\n")
    with pytest.raises(DataError, match=r"short\.csv: INS file .* header lacks"):
        read_ins(short)
