"""photoloc.baselines: mean pose (chordal L2 rotation mean), nearest-position oracle, image retrieval."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.spatial.transform import Rotation

from photoloc.baselines import (
    BASELINE_DESCRIPTIONS,
    BASELINES,
    chordal_mean_quaternion,
    feature_model,
    global_features,
    mean_pose,
    nearest_position_oracle,
    retrieval,
    retrieval_predictions,
    retrieve,
    run_baseline,
)
from photoloc.data.cache import FrameStore
from photoloc.data.camera import Calibration, Intrinsics, save_calibration
from photoloc.data.frames import FrameSettings
from photoloc.errors import ConfigError, DataError
from photoloc.evaluate import pose_metrics

W, H = 64, 48
SETTINGS = FrameSettings(W, H)


def _texture(rng: np.random.Generator) -> np.ndarray:
    """A smooth random colour image (a 4x3 grid of colours, bilinearly enlarged) plus fine noise."""
    coarse = rng.integers(0, 256, size=(3, 4, 3), dtype=np.uint8)
    image = np.array(Image.fromarray(coarse).resize((W, H), Image.Resampling.BILINEAR), dtype=np.int16)
    return np.clip(image + rng.integers(-20, 21, size=image.shape), 0, 255).astype(np.uint8)


def _pose(position, rotvec) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    pose[:3, 3] = position
    return pose


def make_scene(root: Path, train: list[tuple[np.ndarray, np.ndarray]], test: list[tuple[np.ndarray, np.ndarray]],
               scene: str = "toy") -> tuple[FrameStore, FrameStore]:
    """A 7-Scenes-layout scene with registered depth: train frames in seq-01, test frames in seq-02, each an
    (image HxWx3 uint8, pose 4x4) pair; returns the uncached (train, test) stores."""
    scene_dir = root / scene
    for seq, frames in ((1, train), (2, test)):
        folder = scene_dir / f"seq-{seq:02d}"
        folder.mkdir(parents=True)
        for i, (image, pose) in enumerate(frames):
            Image.fromarray(image).save(folder / f"frame-{i:06d}.color.png")
            Image.fromarray(np.full((H, W), 1500, dtype=np.uint16)).save(folder / f"frame-{i:06d}.depth.png")
            np.savetxt(folder / f"frame-{i:06d}.pose.txt", pose)
    (scene_dir / "TrainSplit.txt").write_text("sequence1\n")
    (scene_dir / "TestSplit.txt").write_text("sequence2\n")
    save_calibration(Calibration.registered(Intrinsics(50.0, 50.0, 31.5, 23.5, W, H)), scene_dir)
    return (FrameStore.open(root, scene, "train", SETTINGS, use_cache=False),
            FrameStore.open(root, scene, "test", SETTINGS, use_cache=False))


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """One intra-op thread: on the shared 2-core machine, two threads' barriers stall tiny batches up to 100x."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def model():
    return feature_model("efficientnet_lite0", "imagenet")


# --- rotation mean ---------------------------------------------------------------------------------------
def test_chordal_mean_of_a_symmetric_set_is_its_centre():
    base = Rotation.from_rotvec([0.3, -1.2, 0.5])
    offsets = Rotation.from_rotvec([s * 0.4 * np.eye(3)[i] for i in range(3) for s in (1, -1)])
    q = (base * offsets).as_quat(scalar_first=True)
    q[::2] *= -1  # the sign of a quaternion does not matter
    mean = chordal_mean_quaternion(q)
    expected = base.as_quat(canonical=True, scalar_first=True)
    np.testing.assert_allclose(mean, expected, atol=1e-12)
    assert mean[0] >= 0 and abs(np.linalg.norm(mean) - 1) < 1e-12


def test_chordal_mean_is_top_eigenvector_and_minimises_chordal_distance():
    rng = np.random.default_rng(0)
    q = (Rotation.from_rotvec([0.2, 0.1, 2.0]) * Rotation.from_rotvec(rng.normal(0, 0.5, (40, 3))))
    q = q.as_quat(scalar_first=True)
    weights = rng.uniform(0.1, 2.0, 40)
    mean = chordal_mean_quaternion(q, weights)
    _, vectors = np.linalg.eigh((weights[:, None] * q).T @ q)
    top = vectors[:, -1] * np.sign(vectors[0, -1])
    np.testing.assert_allclose(mean, top, atol=1e-10)

    def cost(m):  # sum_i w_i ||R_i - M||_F^2
        R = Rotation.from_quat(q, scalar_first=True).as_matrix()
        M = Rotation.from_quat(m, scalar_first=True).as_matrix()
        return float(np.sum(weights * np.sum((R - M) ** 2, axis=(1, 2))))

    for delta in rng.normal(0, 0.05, (20, 4)):
        assert cost(mean) < cost(mean + delta)
    assert not np.allclose(mean, chordal_mean_quaternion(q))  # the weights matter


