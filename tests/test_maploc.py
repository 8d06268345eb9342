"""photoloc.maploc: features and lifting, PnP, the map format and its damage checks, the localizer's
stages and fallbacks, the CLI (`map build`, `localize --map`, `eval --map`)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from photoloc.cli import main
from photoloc.data.cache import FrameStore
from photoloc.data.frames import FrameSettings
from photoloc.data.synth import SynthConfig, write_scene
from photoloc.errors import ConfigError, DataError
from photoloc.maploc import FeatureConfig, LocalizerConfig, Map, MapConfig, MapLocalizer, build_map
from photoloc.maploc.features import extract, lift, match, sift
from photoloc.maploc.localizer import solve_pnp
from photoloc.maploc.map import select_keyframes
from photoloc.poses import pose_error

W, H = 320, 240


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> tuple[Path, str]:
    root = tmp_path_factory.mktemp("maploc") / "data"
    write_scene(root, "room", SynthConfig(width=W, height=H, sequences=2, frames=24, test_sequences=(2,)), seed=0)
    return root, "room"


@pytest.fixture(scope="module")
def train_store(scene, tmp_path_factory) -> FrameStore:
    root, name = scene
    return FrameStore.open(root, name, "train", FrameSettings(W, H), cache_dir=tmp_path_factory.mktemp("cache"),
                           progress=False)


@pytest.fixture(scope="module")
def scene_map(train_store, tmp_path_factory) -> Map:
    """Every second training frame is a keyframe: the odd frames are queries the map has not seen."""
    return build_map(train_store, tmp_path_factory.mktemp("map") / "room.map", MapConfig(every=2), progress=False)


# --- features -----------------------------------------------------------------------------------------
def test_lift_inverts_projection_and_drops_depth_edges():
    K = np.array([[200.0, 0, 79.5], [0, 200.0, 59.5], [0, 0, 1]])
    depth = np.full((120, 160), 2.0, np.float32)
    depth[:, 80:] = 4.0  # a depth edge at u = 79.5
    c2w = np.eye(4)
    c2w[:3, :3] = Rotation.from_euler("xyz", [5, -10, 3], degrees=True).as_matrix()
    c2w[:3, 3] = [0.3, -0.2, 1.0]
    uv = np.array([[10.2, 20.7], [60.0, 100.0], [79.6, 50.0], [80.4, 50.0], [150.0, 5.0]], np.float32)
    keep, xyz = lift(uv, depth, K, c2w)
    assert keep.tolist() == [True, True, False, False, True]
    w2c = np.linalg.inv(c2w)
    cam = xyz @ w2c[:3, :3].T + w2c[:3, 3]
    # the depth of the nearest pixel, the exact ray of the keypoint
    assert np.allclose(cam[:, 2], [2.0, 2.0, 4.0], atol=1e-5)
    proj = cam @ K.T
    assert np.allclose(proj[:, :2] / proj[:, 2:], uv[keep], atol=1e-3)


def test_extract_and_match_find_a_shifted_image(train_store):
    image = train_store.frame(0).image
    a = extract(image)
    b = extract(np.ascontiguousarray(np.roll(image, 7, axis=1)))
    assert len(a.keypoints) > 30 and a.descriptors.shape[1] == 128
    assert np.allclose(np.linalg.norm(a.descriptors, axis=1), 1.0, atol=1e-4)  # RootSIFT is unit length
    iq, idb = match(b.descriptors, a.descriptors, ratio=0.8, mutual=True)
    shift = b.keypoints[iq] - a.keypoints[idb]
    inside = b.keypoints[iq, 0] > 10
    assert inside.sum() > 20 and np.median(shift[inside, 0]) == pytest.approx(7.0, abs=0.05)
    black = extract(np.zeros((H, W, 3), np.uint8))
    assert len(black.keypoints) == 0 and match(black.descriptors, a.descriptors)[0].size == 0


def _opencv_matches(query, database, ratio, mutual):
    """The rule `match` implements, with OpenCV's brute-force matcher (the reference)."""
    bf = cv2.BFMatcher(cv2.NORM_L2)
    pairs = [p for p in bf.knnMatch(query, database, k=2) if p[0].distance < ratio * p[1].distance]
    out = {(p[0].queryIdx, p[0].trainIdx) for p in pairs}
    if mutual:
        out = {(q, d) for q, d in out if bf.match(database[d:d + 1], query)[0].trainIdx == q}
    return out


