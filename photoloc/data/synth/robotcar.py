"""A synthetic Oxford RobotCar traversal, in exactly the dataset's layout, on the outdoor street of `synth`.

    write_robotcar(root, "synth-01", RobotCarSynthConfig(width=160, height=120, frames=30), seed=0, start=0)

writes what photoloc.data.robotcar reads (see its docstring): ROOT/<name>/stereo/centre/<t>.png (the view
through a radially distorted lens, ray-cast per distorted pixel, then mosaiced to 8-bit GBRG Bayer),
stereo.timestamps, gps/ins.csv (50 Hz), vo/vo.csv (at the camera rate), lms_front/<t>.bin (a SICK-LMS-151-
like push-broom scanner, 541 beams over 270 deg, 50 Hz, mounted with the SDK's lms_front extrinsics) and
optionally ldmrs/<t>.bin (4 layers, 12.5 Hz), plus ROOT/models/stereo_narrow_left{.txt,_distortion_lut.bin}
and ROOT/extrinsics/*.txt with the SDK's real values. ROOT/<name>/synth_truth.npz holds the exact optical
camera poses (camera-to-world, absolute north-east-down) at the image timestamps.

The motion is continuous (a periodic cubic spline of the street's loop, a smooth speed and small smooth
yaw/pitch/roll oscillations), evaluated at each sensor's own timestamps; the sensors are not synchronised,
so the reader's interpolation of the 50 Hz INS is really tested. World: synth x = easting, y = northing,
z = up, offset to Oxford-like UTM coordinates.
"""

from __future__ import annotations

import errno
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.interpolate import CubicSpline

from photoloc.data.files import free_bytes, write_files_atomic, write_folder_atomic
from photoloc.data.robotcar import CAMERA_MODEL, se3_from_xyzrpy, xyzrpy_from_se3
from photoloc.data.synth import SynthConfig, SyntheticScene
from photoloc.data.synth.motion import poses_from, rotation_ypr
from photoloc.errors import ConfigError, DataError

#: the SDK's extrinsics (x y z roll pitch yaw, sensor in the vehicle frame) and centre camera axes
SDK_EXTRINSICS = {
    "stereo": (0, 0, 0, 0, 0, 0),
    "ins": (-1.7132, 0.1181, 1.1948, -0.0125, 0.0400, 0.0050),
    "lms_front": (1.7589, 0.2268, 1.0411, -0.0437, -1.4572, 0.0356),
    "ldmrs": (1.5349, 0.0090, 1.3777, 0.0205, 0.0767, -0.0299),
}
G_CAMERA_IMAGE = np.array([[0, 0, 1, 0], [1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 1]], np.float64)
#: synth world (x east, y north, z up) -> absolute north-east-down
NED_FROM_SYNTH = np.array([[0, 1, 0, 5735000.0], [1, 0, 0, 620000.0], [0, 0, -1, -60.0], [0, 0, 0, 1]])
T0_US = 1400075945000000  #: 2014-05-14 13:59:05 UTC
TRUTH = "synth_truth.npz"


@dataclass(frozen=True)
class RobotCarSynthConfig:
    """width, height: the native camera size; frames at camera_hz; INS at ins_hz; LMS at lms_hz; speed_mps:
    mean speed; k1, k2: radial distortion (normalised coordinates); lead_s / tail_s: sensor data before the
    first / after the last image (the push-broom scanner must reach 20 m ahead); lidar_noise_m: range noise."""

    width: int = 160
    height: int = 120
    frames: int = 30
    camera_hz: float = 16.0
    ins_hz: float = 50.0
    lms_hz: float = 50.0
    speed_mps: float = 6.0
    k1: float = -0.15
    k2: float = 0.03
    lead_s: float = 1.0
    tail_s: float = 4.5
    ldmrs: bool = False
    lidar_noise_m: float = 0.0

    def __post_init__(self) -> None:
        if self.width < 16 or self.height < 16 or self.width % 2 or self.height % 2:
            raise ConfigError(f"robotcar synth size must be even and >= 16, got {self.width}x{self.height}")
        if self.frames < 2:
            raise ConfigError(f"robotcar synth needs >= 2 frames, got {self.frames}")


