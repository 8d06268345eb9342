"""Training augmentations that keep the pose labels and the warp of L_P / L_S exact.

- `photometric_jitter`: kornia's per-image brightness / contrast / saturation / hue jitter (as MapNet and
  AtLoc use); applied to the network input only, so the photometric terms still compare the real colours.
- `RandomZoomCrop`: per pair, a random zoom s in [1, max_scale] and a random crop window of size
  (W / s, H / s), resampled back to W x H; the same window for both frames of a pair (they share one K),
  the images bilinearly, the depth maps by nearest neighbour (no depth is invented between surfaces), and
  K changed to the crop's camera, so back-projection and projection, hence the warp, stay exact. The pose
  labels are unchanged (a crop is a different camera at the same pose). Written with torch's
  affine_grid / grid_sample because no library adjusts the intrinsics and a nearest-sampled depth with it.

Both draw from torch's global RNG (seeded and checkpointed by photoloc.train), or from `generator`.
Batches follow docs/architecture.md (images Bx3xHxW in [0, 1], depths Bx1xHxW metres, K Bx3x3).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from photoloc.errors import ConfigError


def photometric_jitter(strength: float, hue: float = 0.0) -> torch.nn.Module:
    """kornia ColorJiggle: brightness, contrast, saturation factors in [1 - strength, 1 + strength] and a
    hue shift in [-hue, hue] (fraction of the colour circle, <= 0.5), per image. Bx3xHxW -> same."""
    if not 0 <= strength < 1 or not 0 <= hue <= 0.5:
        raise ConfigError(f"jitter strength must be in [0, 1) and hue in [0, 0.5], got {strength}, {hue}")
    import kornia.augmentation as KA

    return KA.ColorJiggle(brightness=strength, contrast=strength, saturation=strength, hue=hue, p=1.0)


def crop_intrinsics(K: torch.Tensor, scale: torch.Tensor, ox: torch.Tensor, oy: torch.Tensor) -> torch.Tensor:
    """K (Bx3x3) of the camera that sees the window with top-left edge at (ox, oy) (pixels, edge units of
    the input: pixel u spans [u - 0.5, u + 0.5]) magnified by `scale` (B): output pixel u' is input
    u = ox + (u' + 0.5) / s - 0.5, so fx' = s fx and cx' = s (cx - ox + 0.5) - 0.5 (same for y)."""
    K2 = K.clone()
    K2[:, 0, :] = K[:, 0, :] * scale[:, None]
    K2[:, 1, :] = K[:, 1, :] * scale[:, None]
    K2[:, 0, 2] = scale * (K[:, 0, 2] - ox + 0.5) - 0.5
    K2[:, 1, 2] = scale * (K[:, 1, 2] - oy + 0.5) - 0.5
    return K2


class RandomZoomCrop(torch.nn.Module):
    """Random zoom-and-crop of a pair batch (module docstring). max_scale = 1 is the identity.

    forward(batch) returns a new dict: image_prev/cur, depth_prev (and depth_cur if present) resampled,
    K adjusted; every other key as given.
    """

    def __init__(self, max_scale: float = 1.25):
        super().__init__()
        if not 1.0 <= float(max_scale) <= 4.0:
            raise ConfigError(f"crop max_scale must be in [1, 4], got {max_scale}")
        self.max_scale = float(max_scale)

    def forward(self, batch: dict, generator: torch.Generator | None = None) -> dict:
        if self.max_scale == 1.0:
            return dict(batch)
        image = batch["image_prev"]
        B, _, H, W = image.shape
        dev = image.device
        u = torch.rand(B, 3, generator=generator, device="cpu").to(dev, torch.float64)
        s = 1.0 + (self.max_scale - 1.0) * u[:, 0]
        ox = (W - W / s) * u[:, 1]
        oy = (H - H / s) * u[:, 2]
        # normalised coordinates (align_corners=False): x_src = x_out / s + (2 ox / W + 1 / s - 1)
        theta = torch.zeros(B, 2, 3, dtype=torch.float64, device=dev)
        theta[:, 0, 0] = 1.0 / s
        theta[:, 1, 1] = 1.0 / s
        theta[:, 0, 2] = 2.0 * ox / W + 1.0 / s - 1.0
        theta[:, 1, 2] = 2.0 * oy / H + 1.0 / s - 1.0
        grid = F.affine_grid(theta, [B, 1, H, W], align_corners=False).to(image.dtype)
        out = dict(batch)
        for key in ("image_prev", "image_cur"):
            out[key] = F.grid_sample(batch[key], grid, mode="bilinear", padding_mode="border", align_corners=False)
        for key in ("depth_prev", "depth_cur"):
            if key in batch:
                out[key] = F.grid_sample(batch[key], grid, mode="nearest", padding_mode="zeros", align_corners=False)
        K = batch["K"]
        out["K"] = crop_intrinsics(K.double(), s, ox, oy).to(K.dtype)
        return out


__all__ = ["photometric_jitter", "RandomZoomCrop", "crop_intrinsics"]