@pytest.mark.parametrize("bad", [np.zeros((0, 4)), np.ones((3, 3)), np.array([[1.0, 0, 0, np.nan]]), np.zeros((2, 4))])
def test_chordal_mean_rejects_bad_input(bad):
    with pytest.raises(DataError):
        chordal_mean_quaternion(bad)


# --- mean pose and oracle ------------------------------------------------------------------------------
def test_mean_pose_of_a_symmetric_store(tmp_path):
    rng = np.random.default_rng(1)
    centre, base = np.array([1.0, -2.0, 0.5]), np.array([0.0, 0.6, 0.0])
    train = []
    for axis in range(3):
        for sign in (1, -1):
            step = sign * np.eye(3)[axis]
            rot = (Rotation.from_rotvec(base) * Rotation.from_rotvec(0.3 * step)).as_rotvec()
            train.append((_texture(rng), _pose(centre + 0.7 * step, rot)))
    test = [(_texture(rng), _pose(rng.normal(0, 1, 3), rng.normal(0, 0.5, 3))) for _ in range(4)]
    train_store, test_store = make_scene(tmp_path, train, test)
    pred = mean_pose(train_store, test_store)
    assert pred.positions.shape == (4, 3) and pred.quaternions.shape == (4, 4)
    np.testing.assert_allclose(pred.positions, np.tile(centre, (4, 1)), atol=1e-12)
    np.testing.assert_allclose(pred.quaternions, np.tile(Rotation.from_rotvec(base).as_quat(
        canonical=True, scalar_first=True), (4, 1)), atol=1e-9)
    np.testing.assert_allclose(pred.gt_positions, [pose[:3, 3] for _, pose in test], atol=1e-12)
    np.testing.assert_allclose(pred.gt_quaternions, test_store.quaternions())
    assert pred.sequences == ["seq-02"] * 4 and pred.frames == [0, 1, 2, 3]
    t_err, _ = pred.errors()
    np.testing.assert_allclose(t_err, np.linalg.norm(pred.gt_positions - centre, axis=1), atol=1e-9)


def test_oracle_takes_the_pose_of_the_nearest_training_position(tmp_path):
    rng = np.random.default_rng(2)
    grid = np.array([[x, y, z] for x in range(3) for y in range(2) for z in range(2)], dtype=np.float64)
    train = [(_texture(rng), _pose(p, rng.normal(0, 1, 3))) for p in grid]
    queries = grid[[5, 0, 11, 7]] + rng.uniform(-0.3, 0.3, (4, 3))
    test = [(_texture(rng), _pose(p, rng.normal(0, 1, 3))) for p in queries]
    train_store, test_store = make_scene(tmp_path, train, test)
    pred = nearest_position_oracle(train_store, test_store)
    nearest = np.argmin(np.linalg.norm(queries[:, None] - grid[None], axis=2), axis=1)
    np.testing.assert_array_equal(nearest, [5, 0, 11, 7])
    np.testing.assert_array_equal(pred.positions, train_store.positions()[nearest])
    np.testing.assert_array_equal(pred.quaternions, train_store.quaternions()[nearest])
    np.testing.assert_allclose(pred.errors()[0], np.linalg.norm(queries - grid[nearest], axis=1), atol=1e-9)


# --- retrieval ---------------------------------------------------------------------------------------
def test_retrieve_on_descriptors():
    database = np.eye(4, dtype=np.float32)[[0, 1, 2, 3, 1]]  # frames 1 and 4 are the same descriptor
    query = np.array([[0.9, 0.1, 0, 0], [0, 1, 0, 0], [0, 0, 0.6, 0.8]], dtype=np.float32)
    query /= np.linalg.norm(query, axis=1, keepdims=True)
    indices, sims = retrieve(query, database, top_k=2)
    np.testing.assert_array_equal(indices, [[0, 1], [1, 4], [3, 2]])  # a tie keeps the database order
    np.testing.assert_allclose(sims[1], [1.0, 1.0])
    assert np.all(np.diff(sims, axis=1) <= 0)
    with pytest.raises(ConfigError, match="top_k"):
        retrieve(query, database, top_k=6)
    with pytest.raises(DataError):
        retrieve(query[:, :3], database)