class RobotCarSynth:
    """The street of SyntheticScene(outdoor, seed) driven once from arc position `start` (metres along the loop;
    None: from the seed). `camera_pose(t)` is the optical camera's camera-to-world pose (synth world) at UNIX
    time t (microseconds)."""

    def __init__(self, config: RobotCarSynthConfig = RobotCarSynthConfig(), seed: int = 0, start: float | None = None):
        self.config = c = config
        self.focal = c.width * 964.828979 / 1280.0  # the centre camera's field of view
        self.scene = SyntheticScene(
            SynthConfig(width=c.width, height=c.height, focal_px=self.focal, outdoor=True, sequences=2, frames=2), seed
        )
        route = self.scene.layout.route
        closed = np.concatenate([route, route[:1]])
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
        self.loop = float(s[-1])
        self._spline = CubicSpline(s, closed, bc_type="periodic")
        rng = np.random.default_rng([seed, 77])
        self.start = float(rng.uniform(0, self.loop) if start is None else start)
        self.phase = rng.uniform(0, 2 * np.pi, 5)
        self.K = self.scene.K.copy()
        self.dist = np.array([c.k1, c.k2, 0.0, 0.0, 0.0])
        self.G_vehicle_optical = se3_from_xyzrpy(SDK_EXTRINSICS["stereo"]) @ G_CAMERA_IMAGE
        self.image_times = (
            T0_US + round(c.lead_s * 1e6) + 1234 + np.round(np.arange(c.frames) * 1e6 / c.camera_hz).astype(np.int64)
        )
        self.end_time = int(self.image_times[-1] + c.tail_s * 1e6)

    def _arc(self, t_s: np.ndarray) -> np.ndarray:
        v = self.config.speed_mps
        return self.start + v * t_s + 0.12 * v * 5.0 / (2 * np.pi) * np.sin(2 * np.pi * t_s / 5.0 + self.phase[0])

    def camera_pose(self, t_us: np.ndarray) -> np.ndarray:
        """(N, 4, 4) optical camera-to-world poses (synth world, z up) at UNIX times (microseconds)."""
        t = (np.atleast_1d(np.asarray(t_us, np.int64)) - T0_US).astype(np.float64) * 1e-6
        s = self._arc(t) % self.loop
        c, d = self._spline(s), self._spline(s, 1)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        right = np.stack([d[:, 1], -d[:, 0]], axis=1)
        lay = self.scene.layout
        xy = c + (lay.lane_offset + 0.2 * np.sin(2 * np.pi * t / 7.0 + self.phase[1]))[:, None] * right
        z = lay.camera_height + 0.01 * np.sin(2 * np.pi * t / 1.3 + self.phase[2])
        yaw = np.arctan2(d[:, 1], d[:, 0]) + np.deg2rad(0.5) * np.sin(2 * np.pi * t / 3.1 + self.phase[3])
        pitch = np.deg2rad(-3.0 + 0.3 * np.sin(2 * np.pi * t / 2.3 + self.phase[4]))
        roll = np.deg2rad(0.3) * np.sin(2 * np.pi * t / 1.7 + self.phase[0])
        return poses_from(rotation_ypr(yaw, pitch, roll), np.concatenate([xy, z[:, None]], axis=1))

    def vehicle_pose(self, t_us: np.ndarray) -> np.ndarray:
        return self.camera_pose(t_us) @ np.linalg.inv(self.G_vehicle_optical)

    def distorted_image(self, pose: np.ndarray) -> np.ndarray:
        """HxWx3 uint8: the view through the distorted lens (each distorted pixel's own ray)."""
        c = self.config
        u, v = np.meshgrid(np.arange(c.width, dtype=np.float64), np.arange(c.height, dtype=np.float64))
        pts = np.stack([u.ravel(), v.ravel()], axis=1)[:, None, :]
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        und = cv2.undistortPoints(pts, self.K, self.dist, None, None, self.K, crit).reshape(-1, 2)
        rgb, _ = self.scene.render_points(pose, und)
        return np.floor(rgb + 0.5).clip(0, 255).astype(np.uint8).reshape(c.height, c.width, 3)

    def lut(self) -> np.ndarray:
        """The SDK-format LUT (2, H*W) float64: distorted (u; v) of each undistorted pixel."""
        c = self.config
        u, v = np.meshgrid(np.arange(c.width, dtype=np.float64), np.arange(c.height, dtype=np.float64))
        x, y = (u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1]
        r2 = x * x + y * y
        f = 1 + c.k1 * r2 + c.k2 * r2 * r2
        du, dv = x * f * self.K[0, 0] + self.K[0, 2], y * f * self.K[1, 1] + self.K[1, 2]
        return np.stack([du.ravel(), dv.ravel()])

    def lms_scan(self, t_us: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 3) float64 (x, y, reflectance) of one LMS scan (laser frame), beams -135..135 deg by 0.5 deg."""
        a = np.deg2rad(np.arange(-135.0, 135.0 + 1e-9, 0.5))
        d_l = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)])
        L = self.vehicle_pose(np.array([t_us]))[0] @ se3_from_xyzrpy(SDK_EXTRINSICS["lms_front"])
        r = self._cast(L, d_l, 50.0, rng)
        ok = r > 0
        return np.stack([r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok]), np.full(ok.sum(), 1000.0)], axis=1)

    def ldmrs_scan(self, t_us: int, rng: np.random.Generator) -> np.ndarray:
        """(n, 3) float64 (x, y, z) of one LD-MRS-like scan: 4 layers at +-0.8, +-1.6 deg, +-42.5 deg by 0.25."""
        e = np.deg2rad(np.array([-1.6, -0.8, 0.8, 1.6]))[:, None]
        a = np.deg2rad(np.arange(-42.5, 42.5 + 1e-9, 0.25))[None]
        d_l = np.stack(np.broadcast_arrays(np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e))).reshape(3, -1)
        L = self.vehicle_pose(np.array([t_us]))[0] @ se3_from_xyzrpy(SDK_EXTRINSICS["ldmrs"])
        r = self._cast(L, d_l, 50.0, rng)
        ok = r > 0
        return (d_l[:, ok] * r[ok]).T

    def _cast(self, L: np.ndarray, d_l: np.ndarray, max_range: float, rng: np.random.Generator) -> np.ndarray:
        d_w = (L[:3, :3] @ d_l).astype(np.float32)
        hits = self.scene.layout.scene.cast(L[:3, 3], d_w, max_t=max_range)
        r = hits.depth.astype(np.float64)
        if self.config.lidar_noise_m > 0:
            r = r + self.config.lidar_noise_m * rng.standard_normal(r.shape)
        return np.where((hits.face >= 0) & (r > 0.5) & (r < max_range), r, 0.0)


def footprint_depth_range(
    scene: SyntheticScene, pose: np.ndarray, K: np.ndarray, width: int, height: int, ss: int = 4
) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) HxW float32: the min and max rendered z over each pixel's footprint (sub-pixel offsets up to
    +-(0.5 + 0.5 / ss) px, ss x ss samples per pixel plus a ring), 0 where nothing is hit. `pose`: optical
    camera-to-world in the synth world; K: the intrinsics of the width x height image."""
    off = (np.arange(-1, ss + 1) + 0.5) / ss - 0.5  # sample offsets within and just around a pixel
    u = (np.arange(width)[:, None] + off[None]).ravel()
    v = (np.arange(height)[:, None] + off[None]).ravel()
    uu, vv = np.meshgrid(u, v)
    x, y = (uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1]
    dirs = np.einsum("ij,jhw->ihw", pose[:3, :3], np.stack([x, y, np.ones_like(x)])).astype(np.float32)
    z = scene.layout.scene.cast(pose[:3, 3], dirs).depth.reshape(height, ss + 2, width, ss + 2)
    z = z.transpose(0, 2, 1, 3).reshape(height, width, -1)
    valid = z > 0
    lo = np.where(valid, z, np.inf).min(axis=2)
    hi = np.where(valid, z, -np.inf).max(axis=2)
    lo[~valid.any(axis=2)] = 0
    hi[~valid.any(axis=2)] = 0
    return lo.astype(np.float32), hi.astype(np.float32)


