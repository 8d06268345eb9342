"""photoloc.maploc.refine: photometric pose refinement converges on a synthetic room with exact ground truth,
its gradient matches finite differences, degenerate input gives the initial pose back, and settings are validated."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from photoloc.data.synth import SynthConfig, SyntheticScene
from photoloc.errors import ConfigError, DataError
from photoloc.maploc import refine as R
from photoloc.maploc.refine import RefineConfig, RefineView, refine_pose
from photoloc.poses import pose_error

W, H = 160, 120
#: scales relative to 160x120: 20x15 (the basin of a 10 cm / 5 deg start), 40x30, 80x60, 160x120
CFG = RefineConfig(scales=(0.125, 0.25, 0.5, 1.0), iterations=(10, 10, 8, 5), max_keyframes=2)


@pytest.fixture(scope="module")
def scene():
    """A query of the room's test sequence, its two nearest training frames as keyframes (rendered)."""
    room = SyntheticScene(SynthConfig(width=W, height=H), seed=0)
    train_seqs, test_seqs = room.split()  # 1-based sequence numbers
    traj = room.trajectories()
    train_seqs = [s - 1 for s in train_seqs]
    gt = traj[test_seqs[0] - 1][60]
    candidates = [(s, i) for s in train_seqs for i in range(0, len(traj[s]), 2)]
    dist = [np.linalg.norm(traj[s][i][:3, 3] - gt[:3, 3]) for s, i in candidates]
    views = []
    for k in np.argsort(dist)[:2]:
        s, i = candidates[k]
        rgb, depth = room.render(traj[s][i])
        views.append(RefineView(torch.from_numpy(rgb).permute(2, 0, 1).float() / 255,
                                torch.from_numpy(depth)[None].float(), torch.from_numpy(room.K).float(),
                                torch.from_numpy(traj[s][i])))
    rgb, _ = room.render(gt)
    query = torch.from_numpy(rgb).permute(2, 0, 1).float() / 255
    return query, torch.from_numpy(room.K).float(), views, gt


