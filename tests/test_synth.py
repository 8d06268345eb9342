"""photoloc.data.synth: exact geometry, determinism, the 7-Scenes layout on disk, motion statistics,
train/test overlap, sensor options (Kinect-like, LIDAR), lighting change, texture richness and the CLI."""

from __future__ import annotations

import hashlib
import io
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from scipy import ndimage
from scipy.spatial.transform import Rotation

from photoloc.cli import main
from photoloc.data.camera import load_calibration
from photoloc.data.frames import FrameSettings
from photoloc.data.images import read_color
from photoloc.data.sevenscenes import list_frames, load_frame, read_depth_mm, read_pose
from photoloc.data.synth import SYNTH_JSON, SynthConfig, SyntheticScene, read_synth_info, write_scene
from photoloc.data.synth.motion import rotation_ypr
from photoloc.data.synth.png import encode_png
from photoloc.errors import ConfigError, DataError
from photoloc.poses import pose_error

REPO = Path(__file__).resolve().parents[1]
SMALL = SynthConfig(width=160, height=120, sequences=3, frames=6)


@pytest.fixture(scope="module")
def room() -> SyntheticScene:
    """The default indoor scene at 160x120 (geometry and trajectories do not depend on the size)."""
    return SyntheticScene(SynthConfig(width=160, height=120), seed=0)


@pytest.fixture(scope="module")
def street() -> SyntheticScene:
    return SyntheticScene(SynthConfig(width=320, height=240, outdoor=True, sequences=2, frames=60), seed=0)


