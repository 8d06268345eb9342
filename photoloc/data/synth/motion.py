"""Camera trajectories of the synthetic scenes: hand-held (indoor) and vehicle (outdoor) motion.

Poses are camera-to-world 4x4 float64, metres, OpenCV camera axes (x right, y down, z forward) in a
z-up world.

- hand-held: a room has one `Tour` (a closed wobbly ellipse around the middle of the free region,
  looking outwards at the walls and furniture, pitched down ~15 deg), and every sequence walks it from
  a random point in a random direction at ~`step_m` per frame (+-35 % smooth speed variation) with
  its own smooth deviations in position and viewing direction. Separate recordings of one room thus
  cover the same space, as in 7-Scenes, so test frames have training frames nearby. Rotation comes
  from walking round the loop (360 deg per ~2.5 m in the default room): ~1.5 deg per frame at 1 cm;
- vehicle: the centre line of a closed road loop offset into the right lane with slow lateral wander
  (+-0.5 m at most), heading along the path, small pitch and roll (suspension), speed varying smoothly
  by +-20 %; each sequence drives the loop once from a random starting point, in the same direction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from photoloc.errors import ConfigError


def rotation_ypr(yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """Camera-to-world rotations (N, 3, 3), OpenCV camera axes, world z up. The camera looks along
    (cos p cos y, cos p sin y, sin p); roll turns it about that viewing direction. Radians."""
    yaw, pitch, roll = (np.atleast_1d(np.asarray(a, np.float64)) for a in (yaw, pitch, roll))
    f = np.stack([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)], axis=-1)
    r0 = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], axis=-1)  # f x up, normalised
    d0 = np.cross(f, r0)                                                       # down
    c, s = np.cos(roll)[:, None], np.sin(roll)[:, None]
    r = c * r0 + s * d0
    d = -s * r0 + c * d0
    return np.stack([r, d, f], axis=-1)


def poses_from(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Stack rotations (N, 3, 3) and positions (N, 3) into (N, 4, 4) camera-to-world poses."""
    P = np.zeros((len(t), 4, 4))
    P[:, :3, :3] = R
    P[:, :3, 3] = t
    P[:, 3, 3] = 1.0
    return P


def smooth_noise(rng: np.random.Generator, n: int, sigma: float) -> np.ndarray:
    """A smooth random signal of length n: white noise low-passed with a Gaussian of `sigma` samples,
    scaled to unit standard deviation."""
    pad = int(4 * sigma) + 1
    x = ndimage.gaussian_filter1d(rng.standard_normal(n + 2 * pad), sigma)[pad:pad + n]
    return x / (x.std() + 1e-12)


def _speed_profile(rng: np.random.Generator, n: int, mean: float, var: float, sigma: float) -> np.ndarray:
    """Per-frame steps (n-1,) with the given mean and a smooth relative variation of std `var`."""
    if n < 2:
        return np.zeros(0)
    v = 1.0 + var * smooth_noise(rng, n - 1, sigma)
    v = np.clip(v, 0.3, 1.7)
    return mean * v / v.mean()


def periodic_noise(rng: np.random.Generator, theta: np.ndarray, harmonics: int = 4) -> np.ndarray:
    """A smooth 2pi-periodic random function of theta: Fourier harmonics 1..`harmonics` with random
    phases and 1/k amplitudes, scaled to max |value| = 1."""
    k = np.arange(1, harmonics + 1)[:, None]
    amp = rng.standard_normal((harmonics, 1)) / k
    ph = rng.uniform(0, 2 * np.pi, (harmonics, 1))
    f = (amp * np.cos(k * theta[None, :] + ph)).sum(axis=0)
    return f / (np.abs(f).max() + 1e-12)


@dataclass(frozen=True)
class Tour:
    """The route through a room that every hand-held sequence follows (with its own deviations), as
    people recording one room walk similar paths: a closed, wobbly ellipse around the middle of the
    free region, looking outwards at the furniture and walls (yaw = ellipse angle + wobble), pitched
    down ~15 deg. Dense samples over theta in [0, 2pi): position (K, 3), yaw/pitch/roll (K,) radians,
    arc length s (K + 1,) metres (s[-1] = loop length)."""

    position: np.ndarray
    yaw: np.ndarray
    pitch: np.ndarray
    roll: np.ndarray
    s: np.ndarray

    @property
    def length(self) -> float:
        return float(self.s[-1])


