"""The photometric terms on consecutive REAL 7-Scenes frames (../shared/data/7scenes-sample, redkitchen).

Pairs whose two colour images are byte-identical are skipped: about 10 % of this recording's frames repeat the
previous frame's colour and depth while the pose moves on (up to 12 mm), so no pose explains them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from photoloc import geometry as G
from photoloc.data.camera import load_calibration
from photoloc.data.frames import FrameSettings
from photoloc.data.sevenscenes import list_frames, load_frame
from photoloc.losses import photometric_loss, ssim_kornia, ssim_loss

pytestmark = pytest.mark.real_data
W, H = 320, 240


@pytest.fixture(autouse=True)
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def to_tensors(frame) -> dict[str, torch.Tensor]:
    return dict(image=torch.from_numpy(np.array(frame.image)).permute(2, 0, 1).float()[None] / 255,
                depth=torch.from_numpy(np.array(frame.depth))[None, None],
                pose=torch.from_numpy(frame.pose).float()[None], K=torch.from_numpy(frame.K).float()[None])


def consecutive_pairs(root, n_pairs: int, stride: int):
    """Up to n_pairs consecutive (t-1, t) records of the train split, every `stride` frames, same sequence,
    colour images not identical."""
    records = list_frames(root, "redkitchen", "train")
    pairs = []
    for i in range(0, len(records) - 1, stride):
        a, b = records[i], records[i + 1]
        if a.sequence != b.sequence or a.color_path.read_bytes() == b.color_path.read_bytes():
            continue
        pairs.append((a, b))
        if len(pairs) == n_pairs:
            break
    return pairs


@pytest.fixture(scope="module")
def registered_and_raw(sample_root):
    calibration = load_calibration(sample_root / "redkitchen")
    out = []
    for a, b in consecutive_pairs(sample_root, 40, 16):
        item = {}
        for reg in (True, False):
            settings = FrameSettings(W, H, register_depth=reg)
            item[reg] = (to_tensors(load_frame(a, calibration, settings)),
                         to_tensors(load_frame(b, calibration, settings)))
        out.append(item)
    assert len(out) >= 30
    return out


def perturbations():
    for axis in range(3):
        for sign in (1.0, -1.0):
            t = torch.zeros(3)
            t[axis] = 0.02 * sign
            T = torch.eye(4)
            T[:3, 3] = t
            yield f"{sign * 2:+.0f} cm along camera axis {'xyz'[axis]}", T
            aa = torch.zeros(1, 3)
            aa[0, axis] = math.radians(1.0) * sign
            R = torch.eye(4)
            R[:3, :3] = axis_angle_to_rotation_matrix(aa)[0]
            yield f"{sign:+.0f} deg about camera axis {'xyz'[axis]}", R


def terms(prev, cur, c2w_cur):
    res = G.warp_pair(cur["image"], prev["depth"], prev["pose"], c2w_cur, prev["K"])
    return photometric_loss(prev["image"], res.image, res.valid).item(), \
        ssim_loss(prev["image"], res.image, res.valid).item(), res


def test_ground_truth_relative_pose_beats_2cm_1deg_perturbations(registered_and_raw):
    for item in registered_and_raw[::4]:  # 9 pairs
        prev, cur = item[True]
        lp_true, ls_true, res = terms(prev, cur, cur["pose"])
        assert res.valid.float().mean() > 0.5
        for name, T in perturbations():
            lp, ls, _ = terms(prev, cur, cur["pose"] @ T)
            assert lp_true < lp, (name, lp_true, lp)
            assert ls_true < ls, (name, ls_true, ls)


def test_registered_depth_gives_lower_photometric_error_than_raw(registered_and_raw):
    # Both on the pixels where both warps are valid (the raw depth covers more of the colour image, so the
    # masks differ); the camera moves ~7 mm per frame, so misregistered depth costs little per pair and the
    # comparison is over 30+ pairs.
    reg_sum = raw_sum = 0.0
    wins = 0
    for item in registered_and_raw:
        (p_reg, c_reg), (p_raw, c_raw) = item[True], item[False]
        res_reg = G.warp_pair(c_reg["image"], p_reg["depth"], p_reg["pose"], c_reg["pose"], p_reg["K"])
        res_raw = G.warp_pair(c_raw["image"], p_raw["depth"], p_raw["pose"], c_raw["pose"], p_raw["K"])
        both = res_reg.valid & res_raw.valid
        lp_reg = photometric_loss(p_reg["image"], res_reg.image, both).item()
        lp_raw = photometric_loss(p_reg["image"], res_raw.image, both).item()
        reg_sum += lp_reg
        raw_sum += lp_raw
        wins += lp_reg < lp_raw
    n = len(registered_and_raw)
    assert reg_sum / n < raw_sum / n, (reg_sum / n, raw_sum / n)
    assert wins > 0.6 * n, (wins, n)


def test_ssim_window_7_close_to_11_on_real_warps(registered_and_raw):
    # supports LossConfig.ssim_window's default: kornia's 7-tap window (sigma 1.5) vs the classic 11-tap one
    diffs, rel = [], []
    for item in registered_and_raw[::8]:
        prev, cur = item[True]
        res = G.warp_pair(cur["image"], prev["depth"], prev["pose"], cur["pose"], prev["K"])
        filled = torch.where(res.valid, res.image, prev["image"])
        m = res.valid.expand_as(filled)
        diffs.append((ssim_kornia(prev["image"], filled, 7) - ssim_kornia(prev["image"], filled, 11))[m].abs().mean())
        l7 = ssim_loss(prev["image"], res.image, res.valid, "kornia", 7)
        l11 = ssim_loss(prev["image"], res.image, res.valid, "kornia", 11)
        rel.append(abs(l7 - l11) / l11)
    assert max(diffs) < 0.01, diffs
    assert max(rel) < 0.1, rel  # measured ~3 %