def perturb(c2w: np.ndarray, t_m: float, r_deg: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    d, a = rng.normal(size=3), rng.normal(size=3)
    P = np.eye(4)
    P[:3, :3] = Rotation.from_rotvec(a / np.linalg.norm(a) * math.radians(r_deg)).as_matrix()
    P[:3, 3] = d / np.linalg.norm(d) * t_m
    return c2w @ P


def test_refinement_from_10cm_5deg_converges_to_1cm_half_degree(scene):
    query, K, views, gt = scene
    for seed in (0, 1):
        res = refine_pose(query, K, views, perturb(gt, 0.10, 5.0, seed), CFG)
        t, r = pose_error(res.c2w, gt)
        assert t < 0.01 and r < 0.5, (seed, t, r)
        assert res.cost < res.cost_init and math.isfinite(res.cost)
        assert res.c2w.dtype == np.float64 and res.c2w.shape == (4, 4)
        assert 0 < res.valid_fraction <= 1 and res.iterations > 0 and res.seconds > 0


@pytest.mark.slow
def test_adam_from_10cm_5deg_at_least_halves_the_error(scene):
    """Adam (the slower alternative, measured in benchmarks/bench_refine.py) on the same cost."""
    query, K, views, gt = scene
    cfg = RefineConfig(scales=CFG.scales, method="adam", iterations=(100, 60, 30, 10), max_keyframes=2)
    for seed in (0, 1):
        res = refine_pose(query, K, views, perturb(gt, 0.10, 5.0, seed), cfg)
        t, r = pose_error(res.c2w, gt)
        assert t < 0.05 and r < 2.5, (seed, t, r)
        assert res.cost < res.cost_init and math.isfinite(res.cost)
        assert res.c2w.dtype == np.float64 and res.c2w.shape == (4, 4)
        assert 0 < res.valid_fraction <= 1 and res.iterations > 0 and res.seconds > 0


def test_lm_gradient_matches_finite_differences(scene):
    query, K, views, gt = scene
    cfg = RefineConfig(scales=(1.0,), lambda_p=0.3, lambda_s=0.7)
    keys = R._key_levels(views, 1.0, cfg)
    level = R._query_level(query, K, (H, W), cfg)
    c2w = torch.from_numpy(perturb(gt, 0.01, 0.5, 3))
    with torch.no_grad():
        ev = R._evaluate(c2w, level, keys, cfg, True)
        assert ev.cost == pytest.approx(R._evaluate(c2w, level, keys, cfg, False).cost, rel=1e-4)  # float32 sums
        numeric = []
        for k in range(6):
            xi = torch.zeros(6, dtype=torch.float64)
            xi[k] = 1e-4
            plus = R._evaluate(R._retract(c2w, xi), level, keys, cfg, False).cost
            minus = R._evaluate(R._retract(c2w, -xi), level, keys, cfg, False).cost
            numeric.append((plus - minus) / 2e-4)
    numeric = np.array(numeric)
    assert np.abs(ev.g - numeric).max() < 0.05 * np.abs(numeric).max()
    assert np.linalg.eigvalsh(ev.H).min() > 0  # positive definite Gauss-Newton matrix


def test_degenerate_inputs_return_the_initial_pose(scene):
    query, K, views, gt = scene
    init = perturb(gt, 0.05, 2.0, 4)
    cases = {
        "no keyframes": (query, []),
        "black query": (torch.zeros_like(query), views),
        "black keyframes": (query, [v._replace(image=torch.zeros_like(v.image)) for v in views]),
        "no valid depth": (query, [v._replace(depth=torch.zeros_like(v.depth)) for v in views]),
        "keyframes facing away": (query, [v._replace(c2w=v.c2w @ torch.diag(torch.tensor([-1.0, 1, -1, 1],
                                                                                    dtype=torch.float64)))
                                          for v in views]),
    }
    for name, (q, vs) in cases.items():
        for method in ("lm", "adam"):
            res = refine_pose(q, K, vs, init, RefineConfig(scales=(0.5, 1.0), iterations=3, method=method))
            assert np.array_equal(res.c2w, init), name
            assert not res.converged, name
            assert all(math.isfinite(v) for v in (res.cost, res.cost_init, res.valid_fraction)), name
            assert res.cost <= res.cost_init, name


def test_never_worse_than_the_initial_pose(scene):
    query, K, views, gt = scene
    res = refine_pose(query, K, views, gt, RefineConfig(scales=(1.0,), iterations=3))
    assert res.cost <= res.cost_init
    t, r = pose_error(res.c2w, gt)
    assert t < 0.005 and r < 0.2


def test_keyframes_of_another_size_than_the_query(scene):
    """Keyframes stored at half the query's resolution (K scaled): refinement still converges."""
    query, K, views, gt = scene
    small = []
    for v in views:
        K2 = R._scale_K(v.K, (H, W), (H // 2, W // 2))
        small.append(RefineView(torch.nn.functional.avg_pool2d(v.image[None], 2)[0],
                                R._resize_depth(v.depth[None], (H // 2, W // 2))[0], K2, v.c2w))
    res = refine_pose(query, K, small, perturb(gt, 0.03, 1.5, 5), RefineConfig(scales=(0.5, 1.0), iterations=10))
    t, r = pose_error(res.c2w, gt)
    assert t < 0.01 and r < 0.5, (t, r)


def test_bad_tensors_raise_data_errors(scene):
    query, K, views, gt = scene
    with pytest.raises(DataError, match="query image"):
        refine_pose(query[:2], K, views, gt)
    with pytest.raises(DataError, match="query image has NaN"):
        refine_pose(torch.full_like(query, float("nan")), K, views, gt)
    with pytest.raises(DataError, match="c2w_init"):
        refine_pose(query, K, views, np.full((4, 4), np.nan))
    with pytest.raises(DataError, match="not a rigid"):
        refine_pose(query, K, views, 2 * np.eye(4))
    nearly = gt.copy()
    nearly[:3, :3] *= 1.0005  # a pose stored as text: accepted, projected onto a rotation
    res = refine_pose(query, K, views, nearly, RefineConfig(scales=(1.0,), iterations=1))
    assert np.isfinite(res.c2w).all()
    with pytest.raises(DataError, match="keyframe 1 depth"):
        refine_pose(query, K, [views[0], views[1]._replace(depth=views[1].depth[:, :10])], gt,
                    RefineConfig(max_keyframes=2))
    with pytest.raises(DataError, match="query K"):
        refine_pose(query, torch.zeros(3, 3), views, gt)


@pytest.mark.parametrize("kwargs, field", [
    (dict(lambda_p=-1.0), "lambda_p"),
    (dict(lambda_p=0.0, lambda_s=0.0), "lambda_p"),
    (dict(lambda_s=float("nan")), "lambda_s"),
    (dict(scales=()), "scales"),
    (dict(scales=(0.5, 0.25)), "scales"),
    (dict(scales=(0.5, 1.5)), "scales"),
    (dict(scales=[0.5]), "scales"),
    (dict(iterations=0), "iterations"),
    (dict(iterations=(3, 3)), "iterations"),
    (dict(method="sgd"), "method"),
    (dict(max_keyframes=0), "max_keyframes"),
    (dict(gradients="sobel"), "gradients"),
    (dict(cost_floor=0.0), "cost_floor"),
    (dict(min_valid_fraction=1.0), "min_valid_fraction"),
    (dict(affine_brightness="yes"), "affine_brightness"),
])
def test_config_validation_names_the_field(kwargs, field):
    with pytest.raises(ConfigError, match=field):
        RefineConfig(**kwargs)


def test_config_iterations_per_scale():
    assert RefineConfig(scales=(0.25, 0.5), iterations=4).iterations_per_scale() == (4, 4)
    assert RefineConfig(scales=(0.25, 0.5), iterations=(5, 2)).iterations_per_scale() == (5, 2)
    assert len(RefineConfig(method="adam").iterations_per_scale()) == len(RefineConfig().scales)