def pixel_grid(w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    return u, v


def warp_points(depth: np.ndarray, K: np.ndarray, pose_a: np.ndarray, pose_b: np.ndarray):
    """Back-project every pixel of view a with its depth, move it by the true relative pose into view b
    (eq. 1-2 of the paper) and project: (u_b, v_b, z_b, valid) as flat arrays."""
    h, w = depth.shape
    u, v = pixel_grid(w, h)
    z = depth.astype(np.float64).ravel()
    x = np.stack([(u.ravel() - K[0, 2]) / K[0, 0] * z, (v.ravel() - K[1, 2]) / K[1, 1] * z, z])
    T = np.linalg.inv(pose_b) @ pose_a  # camera a -> camera b
    xb = T[:3, :3] @ x + T[:3, 3:4]
    ub = K[0, 0] * xb[0] / xb[2] + K[0, 2]
    vb = K[1, 1] * xb[1] / xb[2] + K[1, 2]
    valid = (z > 0) & (xb[2] > 0) & (ub >= 0) & (ub <= w - 1) & (vb >= 0) & (vb <= h - 1)
    return ub, vb, xb[2], valid


def bilinear(img: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Bilinear samples of an HxW or HxWxC array at continuous pixel positions."""
    chans = img[..., None] if img.ndim == 2 else img
    out = np.stack([ndimage.map_coordinates(chans[..., c].astype(np.float64), [v, u], order=1)
                    for c in range(chans.shape[2])], axis=-1)
    return out[..., 0] if img.ndim == 2 else out


# --- exact geometry -------------------------------------------------------------------------------------
def test_exact_geometry_warp_lands_on_the_same_surface_points(room):
    """Frame t-1 back-projected with its depth and moved by the true relative pose lands on frame t's
    surface: depth agrees to well under 1 mm and colours agree, on the pixels visible in both."""
    K = room.K
    traj = room.trajectories()[0]
    for t in (1, 40, 120):
        rgb_a, depth_a = room.render(traj[t - 1])
        rgb_b, depth_b = room.render(traj[t])
        ub, vb, zb, valid = warp_points(depth_a, K, traj[t - 1], traj[t])
        # exact check: cast frame t's rays through the warped (sub-pixel) positions
        _, z_cast = room.render_points(traj[t], np.stack([ub[valid], vb[valid]], axis=1))
        visible = np.abs(z_cast - zb[valid]) < 1e-3
        assert visible.mean() > 0.9  # a 1 cm step hides (occludes) few points
        err = np.abs(z_cast - zb[valid])[visible]
        assert np.median(err) < 1e-5 and np.percentile(err, 99) < 2e-4

        # against frame t's depth IMAGE: inverse depth is affine on a plane, so its bilinear
        # interpolation is exact where the 3x3 neighbourhood is planar (second differences ~ 0)
        inv_b = np.where(depth_b > 0, 1.0 / np.maximum(depth_b, 1e-9), 0.0)
        d2u = np.abs(np.diff(inv_b, 2, axis=1))
        d2v = np.abs(np.diff(inv_b, 2, axis=0))
        planar = np.zeros_like(inv_b, bool)
        planar[1:-1, 1:-1] = (d2u[1:-1] < 1e-5) & (d2v[:, 1:-1] < 1e-5)
        iu, iv = np.rint(ub[valid]).astype(int), np.rint(vb[valid]).astype(int)
        ok = planar[iv, iu]
        z_img = 1.0 / bilinear(inv_b, ub[valid][ok], vb[valid][ok])
        d_err = np.abs(z_img - zb[valid][ok])
        assert ok.mean() > 0.5
        assert (d_err < 1e-3).mean() > 0.95 and np.median(d_err) < 2e-4

        # colours at corresponding pixels: frame t sampled at the warped positions vs frame t-1
        c_b = bilinear(rgb_b, ub[valid][ok], vb[valid][ok])
        c_a = rgb_a.reshape(-1, 3)[valid][ok].astype(np.float64)
        photo = np.abs(c_b - c_a).mean()
        # the same warp with a pose 1 cm / 0.5 deg off must look clearly worse
        wrong = traj[t].copy()
        wrong[:3, 3] += [0.01, 0.0, 0.0]
        wrong[:3, :3] = wrong[:3, :3] @ Rotation.from_euler("y", 0.5, degrees=True).as_matrix()
        ub2, vb2, _, valid2 = warp_points(depth_a, K, traj[t - 1], wrong)
        both = valid & valid2
        c_wrong = bilinear(rgb_b, ub2[both], vb2[both])
        photo_wrong = np.abs(c_wrong - rgb_a.reshape(-1, 3)[both]).mean()
        assert photo < 2.5, photo  # bilinear resampling of 8-bit images: ~1 level
        assert photo_wrong > 2 * photo, (photo, photo_wrong)


def test_surface_colour_is_view_independent():
    """Without mipmaps a surface point has the same (unrounded) colour from two different views."""
    room = SyntheticScene(SynthConfig(width=160, height=120, mipmap=False), seed=0)
    traj = room.trajectories()[1]
    a, b = traj[10], traj[30]
    h, w = 120, 160
    u, v = pixel_grid(w, h)
    uv = np.stack([u.ravel(), v.ravel()], axis=1)[::7]
    col_a, z_a = room.render_points(a, uv)
    x = np.stack([(uv[:, 0] - room.K[0, 2]) / room.K[0, 0] * z_a, (uv[:, 1] - room.K[1, 2]) / room.K[1, 1] * z_a, z_a])
    T = np.linalg.inv(b) @ a
    xb = T[:3, :3] @ x + T[:3, 3:4]
    uvb = np.stack([room.K[0, 0] * xb[0] / xb[2] + room.K[0, 2], room.K[1, 1] * xb[1] / xb[2] + room.K[1, 2]], 1)
    col_b, z_b = room.render_points(b, uvb)
    same = (np.abs(z_b - xb[2]) < 1e-3) & (xb[2] > 0)
    assert same.mean() > 0.5
    assert np.abs(col_a[same] - col_b[same]).max() < 0.05  # on the 0..255 scale, float32 round-off only


def test_depth_is_z_not_ray_length(room):
    """Looking straight up at the flat ceiling (z = 2.5 m) from z = 1.3 m: every pixel's depth is 1.2 m,
    although the rays to the image corners are ~18 % longer."""
    pose = np.eye(4)
    pose[:3, :3] = rotation_ypr(0.0, np.pi / 2 - 1e-9, 0.0)[0]
    pose[:3, 3] = [0.0, 0.0, 1.3]
    _, depth = room.render(pose)
    np.testing.assert_allclose(depth, 1.2, atol=2e-6)
    corner = np.array([-room.K[0, 2] / room.K[0, 0], -room.K[1, 2] / room.K[1, 1], 1.0])
    assert np.linalg.norm(corner) * 1.2 > 1.2 * 1.15


# --- on disk ----------------------------------------------------------------------------------------------
def test_written_scene_is_a_readable_7scenes_scene(tmp_path):
    config = SynthConfig(width=160, height=120, sequences=3, frames=5, test_sequences=(2,))
    path = write_scene(tmp_path, "synthroom", config, seed=3)
    assert path == tmp_path / "synthroom"
    assert (path / "TrainSplit.txt").read_text() == "sequence1\nsequence3\n"
    assert (path / "TestSplit.txt").read_text() == "sequence2\n"
    scene = SyntheticScene(config, seed=3)
    trajs = scene.trajectories()
    cal = load_calibration(path)
    assert cal.depth_registered and cal.color.size == (160, 120)
    np.testing.assert_array_equal(cal.color.matrix(), scene.K)
    train, test = list_frames(tmp_path, "synthroom", "train"), list_frames(tmp_path, "synthroom", "test")
    assert [r.name for r in test] == [f"seq-02/frame-{i:06d}" for i in range(5)]
    assert len(train) == 10
    rec = test[3]
    with Image.open(rec.color_path) as im:
        assert (im.mode, im.size) == ("RGB", (160, 120))
    with Image.open(rec.depth_path) as im:
        assert im.mode.startswith("I;16")
    pose = read_pose(rec.pose_path)
    np.testing.assert_array_equal(pose, trajs[1][3])  # %.18e text round-trips float64 exactly
    rgb, depth = scene.render(trajs[1][3], sequence=1)
    np.testing.assert_array_equal(read_color(rec.color_path), rgb)
    mm = read_depth_mm(rec.depth_path).astype(np.float64)
    assert np.abs(mm - depth * 1000.0).max() <= 0.5 + 1e-3  # uint16 mm of z, rounded
    frame = load_frame(rec, settings=FrameSettings(width=160, height=120))
    np.testing.assert_array_equal(frame.pose, trajs[1][3])  # registered depth: the pose is kept
    np.testing.assert_array_equal(frame.K, scene.K)
    info = read_synth_info(path)
    assert info["seed"] == 3 and [s["split"] for s in info["sequences"]] == ["train", "test", "train"]
    assert all(s["depth_coverage"] == 1.0 for s in info["sequences"])
    assert info["config"] == config.to_dict()  # the settings read back compare equal (nested tuples as lists)


def _digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_same_seed_gives_identical_files_and_another_seed_differs(tmp_path):
    config = SynthConfig(width=96, height=72, sequences=2, frames=3, kinect_depth=True, lighting_change=True)
    a = _digest(write_scene(tmp_path / "a", "s", config, seed=5))
    b = _digest(write_scene(tmp_path / "b", "s", config, seed=5))
    c = _digest(write_scene(tmp_path / "c", "s", config, seed=6))
    assert a == b
    assert len(a) == 2 + 1 + 1 + 2 * 3 * 3  # splits, camera.json, synth.json, frames
    changed = [k for k in a if a[k] != c[k]]
    assert any(k.endswith(".color.png") for k in changed) and any(k.endswith(".pose.txt") for k in changed)
    assert any(k.endswith(".depth.png") for k in changed)


def test_overwrite_rules(tmp_path):
    write_scene(tmp_path, "s", SMALL, seed=0)
    with pytest.raises(DataError, match="already exists"):
        write_scene(tmp_path, "s", SMALL, seed=0)
    path = write_scene(tmp_path, "s", SynthConfig(width=64, height=48, sequences=2, frames=2), seed=1,
                       overwrite=True)
    assert sorted(p.name for p in path.iterdir() if p.name.startswith("seq-")) == ["seq-01", "seq-02"]
    assert len(list((path / "seq-01").iterdir())) == 6  # no stale frames of the first scene
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("precious")
    with pytest.raises(DataError, match="not made by photoloc synth"):
        write_scene(tmp_path, "mine", SMALL, overwrite=True)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "precious"
    assert not list(tmp_path.glob(".*partial*"))


def test_png_writer_round_trips_through_pillow():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)
    mm = rng.integers(0, 65536, (37, 53), dtype=np.uint16)
    grey = rng.integers(0, 256, (5, 7), dtype=np.uint8)
    for img in (rgb, mm, grey):
        for level in (0, 1, 3):
            with Image.open(io.BytesIO(encode_png(img, level))) as im:
                np.testing.assert_array_equal(np.array(im), img)
    with pytest.raises(DataError):
        encode_png(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(DataError):
        encode_png(np.zeros((0, 4), np.uint8))
    with pytest.raises(DataError, match="level"):
        encode_png(grey, 9)


# --- motion -------------------------------------------------------------------------------------------------
def _steps(traj: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return pose_error(traj[1:], traj[:-1])


def test_handheld_motion_speed_is_7scenes_like(room):
    trajs = room.trajectories()
    assert len(trajs) == 4 and all(t.shape == (200, 4, 4) for t in trajs)
    lo, hi = room.layout.region
    for traj in trajs:
        R = traj[:, :3, :3]
        np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
        assert np.all(traj[:, :3, 3] >= lo - 1e-9) and np.all(traj[:, :3, 3] <= hi + 1e-9)
        dt, dr = _steps(traj)
        assert 0.007 < np.median(dt) < 0.015, np.median(dt)      # ~1 cm per frame
        assert 0.8 < np.median(dr) < 2.0, np.median(dr)          # ~1-2 deg per frame
        assert dt.max() < 0.04 and dr.max() < 10.0               # no jumps
        acc = np.linalg.norm(np.diff(traj[:, :3, 3], 2, axis=0), axis=1)
        assert np.median(acc) < 0.15 * np.median(dt)             # smooth, not jittery
        # the camera looks at the room's content, not at the ceiling: forward axis mostly level/down
        assert np.all(traj[:, 2, 2] < np.sin(np.deg2rad(25)))


def test_train_and_test_sequences_cover_the_same_space(room):
    trajs = room.trajectories()
    train, test = room.split()
    assert (train, test) == ([1, 2, 3], [4])
    tr = np.concatenate([trajs[s - 1] for s in train])
    te = np.concatenate([trajs[s - 1] for s in test])
    dist, ang = pose_error(te[:, None], tr[None, :])
    near = (dist < 0.3) & (ang < 30.0)
    assert near.any(axis=1).mean() > 0.9        # nearly every test frame has a training frame nearby
    assert np.median(dist.min(axis=1)) < 0.2    # 7-Scenes sample: 0.13-0.17 m
    # ... but the recordings are separate: no test pose is a copy of a training pose
    assert dist.min() > 1e-4


def test_vehicle_motion(street):
    for traj in street.trajectories():
        dt, dr = _steps(traj)
        loop = street.layout.route
        perimeter = np.linalg.norm(np.diff(np.vstack([loop, loop[:1]]), axis=0), axis=1).sum()
        assert abs(dt.sum() - perimeter * (len(traj) - 1) / len(traj)) < 0.1 * perimeter
        assert np.all(np.abs(traj[:, 2, 3] - 1.5) < 0.1)     # camera height on a car
        vel = np.diff(traj[:, :2, 3], axis=0)
        fwd = traj[:-1, :2, 2] / np.linalg.norm(traj[:-1, :2, 2], axis=1, keepdims=True)
        heading_err = np.degrees(np.arccos(np.clip((vel * fwd).sum(1) / np.linalg.norm(vel, axis=1), -1, 1)))
        assert np.median(heading_err) < 3.0                   # looks where it drives


# --- sensors and lighting ------------------------------------------------------------------------------------
def test_kinect_depth_has_noise_growing_with_z_holes_at_edges_and_a_max_range():
    clean = SyntheticScene(SynthConfig(width=320, height=240), seed=1)
    kin = SyntheticScene(SynthConfig(width=320, height=240, kinect_depth=True), seed=1)
    errs_near, errs_far, edge_hole, flat_hole, hole_frac = [], [], [], [], []
    for i in (0, 50, 100, 150):
        _, exact, _ = clean.frame(0, i)
        _, noisy, _ = kin.frame(0, i)
        valid = noisy > 0
        assert noisy[exact > kin.config.kinect.max_range_m].max(initial=0) == 0
        err = (noisy - exact)[valid]
        z = exact[valid]
        errs_near.append(err[(z > 0.8) & (z < 1.4)])
        errs_far.append(err[z > 1.9])
        jump = (ndimage.maximum_filter(exact, 3) - ndimage.minimum_filter(exact, 3)) > 0.1
        edge_hole.append((~valid)[jump].mean())
        flat_hole.append((~valid)[~ndimage.binary_dilation(jump, iterations=3)].mean())
        hole_frac.append((~valid).mean())
    near, far = np.concatenate(errs_near), np.concatenate(errs_far)
    assert 0.0005 < near.std() < 0.004 and far.std() > 1.5 * near.std()  # sigma = 1.2 mm + 1.9 mm (z-0.4)^2
    assert abs(np.median(near)) < 0.001                                   # unbiased
    assert np.mean(edge_hole) > 0.3 and np.mean(edge_hole) > 5 * np.mean(flat_hole)
    assert 0.005 < np.mean(hole_frac) < 0.3


def test_kinect_noise_is_seeded_per_frame():
    kin = SyntheticScene(SynthConfig(width=96, height=72, kinect_depth=True), seed=2)
    a, b = kin.frame(1, 3)[1], kin.frame(1, 3)[1]
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, kin.frame(1, 4)[1])


def test_lighting_change_per_sequence():
    lit = SyntheticScene(SynthConfig(width=160, height=120, lighting_change=True), seed=0)
    flat = SyntheticScene(SynthConfig(width=160, height=120), seed=0)
    pose = lit.trajectories()[0][20]
    images = [lit.render(pose, sequence=k) for k in range(4)]
    for k in range(1, 4):
        np.testing.assert_array_equal(images[k][1], images[0][1])      # same geometry
        diff = np.abs(images[k][0].astype(int) - images[0][0].astype(int)).mean()
        assert diff > 4.0, diff                                          # a visible change
    np.testing.assert_array_equal(flat.render(pose, sequence=0)[0], flat.render(pose, sequence=3)[0])
    # within one sequence the lighting is constant: the written frames match render(pose, sequence)
    np.testing.assert_array_equal(lit.frame(2, 20)[0], lit.render(lit.trajectories()[2][20], sequence=2)[0])


def test_outdoor_variant_has_sparse_lidar_depth_and_sky(street):
    traj = street.trajectories()[0]
    coverage, sky_frac, sky_top = [], [], []
    for i in range(0, 60, 10):
        rgb, depth, pose = street.frame(0, i)
        _, exact = street.render(pose)
        valid = depth > 0
        coverage.append(valid.mean())
        assert depth.max() < 20.0
        sky = exact == 0                               # sky: no depth
        sky_frac.append(sky.mean())
        sky_top.append(sky[:24].mean() > 2 * sky[-120:].mean())
        if sky.any():
            col = rgb[sky].astype(float)
            assert col[:, 2].mean() > col[:, 0].mean()  # blue-ish
        # LIDAR hits lie on the rendered surfaces except where the LIDAR sees past a foreground edge
        agree = np.abs(depth[valid] - exact[valid]) < 0.15
        assert agree.mean() > 0.8
    assert 0.005 < np.mean(coverage) < 0.05 and max(coverage) < 0.05
    assert np.mean(sky_frac) > 0.03 and np.mean(sky_top) > 0.6  # sky in most views, at the top
    np.testing.assert_array_equal(traj[0], street.frame(0, 0)[2])


# --- textures -------------------------------------------------------------------------------------------
def _gradient_stats(rgb: np.ndarray) -> tuple[float, float]:
    g = np.asarray(Image.fromarray(rgb).convert("L").resize((320, 240), Image.BILINEAR), np.float32) / 255
    mag = np.hypot(ndimage.sobel(g, 1), ndimage.sobel(g, 0)) / 8
    weak = ndimage.uniform_filter(mag, 15) < 0.004
    return float(mag.mean()), float(weak.mean())


@pytest.fixture(scope="module")
def synth_texture_stats():
    scene = SyntheticScene(SynthConfig(width=320, height=240), seed=0)
    trajs = scene.trajectories()
    return np.array([_gradient_stats(scene.render(trajs[k][i])[0]) for k in range(4) for i in (0, 70, 140)])


def test_textures_are_rich_with_some_weak_surfaces(synth_texture_stats):
    grad, weak = synth_texture_stats[:, 0], synth_texture_stats[:, 1]
    assert np.median(grad) > 0.012          # mean |gradient| per pixel (grey 0..1 at 320x240)
    assert grad.std() > 0.002               # views differ in content
    assert 0.005 < np.median(weak) < 0.5    # weakly textured areas exist, as in offices


@pytest.mark.real_data
def test_texture_richness_is_comparable_to_real_7scenes(synth_texture_stats, sample_root):
    frames = sorted((sample_root / "redkitchen").glob("seq-0*/frame-*.color.jpg"))[::70]
    real = np.array([_gradient_stats(read_color(f)) for f in frames])
    assert np.median(synth_texture_stats[:, 0]) > 0.6 * np.median(real[:, 0])


def test_a_rolling_shutter_sees_each_band_of_rows_at_its_own_instant():
    """readout_s 20 ms: the top band is the view from the pose 10 ms before the frame's (interpolated between the
    frames' poses), the middle rows that of the frame's own pose; the depth and the recorded pose are the global
    shutter's."""
    from photoloc.data.synth import FPS, ROLLING_BAND
    from photoloc.poses import interpolate_poses

    rolling = SyntheticScene(SynthConfig(width=160, height=120, sequences=2, frames=12, readout_s=0.02), seed=0)
    still = SyntheticScene(SynthConfig(width=160, height=120, sequences=2, frames=12), seed=0)
    rgb, depth, pose = rolling.frame(0, 6)
    rgb0, depth0, pose0 = still.frame(0, 6)
    assert np.array_equal(depth, depth0) and np.array_equal(pose, pose0)
    traj = still.trajectories()[0]
    assert pose_error(traj[5], traj[7])[1] > 1.0  # the camera turns: the shutter shows
    top = 6 / FPS + 0.02 * ((ROLLING_BAND - 1) / 2 - (120 - 1) / 2) / 120
    _, at = interpolate_poses(np.arange(12) / FPS, traj, [top])
    seen = still.render(at[0], 0)[0][:ROLLING_BAND]
    assert np.abs(seen.astype(int) - rgb[:ROLLING_BAND].astype(int)).max() <= 1  # rounding
    diff = np.abs(rgb.astype(int) - rgb0.astype(int)).mean(axis=(1, 2))
    band = lambda v: diff[v:v + ROLLING_BAND].mean()  # noqa: E731
    assert band(56) < 0.2 * band(0) and band(56) < 0.2 * band(112), diff  # the middle band: the frame's instant
    assert np.array_equal(SyntheticScene(SynthConfig(width=160, height=120, sequences=2, frames=12, readout_s=0.0),
                                         seed=0).frame(0, 6)[0], rgb0)


# --- config, bad input, CLI ------------------------------------------------------------------------------
@pytest.mark.parametrize("kwargs", [dict(width=0), dict(sequences=1), dict(frames=-3), dict(test_sequences=(5,)),
                                    dict(sequences=2, test_sequences=(1, 2)), dict(step_m=0.0),
                                    dict(png_compress_level=4), dict(focal_px=-1.0),
                                    dict(readout_s=-0.01), dict(readout_s=0.05), dict(readout_s=True)])
def test_bad_config_is_a_config_error(kwargs):
    with pytest.raises(ConfigError):
        SynthConfig(**kwargs)


def test_bad_pose_and_name(room, tmp_path):
    bad = np.eye(4)
    bad[0, 0] = np.nan
    with pytest.raises(DataError, match="finite"):
        room.render(bad)
    with pytest.raises(DataError, match="rotation"):
        room.render(np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ConfigError):
        write_scene(tmp_path, "../evil", SMALL)
    with pytest.raises(ConfigError):
        SyntheticScene(SMALL, seed=-1)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(DataError, match="afile"):
        write_scene(tmp_path / "afile", "s", SMALL)


def test_cli_end_to_end(tmp_path, capsys):
    rc = main(["synth", str(tmp_path), "--scene", "demo", "--seed", "4", "--width", "96", "--height", "72",
               "--sequences", "3", "--frames", "4", "--kinect-depth", "--lighting-change"])
    out = capsys.readouterr().out
    assert rc == 0
    assert str((tmp_path / "demo").resolve()) in out
    assert "train: sequence1 (4 frames), sequence2 (4 frames); 8 frames" in out
    assert "test : sequence3 (4 frames); 4 frames" in out
    assert "96x72" in out and "frames/s" in out and "depth coverage" in out
    assert read_synth_info(tmp_path / "demo")["config"]["kinect_depth"] is True
    rc = main(["synth", str(tmp_path), "--scene", "demo", "--frames", "2"])
    assert rc == 2 and "already exists" in capsys.readouterr().err


def test_cli_runs_as_a_program(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "photoloc.cli", "synth", str(tmp_path), "--scene", "street",
                           "--outdoor", "--width", "128", "--height", "96", "--sequences", "2", "--frames", "3"],
                          capture_output=True, text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "outdoor street loop" in proc.stdout
    assert (tmp_path / "street" / SYNTH_JSON).is_file()
    assert len(list_frames(tmp_path, "street", "all")) == 6