def surface_distance(scene: SyntheticScene, points: np.ndarray) -> np.ndarray:
    """(N,) metres from each world point (N, 3) to the nearest box surface of the scene (inside or outside)."""
    box = scene.layout.scene
    lo, hi = box.LO[None], box.HI[None]
    p = np.asarray(points, np.float64)[:, None]
    out = np.maximum(lo - p, 0) + np.maximum(p - hi, 0)
    outside = np.linalg.norm(out, axis=2)
    inside = np.minimum(p - lo, hi - p).min(axis=2)  # > 0 only inside the box
    return np.where(inside > 0, inside, outside).min(axis=1)


def _csv(path: Path, header: str, rows: list[str]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(header + "\n" + "\n".join(rows) + "\n")


def _write_camera(tmp: Path, synth: RobotCarSynth) -> np.ndarray:
    """The centre camera's raw GBRG Bayer PNGs and stereo.timestamps -> the camera poses (Nx4x4, synth frame)."""
    (tmp / "stereo" / "centre").mkdir(parents=True)
    poses = synth.camera_pose(synth.image_times)
    for t, pose in zip(synth.image_times.tolist(), poses):
        rgb = synth.distorted_image(pose)
        bayer = np.empty(rgb.shape[:2], np.uint8)  # GBRG: row 0 G B, row 1 R G
        bayer[0::2, 0::2] = rgb[0::2, 0::2, 1]
        bayer[0::2, 1::2] = rgb[0::2, 1::2, 2]
        bayer[1::2, 0::2] = rgb[1::2, 0::2, 0]
        bayer[1::2, 1::2] = rgb[1::2, 1::2, 1]
        image = tmp / "stereo" / "centre" / f"{t}.png"
        if not cv2.imwrite(str(image), bayer):  # OpenCV gives no reason: a full disk is the usual one
            full = (free_bytes(tmp) or 0) < 2 * bayer.nbytes + (1 << 16)
            raise OSError(errno.ENOSPC if full else errno.EIO, "cannot write the image", str(image))
    (tmp / "stereo.timestamps").write_text("".join(f"{t} 1\n" for t in synth.image_times.tolist()))
    return poses


def _write_ins(tmp: Path, synth: RobotCarSynth, c: RobotCarSynthConfig) -> None:
    """gps/ins.csv: the INS's own pose (absolute NED) at c.ins_hz from T0."""
    G_vehicle_ins = se3_from_xyzrpy(SDK_EXTRINSICS["ins"])
    ins_t = (
        T0_US + 3000 + np.round(np.arange(0, (synth.end_time - T0_US) * 1e-6, 1 / c.ins_hz) * 1e6).astype(np.int64)
    )
    ned = NED_FROM_SYNTH @ synth.vehicle_pose(ins_t) @ G_vehicle_ins
    x = xyzrpy_from_se3(ned)
    vel = np.gradient(ned[:, :3, 3], (ins_t - ins_t[0]) * 1e-6, axis=0)
    rows = [
        f"{t},INS_SOLUTION_GOOD,51.7600000,-1.2600000,{-p[2]:.6f},{p[0]:.6f},{p[1]:.6f},{p[2]:.6f},30U,"
        f"{vv[0]:.6f},{vv[1]:.6f},{vv[2]:.6f},{p[3]:.10f},{p[4]:.10f},{p[5]:.10f}"
        for t, p, vv in zip(ins_t.tolist(), x, vel)
    ]
    _csv(
        tmp / "gps" / "ins.csv",
        "timestamp,ins_status,latitude,longitude,altitude,northing,easting,down,utm_zone,"
        "velocity_north,velocity_east,velocity_down,roll,pitch,yaw",
        rows,
    )


def _write_vo(tmp: Path, synth: RobotCarSynth, c: RobotCarSynthConfig) -> None:
    """vo/vo.csv at the camera rate over the whole recording: row = source pose in the destination (previous) frame."""
    vo_t = (
        T0_US
        + 1234
        + np.round(np.arange(0, (synth.end_time - T0_US) * 1e-6, 1 / c.camera_hz) * 1e6).astype(np.int64)
    )
    V = synth.vehicle_pose(vo_t)
    rel = xyzrpy_from_se3(np.linalg.inv(V[:-1]) @ V[1:])
    _csv(
        tmp / "vo" / "vo.csv",
        "source_timestamp,destination_timestamp,x,y,z,roll,pitch,yaw",
        [f"{vo_t[k + 1]},{vo_t[k]}," + ",".join(f"{a:.10f}" for a in rel[k]) for k in range(len(rel))],
    )


def _write_lidar(tmp: Path, synth: RobotCarSynth, c: RobotCarSynthConfig, rng: np.random.Generator) -> None:
    """The LMS (and LD-MRS) scans as .bin files with their timestamps files."""
    lidars = [("lms_front", c.lms_hz, synth.lms_scan, 7000)] + (
        [("ldmrs", 12.5, synth.ldmrs_scan, 11000)] if c.ldmrs else []
    )
    for lidar, hz, scan, offset in lidars:
        (tmp / lidar).mkdir()
        times = (
            T0_US + offset + np.round(np.arange(0, (synth.end_time - T0_US) * 1e-6, 1 / hz) * 1e6).astype(np.int64)
        )
        for t in times.tolist():
            scan(t, rng).astype("<f8").tofile(tmp / lidar / f"{t}.bin")
        (tmp / f"{lidar}.timestamps").write_text("".join(f"{t} 1\n" for t in times.tolist()))


def _write_truth(tmp: Path, synth: RobotCarSynth, c: RobotCarSynthConfig, poses: np.ndarray, seed: int) -> None:
    """The generator's ground truth (TRUTH .npz) and its settings (synth_robotcar.json)."""
    np.savez(
        tmp / TRUTH,
        image_times=synth.image_times,
        camera_poses_ned=NED_FROM_SYNTH @ poses,
        ned_from_synth=NED_FROM_SYNTH,
        K=synth.K,
        dist=synth.dist,
    )
    (tmp / "synth_robotcar.json").write_text(
        json.dumps(
            {
                "generator": "photoloc.data.synth.robotcar",
                "seed": seed,
                "start_m": synth.start,
                "config": asdict(c),
            },
            indent=2,
        )
        + "\n"
    )


def _write_models(root: Path, synth: RobotCarSynth) -> None:
    """The camera model, its distortion LUT and the SDK extrinsics, shared by the traversals of ROOT."""
    models, extr = root / "models", root / "extrinsics"
    models.mkdir(parents=True, exist_ok=True)
    extr.mkdir(parents=True, exist_ok=True)
    f, cx, cy = synth.K[0, 0], synth.K[0, 2], synth.K[1, 2]
    text = f"{f:.6f} {f:.6f} {cx:.6f} {cy:.6f}\n" + "".join(
        " ".join(f"{v:.6f}" for v in row) + "\n" for row in G_CAMERA_IMAGE
    )
    _atomic_write(models / f"{CAMERA_MODEL}.txt", text.encode())
    _atomic_write(models / f"{CAMERA_MODEL}_distortion_lut.bin", synth.lut().astype("<f8").tobytes())
    for sensor, values in SDK_EXTRINSICS.items():
        _atomic_write(extr / f"{sensor}.txt", (" ".join(f"{v:g}" for v in values) + "\n").encode())


def write_robotcar(
    root: str | os.PathLike,
    name: str,
    config: RobotCarSynthConfig = RobotCarSynthConfig(),
    seed: int = 0,
    start: float | None = None,
    overwrite: bool = False,
) -> Path:
    """Write one synthetic traversal ROOT/<name> (and ROOT/models, ROOT/extrinsics) in the RobotCar layout;
    built in a temporary folder (ROOT/.NAME.partial-HOST-PID, removed on a failure and, after a kill, by the next
    write) and renamed when complete. A full disk -> DataError naming ROOT. Returns the traversal folder."""
    root = Path(root)
    target = root / name
    if target.exists() and not overwrite:
        raise DataError("already exists (overwrite=True / --overwrite replaces it)", target)
    if target.exists() and not (target / TRUTH).is_file():
        raise DataError(f"exists and was not made by the RobotCar synthesiser (no {TRUTH}); not replacing it", target)
    synth = RobotCarSynth(config, seed, start)
    c = config
    rng = np.random.default_rng([seed, 78])

    def write(tmp: Path) -> None:
        poses = _write_camera(tmp, synth)
        _write_ins(tmp, synth, c)
        _write_vo(tmp, synth, c)
        _write_lidar(tmp, synth, c, rng)
        _write_truth(tmp, synth, c, poses, seed)
        _write_models(root, synth)

    return write_folder_atomic(target, write, f"the traversal {name}")


def _atomic_write(path: Path, data: bytes) -> None:
    write_files_atomic({path: data}, path.name)


def read_truth(traversal_dir: str | os.PathLike) -> dict[str, np.ndarray]:
    """The generator's ground truth of a traversal: image_times, camera_poses_ned (absolute), ned_from_synth."""
    with np.load(Path(traversal_dir) / TRUTH) as z:
        return {k: z[k] for k in z.files}
