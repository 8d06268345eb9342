"""photoloc.losses: masks, L_P, L_S, L_D, the total, on hand-made cases, on an analytic box room (exact
renders, optional noise) and on the project's synthetic scene generator (photoloc.data.synth)."""

from __future__ import annotations

import math

import kornia
import numpy as np
import pytest
import torch
from kornia.geometry.conversions import axis_angle_to_rotation_matrix
from scipy.ndimage import uniform_filter
from skimage.metrics import structural_similarity

from photoloc import geometry as G
from photoloc.errors import ConfigError, DataError
from photoloc.losses import (
    GeometryAwareLoss,
    LossConfig,
    masked_mean,
    photometric_loss,
    robust_mask,
    self_adaption_mask,
    ssim_avgpool3,
    ssim_kornia,
    ssim_loss,
)


@pytest.fixture(autouse=True)
def one_thread():
    """Small tensors: one intra-op thread is faster, and far faster on a CPU shared with other jobs."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


# --- an analytic synthetic scene ------------------------------------------------------------------------
class BoxRoom:
    """The inside of an axis-aligned box painted with a smooth solid (3D) texture, rendered exactly.

    Every surface point has one colour whatever the viewpoint (Lambertian, static): photometric consistency
    holds exactly, and depth is exact. Texture: a sum of 3D sinusoids with 0.3-1 m wavelengths.
    """

    def __init__(self, seed: int = 0, half=(2.0, 1.5, 2.5), n_waves: int = 24):
        g = torch.Generator().manual_seed(seed)
        d = torch.randn(n_waves, 3, generator=g, dtype=torch.float64)
        lam = 0.3 + 0.7 * torch.rand(n_waves, generator=g, dtype=torch.float64)
        self.k = 2 * math.pi * d / d.norm(dim=1, keepdim=True) / lam[:, None]
        self.phase = 2 * math.pi * torch.rand(n_waves, 3, generator=g, dtype=torch.float64)
        self.amp = torch.rand(n_waves, 3, generator=g, dtype=torch.float64)
        self.half = torch.tensor(half, dtype=torch.float64)

    def render(self, c2w: torch.Tensor, K: torch.Tensor, H: int, W: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(image 3xHxW in [0, 1], depth 1xHxW z in metres) of a camera-to-world pose inside the box."""
        v, u = torch.meshgrid(torch.arange(H, dtype=torch.float64), torch.arange(W, dtype=torch.float64),
                              indexing="ij")
        rays = torch.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)], -1)
        d = rays @ c2w[:3, :3].T
        c = c2w[:3, 3]
        t = torch.maximum((self.half - c) / d, (-self.half - c) / d).min(dim=-1).values  # exit point; z = t
        p = c + t[..., None] * d
        s = torch.sin((p @ self.k.T)[..., None] + self.phase)
        img = (0.5 + 0.9 * (self.amp * s).sum(-2) / self.amp.sum(0)).clamp(0, 1)
        return img.permute(2, 0, 1), t[None]


def rot(axis, angle_deg: float) -> torch.Tensor:
    a = torch.tensor(axis, dtype=torch.float64)
    return axis_angle_to_rotation_matrix((a / a.norm() * math.radians(angle_deg))[None])[0]