@pytest.mark.parametrize("mutual", [False, True])
def test_match_is_opencvs_ratio_test(train_store, mutual, monkeypatch):
    """The matrix-product matcher finds the matches of OpenCV's knnMatch + ratio test (+ cross check) on the
    SIFT of two frames, and blocks over the query rows give the same answer."""
    a = extract(train_store.frame(0).image)
    b = extract(train_store.frame(3).image)
    iq, idb = match(b.descriptors, a.descriptors, ratio=0.8, mutual=mutual)
    assert np.all(np.diff(iq) > 0) and iq.dtype == idb.dtype == np.int64
    found = set(zip(iq.tolist(), idb.tolist()))
    assert len(found) > 20 and found == _opencv_matches(b.descriptors, a.descriptors, 0.8, mutual)
    import photoloc.maploc.features as features

    monkeypatch.setattr(features, "_MATCH_BLOCK", 7 * len(a.descriptors))  # query blocks of 7 rows
    blocked = match(b.descriptors, a.descriptors, ratio=0.8, mutual=mutual)
    assert np.array_equal(blocked[0], iq) and np.array_equal(blocked[1], idb)
    twice = np.concatenate([a.descriptors] * 2)  # every candidate twice: no ratio test passes
    assert match(b.descriptors, twice)[0].size == 0


