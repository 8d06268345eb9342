"""Novel views (photoloc.data.views) and pose-safe augmentations (photoloc.data.augment), checked against the
synthetic renderer's exact images and the ground-truth warp of L_P."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from photoloc.data.augment import RandomZoomCrop, crop_intrinsics, photometric_jitter
from photoloc.data.cache import FrameStore
from photoloc.data.frames import FrameSettings
from photoloc.data.pairs import PairDataset
from photoloc.data.synth import SynthConfig, SyntheticScene, write_scene
from photoloc.data.views import (
    ViewPairs,
    ViewSettings,
    mix_indices,
    nearest_frames,
    perturb_about,
    random_motion,
    render_view,
)
from photoloc.errors import ConfigError
from photoloc.geometry import relative_transform, warp_pair
from photoloc.poses import rotation_angle_deg


@pytest.fixture(scope="module")
def scene() -> SyntheticScene:
    return SyntheticScene(SynthConfig(width=160, height=120, sequences=2, frames=40), seed=0)


def _t(x) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x)).float()


def _img(x: np.ndarray) -> torch.Tensor:
    return _t(x.transpose(2, 0, 1) / 255.0)[None]


def _gt_warp_l1(image_prev, image_cur, depth_prev, pose_prev, pose_cur, K) -> float:
    """Mean L1 (over channels, valid pixels) between I_{t-1} and I_t warped with the GT poses: L_P at GT."""
    w = warp_pair(image_cur, depth_prev, pose_prev, pose_cur, K)
    return float((w.image - image_prev).abs().mean(1, keepdim=True)[w.valid].mean())


def test_rendered_view_matches_the_synthetic_renderer(scene):
    traj = scene.trajectories()[0]
    K = scene.K
    level = []
    for t in (11, 20, 29):  # the GT-warp level of real neighbouring frames of this scene
        (a, ad), (b, _) = scene.render(traj[t - 1]), scene.render(traj[t])
        level.append(_gt_warp_l1(_img(a), _img(b), _t(ad)[None, None], _t(traj[t - 1])[None], _t(traj[t])[None],
                                 _t(K)[None]))
    gt_level = float(np.median(level))
    rng = np.random.default_rng(3)
    for centre in (12, 25):
        R, t = random_motion(rng, 0.1, 5.0)
        new = perturb_about(traj[centre][None], traj[centre][:3, 3], R, t)[0]
        src = nearest_frames(traj, new, 3)
        frames = [scene.render(traj[i]) for i in src]
        image, depth, valid = render_view(new, K, [f[0] for f in frames], [f[1] for f in frames],
                                          [traj[i] for i in src])
        ref_image, ref_depth = scene.render(new)
        assert image.shape == ref_image.shape and image.dtype == np.uint8
        assert valid.mean() > 0.8
        l1 = np.abs(image.astype(np.float64) - ref_image)[valid].mean() / 255.0
        assert l1 < 1.5 * gt_level, (l1, gt_level)
        assert np.all(depth[~valid] == 0)
        assert np.median(np.abs(depth - ref_depth)[valid] / ref_depth[valid]) < 0.01
        # a wrong pose label would not match: the same rendering compared with the view 5 cm away is worse
        off = new.copy()
        off[:3, 3] += off[:3, 0] * 0.05
        off_image, _ = scene.render(off)
        assert np.abs(image.astype(np.float64) - off_image)[valid].mean() / 255.0 > 2 * l1


def _synthetic_pair(scene, t: int = 20) -> dict:
    traj = scene.trajectories()[0]
    (a, ad), (b, bd) = scene.render(traj[t - 1]), scene.render(traj[t])
    return {"image_prev": _img(a), "image_cur": _img(b), "depth_prev": _t(ad)[None, None],
            "depth_cur": _t(bd)[None, None], "K": _t(scene.K)[None], "pose_prev": _t(traj[t - 1])[None],
            "pose_cur": _t(traj[t])[None]}


def test_crop_keeps_the_warp_exact(scene):
    batch = _synthetic_pair(scene)
    keys = ("image_prev", "image_cur", "depth_prev", "pose_prev", "pose_cur", "K")
    before = _gt_warp_l1(*(batch[k] for k in keys))
    torch.manual_seed(0)
    cropped = RandomZoomCrop(1.6)(batch)
    assert cropped["image_prev"].shape == batch["image_prev"].shape
    assert not torch.equal(cropped["K"], batch["K"])
    after = _gt_warp_l1(*(cropped[k] for k in keys))
    assert after < 1.3 * before, (after, before)
    # with the intrinsics left as they were, the warp is wrong: the adjustment is what keeps it exact
    stale = _gt_warp_l1(*(cropped[k] for k in keys[:-1]), batch["K"])
    assert stale > 2 * after
    # depth is sampled, never blended: every output value is an input value (or 0 outside)
    values = set(batch["depth_prev"].unique().tolist()) | {0.0}
    assert set(cropped["depth_prev"].unique().tolist()) <= values


def test_crop_intrinsics_formula():
    K = torch.tensor([[[100.0, 0.0, 79.5], [0.0, 100.0, 59.5], [0.0, 0.0, 1.0]]])
    # the identity window gives the identity
    assert torch.allclose(crop_intrinsics(K, torch.tensor([1.0]), torch.tensor([0.0]), torch.tensor([0.0])), K)
    # 2x zoom on the centre window keeps the principal point at the centre
    K2 = crop_intrinsics(K, torch.tensor([2.0]), torch.tensor([40.0]), torch.tensor([30.0]))
    assert torch.allclose(K2[0, :2, 2], torch.tensor([79.5, 59.5])) and K2[0, 0, 0] == 200.0


def test_augmentation_is_seeded(scene):
    batch = _synthetic_pair(scene)
    crop, jitter = RandomZoomCrop(1.3), photometric_jitter(0.3, 0.05)

    def run(seed: int) -> tuple[torch.Tensor, torch.Tensor]:
        torch.manual_seed(seed)
        out = crop(batch)
        return out["image_prev"], jitter(torch.cat([out["image_prev"], out["image_cur"]]))

    a, b, c = run(5), run(5), run(6)
    assert torch.equal(a[0], b[0]) and torch.equal(a[1], b[1])
    assert not torch.equal(a[0], c[0]) and not torch.equal(a[1], c[1])
    g1, g2 = torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)
    assert torch.equal(crop(batch, generator=g1)["K"], crop(batch, generator=g2)["K"])
    assert torch.equal(RandomZoomCrop(1.0)(batch)["image_prev"], batch["image_prev"])
    with pytest.raises(ConfigError):
        RandomZoomCrop(0.5)
    with pytest.raises(ConfigError):
        photometric_jitter(0.2, hue=0.7)


def test_perturbation_keeps_the_relative_pose(scene):
    traj = scene.trajectories()[0]
    R, t = random_motion(np.random.default_rng(0), 0.2, 10.0)
    new = perturb_about(traj[[4, 5]], traj[5][:3, 3], R, t)
    rel = relative_transform(_t(traj[4])[None].double(), _t(traj[5])[None].double())
    rel_new = relative_transform(torch.from_numpy(new[:1]), torch.from_numpy(new[1:]))
    assert torch.allclose(rel, rel_new, atol=1e-5)
    assert np.linalg.norm(new[1][:3, 3] - traj[5][:3, 3]) <= 0.2 + 1e-9
    angle = rotation_angle_deg(R, np.eye(3))
    assert angle <= 10.0 + 1e-9


def test_mix_indices_replaces_an_exact_share_of_each_batch():
    indices = list(range(40))
    mixed = mix_indices(indices, batch=8, n_views=30, n_real=100, share=0.25, seed=0, epoch=0)
    assert mixed == mix_indices(indices, batch=8, n_views=30, n_real=100, share=0.25, seed=0, epoch=0)
    assert mixed != mix_indices(indices, batch=8, n_views=30, n_real=100, share=0.25, seed=0, epoch=1)
    for b in range(5):
        chunk = mixed[8 * b: 8 * b + 8]
        assert chunk[:6] == indices[8 * b: 8 * b + 6]
        assert all(100 <= i < 130 for i in chunk[6:])
    assert len(set(mixed[6::8] + mixed[7::8])) == 10  # drawn without replacement
    assert mix_indices(indices, 8, 30, 100, 0.0, 0, 0) == indices


def test_view_pairs_dataset_collates_with_real_pairs(tmp_path):
    write_scene(tmp_path, "tiny", SynthConfig(width=64, height=48, sequences=2, frames=6), seed=2)
    store = FrameStore.open(tmp_path, "tiny", "train", FrameSettings(64, 48), cache_dir=tmp_path / "cache",
                            progress=False)
    pairs = PairDataset(store)
    settings = ViewSettings(max_translation_m=0.05, max_rotation_deg=3.0, seed=1)
    views = ViewPairs(pairs, settings, progress=False)
    assert len(views) == len(pairs) and views.render_seconds > 0
    again = ViewPairs(pairs, settings, progress=False)  # from the cache
    assert again.render_seconds == 0 and np.array_equal(again.images, views.images)
    assert len(list((tmp_path / "cache").glob("views-*.npz"))) == 1
    seen = [views.valid[j, side].mean() for j in range(len(views)) for side in range(2)]
    assert 0.5 < views.seen_share() <= 1.0 and views.seen_share() == pytest.approx(float(np.median(seen)))
    sample, real = views[0], pairs[0]
    assert set(sample) == set(real)
    for key in sample:
        assert sample[key].shape == real[key].shape and sample[key].dtype == real[key].dtype, key
    batch = next(iter(torch.utils.data.DataLoader(torch.utils.data.ConcatDataset([pairs, views]), batch_size=4,
                                                  sampler=[0, 1, len(pairs), len(pairs) + 1])))
    assert batch["image_prev"].shape == (4, 3, 48, 64)
    assert torch.all(batch["index_prev"][2:] == -1)
    assert float(batch["depth_prev"][2:].gt(0).float().mean()) > 0.5
    with pytest.raises(ConfigError):
        ViewSettings(max_rotation_deg=120.0)


def test_training_with_views_and_crops_resumes_exactly(tmp_path):
    from photoloc.train import resolve_config, resume_run, train

    write_scene(tmp_path / "data", "tiny", SynthConfig(width=96, height=72, sequences=2, frames=14), seed=3)
    base = [f"data.root={tmp_path / 'data'}", "data.scene=tiny", "data.width=64", "data.height=48",
            f"data.cache_dir={tmp_path / 'cache'}", "model.backbone=resnet18", "model.pretrained=none",
            "optim.epochs=1", "optim.batch_pairs=4", "runtime.val_every=0", "runtime.progress=false",
            "runtime.threads=1", "data.views_share=0.5", "data.crop_scale=1.2", "data.color_jitter=0.2",
            "data.jitter_hue=0.05", "data.views_max_translation_m=0.05", "data.views_max_rotation_deg=3"]
    train(resolve_config("paper", overrides=base), tmp_path / "straight")
    stopped = train(resolve_config("paper", overrides=base + ["runtime.stop_after_steps=2"]), tmp_path / "resumed")
    assert stopped["stopped"]
    resume_run(tmp_path / "resumed", ["runtime.stop_after_steps=0"])
    a = torch.load(tmp_path / "straight" / "checkpoints" / "final.pt", weights_only=True)
    b = torch.load(tmp_path / "resumed" / "checkpoints" / "final.pt", weights_only=True)
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    for bad in ("data.views_share=1.5", "data.crop_scale=0.9", "data.jitter_hue=0.6", "data.views_per_pair=0"):
        with pytest.raises(ConfigError, match=bad.split("=")[0]):
            resolve_config("paper", overrides=base + [bad])