def test_retrieval_of_identical_images_returns_the_matching_frames(tmp_path, model):
    rng = np.random.default_rng(3)
    train = [(_texture(rng), _pose(rng.normal(0, 1, 3), rng.normal(0, 1, 3))) for _ in range(8)]
    match = [6, 2, 2, 0, 7]
    test = [(train[j][0], _pose(rng.normal(0, 1, 3), rng.normal(0, 1, 3))) for j in match]
    train_store, test_store = make_scene(tmp_path, train, test)
    timings: dict[str, float] = {}
    pred = retrieval(train_store, test_store, model=model, batch_size=3, timings=timings)
    np.testing.assert_array_equal(pred.positions, train_store.positions()[match])
    np.testing.assert_array_equal(pred.quaternions, train_store.quaternions()[match])
    np.testing.assert_allclose(pred.gt_positions, test_store.positions())
    assert set(timings) == {"model_load_s", "train_features_s", "test_features_s", "match_s", "total_s"}
    assert pred.seconds == pytest.approx(timings["test_features_s"] + timings["match_s"])

    feats = global_features(train_store, model, batch_size=5)
    assert feats.shape == (8, 1280) and feats.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(feats, axis=1), 1.0, atol=1e-5)
    _, sims = retrieve(global_features(test_store, model), feats, top_k=2)
    np.testing.assert_allclose(sims[:, 0], 1.0, atol=1e-5)
    assert np.all(sims[:, 1] < 0.99)  # distinct textures are not confused

    # top-2 averaging: the mean of the two most similar training poses
    pred2 = retrieval_predictions(train_store, test_store, feats, global_features(test_store, model), top_k=2)
    idx, _ = retrieve(global_features(test_store, model), feats, top_k=2)
    np.testing.assert_allclose(pred2.positions, train_store.positions()[idx].mean(axis=1), atol=1e-12)
    q2 = train_store.quaternions()[idx]
    for k in range(len(match)):
        np.testing.assert_allclose(pred2.quaternions[k], chordal_mean_quaternion(q2[k]), atol=1e-12)


def test_retrieval_survives_noise_and_bf16(tmp_path, model):
    """Not only bit-identical images: noisy, brighter copies still find their frame (fp32 and bf16)."""
    rng = np.random.default_rng(4)
    train = [(_texture(rng), _pose(rng.normal(0, 1, 3), rng.normal(0, 1, 3))) for _ in range(6)]
    match = [3, 5, 0, 1]
    noisy = [np.clip(train[j][0].astype(np.int16) + 15 + rng.integers(-10, 11, (H, W, 3)), 0, 255).astype(np.uint8)
             for j in match]
    test = [(img, _pose(rng.normal(0, 1, 3), rng.normal(0, 1, 3))) for img in noisy]
    train_store, test_store = make_scene(tmp_path, train, test)
    for bf16 in (False, True):
        pred = retrieval(train_store, test_store, model=model, bf16=bf16)
        np.testing.assert_array_equal(pred.positions, train_store.positions()[match], err_msg=f"bf16={bf16}")


# --- by name -------------------------------------------------------------------------------------------
def test_run_baseline_by_name(tmp_path):
    rng = np.random.default_rng(5)
    frames = [(_texture(rng), _pose(rng.normal(0, 1, 3), rng.normal(0, 1, 3))) for _ in range(3)]
    train_store, test_store = make_scene(tmp_path, frames, frames[:2])
    assert set(BASELINES) == set(BASELINE_DESCRIPTIONS) and "retrieval" in BASELINES
    a = run_baseline("nearest_position_oracle", train_store, test_store)
    np.testing.assert_allclose(a.errors()[0], 0.0, atol=1e-12)
    np.testing.assert_array_equal(run_baseline("mean_pose", train_store, test_store).positions,
                                  mean_pose(train_store, test_store).positions)
    with pytest.raises(ConfigError, match="unknown baseline 'posenet'"):
        run_baseline("posenet", train_store, test_store)
    with pytest.raises(ConfigError, match="unknown options"):
        run_baseline("mean_pose", train_store, test_store, top_k=3)
    with pytest.raises(ConfigError, match="unknown options"):
        run_baseline("retrieval", train_store, test_store, topk=3)
    with pytest.raises(ConfigError, match="top_k"):
        run_baseline("retrieval", train_store, test_store, top_k=4)
    with pytest.raises(ConfigError, match="backbone"):
        run_baseline("retrieval", train_store, test_store, backbone="vgg16")


# --- the real sample -----------------------------------------------------------------------------------
@pytest.mark.real_data
def test_real_sample_retrieval_beats_mean_pose(sample_root, model):
    """Every 8th frame of the real train/test splits at 160x120: retrieval with ImageNet EfficientNet-Lite0
    features has less than half the median translation error of the mean pose, and a smaller rotation error."""
    from photoloc.data.camera import load_calibration
    from photoloc.data.sevenscenes import list_frames

    settings = FrameSettings(160, 120)
    calibration = load_calibration(sample_root / "redkitchen")
    stores = [FrameStore.from_records(list_frames(sample_root, "redkitchen", split)[::8], calibration, settings,
                                      use_cache=False, split=split) for split in ("train", "test")]
    metrics = {}
    for name, kw in (("mean_pose", {}), ("retrieval", {"model": model})):
        metrics[name] = pose_metrics(*run_baseline(name, *stores, **kw).errors())
    mean_m, retr_m = (metrics[n]["median_translation_m"] for n in ("mean_pose", "retrieval"))
    mean_d, retr_d = (metrics[n]["median_rotation_deg"] for n in ("mean_pose", "retrieval"))
    assert mean_m > 0.5 and retr_m < 0.5 * mean_m, metrics
    assert retr_d < mean_d, metrics
