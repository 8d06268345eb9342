"""photoloc.data.pairs: FrameDataset / PairDataset keys, pairing rules, seeded sparsification, errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_sevenscenes import SCENE, make_scene
from torch.utils.data import DataLoader

from photoloc.data.cache import FrameStore
from photoloc.data.camera import SEVEN_SCENES_CALIBRATION
from photoloc.data.frames import FrameSettings
from photoloc.data.pairs import FrameDataset, PairDataset, frame_seed
from photoloc.errors import ConfigError, DataError

pytestmark = pytest.mark.real_data

PAIR_KEYS = {
    "image_prev": ((3, 240, 320), torch.float32), "image_cur": ((3, 240, 320), torch.float32),
    "depth_prev": ((1, 240, 320), torch.float32),
    "pose_prev": ((4, 4), torch.float32), "pose_cur": ((4, 4), torch.float32),
    "position_prev": ((3,), torch.float32), "position_cur": ((3,), torch.float32),
    "quaternion_prev": ((4,), torch.float32), "quaternion_cur": ((4,), torch.float32),
    "K": ((3, 3), torch.float32),
    "index_prev": ((), torch.int64), "index_cur": ((), torch.int64),
}


@pytest.fixture
def small_store(sample_root, tmp_path) -> FrameStore:
    root = make_scene(sample_root, tmp_path, train=((1, 4), (3, 3)), test=((2, 2),))
    return FrameStore.open(root, SCENE, "train", use_cache=False)


def test_pairs_on_real_split(sample_root):
    store = FrameStore.open(sample_root, SCENE, "train", use_cache=False)  # listing only: no decoding
    pairs = PairDataset(store, skip_repeated=False)
    # 4 training sequences of 90, 240, 240, 80 frames: one pair fewer than frames in each.
    assert len(pairs) == 650 - 4
    assert len(PairDataset(store, gap=2, skip_repeated=False)) == 650 - 8
    for i, j in pairs.pairs:
        a, b = store.records[i], store.records[j]
        assert a.sequence == b.sequence and b.frame - a.frame == 1
    test_store = FrameStore.open(sample_root, SCENE, "test", use_cache=False)
    assert len(PairDataset(test_store, skip_repeated=False)) == 200 - 2


def test_pair_sample_keys_and_values(small_store):
    ds = PairDataset(small_store)
    assert ds.pairs == [(0, 1), (1, 2), (2, 3), (4, 5), (5, 6)]  # never seq-01 frame 3 -> seq-03 frame 0
    sample = ds[3]
    assert set(sample) == set(PAIR_KEYS)
    for key, (shape, dtype) in PAIR_KEYS.items():
        assert tuple(sample[key].shape) == shape and sample[key].dtype == dtype, key
    assert (sample["index_prev"].item(), sample["index_cur"].item()) == (4, 5)
    prev = small_store.frame(4)
    np.testing.assert_allclose(sample["image_prev"].permute(1, 2, 0).numpy() * 255, prev.image, atol=1e-3)
    assert 0.0 <= sample["image_cur"].min() and sample["image_cur"].max() <= 1.0
    np.testing.assert_array_equal(sample["depth_prev"][0].numpy(), prev.depth)
    np.testing.assert_allclose(sample["pose_prev"].numpy(), prev.pose, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(sample["position_cur"], sample["pose_cur"][:3, 3])
    for q in (sample["quaternion_prev"], sample["quaternion_cur"]):
        assert q[0] >= 0 and abs(float(q.norm()) - 1.0) < 1e-6
    np.testing.assert_allclose(sample["K"].numpy(), SEVEN_SCENES_CALIBRATION.color.scaled(320, 240).matrix())
    assert "depth_cur" not in sample
    both = PairDataset(small_store, both_depths=True)[3]
    assert set(both) == set(PAIR_KEYS) | {"depth_cur"}
    np.testing.assert_array_equal(both["depth_cur"][0].numpy(), small_store.frame(5).depth)


def test_frame_dataset(small_store):
    ds = FrameDataset(small_store)
    assert len(ds) == 7
    sample = ds[6]
    assert set(sample) == {"image", "depth", "pose", "position", "quaternion", "K", "index"}
    assert sample["image"].shape == (3, 240, 320) and sample["depth"].shape == (1, 240, 320)
    assert sample["index"].dtype == torch.int64 and sample["index"].item() == 6
    with pytest.raises(IndexError):
        ds[7]


def test_sparsification_is_seeded_per_frame(small_store):
    ds = PairDataset(small_store, depth_fraction=0.2, both_depths=True, seed=3)
    full = small_store.frame(1).depth
    a = ds[0]["depth_cur"][0].numpy()  # frame 1 as "cur" of pair (0, 1) ...
    b = ds[1]["depth_prev"][0].numpy()  # ... and as "prev" of pair (1, 2)
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(ds[1]["depth_prev"], ds[1]["depth_prev"])  # next epoch: same pixels
    np.testing.assert_array_equal(FrameDataset(small_store, depth_fraction=0.2, seed=3)[1]["depth"][0], a)
    kept, valid = (a > 0).sum(), (full > 0).sum()
    assert kept == round(0.2 * valid)
    assert np.all(a[a > 0] == full[a > 0])
    other = PairDataset(small_store, depth_fraction=0.2, both_depths=True, seed=4)[0]["depth_cur"][0].numpy()
    assert not np.array_equal(a > 0, other > 0)
    # The seed depends on the frame's identity, not on its position in a split.
    assert frame_seed(small_store.records[1], 3) == (3, frame_seed(small_store.records[1], 0)[1])
    assert frame_seed(small_store.records[1], 3) != frame_seed(small_store.records[2], 3)


def test_dataloader_batches(small_store, tmp_path):
    store = FrameStore.open(small_store.scene_dir.parent, SCENE, "train", FrameSettings(160, 120),
                            cache_dir=tmp_path / "cache", progress=False)
    loader = DataLoader(PairDataset(store, depth_fraction=0.6), batch_size=2, shuffle=False)
    batches = list(loader)
    assert len(batches) == 3
    assert batches[0]["image_prev"].shape == (2, 3, 120, 160) and batches[0]["index_cur"].tolist() == [1, 2]
    assert batches[-1]["depth_prev"].shape == (1, 1, 120, 160)


def test_missing_frames_break_pairs(sample_root, tmp_path):
    root = make_scene(sample_root, tmp_path, train=((1, 5),), test=((2, 2),))
    for suffix in ("color.jpg", "depth.png", "pose.txt"):
        (root / SCENE / "seq-01" / f"frame-000002.{suffix}").unlink()
    store = FrameStore.open(root, SCENE, "train", use_cache=False)
    numbers = [(store.records[i].frame, store.records[j].frame) for i, j in PairDataset(store).pairs]
    assert numbers == [(0, 1), (3, 4)]
    assert [(store.records[i].frame, store.records[j].frame) for i, j in PairDataset(store, gap=2).pairs] == [
        (1, 3)]


def test_no_pairs_and_bad_settings(sample_root, tmp_path):
    root = make_scene(sample_root, tmp_path, train=((1, 1), (3, 1)), test=((2, 3),))
    store = FrameStore.open(root, SCENE, "train", use_cache=False)
    with pytest.raises(DataError, match="no frame pairs with gap 1") as info:
        PairDataset(store)
    assert str(root / SCENE) in str(info.value)
    test_store = FrameStore.open(root, SCENE, "test", use_cache=False)
    with pytest.raises(DataError, match="gap 3"):
        PairDataset(test_store, gap=3)
    for bad in (dict(gap=0), dict(gap=1.5), dict(depth_fraction=-0.1), dict(depth_fraction=2)):
        with pytest.raises(ConfigError):
            PairDataset(test_store, **bad)
    empty = FrameStore([], SEVEN_SCENES_CALIBRATION, FrameSettings(), scene_dir=root / SCENE, split="train")
    for cls in (PairDataset, FrameDataset):
        with pytest.raises(DataError, match="no frames") as info:
            cls(empty)
        assert str(root / SCENE) in str(info.value)


def test_pairs_with_a_repeated_colour_image_are_dropped(sample_root, tmp_path):
    """The real sample repeats colour images (the colour stream stalled while the pose moved on)."""
    from photoloc.data.cache import FrameStore
    from photoloc.data.frames import FrameSettings
    from photoloc.data.pairs import PairDataset
    from photoloc.data.sevenscenes import list_frames

    records = [r for r in list_frames(sample_root, "redkitchen", "train") if r.sequence == "seq-03"][:40]
    store = FrameStore.from_records(records, load_calibration_for(records), FrameSettings(64, 48),
                                    cache_dir=tmp_path, progress=False)
    kept = PairDataset(store)
    everything = PairDataset(store, skip_repeated=False)
    assert len(kept.repeated) >= 3 and len(kept) + len(kept.repeated) == len(everything)
    for i, j in kept.repeated:
        assert (store.frame(i).image == store.frame(j).image).all()
        assert abs(store.frame(i).pose - store.frame(j).pose).max() > 0
    for i, j in kept.pairs:
        assert (store.frame(i).image != store.frame(j).image).any()


def load_calibration_for(records):
    from photoloc.data.camera import load_calibration

    return load_calibration(records[0].color_path.parent.parent)
