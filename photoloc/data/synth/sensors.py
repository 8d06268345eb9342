"""Depth-sensor models for the synthetic scenes: a Kinect-like structured-light camera and a spinning
LIDAR whose hits are projected into the colour camera (the paper's RobotCar set-up, Table 5).

Depth maps are HxW float32 metres of z in the camera frame, 0 = no measurement.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from PIL import Image
from scipy import ndimage, special

from photoloc.data.depth import project_points_to_depth
from photoloc.data.synth.render import BoxScene


@dataclass(frozen=True)
class KinectModel:
    """A Kinect-v1-like depth camera (defaults from Nguyen, Izadi, Lovell 2012 and Khoshelham 2012).

    - axial noise: sigma(z) = noise_a + noise_b * (z - 0.4)^2 metres (grows with z^2);
    - range: nothing below min_range_m or beyond max_range_m;
    - holes at depth edges: pixels within `edge_px` of a depth jump > edge_jump_m + edge_rel * z, on the
      far (background) side, like the projector shadows and mixed pixels of a real Kinect;
    - grazing incidence: nothing where the angle between ray and surface normal exceeds grazing_deg;
    - random dropouts: blobs covering about `dropout` of the image plus `speckle` isolated pixels.
    """

    noise_a: float = 0.0012
    noise_b: float = 0.0019
    min_range_m: float = 0.4
    max_range_m: float = 4.0
    edge_jump_m: float = 0.03
    edge_rel: float = 0.02
    edge_px: int = 2
    grazing_deg: float = 78.0
    dropout: float = 0.02
    speckle: float = 0.003

    def apply(self, depth: np.ndarray, incidence_cos: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Sensor depth from exact depth (HxW float32 m, 0 = none) and |cos| of the incidence angle."""
        z = depth.astype(np.float32, copy=True)
        valid = z > 0
        H, W = z.shape
        # holes on the far side of depth discontinuities
        big = np.where(valid, z, np.float32(1e3))
        near = ndimage.minimum_filter(big, size=2 * self.edge_px + 1)
        jump = z - near > (self.edge_jump_m + self.edge_rel * z)
        holes = jump
        # grazing angles, range limits
        holes |= incidence_cos < np.float32(np.cos(np.deg2rad(self.grazing_deg)))
        holes |= (z < self.min_range_m) | (z > self.max_range_m)
        # blob dropouts: a smooth random field (1/8 resolution, bilinearly enlarged with Pillow, 1 ms)
        # thresholded at the normal quantile of `dropout`: irregular blobs of ~10-30 px
        if self.dropout > 0:
            cell = 8
            ch, cw = H // cell + 2, W // cell + 2
            field = ndimage.gaussian_filter(rng.standard_normal((ch, cw)).astype(np.float32), 1.0)
            field /= field.std() + np.float32(1e-12)
            big_field = np.asarray(Image.fromarray(field).resize((cw * cell, ch * cell), Image.BILINEAR))
            holes |= big_field[:H, :W] > np.float32(special.ndtri(1.0 - self.dropout))
        holes |= rng.random((H, W), dtype=np.float32) < self.speckle
        sigma = np.float32(self.noise_a) + np.float32(self.noise_b) * (z - np.float32(0.4)) ** 2
        z += sigma * rng.standard_normal((H, W), dtype=np.float32)
        z[holes | ~valid] = 0.0
        z[z < 0] = 0.0
        return z