def room_tour(rng: np.random.Generator, region: tuple[np.ndarray, np.ndarray], samples: int = 4096) -> Tour:
    """The tour of a room whose camera region is the box `region` = (lo, hi) (see Tour). The ellipse's
    semi-axes are 30 % of the region's extent, the wobble 15 %, leaving 20 % for the sequences'
    own deviations (at most `handheld_trajectory`'s limits), so every pose stays inside the region."""
    lo, hi = (np.asarray(a, np.float64) for a in region)
    c, ext = (lo + hi) / 2, hi - lo
    th = np.linspace(0, 2 * np.pi, samples, endpoint=False)
    ax, ay = 0.3 * ext[0], 0.3 * ext[1]
    x = c[0] + ax * (1 + 0.15 * periodic_noise(rng, th)) * np.cos(th)
    y = c[1] + ay * (1 + 0.15 * periodic_noise(rng, th)) * np.sin(th)
    z = c[2] + 0.25 * ext[2] * periodic_noise(rng, th)
    pos = np.stack([x, y, z], axis=1)
    yaw = th + np.deg2rad(25) * periodic_noise(rng, th, 6)  # outwards; 1-2 deg/cm round the ellipse
    pitch = np.deg2rad(-15.0 + 12.0 * periodic_noise(rng, th, 6))
    roll = np.deg2rad(3.0 * periodic_noise(rng, th, 6))
    closed = np.concatenate([pos, pos[:1]], axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    return Tour(pos, yaw, pitch, roll, s)


def handheld_trajectory(rng: np.random.Generator, tour: Tour, region: tuple[np.ndarray, np.ndarray],
                        n_frames: int, step_m: float = 0.01) -> np.ndarray:
    """One hand-held sequence (n_frames, 4, 4) c2w: the `tour` walked from a random point in a random
    direction at a mean `step_m` metres per frame (speed varying smoothly by +-35 %), with the
    sequence's own smooth deviations: position up to 10 % of the region's extent, yaw +-15 deg, pitch
    +-10 deg, roll +-4 deg. Poses are clipped into `region` (the limits above keep them inside)."""
    if n_frames < 1:
        raise ConfigError(f"a sequence needs at least one frame, got {n_frames}")
    lo, hi = (np.asarray(a, np.float64) for a in region)
    L = tour.length
    steps = _speed_profile(rng, n_frames, step_m, 0.35, 12.0)
    direction = rng.choice([-1.0, 1.0])
    arc = (rng.uniform(0, L) + direction * np.concatenate([[0.0], np.cumsum(steps)])) % L
    K = len(tour.yaw)
    idx = np.concatenate([np.arange(K), [0]])
    pos = np.stack([np.interp(arc, tour.s, tour.position[idx, i]) for i in range(3)], axis=1)
    ang = [np.interp(arc, tour.s, np.unwrap(a[idx])) for a in (tour.yaw, tour.pitch, tour.roll)]

    def wobble(amplitude: float) -> np.ndarray:
        return amplitude * np.clip(smooth_noise(rng, n_frames, 15.0) / 2.5, -1, 1)

    ext = hi - lo
    pos = pos + np.stack([wobble(0.1 * e) for e in ext], axis=1)
    pos = np.clip(pos, lo, hi)
    yaw = ang[0] + wobble(np.deg2rad(15.0))
    pitch = ang[1] + wobble(np.deg2rad(10.0))
    roll = ang[2] + wobble(np.deg2rad(4.0))
    return poses_from(rotation_ypr(yaw, pitch, roll), pos)


def loop_poses(base: np.ndarray, n: int, radius: float = 0.25, yaw_deg: float = 25.0) -> np.ndarray:
    """n camera-to-world poses (nx4x4) from `base` (4x4) round a circle of `radius` m in its camera's x-z plane
    with a yaw sweep of +-yaw_deg, the last equal to the first: the view returns to its start, so a mapper's loop
    can close (tests and benchmarks of photoloc.mapping)."""
    out = []
    for k in range(n):
        t = 2 * np.pi * k / (n - 1)
        a = np.radians(yaw_deg * np.sin(t))
        T = np.eye(4)
        T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
        T[:3, 3] = [radius * (1 - np.cos(t)), 0.0, 0.6 * radius * np.sin(t)]
        out.append(base @ T)
    return np.array(out)


def rounded_rectangle(half_x: float, half_y: float, radius: float, spacing: float = 0.25) -> np.ndarray:
    """A closed, counter-clockwise rounded-rectangle polyline (N, 2) centred at the origin, points about
    `spacing` metres apart (the last point is not repeated)."""
    ax, ay = half_x - radius, half_y - radius
    pts = []
    corners = [(ax, ay, 0.0), (-ax, ay, 0.5 * np.pi), (-ax, -ay, np.pi), (ax, -ay, 1.5 * np.pi)]
    for i, (cx, cy, a0) in enumerate(corners):
        arc = np.linspace(a0, a0 + 0.5 * np.pi, max(2, int(0.5 * np.pi * radius / spacing)), endpoint=False)
        pts.append(np.stack([cx + radius * np.cos(arc), cy + radius * np.sin(arc)], axis=1))
        nx, ny, _ = corners[(i + 1) % 4]
        p0 = np.array([cx + radius * np.cos(a0 + 0.5 * np.pi), cy + radius * np.sin(a0 + 0.5 * np.pi)])
        p1 = np.array([nx + radius * np.cos(a0 + 0.5 * np.pi), ny + radius * np.sin(a0 + 0.5 * np.pi)])
        n = max(2, int(np.linalg.norm(p1 - p0) / spacing))
        pts.append(p0 + np.linspace(0, 1, n, endpoint=False)[:, None] * (p1 - p0))
    return np.concatenate(pts, axis=0)


def vehicle_trajectory(rng: np.random.Generator, route: np.ndarray, n_frames: int, lane_offset: float,
                       height: float, pitch_deg: float = -3.0) -> np.ndarray:
    """A car driving once around the closed `route` (N, 2 polyline, counter-clockwise), `lane_offset`
    metres to the right of it, camera `height` metres above the ground, from a random start."""
    if n_frames < 1:
        raise ConfigError(f"a sequence needs at least one frame, got {n_frames}")
    closed = np.concatenate([route, route[:1]], axis=0)
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    s_route = np.concatenate([[0.0], np.cumsum(seg)])
    loop = s_route[-1]
    steps = _speed_profile(rng, n_frames + 1, loop / max(n_frames, 1), 0.2, 20.0)
    s = (rng.uniform(0, loop) + np.concatenate([[0.0], np.cumsum(steps)])) % loop  # n_frames + 1 samples

    def at(arc: np.ndarray) -> np.ndarray:
        return np.stack([np.interp(arc, s_route, closed[:, i]) for i in range(2)], axis=1)

    c = at(s)
    tang = at((s + 0.5) % loop) - at((s - 0.5) % loop)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    right = np.stack([tang[:, 1], -tang[:, 0]], axis=1)
    offset = lane_offset + np.clip(0.3 * smooth_noise(rng, len(s), 25.0), -0.5, 0.5)
    xy = c + offset[:, None] * right
    z = height + 0.02 * smooth_noise(rng, len(s), 5.0)
    pos = np.concatenate([xy, z[:, None]], axis=1)
    # heading along the driven path (central differences, wrapping), plus small yaw/pitch/roll jitter
    nxt = np.roll(xy, -1, axis=0)
    prv = np.roll(xy, 1, axis=0)
    d = nxt - prv
    d[0] = xy[1] - xy[0]
    d[-1] = xy[-1] - xy[-2]
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    yaw = heading + np.deg2rad(0.4) * smooth_noise(rng, len(s), 4.0)
    pitch = np.deg2rad(pitch_deg) + np.deg2rad(0.4) * smooth_noise(rng, len(s), 4.0)
    roll = np.deg2rad(0.3) * smooth_noise(rng, len(s), 4.0)
    return poses_from(rotation_ypr(yaw, pitch, roll), pos)[:n_frames]