def rigid(R: torch.Tensor | None = None, t=(0.0, 0.0, 0.0)) -> torch.Tensor:
    T = torch.eye(4, dtype=torch.float64)
    if R is not None:
        T[:3, :3] = R
    T[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return T


def intrinsics(f: float, H: int, W: int) -> torch.Tensor:
    return torch.tensor([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], dtype=torch.float64)


# t-1 looks into a corner of the room (depths 1.5-3.6 m); t is 2.3 cm and ~1.1 deg away
POSE_PREV = rigid(rot([0, 1, 0], 35) @ rot([1, 0, 0], -10), (0.3, 0.2, -0.5))
POSE_CUR = POSE_PREV @ rigid(rot([0.5, 1, 0], 1.1), (0.02, -0.01, 0.005))


def make_batch(poses_prev, poses_cur, H=48, W=64, f=50.0, noise=0.0, seed=0, dtype=torch.float32,
               both_depths=False) -> dict[str, torch.Tensor]:
    """A pair batch (docs/architecture.md keys) rendered from the BoxRoom; optional Gaussian image noise."""
    room = BoxRoom(seed)
    K = intrinsics(f, H, W)
    g = torch.Generator().manual_seed(seed + 1)
    cols: dict[str, list[torch.Tensor]] = {}
    for i, (pp, pc) in enumerate(zip(poses_prev, poses_cur)):
        ip, dp = room.render(pp, K, H, W)
        ic, dc = room.render(pc, K, H, W)
        if noise:
            ip = ip + noise * torch.randn(ip.shape, generator=g, dtype=torch.float64)
            ic = ic + noise * torch.randn(ic.shape, generator=g, dtype=torch.float64)
        xp, qp = G.matrix_to_pose(pp)
        xc, qc = G.matrix_to_pose(pc)
        item = dict(image_prev=ip, image_cur=ic, depth_prev=dp, pose_prev=pp, pose_cur=pc, position_prev=xp,
                    position_cur=xc, quaternion_prev=qp, quaternion_cur=qc, K=K,
                    index_prev=torch.tensor(2 * i), index_cur=torch.tensor(2 * i + 1))
        if both_depths:
            item["depth_cur"] = dc
        for k, v in item.items():
            cols.setdefault(k, []).append(v)
    return {k: torch.stack(v).to(dtype) if v[0].is_floating_point() else torch.stack(v) for k, v in cols.items()}


def predict(batch, key: str, requires_grad: bool = True, dtype=None):
    x, q = batch[f"position_{key}"].clone(), batch[f"quaternion_{key}"].clone()
    if dtype is not None:
        x, q = x.to(dtype), q.to(dtype)
    return x.requires_grad_(requires_grad), q.requires_grad_(requires_grad)


def loss_at(loss: GeometryAwareLoss, batch, c2w_cur: torch.Tensor) -> dict[str, torch.Tensor]:
    """Loss with the ground truth for t-1 and the camera-to-world ``c2w_cur`` (B x 4 x 4) predicted for t."""
    xp, qp = predict(batch, "prev", requires_grad=False)
    xc, qc = G.matrix_to_pose(c2w_cur.to(batch["K"].dtype))
    return loss(xp, qp, xc, qc, batch)


# --- config ---------------------------------------------------------------------------------------------
def test_config_defaults_are_the_papers():
    c = LossConfig()
    assert (c.lambda_d, c.lambda_p, c.lambda_s, c.beta) == (1.0, 0.01, 0.1, 3.0)
    assert (c.strategy, c.adaptive, c.adaptive_threshold_px) == ("self_supervised", "gt", 10.0)
    assert not c.learn_beta and c.robust_drop_fraction == 0.0


@pytest.mark.parametrize("bad", [dict(lambda_p=-1.0), dict(beta=float("nan")), dict(adaptive="sometimes"),
                                 dict(strategy="gt"), dict(ssim="msssim"), dict(ssim_window=8),
                                 dict(robust_drop_fraction=1.0), dict(z_min=0.0), dict(adaptive_threshold_px=0)])
def test_config_rejects_bad_settings(bad):
    with pytest.raises(ConfigError, match=next(iter(bad))):
        LossConfig(**bad)


def test_config_from_dict_names_unknown_keys():
    assert LossConfig.from_dict({"lambda_p": 0.02}).lambda_p == 0.02
    with pytest.raises(ConfigError, match="lamda_p"):
        LossConfig.from_dict({"lamda_p": 0.02})


# --- normalisation, L_P, SSIM ---------------------------------------------------------------------------
def test_masked_mean_and_photometric_loss_normalisation():
    target = torch.zeros(2, 3, 2, 2)
    warped = torch.zeros(2, 3, 2, 2)
    warped[:, 0] = 0.3
    warped[:, 1] = 0.6  # per-pixel L1 colour error = (0.3 + 0.6 + 0) / 3 = 0.3
    warped[1, :, 0, 0] = 9.0  # a masked-out pixel must not count
    mask = torch.ones(2, 1, 2, 2, dtype=torch.bool)
    mask[1, 0, 0, 0] = False
    assert math.isclose(photometric_loss(target, warped, mask).item(), 0.3, rel_tol=1e-6)
    # mean over masked pixels and channels, pooled over the batch: (4 + 3) pixels x 3 channels
    values = torch.arange(2 * 3 * 2 * 2, dtype=torch.float32).reshape(2, 3, 2, 2)
    expected = values.permute(0, 2, 3, 1)[mask[:, 0]].mean()
    assert torch.allclose(masked_mean(values, mask), expected)


def test_ssim_avgpool3_matches_scipy_reference():
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(2, 3, 9, 12, generator=gen, dtype=torch.float64)
    y = (x + 0.2 * torch.rand(2, 3, 9, 12, generator=gen, dtype=torch.float64)).clamp(0, 1)
    ours = ssim_avgpool3(x, y).numpy()
    xn, yn = x.numpy(), y.numpy()

    def box(a):  # torch's "reflect" padding is scipy's "mirror"
        return uniform_filter(a, size=(1, 1, 3, 3), mode="mirror")

    c1, c2 = 0.01**2, 0.03**2
    mx, my = box(xn), box(yn)
    vx, vy, cxy = box(xn * xn) - mx**2, box(yn * yn) - my**2, box(xn * yn) - mx * my
    ref = (2 * mx * my + c1) * (2 * cxy + c2) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    np.testing.assert_allclose(ours, ref, atol=1e-12)


def test_ssim_kornia_matches_skimage_inside_the_border():
    # kornia's window 11 with sigma 1.5 is scikit-image's gaussian_weights=True window (truncate 3.5)
    rng = np.random.default_rng(1)
    a = rng.random((40, 50))
    b = np.clip(a + 0.1 * rng.standard_normal((40, 50)), 0, 1)
    _, ref = structural_similarity(a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
                                   data_range=1.0, full=True)
    ours = ssim_kornia(torch.from_numpy(a)[None, None], torch.from_numpy(b)[None, None], 11)[0, 0].numpy()
    np.testing.assert_allclose(ours[5:-5, 5:-5], ref[5:-5, 5:-5], atol=1e-6)


@pytest.mark.parametrize("kind", ["kornia", "avgpool3"])
def test_ssim_loss_zero_for_identical_and_grows_with_noise(kind):
    gen = torch.Generator().manual_seed(2)
    x = torch.rand(2, 3, 16, 20, generator=gen)
    mask = torch.ones(2, 1, 16, 20, dtype=torch.bool)
    assert ssim_loss(x, x.clone(), mask, kind).item() < 1e-6
    small = ssim_loss(x, (x + 0.02 * torch.randn(x.shape, generator=gen)).clamp(0, 1), mask, kind).item()
    large = ssim_loss(x, (x + 0.2 * torch.randn(x.shape, generator=gen)).clamp(0, 1), mask, kind).item()
    assert 0 < small < large <= 1


def test_kornia_nchw_ssim_is_plain_kornia_with_the_channels_last_values_and_gradients():
    # the peers' SSIM (benchmarks' peer loop): kornia.metrics.ssim on NCHW, same numbers as "kornia"
    gen = torch.Generator().manual_seed(4)
    x = torch.rand(2, 3, 24, 32, generator=gen)
    y = (x + 0.1 * torch.randn(x.shape, generator=gen)).clamp(0, 1)
    mask = torch.rand(2, 1, 24, 32, generator=gen) > 0.3
    losses, grads = {}, {}
    for kind in ("kornia", "kornia_nchw"):
        yy = y.clone().requires_grad_(True)
        losses[kind] = ssim_loss(x, yy, mask, kind, 11)
        losses[kind].backward()
        grads[kind] = yy.grad
    filled = torch.where(mask, y, x)
    plain = ((1 - kornia.metrics.ssim(x, filled, 11, max_val=1.0)) / 2).clamp(0, 1)
    torch.testing.assert_close(losses["kornia_nchw"], plain[mask.expand_as(plain)].mean(), atol=1e-6, rtol=0)
    torch.testing.assert_close(losses["kornia_nchw"], losses["kornia"], atol=1e-6, rtol=0)
    torch.testing.assert_close(grads["kornia_nchw"], grads["kornia"], atol=1e-7, rtol=1e-4)
    assert LossConfig(ssim="kornia_nchw", ssim_window=11).ssim == "kornia_nchw"


def test_ssim_loss_ignores_masked_out_pixels():
    gen = torch.Generator().manual_seed(3)
    x = torch.rand(1, 3, 16, 20, generator=gen)
    y = x.clone()
    y[..., :, :8] = torch.rand(1, 3, 16, 8, generator=gen)  # garbage on the left, masked out
    mask = torch.zeros(1, 1, 16, 20, dtype=torch.bool)
    mask[..., :, 8:] = True
    for kind in ("kornia", "avgpool3", "kornia_nchw"):
        assert ssim_loss(x, y, mask, kind).item() < 1e-6


# --- masks ----------------------------------------------------------------------------------------------
def plane_batch(flow_px: float, H=24, W=32, f=20.0, z=2.0):
    """Fronto-parallel textured plane at depth z; camera t moved along x so that the true flow is flow_px."""
    tx = -flow_px * z / f
    pose_cur = rigid(t=(tx, 0.0, 0.0))
    gen = torch.Generator().manual_seed(4)
    batch = dict(image_prev=torch.rand(1, 3, H, W, generator=gen), image_cur=torch.rand(1, 3, H, W, generator=gen),
                 depth_prev=torch.full((1, 1, H, W), z), pose_prev=torch.eye(4)[None], pose_cur=pose_cur[None].float(),
                 position_prev=torch.zeros(1, 3), position_cur=pose_cur[None, :3, 3].float(),
                 quaternion_prev=torch.tensor([[1.0, 0, 0, 0]]), quaternion_cur=torch.tensor([[1.0, 0, 0, 0]]),
                 K=intrinsics(f, H, W)[None].float())
    return batch


def mask_fraction_for(batch, predicted_flow_px: float, adaptive: str, f=20.0, z=2.0) -> tuple[float, float]:
    loss = GeometryAwareLoss(LossConfig(adaptive=adaptive))
    x = torch.tensor([[-predicted_flow_px * z / f, 0.0, 0.0]])
    out = loss(batch["position_prev"], batch["quaternion_prev"], x, batch["quaternion_cur"], batch)
    return out["mask_fraction"].item(), out["valid_fraction"].item()


def test_self_adaption_gt_reading_keeps_correct_predictions_of_large_motion():
    batch = plane_batch(flow_px=15.0)  # the true motion moves every pixel 15 px > h = 10
    m, v = mask_fraction_for(batch, 15.0, "gt")  # correct prediction: every valid pixel counts
    assert m == pytest.approx(v) and v > 0.4
    assert mask_fraction_for(batch, 15.0, "flow")[0] == 0.0  # literal reading: all masked (flow 15 > 10)
    assert mask_fraction_for(batch, 15.0, "off")[0] == pytest.approx(v)


def test_self_adaption_gt_reading_masks_collapsed_predictions():
    batch = plane_batch(flow_px=15.0)
    # predicting no motion: 15 px from the true correspondence -> masked in (a); zero flow -> kept by (b)
    assert mask_fraction_for(batch, 0.0, "gt")[0] == 0.0
    m_flow, v_flow = mask_fraction_for(batch, 0.0, "flow")
    assert m_flow == pytest.approx(v_flow) and m_flow > 0.9
    # 6 px from the truth: kept; 12 px: dropped
    assert mask_fraction_for(batch, 9.0, "gt")[0] > 0.4
    assert mask_fraction_for(batch, 3.0, "gt")[0] == 0.0


def test_self_adaption_mask_function_l1_threshold():
    pixels = torch.tensor([[[[0.0, 0.0], [6.0, 4.0], [6.0, 4.1]]]])
    ref = torch.zeros_like(pixels)
    assert self_adaption_mask(pixels, ref, 10.0).tolist() == [[[[True, True, False]]]]


def test_robust_mask_drops_the_largest_errors_per_pair():
    error = torch.arange(20, dtype=torch.float32).reshape(2, 1, 2, 5)
    mask = torch.ones(2, 1, 2, 5, dtype=torch.bool)
    mask[1, 0, 0, 0] = False
    keep = robust_mask(error, mask, 0.2)
    assert keep[0].sum() == 8 and not keep[0, 0, 1, 3:].any()  # 2 of 10 dropped: the largest
    assert keep[1].sum() == 9 - 1 and not keep[1, 0, 1, 4]  # floor(0.2 * 9) = 1 of the 9 masked dropped
    assert torch.equal(robust_mask(error, mask, 0.0), mask)


def test_robust_mask_removes_a_moving_object():
    batch = make_batch([POSE_PREV], [POSE_CUR], noise=0.01)
    batch["image_cur"][..., 10:20, 20:30] = 1 - batch["image_cur"][..., 10:20, 20:30]  # something moved
    plain = loss_at(GeometryAwareLoss(LossConfig()), batch, batch["pose_cur"])["L_P"].item()
    robust = loss_at(GeometryAwareLoss(LossConfig(robust_drop_fraction=0.08)), batch, batch["pose_cur"])["L_P"].item()
    clean = loss_at(GeometryAwareLoss(LossConfig()), make_batch([POSE_PREV], [POSE_CUR], noise=0.01),
                    batch["pose_cur"])["L_P"].item()
    assert plain > 1.5 * clean  # the moving patch dominates the plain loss
    assert robust < clean  # dropping 8 % of the pixels (the patch is 3.3 %) removes it and some noise tail


# --- L_D ------------------------------------------------------------------------------------------------
def test_pose_loss_fixed_beta_hand_value():
    batch = make_batch([POSE_PREV], [POSE_CUR])
    xp, qp = predict(batch, "prev", requires_grad=False)
    xc, qc = predict(batch, "cur", requires_grad=False)
    xp = xp + torch.tensor([[0.3, 0.4, 0.0]])  # 0.5 m
    qc = torch.tensor([[0.0, 1.0, 0.0, 0.0]])  # unit, ||q - q^|| computed below
    loss = GeometryAwareLoss(LossConfig(lambda_p=0, lambda_s=0))
    out = loss(xp, qp, xc, qc, batch)
    dq = (qc - batch["quaternion_cur"]).norm().item()
    assert out["L_D"].item() == pytest.approx(0.5 + 3.0 * dq, rel=1e-5)
    assert out["total"].item() == pytest.approx(out["L_D"].item())
    assert "L_P" not in out and "L_S" not in out
    # the raw network quaternion is normalised before the comparison
    out2 = loss(xp, qp, xc, 7.0 * qc, batch)
    assert out2["L_D"].item() == pytest.approx(out["L_D"].item(), rel=1e-6)


def test_learned_beta_gets_gradients_and_starts_at_the_papers_beta():
    batch = make_batch([POSE_PREV, POSE_PREV], [POSE_CUR, POSE_CUR])
    loss = GeometryAwareLoss(LossConfig(learn_beta=True, lambda_p=0, lambda_s=0))
    params = dict(loss.named_parameters())
    assert set(params) == {"pose_loss.s_x", "pose_loss.s_q"}
    assert not list(GeometryAwareLoss(LossConfig()).parameters())
    xp, qp = predict(batch, "prev")
    xc, qc = predict(batch, "cur")
    out = loss(xp + 0.1, qp + 0.05, xc, qc, batch)
    assert out["beta"].item() == pytest.approx(3.0, rel=1e-6)
    L_x, L_q = out["L_x"].item(), out["L_q"].item()
    s_x, s_q = 0.0, -math.log(3.0)
    assert out["L_D"].item() == pytest.approx(L_x * math.exp(-s_x) + s_x + L_q * math.exp(-s_q) + s_q, rel=1e-5)
    out["total"].backward()
    for name, p in params.items():
        assert p.grad is not None and p.grad.abs().item() > 0, name
    # dL/ds = 1 - L e^{-s}
    assert params["pose_loss.s_x"].grad.item() == pytest.approx(1 - L_x, rel=1e-4)
    opt = torch.optim.SGD(loss.parameters(), lr=0.1)
    before = params["pose_loss.s_q"].item()
    opt.step()
    assert params["pose_loss.s_q"].item() != before


# --- the photometric terms on the synthetic scene -------------------------------------------------------
def test_true_pose_warp_matches_at_noise_level():
    sigma = 0.01
    noisy = make_batch([POSE_PREV], [POSE_CUR], H=96, W=128, f=100.0, noise=sigma)
    clean = make_batch([POSE_PREV], [POSE_CUR], H=96, W=128, f=100.0)
    loss = GeometryAwareLoss(LossConfig())
    out_clean = loss_at(loss, clean, clean["pose_cur"])
    out_noisy = loss_at(loss, noisy, noisy["pose_cur"])
    assert out_clean["valid_fraction"].item() > 0.9
    assert out_clean["mask_fraction"].item() == pytest.approx(out_clean["valid_fraction"].item())
    # exact images: only bilinear interpolation of I_t remains, 0.1 % of the range
    assert out_clean["L_P"].item() < 2e-3
    # noise sigma in both images: E|n - bilinear(n')| lies between 0.89 and 1.13 sigma
    assert out_noisy["L_P"].item() < 1.2 * sigma


@pytest.mark.parametrize("kind", ["kornia", "avgpool3"])
def test_photometric_terms_rise_with_translation_and_rotation_error(kind):
    batch = make_batch([POSE_PREV], [POSE_CUR], H=96, W=128, f=100.0, noise=0.01)
    loss = GeometryAwareLoss(LossConfig(ssim=kind, adaptive="off"))
    cur = batch["pose_cur"][0].double()

    def terms(T):
        out = loss_at(loss, batch, (cur @ T)[None])
        return out["L_P"].item() + out["L_S"].item()

    base = terms(rigid())
    for direction in ([1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]):
        d = torch.tensor(direction)
        seq = [terms(rigid(t=tuple((s * d).tolist()))) for s in (0.005, 0.01, 0.02, 0.04)]
        assert base < seq[0] < seq[1] < seq[2] < seq[3], (direction, base, seq)
    for axis in ([1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]):
        seq = [terms(rigid(rot(axis, a))) for a in (0.25, 0.5, 1.0, 2.0)]
        assert base < seq[0] < seq[1] < seq[2] < seq[3], (axis, base, seq)


@pytest.mark.parametrize("kind", ["kornia", "avgpool3"])
def test_descent_on_photometric_terms_recovers_the_relative_pose(kind):
    # t's predicted pose starts 2.9 cm / 1.9 deg off; t-1's is exact. Only L_P + L_S (no L_D, no mask from
    # the ground truth) drive a quasi-Newton gradient descent (L-BFGS, float64) back to the true pose.
    batch = make_batch([POSE_PREV], [POSE_CUR], H=96, W=128, f=100.0, noise=0.005, dtype=torch.float64)
    start = POSE_CUR @ rigid(rot([1.5, -1.2, 0.3], 1.9), (0.02, -0.015, 0.015))
    x_true, q_true = batch["position_cur"], batch["quaternion_cur"]
    x0, q0 = G.matrix_to_pose(start[None])
    assert G.translation_error(x0, x_true).item() > 0.025 and G.rotation_error_deg(q0, q_true).item() > 1.5
    loss = GeometryAwareLoss(LossConfig(lambda_d=0, lambda_p=1, lambda_s=1, adaptive="off", ssim=kind))
    xp, qp = predict(batch, "prev", requires_grad=False)
    x, q = x0.clone().requires_grad_(True), q0.clone().requires_grad_(True)
    opt = torch.optim.LBFGS([x, q], lr=1, max_iter=100, line_search_fn="strong_wolfe", tolerance_grad=1e-12,
                            tolerance_change=1e-14, history_size=20)

    def closure():
        opt.zero_grad()
        total = loss(xp, qp, x, q, batch)["total"]
        total.backward()
        return total

    opt.step(closure)
    t_err = G.translation_error(x.detach(), x_true).item()
    r_err = G.rotation_error_deg(q.detach(), q_true).item()
    assert t_err < 0.01 and r_err < 0.5, (t_err, r_err)


# --- gradients, strategies, degenerate batches ----------------------------------------------------------
@pytest.mark.parametrize("adaptive", ["off", "gt"])
@pytest.mark.parametrize("kind", ["kornia", "avgpool3"])
def test_full_loss_gradcheck_float64(kind, adaptive):
    batch = make_batch([POSE_PREV], [POSE_CUR], H=10, W=12, f=10.0, noise=0.0, dtype=torch.float64)
    cfg = LossConfig(lambda_d=1.0, lambda_p=1.0, lambda_s=1.0, ssim=kind, ssim_window=5, adaptive=adaptive,
                     adaptive_threshold_px=50.0)
    loss = GeometryAwareLoss(cfg)
    xp, qp = predict(batch, "prev")
    xc, qc = predict(batch, "cur")
    with torch.no_grad():  # away from the kink of ||x - x^|| at zero, which finite differences cannot see
        xp += torch.tensor([[-0.004, 0.002, 0.003]], dtype=torch.float64)
        qp += torch.tensor([[0.001, -0.003, 0.002, 0.001]], dtype=torch.float64)
        xc += torch.tensor([[0.01, -0.005, 0.003]], dtype=torch.float64)
        qc += torch.tensor([[0.0, 0.004, -0.003, 0.002]], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda a, b, c, d: loss(a, b, c, d, batch)["total"], (xp, qp, xc, qc))


def grads_of_photometric_terms(strategy: str):
    batch = make_batch([POSE_PREV], [POSE_CUR], H=24, W=32, f=25.0, noise=0.01)
    loss = GeometryAwareLoss(LossConfig(lambda_d=0, strategy=strategy))
    xp, qp = predict(batch, "prev")
    xc, qc = predict(batch, "cur")
    with torch.no_grad():
        xp += 0.005
        xc -= 0.005
    loss(xp, qp, xc, qc, batch)["total"].backward()
    return [t.grad for t in (xp, qp, xc, qc)]


def test_self_supervised_strategy_sends_gradients_to_both_poses():
    for g in grads_of_photometric_terms("self_supervised"):
        assert g is not None and g.abs().sum() > 0 and torch.isfinite(g).all()


def test_gt_current_strategy_uses_the_ground_truth_pose_of_t():
    gp, gq, gc, gqc = grads_of_photometric_terms("gt_current")
    assert gp.abs().sum() > 0 and gq.abs().sum() > 0
    assert gc is None or gc.abs().sum() == 0
    assert gqc is None or gqc.abs().sum() == 0


@pytest.mark.parametrize("kind", ["kornia", "avgpool3"])
@pytest.mark.parametrize("case", ["no_depth", "behind", "outside", "adaption"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_no_valid_pixel_gives_zero_loss_and_zero_gradient(kind, case, dtype):
    batch = make_batch([POSE_PREV, POSE_PREV], [POSE_CUR, POSE_CUR], H=12, W=16, f=12.0, dtype=dtype)
    xc_shift = torch.zeros(1, 3, dtype=dtype)
    if case == "no_depth":
        batch["depth_prev"].zero_()
    elif case == "behind":
        xc_shift = (batch["pose_cur"][0, :3, :3] @ torch.tensor([0.0, 0.0, 10.0], dtype=dtype))[None]
    elif case == "outside":
        xc_shift = (batch["pose_cur"][0, :3, :3] @ torch.tensor([30.0, 0.0, 0.0], dtype=dtype))[None]
    elif case == "adaption":  # 0.5 m sideways: every pixel moves 1.7-4 px, more than h = 1 px
        xc_shift = (batch["pose_cur"][0, :3, :3] @ torch.tensor([0.5, 0.0, 0.0], dtype=dtype))[None]
    cfg = LossConfig(lambda_d=0, lambda_p=1, lambda_s=1, ssim=kind,
                     adaptive="gt" if case == "adaption" else "off", adaptive_threshold_px=1.0)
    loss = GeometryAwareLoss(cfg)
    xp, qp = predict(batch, "prev")
    xc, qc = predict(batch, "cur")
    with torch.no_grad():
        xc += xc_shift
    out = loss(xp, qp, xc, qc, batch)
    assert out["mask_fraction"].item() == 0.0
    assert out["L_P"].item() == 0.0 and out["L_S"].item() == 0.0 and out["total"].item() == 0.0
    out["total"].backward()
    for t in (xp, qp, xc, qc):
        assert t.grad is not None and torch.isfinite(t.grad).all() and (t.grad == 0).all()


def test_dtypes_and_bf16_autocast():
    batch = make_batch([POSE_PREV], [POSE_CUR], H=24, W=32, f=25.0, noise=0.01)
    loss = GeometryAwareLoss(LossConfig())
    xp, qp = predict(batch, "prev")
    xc, qc = predict(batch, "cur")
    ref = loss(xp, qp, xc + 0.01, qc, batch)
    assert ref["total"].dtype == torch.float32
    out64 = loss(*(t.double() for t in (xp, qp, xc + 0.01, qc)), batch)
    assert out64["total"].dtype == torch.float64
    assert out64["total"].item() == pytest.approx(ref["total"].item(), rel=1e-4)
    # a network under bf16 autocast hands over bf16 outputs; the loss runs in float32 anyway
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = loss(*(t.bfloat16() for t in (xp, qp, xc + 0.01, qc)), batch)
    assert out["total"].dtype == torch.float32 and torch.isfinite(out["total"])
    assert out["L_P"].item() == pytest.approx(ref["L_P"].item(), rel=0.05)  # bf16 rounding of the poses only


def test_output_keys():
    batch = make_batch([POSE_PREV], [POSE_CUR], H=12, W=16, f=12.0)
    xp, qp = predict(batch, "prev")
    xc, qc = predict(batch, "cur")
    out = GeometryAwareLoss(LossConfig(learn_beta=True))(xp, qp, xc, qc, batch)
    assert set(out) == {"total", "L_D", "L_x", "L_q", "beta", "s_x", "s_q", "L_P", "L_S", "valid_fraction",
                        "mask_fraction"}
    assert all(v.dim() == 0 and torch.isfinite(v) for v in out.values())
    out = GeometryAwareLoss(LossConfig(lambda_p=0, lambda_s=0, log_unweighted=True))(xp, qp, xc, qc, batch)
    assert "L_P" in out and not out["L_P"].requires_grad


def test_bidirectional_pools_both_directions():
    batch = make_batch([POSE_PREV], [POSE_CUR], H=24, W=32, f=25.0, noise=0.01, both_depths=True)
    loss = GeometryAwareLoss(LossConfig(bidirectional=True, adaptive="off"))
    xp, qp = predict(batch, "prev")
    xc, qc = predict(batch, "cur")
    xc = xc + 0.01
    out = loss(xp, qp, xc, qc, batch)
    c2w_p, c2w_c = G.pose_to_matrix(xp, qp), G.pose_to_matrix(xc, qc)
    fwd = G.warp(batch["image_cur"], batch["depth_prev"], G.relative_transform(c2w_p, c2w_c), batch["K"])
    rev = G.warp(batch["image_prev"], batch["depth_cur"], G.relative_transform(c2w_c, c2w_p), batch["K"])
    target = torch.cat([batch["image_prev"], batch["image_cur"]])
    expected = photometric_loss(target, torch.cat([fwd.image, rev.image]), torch.cat([fwd.valid, rev.valid]))
    assert out["L_P"].item() == pytest.approx(expected.item(), rel=1e-6)
    one_way = GeometryAwareLoss(LossConfig(adaptive="off"))(xp, qp, xc, qc, batch)["L_P"].item()
    assert out["L_P"].item() != pytest.approx(one_way, rel=1e-6)


# --- bad input ------------------------------------------------------------------------------------------
def test_bad_batches_raise_data_errors():
    batch = make_batch([POSE_PREV], [POSE_CUR], H=12, W=16, f=12.0)
    xp, qp = predict(batch, "prev")
    xc, qc = predict(batch, "cur")
    loss = GeometryAwareLoss()
    with pytest.raises(DataError, match="depth_prev"):
        loss(xp, qp, xc, qc, {k: v for k, v in batch.items() if k != "depth_prev"})
    with pytest.raises(DataError, match="depth_prev must have shape"):
        loss(xp, qp, xc, qc, {**batch, "depth_prev": batch["depth_prev"][:, :, :-1]})
    bad = {**batch, "image_cur": batch["image_cur"].clone()}
    bad["image_cur"][0, 0, 0, 0] = float("nan")
    with pytest.raises(DataError, match=r"frames 0->1\): image_cur has NaN"):
        loss(xp, qp, xc, qc, bad)
    with pytest.raises(DataError, match="predictions"):
        loss(xp[:, :2], qp, xc, qc, batch)


# --- the project's synthetic scene generator (photoloc.data.synth) --------------------------------------
@pytest.fixture(scope="module")
def synth_pair():
    """Frames 5 and 6 of sequence 0 of a SyntheticScene at 160x120 (textured room, exact depth, uint8 colour)."""
    synth = pytest.importorskip("photoloc.data.synth", reason="photoloc.data.synth (the scene generator) absent")
    scene = synth.SyntheticScene(synth.SynthConfig(width=160, height=120, sequences=2, frames=40), seed=0)
    traj = scene.trajectories()[0]
    (rgb_p, depth_p), (rgb_c, _) = scene.render(traj[5]), scene.render(traj[6])
    pp, pc = torch.from_numpy(traj[5]), torch.from_numpy(traj[6])
    xp, qp = G.matrix_to_pose(pp)
    xc, qc = G.matrix_to_pose(pc)
    img = lambda a: torch.from_numpy(np.array(a)).permute(2, 0, 1).double() / 255  # noqa: E731
    return dict(image_prev=img(rgb_p)[None], image_cur=img(rgb_c)[None],
                depth_prev=torch.from_numpy(np.array(depth_p)).double()[None, None], pose_prev=pp[None],
                pose_cur=pc[None], position_prev=xp[None], position_cur=xc[None], quaternion_prev=qp[None],
                quaternion_cur=qc[None], K=torch.from_numpy(scene.K)[None])


@pytest.mark.parametrize("kind", ["kornia", "avgpool3"])
def test_synth_scene_true_pose_lowest_and_terms_rise(synth_pair, kind):
    batch = synth_pair
    loss = GeometryAwareLoss(LossConfig(ssim=kind, adaptive="off"))
    cur = batch["pose_cur"][0]

    def terms(T):
        out = loss_at(loss, batch, (cur @ T)[None])
        return out["L_P"].item(), out["L_S"].item()

    lp_true, ls_true = terms(rigid())
    assert lp_true < 0.005  # uint8 rounding and bilinear resampling of exact renders
    base = lp_true + ls_true
    for d in ([1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]):
        seq = [sum(terms(rigid(t=tuple(s * np.array(d))))) for s in (0.005, 0.01, 0.02, 0.04)]
        assert base < seq[0] < seq[1] < seq[2] < seq[3], (d, base, seq)
    for axis in ([1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]):
        seq = [sum(terms(rigid(rot(axis, a)))) for a in (0.25, 0.5, 1.0, 2.0)]
        assert base < seq[0] < seq[1] < seq[2] < seq[3], (axis, base, seq)


@pytest.mark.parametrize("kind", ["kornia", "avgpool3"])
def test_synth_scene_descent_recovers_the_relative_pose(synth_pair, kind):
    batch = synth_pair
    start = batch["pose_cur"][0] @ rigid(rot([1.5, -1.2, 0.3], 1.9), (0.02, -0.015, 0.015))
    x0, q0 = G.matrix_to_pose(start[None])
    loss = GeometryAwareLoss(LossConfig(lambda_d=0, lambda_p=1, lambda_s=1, adaptive="off", ssim=kind))
    xp, qp = predict(batch, "prev", requires_grad=False)
    x, q = x0.clone().requires_grad_(True), q0.clone().requires_grad_(True)
    opt = torch.optim.LBFGS([x, q], lr=1, max_iter=100, line_search_fn="strong_wolfe", tolerance_grad=1e-12,
                            tolerance_change=1e-14, history_size=20)

    def closure():
        opt.zero_grad()
        total = loss(xp, qp, x, q, batch)["total"]
        total.backward()
        return total

    opt.step(closure)
    t_err = G.translation_error(x.detach(), batch["position_cur"]).item()
    r_err = G.rotation_error_deg(q.detach(), batch["quaternion_cur"]).item()
    assert t_err < 0.01 and r_err < 0.5, (t_err, r_err)  # measured ~4-5 mm, 0.1-0.16 deg