# --- PnP ----------------------------------------------------------------------------------------------
def test_pnp_recovers_exact_pose_below_a_millimetre_with_outliers():
    rng = np.random.default_rng(0)
    K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, :3] = Rotation.from_euler("xyz", [10, 25, -5], degrees=True).as_matrix()
    c2w[:3, 3] = [0.5, -0.3, 0.2]
    cam = np.stack([rng.uniform(-1.5, 1.5, 300), rng.uniform(-1, 1, 300), rng.uniform(1, 4, 300)], 1)
    world = cam @ c2w[:3, :3].T + c2w[:3, 3]
    uv = cam[:, :2] / cam[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    uv[:90] = rng.uniform([0, 0], [640, 480], (90, 2))  # 30 % outliers
    est, inliers = solve_pnp(uv, world, K, (640, 480))
    t, r = pose_error(est, c2w)
    assert t < 1e-3 and r < 0.01
    assert inliers[90:].all() and inliers[:90].mean() < 0.1
    none, mask = solve_pnp(uv[:10], world[:10], K, (640, 480), min_inliers=20)
    assert none is None and not mask.any()


def test_pnp_refined_with_a_tight_loss_is_pulled_less_by_points_with_wrong_3d():
    """150 points of a wall 2 m away seen 3 cm / 2 deg apart, 0.1 px noise; a sixth of them 8 mm off in 3D (the
    mixed pixels of a depth edge: ~2 px, inside the 3 px bar). PoseLib's own refinement (its Cauchy scale follows
    the bar) leaves the pose ~4 mm off; refined once more at 0.5 px (refine_px) it is half as far."""
    rng = np.random.default_rng(0)
    K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
    c2w = np.eye(4)
    c2w[:3, :3] = Rotation.from_euler("xyz", [0, 2, 0], degrees=True).as_matrix()
    c2w[:3, 3] = [0.03, 0.0, 0.0]
    uv0 = rng.uniform([170, 90], [470, 390], (150, 2))
    z = 2.0 + rng.normal(0, 0.002, 150)
    world = np.c_[(uv0 - K[:2, 2]) / 525.0 * z[:, None], z]
    cam = (world - c2w[:3, 3]) @ c2w[:3, :3]
    uv = cam[:, :2] / cam[:, 2:] * 525.0 + K[:2, 2] + rng.normal(0, 0.1, (150, 2))
    world[:25, 0] += 0.008
    plain, inliers = solve_pnp(uv, world, K, (640, 480), 3.0)
    tight, inliers_tight = solve_pnp(uv, world, K, (640, 480), 3.0, refine_px=0.5)
    t_plain, r_plain = pose_error(plain, c2w)
    t_tight, r_tight = pose_error(tight, c2w)
    assert inliers.all() and inliers_tight.all()  # the wrong points are inliers: only the loss tells them apart
    assert t_plain > 0.003 and t_tight < 0.6 * t_plain and r_tight < 0.6 * r_plain


# --- the map on disk ------------------------------------------------------------------------------------
def test_map_holds_keyframes_points_and_summary(scene_map, train_store):
    assert len(scene_map) == (len(train_store) + 1) // 2
    assert np.array_equal(scene_map.poses(), train_store.poses()[::2])
    assert scene_map.image_size == (W // 2, H // 2) and scene_map.source_size == (W, H)
    uv, desc, xyz = scene_map.keypoints(3)
    assert len(uv) == len(desc) == len(xyz) > 10
    image, depth, K, c2w = scene_map.keyframe(3)
    assert image.shape == (H // 2, W // 2, 3) and depth.shape == (H // 2, W // 2) and depth.max() > 0
    # stored points project onto their keypoints in their own keyframe
    w2c = np.linalg.inv(c2w)
    cam = xyz @ w2c[:3, :3].T + w2c[:3, 3]
    K_src = scene_map.source_K
    proj = cam @ K_src.T
    assert np.abs(proj[:, :2] / proj[:, 2:] - uv).max() < 0.01
    text = scene_map.summary()
    assert "keyframes" in text and "3D points" in text and "MB" in text
    Map.open(scene_map.path, verify=True)


def test_damaged_maps_are_refused_naming_the_file(scene_map, tmp_path):
    import shutil

    bad = tmp_path / "bad.map"
    shutil.copytree(scene_map.path, bad)
    data = (bad / "kp_xyz.npy").read_bytes()
    (bad / "kp_xyz.npy").write_bytes(data[: len(data) // 2])
    with pytest.raises(DataError, match="kp_xyz.npy"):
        Map.open(bad)
    manifest = json.loads((scene_map.path / "manifest.json").read_text())
    shutil.copy(scene_map.path / "kp_xyz.npy", bad / "kp_xyz.npy")
    arr = np.load(bad / "poses.npy")
    arr[0, 0, 3] += 1.0
    np.save(bad / "poses.npy", arr)  # same shape, other bytes: every open checks the digests (issue 29)
    with pytest.raises(DataError, match="poses does not match its SHA-256") as info:
        Map.open(bad)
    assert "poses.npy" in str(info.value)
    Map.open(bad, verify=False)  # only for a map the process has just written
    (bad / "manifest.json").write_text(json.dumps({**manifest, "version": 99}))
    with pytest.raises(DataError, match="version 99"):
        Map.open(bad)
    with pytest.raises(DataError, match="not a photoloc map"):
        Map.open(tmp_path)


def test_version2_keyframes_round_trip_and_are_smaller_than_version1(scene_map, train_store):
    """JPEG colour within its quantisation, PNG depth exact, the descriptors bit for bit a query's RootSIFT (the
    map stores OpenCV's uint8 SIFT); version 1's raw arrays (images uint8, depth_mm uint16, kp_desc float16)
    took > 3x the bytes."""
    from photoloc.data.depth import depth_m_to_mm, resize_depth
    from photoloc.data.frames import resize_image

    w, h = scene_map.image_size
    for j in (0, 3, len(scene_map) - 1):
        frame = train_store.frame(2 * j)
        image, depth, K, c2w = scene_map.keyframe(j)
        raw = resize_image(frame.image, w, h).astype(np.int16)
        assert image.dtype == np.uint8 and image.shape == (h, w, 3)
        err = np.abs(image - raw)
        assert err.mean() < 4.0 and np.percentile(err, 99) < 24  # JPEG q95 of a textured 160x120 image
        assert np.array_equal(scene_map.depth_mm(j), depth_m_to_mm(resize_depth(frame.depth, w, h)))
        assert depth.dtype == np.float32 and np.array_equal(depth, scene_map.depth_mm(j) / np.float32(1000))
        assert np.array_equal(c2w, frame.pose)
    uv, desc, _ = scene_map.keypoints(3)
    feats = extract(train_store.frame(6).image, FeatureConfig(**scene_map.manifest["settings"]["features"]))
    at: dict[tuple, list] = {}  # SIFT gives some locations several orientations
    for p, d in zip(feats.keypoints, feats.descriptors):
        at.setdefault(tuple(p), []).append(d)
    assert desc.dtype == np.float32 and scene_map.arrays["kp_desc"].dtype == np.uint8
    assert all(any(np.array_equal(d, q) for q in at[tuple(p)]) for p, d in zip(uv, desc))
    n, m = len(scene_map), len(scene_map.arrays["kp_xyz"])
    v1_bytes = scene_map.nbytes() - sum(scene_map.arrays[k].nbytes for k in (
        "image_jpeg", "image_offsets", "image_crc32", "depth_png", "depth_offsets", "depth_crc32", "kp_desc")) \
        + n * h * w * (3 + 2) + m * 128 * 2
    assert scene_map.nbytes() * 3 < v1_bytes


def _copy(scene_map, tmp_path) -> Path:
    import shutil

    bad = tmp_path / "bad.map"
    shutil.copytree(scene_map.path, bad)
    return bad


def test_damaged_keyframe_files_are_refused_naming_the_file(scene_map, tmp_path):
    import zlib

    bad = _copy(scene_map, tmp_path)
    offsets = np.load(bad / "image_offsets.npy")
    blob = np.load(bad / "image_jpeg.npy")
    s, e = int(offsets[2]), int(offsets[3])
    blob[s + (e - s) // 2] ^= 0xFF  # one flipped byte: OpenCV would decode it into other pixels
    np.save(bad / "image_jpeg.npy", blob)
    with pytest.raises(DataError, match=r"image_jpeg\.npy.*SHA-256"):
        Map.open(bad)  # every open checks the digests (issue 29); the per-keyframe CRC32 is the second line
    damaged = Map.open(bad, verify=False)  # opening reads no keyframe
    damaged.keyframe(1)
    with pytest.raises(DataError, match=r"image_jpeg\.npy: keyframe 2's .*CRC32"):
        damaged.keyframe(2)
    blob[s:e] = 0  # garbage with a matching CRC: OpenCV decodes nothing
    np.save(bad / "image_jpeg.npy", blob)
    crc = np.load(bad / "image_crc32.npy")
    crc[2] = zlib.crc32(blob[s:e])
    np.save(bad / "image_crc32.npy", crc)
    with pytest.raises(DataError, match=r"image_jpeg\.npy: keyframe 2's file decodes to nothing"):
        Map.open(bad, verify=False).keyframe(2)
    # a truncated depth file, offsets that do not cover their file
    data = (bad / "depth_png.npy").read_bytes()
    (bad / "depth_png.npy").write_bytes(data[: len(data) - 100])
    with pytest.raises(DataError, match=r"depth_png\.npy"):
        Map.open(bad)
    (bad / "depth_png.npy").write_bytes(data)
    depth_offsets = np.load(bad / "depth_offsets.npy")
    depth_offsets[4] = depth_offsets[3]  # an empty file for keyframe 3
    np.save(bad / "depth_offsets.npy", depth_offsets)
    with pytest.raises(DataError, match=r"depth_offsets\.npy: .*cover depth_png\.npy"):
        Map.open(bad)


def test_version1_maps_are_refused_with_the_rebuild_command_and_rebuilt_in_place(scene_map, train_store, tmp_path):
    from photoloc.maploc.map import check_map_target

    old = _copy(scene_map, tmp_path)
    manifest = json.loads((old / "manifest.json").read_text())
    (old / "manifest.json").write_text(json.dumps({**manifest, "version": 1}))
    for name in ("images.npy", "depth_mm.npy"):  # what a version-1 map holds instead of the blobs
        np.save(old / name, np.zeros((2, 2), np.uint8))
    with pytest.raises(DataError, match=r"manifest\.json: map format version 1; this photoloc reads version 2: "
                       r"rebuild the map with `photoloc map build`") as info:
        Map.open(old)
    assert "\n" not in str(info.value)
    check_map_target(old)  # a version-1 map's own files are no reason to refuse replacing it
    rebuilt = build_map(train_store, old, MapConfig(every=8), progress=False)
    assert rebuilt.manifest["version"] == 2 and not (old / "images.npy").exists()


def test_keyframes_dropped_by_overlap(train_store, tmp_path):
    import dataclasses

    from photoloc.maploc.map import view_overlap

    a, b = train_store.frame(0), train_store.frame(1)
    assert view_overlap(a, a) == 1.0 and 0.0 < view_overlap(b, a) < 1.0
    assert view_overlap(dataclasses.replace(a, depth=np.zeros_like(a.depth)), a) == 0.0
    far = dataclasses.replace(b, pose=b.pose @ np.diag([-1.0, 1.0, -1.0, 1.0]))  # turned round: sees none of a
    assert view_overlap(far, a) == 0.0
    assert select_keyframes(train_store, 2) == list(range(0, len(train_store), 2))
    kept = select_keyframes(train_store, 1, 0.6)
    assert kept[0] == 0 and kept == sorted(set(kept)) and 2 <= len(kept) < len(train_store)
    for prev, i in zip(kept, kept[1:]):  # each kept frame is one the previous keyframe did not show enough of
        assert view_overlap(train_store.frame(i), train_store.frame(prev)) < 0.6
    the_map = build_map(train_store, tmp_path / "sparse.map", MapConfig(max_overlap=0.6), progress=False)
    assert np.array_equal(the_map.poses(), train_store.poses()[kept])
    with pytest.raises(ConfigError, match="max_overlap"):
        MapConfig(max_overlap=0.0)


def test_a_rolling_shutter_maps_points_where_the_middle_row_sees_them(tmp_path):
    """A room seen by a 30 ms rolling shutter, its map built with that readout: each keypoint's world point is where
    the camera at the frame's instant sees it (its row's pose is not the recorded one), so it lies on the surface
    its pixel saw (rendered at its row's instant) far closer than the points lifted as a global shutter's; without
    a readout the points are lifted as before."""
    from photoloc.data.synth import FPS, SyntheticScene
    from photoloc.poses import interpolate_poses

    config = SynthConfig(width=W, height=H, sequences=2, frames=10, test_sequences=(2,), readout_s=0.03)
    write_scene(tmp_path / "data", "rs", config, seed=0)
    store = FrameStore.open(tmp_path / "data", "rs", "train", FrameSettings(W, H), cache_dir=tmp_path / "cache",
                            progress=False)
    maps = {r: build_map(store, tmp_path / f"rs{r}.map", MapConfig(every=3, readout_s=r), progress=False)
            for r in (0.0, 0.03)}
    assert maps[0.03].points_mid_row and not maps[0.0].points_mid_row
    assert "points at the middle row's instant" in maps[0.03].summary() and "instant" not in maps[0.0].summary()
    import shutil  # a map an earlier photoloc built with a readout (no flag): read as built, and the summary says so

    shutil.copytree(tmp_path / "rs0.03.map", tmp_path / "old.map")
    manifest = json.loads((tmp_path / "old.map" / "manifest.json").read_text())
    del manifest["settings"]["points_mid_row"]
    (tmp_path / "old.map" / "manifest.json").write_text(json.dumps(manifest))
    old = Map.open(tmp_path / "old.map")
    assert not old.points_mid_row and "points as lifted" in old.summary() and old.readout_s == 0.03
    scene, poses = SyntheticScene(config, seed=0), store.poses()
    times = np.arange(len(poses)) / FPS
    off = {}
    for r, the_map in maps.items():
        gaps = []
        for k, i in enumerate(select_keyframes(store, 3)):
            if i in (0, len(poses) - 1):  # the render holds the end poses beyond the trajectory: no velocity there
                continue
            uv, _, xyz = the_map.keypoints(k)
            instants = np.clip(times[i] + 0.03 * (uv[:, 1] - (H - 1) / 2) / H, times[0], times[-1])
            _, at = interpolate_poses(times, poses, instants)
            for (u, v), x, pose in zip(uv[::5], xyz[::5], at[::5]):
                _, z = scene.render_points(pose, np.array([[u, v]]), 0)
                ray = np.linalg.inv(scene.K) @ [u, v, 1.0]
                truth = pose[:3, :3] @ (ray * z[0]) + pose[:3, 3]
                gaps.append(np.linalg.norm(truth - x))
        off[r] = float(np.median(gaps))
    assert off[0.03] < 0.6 * off[0.0], off  # when written: 4.1 -> 2.1 mm (the depth's pixel rounding stays)


def test_map_build_leaves_no_partial_folder_on_failure(train_store, tmp_path):
    class Broken:
        spec = {"kind": "broken"}

        def __call__(self, images):
            raise DataError("descriptor failed")

    with pytest.raises(DataError):
        build_map(train_store, tmp_path / "m", MapConfig(every=4), descriptor=Broken(), progress=False)
    assert list(tmp_path.iterdir()) == []


def test_a_low_contrast_image_is_detected_again_at_the_lower_threshold():
    import cv2

    rng = np.random.default_rng(0)
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (240, 320)).astype(np.float32), (0, 0), 2.0)
    faint = np.clip(128 + 0.35 * (texture - texture.mean()), 0, 255).astype(np.uint8)  # a plain, faintly textured wall
    image = np.repeat(faint[:, :, None], 3, axis=2)
    plain = sift(image, FeatureConfig(max_keypoints=500))
    retried = sift(image, FeatureConfig(max_keypoints=500, min_keypoints=200))
    assert len(plain[0]) < 200 <= len(retried[0]) <= 500
    assert retried[1].shape == (len(retried[0]), 128) and retried[1].dtype == np.uint8
    # enough keypoints at the usual threshold: the same answer, bit for bit
    strong = np.repeat(np.clip(128 + 4 * (texture - texture.mean()), 0, 255).astype(np.uint8)[:, :, None], 3, axis=2)
    a, b = sift(strong, FeatureConfig(max_keypoints=500)), sift(strong, FeatureConfig(max_keypoints=500,
                                                                                        min_keypoints=50))
    assert len(a[0]) >= 50 and np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1])


def test_settings_are_validated():
    with pytest.raises(ConfigError, match="every"):
        MapConfig(every=0)
    with pytest.raises(ConfigError, match="jpeg_quality"):
        MapConfig(jpeg_quality=0)
    with pytest.raises(ConfigError, match="jpeg_chroma"):
        MapConfig(jpeg_chroma="422")
    with pytest.raises(ConfigError, match="max_keypoints"):
        FeatureConfig(max_keypoints=2)
    with pytest.raises(ConfigError, match="min_keypoints"):
        FeatureConfig(min_keypoints=-1)
    with pytest.raises(ConfigError, match="low_contrast"):
        FeatureConfig(low_contrast=0.05)
    with pytest.raises(ConfigError, match="min_inliers"):
        LocalizerConfig(min_inliers=3)
    with pytest.raises(ConfigError, match="candidate"):
        LocalizerConfig(retrieval_k=0, prior_k=0)
    with pytest.raises(ConfigError, match="prior_engine"):
        LocalizerConfig(prior_engine="fast")


# --- localization ---------------------------------------------------------------------------------------
def test_pnp_localizes_unseen_frames_to_centimetres(scene_map, train_store):
    localizer = MapLocalizer(scene_map, cfg=LocalizerConfig(refine="off", retrieval_k=4))
    errors = []
    for i in range(1, len(train_store), 6):  # odd frames: between keyframes
        frame = train_store.frame(i)
        result = localizer.localize(frame.image, frame.K)
        assert result.stage == "pnp" and result.inliers >= 20 and 0 < result.confidence < 1
        errors.append(pose_error(result.pose, frame.pose))
        assert set(result.timings_ms) >= {"retrieval", "features", "pnp", "total"}
    t, r = np.median(errors, axis=0)
    assert t < 0.01 and r < 0.5


def test_features_beside_retrieval_and_the_onnx_descriptor_give_the_same_answers(scene_map, train_store):
    """overlap (features on a second thread) and the ONNX descriptor engine change the cost, not the answer; the
    PnP inliers come back with the pose and reproject onto their pixels under it."""
    fast = MapLocalizer(scene_map, cfg=LocalizerConfig(refine="off", retrieval_k=4))
    plain = MapLocalizer(scene_map, cfg=LocalizerConfig(refine="off", retrieval_k=4, overlap=False,
                                                        descriptor_engine="eager"))
    frame = train_store.frame(7)
    a, b = fast.localize(frame.image, frame.K), plain.localize(frame.image, frame.K)
    assert a.stage == b.stage == "pnp" and a.keyframes == b.keyframes and a.inliers == b.inliers
    assert np.allclose(a.pose, b.pose, atol=1e-9)
    assert a.timings_ms["features"] > 0 and a.timings_ms["total"] > 0
    given = fast.localize(frame.image, frame.K, features=extract(frame.image, fast.features))  # a tracker's SIFT
    assert np.allclose(given.pose, a.pose, atol=1e-9) and "features" not in given.timings_ms
    assert np.allclose(fast.describe(frame.image[None]), plain.describe(frame.image[None]), atol=1e-5)
    assert len(a.points2d) == len(a.points3d) >= a.inliers >= 20 and "points2d" not in a.to_dict()
    w2c = np.linalg.inv(a.pose)
    cam = a.points3d @ w2c[:3, :3].T + w2c[:3, 3]
    uv = cam[:, :2] / cam[:, 2:] * [frame.K[0, 0], frame.K[1, 1]] + [frame.K[0, 2], frame.K[1, 2]]
    assert np.median(np.linalg.norm(uv - a.points2d, axis=1)) < 2.0
    assert len(fast.localize(np.zeros((H, W, 3), np.uint8)).points2d) == 0  # no PnP pose: no inliers
    with pytest.raises(ConfigError, match="descriptor_engine"):
        LocalizerConfig(descriptor_engine="tensorrt")
    with pytest.raises(ConfigError, match="overlap"):
        LocalizerConfig(overlap="yes")


def test_query_of_another_size_is_resized_with_the_map_intrinsics(scene_map, train_store):
    from photoloc.data.frames import resize_image

    localizer = MapLocalizer(scene_map, cfg=LocalizerConfig(refine="off", retrieval_k=4))
    frame = train_store.frame(5)
    small = resize_image(frame.image, W * 3 // 4, H * 3 // 4)
    result = localizer.localize(small)  # no K: the map's camera, resized
    t, r = pose_error(result.pose, frame.pose)
    assert result.stage == "pnp" and t < 0.03 and r < 1.0
    with pytest.raises(DataError, match="HxWx3 uint8"):
        localizer.localize(np.zeros((H, W), np.uint16))
    with pytest.raises(DataError, match="intrinsics"):
        localizer.localize(frame.image, np.full((3, 3), np.nan))


def test_no_match_falls_back_with_confidence_zero(scene_map):
    localizer = MapLocalizer(scene_map, cfg=LocalizerConfig(refine="off", retrieval_k=2))
    result = localizer.localize(np.zeros((H, W, 3), np.uint8))
    assert result.stage == "retrieval" and result.confidence == 0.0 and "PnP failed" in result.note
    assert np.all(np.isfinite(result.pose))


def test_cli_map_build_localize_and_eval(scene, tmp_path, capsys, monkeypatch):
    root, name = scene
    monkeypatch.setenv("PHOTOLOC_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "cli.map"
    assert main(["map", "build", "--data", str(root), "--scene", name, "--out", str(out), "--every", "3",
                 "--readout", "0.025"]) == 0
    assert "rolling-shutter readout 25.0 ms" in capsys.readouterr().out  # the summary says it
    assert Map.open(out).readout_s == 0.025  # the camera's rolling shutter, for the tracker
    assert main(["map", "build", "--data", str(root), "--scene", name, "--out", str(tmp_path / "bad.map"),
                 "--readout", "-0.01"]) == 2
    assert "readout_s" in capsys.readouterr().err
    assert main(["map", "build", "--data", str(root), "--scene", name, "--out", str(tmp_path / "bad.map"),
                 "--readout", "fast"]) == 2
    assert "seconds or 'estimate'" in capsys.readouterr().err
    assert main(["map", "info", str(out), "--verify"]) == 0
    image = next((root / name / "seq-01").glob("frame-000004.color.png"))
    assert main(["localize", "--map", str(out), "--refine", "off", str(image)]) == 0
    row = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert row["stage"] == "pnp" and len(row["pose"]) == 4
    assert main(["eval", "--map", str(out), "--data", str(root), "--scene", name, "--split", "test", "--refine", "off",
                 "--out", str(tmp_path / "eval")]) == 0
    metrics = json.loads((tmp_path / "eval" / "metrics.json").read_text())
    assert metrics["frames"] == 24 and sum(metrics["stages"].values()) == 24 and "total" in metrics["latency_ms"]
    assert main(["localize", "--map", str(tmp_path / "nothing"), str(image)]) == 2
    assert "not a photoloc map" in capsys.readouterr().err


def test_refine_modes_and_the_fallback_chain_with_a_prior(scene_map, train_store, tmp_path):
    """With a regressor prior, a query PnP cannot place falls back to refinement from the prior (confidence 0);
    refine="always" refines PnP poses too and never returns a pose of higher photometric cost."""
    import torch

    from photoloc.models import PoseRegressor

    torch.manual_seed(0)
    model = PoseRegressor("resnet18", input_size=(48, 64)).eval()
    checkpoint = tmp_path / "prior.pt"
    torch.save({"model_config": model.config(), "model": model.state_dict()}, checkpoint)
    fallback = MapLocalizer(scene_map, checkpoint, LocalizerConfig(retrieval_k=2, prior_k=2, prior_engine="eager"))
    black = fallback.localize(np.zeros((H, W, 3), np.uint8))
    assert black.stage in ("prior+refine", "prior") and black.confidence == 0.0 and np.isfinite(black.pose).all()
    assert "prior" in black.timings_ms and "PnP failed" in black.note
    frame = train_store.frame(7)
    plain = fallback.localize(frame.image, frame.K)
    assert plain.stage == "pnp" and "refine" not in plain.timings_ms  # the default leaves PnP poses alone
    always = MapLocalizer(scene_map, None, LocalizerConfig(retrieval_k=4, refine="always"))
    always = always.localize(frame.image, frame.K)
    assert always.stage in ("pnp+refine", "pnp") and "refine" in always.timings_ms
    assert always.photometric_error is not None and np.isfinite(always.photometric_error)
    t, r = pose_error(always.pose, frame.pose)
    assert t < 0.01 and r < 0.5
    with pytest.raises(ConfigError, match="localizer.refine"):
        LocalizerConfig(refine=True)


def test_a_map_needs_registered_depth(sample_root, tmp_path):
    """7-Scenes depth is not registered to colour: with registration off its 3D points would sit 10-20 px off
    the keypoints, so build_map refuses before doing any work."""
    from photoloc.data.camera import load_calibration
    from photoloc.data.sevenscenes import list_frames

    records = list_frames(sample_root, "redkitchen", "train")[:3]
    calibration = load_calibration(sample_root / "redkitchen")
    store = FrameStore.from_records(records, calibration, FrameSettings(640, 480, register_depth=False),
                                    use_cache=False, progress=False)
    with pytest.raises(ConfigError, match="not registered"):
        build_map(store, tmp_path / "m", progress=False)
    assert not (tmp_path / "m").exists()


# --- the benchmark script ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def wide_scene(tmp_path_factory) -> tuple[Path, str]:
    """Three sequences walking the room's whole tour (0.3 m per frame), so the test sequence (3) passes where
    the map's two training sequences did: the bench's map = train, queries = test."""
    root = tmp_path_factory.mktemp("maploc-wide") / "data"
    write_scene(root, "room", SynthConfig(width=W, height=H, sequences=3, frames=16, step_m=0.3,
                                          test_sequences=(3,)), seed=0)
    return root, "room"


def test_bench_maploc_writes_its_rows_and_reuses_the_map(wide_scene, tmp_path, capsys):
    """benchmarks.bench_maploc (every 4th test frame as a query): every row it promises is there with the
    numbers a working localizer gives (PnP through exact depth to millimetres, far ahead of retrieval's
    pose), the prior rows say why they are skipped, the Markdown carries the table and the command it was
    given, and a second run reuses the map it built."""
    import cv2
    import torch

    from benchmarks import bench_maploc

    root, name = wide_scene
    args = ["--root", str(root), "--scene", name, "--every", "4", "--synth-dir", str(tmp_path),
            "--out", str(tmp_path / "results"), "--stem", "smoke", "--threads", str(torch.get_num_threads())]
    cv_threads = cv2.getNumThreads()
    try:
        assert bench_maploc.main(args + ["--rows", "regressor,retrieval,pnp,default,classical,floor"]) == 0
        info = json.loads((tmp_path / "results" / "smoke.json").read_text())
        assert info["frames"] == {"map": 32, "queries": 4} and not info["map"]["reused"]
        rows = info["rows"]
        assert rows["regressor"] == {"label": "regressor only", "skipped": "needs --checkpoint"}
        for key in ("pnp", "default", "classical"):
            assert rows[key]["median_translation_m"] < 0.01 and rows[key]["median_rotation_deg"] < 0.5, key
        assert rows["retrieval"]["median_translation_m"] > 10 * rows["pnp"]["median_translation_m"]
        # one of the 4 queries has 17 distinct inliers (< min_inliers 20; it passed only while a keypoint counted
        # once per keyframe, issue 18): it falls back to retrieval at confidence 0
        assert rows["pnp"]["stages"] == {**rows["pnp"]["stages"], "pnp": 3, "retrieval": 1}
        assert rows["pnp"]["latency_ms"]["total"]["median_ms"] > 0
        assert info["floor"]["median_translation_m"] < 0.01
        md = (tmp_path / "results" / "smoke.md").read_text()
        assert "| retrieval + PnP |" in md and "needs --checkpoint" in md and "Ground-truth floor" in md
        assert "--stem smoke" in md
        assert bench_maploc.main(args + ["--rows", "pnp"]) == 0
        again = json.loads((tmp_path / "results" / "smoke.json").read_text())
        assert again["map"]["reused"] and set(again["rows"]) == {"pnp"}
        assert again["rows"]["pnp"]["median_translation_m"] == rows["pnp"]["median_translation_m"]
        with pytest.raises(SystemExit):
            bench_maploc.main(args + ["--rows", "pnp,nonsense"])
        assert "unknown ['nonsense']" in capsys.readouterr().err
    finally:
        cv2.setNumThreads(cv_threads)  # the script sets both libraries' thread counts process-wide