@dataclass(frozen=True)
class LidarModel:
    """A spinning multi-beam LIDAR (Velodyne-HDL-32E-like: 32 beams from -30 to +10 deg, 0.2 deg azimuth
    steps) mounted `offset_m` from the camera in the camera frame (x right, y down, z forward: default
    0.35 m above and 0.25 m behind it), horizontal. Only beams within the camera's horizontal half
    field of view plus `fov_margin_deg` of the heading are cast (the others cannot reach the image).
    Hits beyond `max_range_m` are dropped (paper: < 20 m); ranges get Gaussian noise `noise_m`.

    The scan pattern is kept sparse in the camera image at any resolution: the azimuth step is at least
    `min_px_az` camera pixels and the beams at least `min_px_elev` pixels apart (fewer beams at low
    resolutions), so the projected depth covers ~2-4 % of the pixels (< 5 %, as RobotCar's)."""

    beams: int = 32
    elev_min_deg: float = -30.0
    elev_max_deg: float = 10.0
    az_step_deg: float = 0.2
    fov_margin_deg: float = 10.0
    max_range_m: float = 20.0
    noise_m: float = 0.02
    offset_m: tuple[float, float, float] = (0.0, -0.35, -0.25)
    min_px_az: float = 2.0
    min_px_elev: float = 8.0

    def pattern(self, focal_px: float) -> "LidarModel":
        """This LIDAR with azimuth step and beam count adapted to a camera of focal length focal_px."""
        deg_per_px = np.degrees(1.0 / focal_px)
        span = self.elev_max_deg - self.elev_min_deg
        beams = int(min(self.beams, np.floor(span / (self.min_px_elev * deg_per_px)) + 1))
        step = max(self.az_step_deg, self.min_px_az * deg_per_px)
        return dataclasses.replace(self, beams=max(beams, 2), az_step_deg=float(step))

    def directions(self, half_fov_deg: float = 180.0) -> np.ndarray:
        """Unit beam directions (3, beams, n_azimuth) in a frame with x forward, y left, z up, for
        azimuths within +-half_fov_deg of forward."""
        e = np.deg2rad(np.linspace(self.elev_min_deg, self.elev_max_deg, self.beams))[:, None]
        n = int(np.floor(min(half_fov_deg, 180.0) / self.az_step_deg))
        a = np.deg2rad(np.arange(-n, n + 1) * self.az_step_deg)[None, :]
        return np.stack(np.broadcast_arrays(np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)))

    def lidar_pose(self, cam_pose: np.ndarray) -> np.ndarray:
        """LIDAR-to-world: at the camera plus `offset_m` (camera frame), level, facing the camera's
        heading (its forward axis projected on the ground)."""
        f = cam_pose[:3, 2].copy()
        f[2] = 0.0
        f /= max(np.linalg.norm(f), 1e-9)
        left = np.array([-f[1], f[0], 0.0])
        P = np.eye(4)
        P[:3, 0], P[:3, 1], P[:3, 2] = f, left, (0.0, 0.0, 1.0)
        P[:3, 3] = cam_pose[:3, :3] @ np.asarray(self.offset_m) + cam_pose[:3, 3]
        return P

    def scan(self, scene: BoxScene, cam_pose: np.ndarray, rng: np.random.Generator,
             half_fov_deg: float = 180.0) -> np.ndarray:
        """World points (N, 3) of one scan (azimuths within +-half_fov_deg of the heading) taken at
        the LIDAR pose that goes with `cam_pose`."""
        P = self.lidar_pose(cam_pose)
        d_l = self.directions(half_fov_deg).reshape(3, -1)
        d_w = (P[:3, :3] @ d_l).astype(np.float32)
        hits = scene.cast(P[:3, 3], d_w, max_t=self.max_range_m)
        r = hits.depth  # unit directions: ray parameter = range in metres
        r = r + np.float32(self.noise_m) * rng.standard_normal(r.shape, dtype=np.float32)
        keep = (hits.face >= 0) & (r > 0.5) & (r < self.max_range_m)
        return (P[:3, 3][:, None] + d_w[:, keep] * r[keep]).T

    def depth(self, scene: BoxScene, cam_pose: np.ndarray, K: np.ndarray, width: int, height: int,
              rng: np.random.Generator) -> np.ndarray:
        """Sparse camera depth (HxW float32 m): the scan projected into the camera and z-buffered,
        kept below `max_range_m` from the camera too."""
        half = np.degrees(np.arctan(max(K[0, 2] + 0.5, width - 0.5 - K[0, 2]) / K[0, 0]))
        pts = self.pattern(K[0, 0]).scan(scene, cam_pose, rng, half + self.fov_margin_deg)
        return project_points_to_depth(pts, cam_pose, K, width, height, max_range_m=self.max_range_m)
