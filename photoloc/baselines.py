"""Reference rows that place a pose regressor's numbers (issue 5): poses for a test FrameStore that need no
training of a network, each returned as a photoloc.evaluate.Predictions.

- ``mean_pose``: every test frame gets the mean training position and the mean training rotation. The
  rotation mean is the chordal L2 mean: the rotation M minimising sum_i ||R_i - M||_F^2, which (as
  ||R(p) - R(q)||_F^2 = 8 (1 - <p, q>^2)) is the unit eigenvector of the largest eigenvalue of
  sum_i q_i q_i^T (Markley et al. 2007; scipy's Rotation.mean computes it).
- ``nearest_position_oracle``: the pose of the training frame nearest to the TEST GROUND-TRUTH position.
  An ORACLE: it reads the answer, no method can do this at test time; it says how far the test frames are
  from what training saw.
- ``retrieval``: the pose of the most similar training image by ImageNet-pretrained global features (global
  average pooling of the trunk of photoloc.models.PoseRegressor, L2-normalised, cosine similarity),
  optionally the mean pose of the top k. Sattler et al. 2019 ("Understanding the limitations of CNN-based
  absolute camera pose regression") showed most absolute pose regressors do not beat this.

Poses are camera-to-world, metres; quaternions w-first with w >= 0 (docs/architecture.md). The ground
truth comes from `FrameStore.poses()` (the colour camera's when depth is registered).
"""

from __future__ import annotations

import inspect
import time
from collections.abc import Iterator
from typing import Any, Callable

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from photoloc.data.cache import FrameStore
from photoloc.errors import ConfigError, DataError
from photoloc.evaluate import Predictions
from photoloc.models import BACKBONES, PoseRegressor

__all__ = [
    "BASELINES",
    "BASELINE_DESCRIPTIONS",
    "chordal_mean_quaternion",
    "mean_pose",
    "nearest_position_oracle",
    "feature_model",
    "global_features",
    "retrieve",
    "retrieval_predictions",
    "retrieval",
    "run_baseline",
]

BASELINES = ("mean_pose", "nearest_position_oracle", "retrieval")

#: One line per baseline, for reports.
BASELINE_DESCRIPTIONS = {
    "mean_pose": "mean training position and chordal L2 mean training rotation, for every test frame",
    "nearest_position_oracle": "pose of the training frame nearest to the test ground-truth position "
                               "(ORACLE: uses the test ground truth)",
    "retrieval": "pose of the most similar training image (ImageNet-pretrained global features, cosine)",
}


# --- rotation averaging ------------------------------------------------------------------------------------
def chordal_mean_quaternion(quaternions: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Chordal L2 mean of N rotations given as quaternions Nx4 (w-first; normalised here; the sign of each
    is irrelevant) -> (4,) unit quaternion, w-first, w >= 0, float64.

    The eigenvector of the largest eigenvalue of sum_i w_i q_i q_i^T (scipy's Rotation.mean). `weights`:
    N non-negative numbers (default all 1). Non-finite or zero quaternions -> DataError.
    """
    q = np.asarray(quaternions, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 4 or len(q) == 0:
        raise DataError(f"quaternions must be an Nx4 array with N >= 1, got shape {q.shape}")
    if not np.all(np.isfinite(q)) or np.any(np.linalg.norm(q, axis=1) < 1e-12):
        raise DataError("quaternions must be finite and non-zero")
    mean = Rotation.from_quat(q, scalar_first=True).mean(weights=weights)
    return mean.as_quat(canonical=True, scalar_first=True)


# --- predictions ---------------------------------------------------------------------------------------
def _predictions(test: FrameStore, positions: np.ndarray, quaternions: np.ndarray, seconds: float) -> Predictions:
    """Predictions for every frame of `test` (ground truth from test.poses(), no image decoded)."""
    n = len(test)
    positions = np.array(np.broadcast_to(positions, (n, 3)), dtype=np.float64)  # a writable copy
    quaternions = np.array(np.broadcast_to(quaternions, (n, 4)), dtype=np.float64)
    return Predictions(positions=positions, quaternions=quaternions, gt_positions=test.positions(),
                       gt_quaternions=test.quaternions(), sequences=[r.sequence for r in test.records],
                       frames=[r.frame for r in test.records], seconds=float(seconds))


def mean_pose(train: FrameStore, test: FrameStore) -> Predictions:
    """Every test frame gets the arithmetic mean of the training positions (metres) and the chordal L2 mean
    of the training rotations (`chordal_mean_quaternion`). `seconds`: the time to compute both."""
    start = time.perf_counter()
    position = train.positions().mean(axis=0)
    quaternion = chordal_mean_quaternion(train.quaternions())
    return _predictions(test, position, quaternion, time.perf_counter() - start)


def nearest_position_oracle(train: FrameStore, test: FrameStore) -> Predictions:
    """ORACLE (reads the test ground truth): each test frame gets the pose (position and rotation) of the
    training frame whose position is nearest (Euclidean, a scipy k-d tree) to the test frame's TRUE position.
    Its error is how far the test frames are from the training frames, not something a method can reach
    from an image alone. `seconds`: the time of the search."""
    start = time.perf_counter()
    train_positions, train_quaternions = train.positions(), train.quaternions()
    _, nearest = cKDTree(train_positions).query(test.positions(), k=1)
    return _predictions(test, train_positions[nearest], train_quaternions[nearest], time.perf_counter() - start)


# --- image retrieval -------------------------------------------------------------------------------------
def _device(device: str | torch.device) -> torch.device:
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ConfigError(f"device: {exc}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device: {device!r} asked for but CUDA is not available")
    return dev


def feature_model(backbone: str = "efficientnet_lite0", pretrained: str | None = "imagenet") -> PoseRegressor:
    """The photoloc.models.PoseRegressor whose `features` (its trunk, the backbone's own input normalisation,
    global average pooling) give the retrieval descriptors; eval mode, CPU. Only the trunk is used."""
    if backbone not in BACKBONES:
        raise ConfigError(f"backbone: unknown backbone {backbone!r}; choose one of {', '.join(BACKBONES)}")
    return PoseRegressor(backbone=backbone, pretrained=pretrained).eval()


def _image_batches(store: FrameStore, batch_size: int) -> Iterator[np.ndarray]:
    """BxHxWx3 uint8 batches of the store's images, in order (cache slices, else decoded colour files)."""
    arrays = store.arrays
    for start in range(0, len(store), batch_size):
        stop = min(start + batch_size, len(store))
        if arrays is not None:
            yield np.asarray(arrays["images"][start:stop])
        else:
            yield np.stack([store.image(i) for i in range(start, stop)])


def _check_positive_int(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ConfigError(f"{name}: must be a positive integer, got {value!r}")
    return int(value)


@torch.inference_mode()
def global_features(store: FrameStore, model: PoseRegressor | None = None, batch_size: int = 32,
                    bf16: bool = False, device: str | torch.device = "cpu") -> np.ndarray:
    """NxC float32 L2-normalised global descriptors of the store's images (C = 1280 for EfficientNet-Lite0).

    `model`: a PoseRegressor (default `feature_model()`, ImageNet EfficientNet-Lite0); its `features`
    (normalisation, trunk, global average pooling) run on RGB in [0, 1] at the store's size, in batches of
    `batch_size`, under bfloat16 autocast when `bf16`. A non-finite descriptor -> DataError.
    """
    batch_size = _check_positive_int(batch_size, "batch_size")
    dev = _device(device)
    model = feature_model() if model is None else model
    was_training = model.training
    model.eval().to(dev)
    out = []
    try:
        for batch in _image_batches(store, batch_size):
            images = torch.from_numpy(np.array(batch)).to(dev).permute(0, 3, 1, 2).float().div_(255.0)
            with torch.autocast(dev.type, dtype=torch.bfloat16, enabled=bool(bf16)):
                feats = model.features(images)
            out.append(torch.nn.functional.normalize(feats.float(), dim=1).cpu())
    finally:
        model.train(was_training)
    features = torch.cat(out).numpy()
    bad = ~np.all(np.isfinite(features), axis=1)
    if bad.any():
        first = store.records[int(np.flatnonzero(bad)[0])]
        raise DataError(f"non-finite image descriptor for {int(bad.sum())} frame(s)", first.color_path)
    return features


def retrieve(query: np.ndarray, database: np.ndarray, top_k: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Cosine nearest neighbours of L2-normalised descriptors: query QxC, database NxC ->
    (indices QxK int64 into the database, similarities QxK float32), most similar first (ties: lowest index)."""
    top_k = _check_positive_int(top_k, "top_k")
    query = np.asarray(query, dtype=np.float32)
    database = np.asarray(database, dtype=np.float32)
    if query.ndim != 2 or database.ndim != 2 or query.shape[1] != database.shape[1]:
        raise DataError(f"descriptors must be QxC and NxC with one C, got {query.shape} and {database.shape}")
    if top_k > len(database):
        raise ConfigError(f"top_k: {top_k} is more than the {len(database)} training frames")
    similarity = torch.from_numpy(query) @ torch.from_numpy(database).T
    # a stable descending sort: equal similarities keep the database order
    order = torch.sort(similarity, dim=1, descending=True, stable=True).indices[:, :top_k]
    return order.numpy().astype(np.int64), torch.gather(similarity, 1, order).numpy()


def retrieval_predictions(train: FrameStore, test: FrameStore, train_features: np.ndarray,
                          test_features: np.ndarray, top_k: int = 1, seconds: float = 0.0) -> Predictions:
    """Predictions from descriptors already computed (`global_features`): each test frame gets the pose of its
    most similar training frame (top_k=1), or the mean of the top_k training poses (arithmetic mean of the
    positions, chordal L2 mean of the rotations, equal weights). `seconds` is added to the matching time."""
    start = time.perf_counter()
    if len(train_features) != len(train) or len(test_features) != len(test):
        raise DataError(f"descriptor counts {len(train_features)}, {len(test_features)} do not match the stores' "
                        f"{len(train)}, {len(test)} frames")
    indices, _ = retrieve(test_features, train_features, top_k)
    train_positions, train_quaternions = train.positions(), train.quaternions()
    positions = train_positions[indices].mean(axis=1)
    if indices.shape[1] == 1:
        quaternions = train_quaternions[indices[:, 0]]
    else:
        quaternions = np.stack([chordal_mean_quaternion(train_quaternions[row]) for row in indices])
    return _predictions(test, positions, quaternions, seconds + time.perf_counter() - start)


def retrieval(train: FrameStore, test: FrameStore, backbone: str = "efficientnet_lite0",
              pretrained: str | None = "imagenet", top_k: int = 1, batch_size: int = 32, bf16: bool = False,
              device: str | torch.device = "cpu", model: PoseRegressor | None = None,
              timings: dict[str, float] | None = None) -> Predictions:
    """Image retrieval: each test frame gets the pose of the most similar training image (or the mean pose of
    the top_k), by L2-normalised global-average-pooled trunk features of an ImageNet-pretrained backbone
    (`feature_model(backbone, pretrained)`, or `model`) and cosine similarity.

    Predictions.seconds is the test-time cost: the test descriptors plus matching (the training descriptors
    are the "map", built once). Pass a dict as `timings` to receive model_load_s, train_features_s,
    test_features_s, match_s and total_s.
    """
    top_k = _check_positive_int(top_k, "top_k")
    if top_k > len(train):
        raise ConfigError(f"top_k: {top_k} is more than the {len(train)} training frames")
    clock: dict[str, float] = {}
    start = time.perf_counter()

    def timed(name: str, fn: Callable[[], Any]) -> Any:
        t0 = time.perf_counter()
        result = fn()
        clock[name] = time.perf_counter() - t0
        return result

    if model is None:
        model = timed("model_load_s", lambda: feature_model(backbone, pretrained))
    else:
        clock["model_load_s"] = 0.0
    kw = dict(model=model, batch_size=batch_size, bf16=bf16, device=device)
    train_features = timed("train_features_s", lambda: global_features(train, **kw))
    test_features = timed("test_features_s", lambda: global_features(test, **kw))
    pred = timed("match_s", lambda: retrieval_predictions(train, test, train_features, test_features, top_k))
    pred.seconds = clock["test_features_s"] + clock["match_s"]
    clock["total_s"] = time.perf_counter() - start
    if timings is not None:
        timings.update(clock)
    return pred


# --- by name ----------------------------------------------------------------------------------------
_FUNCTIONS: dict[str, Callable[..., Predictions]] = {
    "mean_pose": mean_pose,
    "nearest_position_oracle": nearest_position_oracle,
    "retrieval": retrieval,
}


def run_baseline(name: str, train_store: FrameStore, test_store: FrameStore, **kw: Any) -> Predictions:
    """Run the baseline `name` (one of BASELINES) for `test_store` given `train_store`; `kw` go to it (only
    `retrieval` takes options). An unknown name or option -> ConfigError."""
    if name not in _FUNCTIONS:
        raise ConfigError(f"baseline: unknown baseline {name!r}; choose one of {', '.join(BASELINES)}")
    function = _FUNCTIONS[name]
    allowed = list(inspect.signature(function).parameters)[2:]
    unknown = sorted(set(kw) - set(allowed))
    if unknown:
        raise ConfigError(f"baseline {name!r}: unknown options {unknown}; it takes {allowed or 'none'}")
    return function(train_store, test_store, **kw)
