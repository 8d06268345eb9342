"""Synthetic RGB-D scenes with exact ground truth, written in the 7-Scenes layout plus camera.json.

    scene = SyntheticScene(SynthConfig(width=320, height=240, sequences=3, frames=50), seed=0)
    rgb, depth = scene.render(scene.trajectories()[0][0])   # HxWx3 uint8, HxW float32 metres (z)
    path = write_scene("data", "synthroom", SynthConfig(), seed=0)

Conventions: world frame in metres with z up; poses camera-to-world 4x4 (OpenCV camera axes: x right,
y down, z forward); depth is z in the camera frame (not ray length), 0 = no surface; pixel (u, v) =
(column, row) with the centre of the top-left pixel at (0, 0). Intrinsics: fx = fy = 525 * width / 640
(the 7-Scenes colour camera), principal point at the image centre ((W - 1) / 2, (H - 1) / 2). Depth is
rendered in the colour camera, so camera.json says `depth_registered: true` (identity depth-to-colour).

On disk (what `write_scene` makes, readable by photoloc.data.sevenscenes):

    ROOT/NAME/TrainSplit.txt, TestSplit.txt   lines "sequenceN"
    ROOT/NAME/camera.json                     photoloc.data.camera schema, depth_registered: true
    ROOT/NAME/synth.json                      how it was made (seed, config, per-sequence statistics)
    ROOT/NAME/seq-NN/frame-XXXXXX.color.png   8-bit RGB
    ROOT/NAME/seq-NN/frame-XXXXXX.depth.png   uint16 millimetres of z, 0 = no measurement
    ROOT/NAME/seq-NN/frame-XXXXXX.pose.txt    4x4 camera-to-world, metres, 7-Scenes text format

Sequence k (0-based, as in `trajectories()[k]`) is written as seq-{k+1:02d} and listed as
"sequence{k+1}". Same seed and config -> byte-identical files (on one platform and library set).

What is rendered (modules): layout (the room / street boxes and their textures), textures
(skimage photographs, procedural patterns, mip-mapped atlas), render (the ray caster and
shading), motion (the room's tour and hand-held sequences; the car on the loop), sensors
(Kinect-like depth, LIDAR), png (the PNG writer).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from photoloc.data.camera import Calibration, Intrinsics, save_calibration
from photoloc.data.depth import depth_m_to_mm
from photoloc.data.files import write_folder_atomic
from photoloc.data.synth.layout import Layout, build_room, build_street
from photoloc.data.synth.motion import handheld_trajectory, room_tour, vehicle_trajectory
from photoloc.data.synth.png import PNG_LEVELS, write_png
from photoloc.data.synth.render import Hits, Lighting, camera_rays, world_dirs
from photoloc.data.synth.sensors import KinectModel, LidarModel
from photoloc.errors import ConfigError, DataError

__all__ = ["SynthConfig", "SyntheticScene", "write_scene", "KinectModel", "LidarModel", "SYNTH_JSON"]

SYNTH_JSON = "synth.json"
_BAND_PIXELS = 32768
_STREAM_LAYOUT, _STREAM_MOTION, _STREAM_LIGHT, _STREAM_SENSOR, _STREAM_TOUR = 0, 1, 2, 3, 4


FPS = 30.0  #: the frame rate a rolling shutter's readout is timed against (s between frames: 1 / FPS)
ROLLING_BAND = 8  #: rows exposed at one instant in a rolling-shutter render (a 20 ms readout: 0.33 ms a band)


@dataclass(frozen=True)
class SynthConfig:
    """What to render. Defaults: a learnable but small indoor scene (4 sequences x 200 frames at
    640x480; sequences 1-3 train, 4 test), noise-free dense depth, constant lighting.

    - width, height: image size in pixels; focal_px: None = 525 * width / 640.
    - sequences, frames: number of sequences and frames per sequence (>= 2 sequences: train and test).
    - test_sequences: 1-based sequence numbers listed in TestSplit.txt; () = the last
      max(1, sequences // 4). All others go to TrainSplit.txt.
    - step_m: mean translation per frame of the hand-held motion in metres (7-Scenes: ~0.01 m; the
      rotation, ~1.5 deg per frame at 0.01 m, follows from walking round the room's tour). Outdoor
      sequences drive the whole loop (~180 m) once, so their step is loop / frames (0.9 m at 200
      frames) and step_m is not used.
    - kinect_depth: apply `kinect` (noise growing with z^2, edge holes, range limits, dropouts).
    - lighting_change: each sequence gets its own lighting (gain, colour cast, light position and
      strength); within a sequence lighting is constant, so consecutive frames stay photo-consistent.
    - outdoor: a street loop driven by a car instead of the room; depth is sparse LIDAR (`lidar`,
      < 5 % of the pixels, < 20 m) and the sky has no depth.
    - mipmap: trilinear mip-mapping of the textures (level of detail from each pixel's footprint), so
      far or small surfaces are filtered instead of aliased (which would add pixel noise to the
      photometric error, worst at low resolutions). False: plain bilinear lookup, so a surface
      point's colour is exactly the same from every view (with mipmaps it changes only with the
      viewing distance and angle, smoothly: ~0.01 mip levels between consecutive frames).
    - png_compress_level: deflate level of the PNG files, 0-3 (ISA-L; 1 = fast, 3 = smallest).
    - readout_s: the colour camera's rolling shutter (s, 0: a global shutter): its rows exposed top to bottom over
      readout_s, the frames FPS (30) a second apart, each band of ROLLING_BAND rows seen from the trajectory's pose
      at its own instant (interpolated between the frames' poses, held at the first / last frame's beyond them);
      the middle row at the frame's instant, the pose the files record. Depth stays a global shutter (the frame's
      instant). A Kinect's colour camera reads out in ~20 ms (the TUM sample's: 21 ms, photoloc.shutter).
    """

    width: int = 640
    height: int = 480
    focal_px: float | None = None
    sequences: int = 4
    frames: int = 200
    test_sequences: tuple[int, ...] = ()
    step_m: float = 0.01
    kinect_depth: bool = False
    kinect: KinectModel = field(default_factory=KinectModel)
    lighting_change: bool = False
    outdoor: bool = False
    lidar: LidarModel = field(default_factory=LidarModel)
    mipmap: bool = True
    png_compress_level: int = 1
    readout_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("width", "height", "sequences", "frames"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ConfigError(f"synth {name} must be a positive integer, got {v!r}")
        if self.width < 8 or self.height < 8:
            raise ConfigError(f"synth image must be at least 8x8, got {self.width}x{self.height}")
        if self.sequences < 2:
            raise ConfigError(f"synth needs at least 2 sequences (train and test), got {self.sequences}")
        if self.focal_px is not None and not (np.isfinite(self.focal_px) and self.focal_px > 0):
            raise ConfigError(f"synth focal_px must be positive, got {self.focal_px}")
        test = tuple(int(s) for s in self.test_sequences)
        object.__setattr__(self, "test_sequences", test)
        bad = [s for s in test if not 1 <= s <= self.sequences]
        if bad:
            raise ConfigError(f"synth test_sequences {bad} outside 1..{self.sequences}")
        if test and len(set(test)) >= self.sequences:
            raise ConfigError("synth test_sequences leave no training sequence")
        if not (np.isfinite(self.step_m) and self.step_m > 0):
            raise ConfigError(f"synth step_m must be positive, got {self.step_m}")
        if (isinstance(self.readout_s, bool) or not isinstance(self.readout_s, (int, float))
                or not 0.0 <= self.readout_s <= 1.0 / FPS):
            raise ConfigError(f"synth readout_s must be seconds in [0, 1/{FPS:g}], got {self.readout_s!r}")
        if self.png_compress_level not in PNG_LEVELS:
            raise ConfigError(f"png_compress_level must be one of {PNG_LEVELS}, got {self.png_compress_level}")

    def split(self) -> tuple[list[int], list[int]]:
        """(train, test) 1-based sequence numbers."""
        test = sorted(set(self.test_sequences)) or list(
            range(self.sequences - max(1, self.sequences // 4) + 1, self.sequences + 1))
        train = [s for s in range(1, self.sequences + 1) if s not in test]
        return train, test

    def to_dict(self) -> dict:
        """The settings in their JSON form, as synth.json stores them (tuples, also nested ones, as lists), so
        a dict read back with read_synth_info compares equal."""
        return json.loads(json.dumps(dataclasses.asdict(self)))


class SyntheticScene:
    """One synthetic scene: geometry and textures (fixed by the seed alone), camera trajectories and
    lighting per sequence (seed + sequence number), sensor noise per frame (seed + sequence + frame).

    Changing `frames` or `sequences` keeps the room, its tour and each sequence's start and direction.
    """

    def __init__(self, config: SynthConfig | None = None, seed: int = 0):
        self.config = config or SynthConfig()
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ConfigError(f"synth seed must be a non-negative integer, got {seed!r}")
        self.seed = int(seed)
        c = self.config
        rng = self._rng(_STREAM_LAYOUT)
        self.layout: Layout = build_street(rng) if c.outdoor else build_room(rng)
        f = c.focal_px if c.focal_px is not None else 525.0 * c.width / 640.0
        self.intrinsics = Intrinsics(f, f, (c.width - 1) / 2.0, (c.height - 1) / 2.0, c.width, c.height)
        self.K = self.intrinsics.matrix()
        self.calibration = Calibration.registered(self.intrinsics)
        self._rays = camera_rays(self.K, c.width, c.height)
        self._pixel_angle = 1.0 / f if c.mipmap else None
        self._traj: list[np.ndarray] | None = None
        self._light: dict[int, Lighting] = {}

    def _rng(self, *stream: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, *stream])

    # --- trajectories and lighting ---------------------------------------------------------------
    def trajectories(self) -> list[np.ndarray]:
        """One (frames, 4, 4) float64 array of camera-to-world poses per sequence (index 0 = seq-01)."""
        if self._traj is None:
            c, L = self.config, self.layout
            tour = None if c.outdoor else room_tour(self._rng(_STREAM_TOUR), L.region)
            out = []
            for k in range(c.sequences):
                rng = self._rng(_STREAM_MOTION, k)
                if c.outdoor:
                    out.append(vehicle_trajectory(rng, L.route, c.frames, L.lane_offset, L.camera_height))
                else:
                    out.append(handheld_trajectory(rng, tour, L.region, c.frames, c.step_m))
            self._traj = out
        return [t.copy() for t in self._traj]

    def split(self) -> tuple[list[int], list[int]]:
        """(train, test) 1-based sequence numbers, as listed in TrainSplit.txt / TestSplit.txt."""
        return self.config.split()

    def lighting(self, sequence: int | None = None) -> Lighting:
        """The lighting of sequence index `sequence` (0-based); None or no lighting_change: the base."""
        base = self.layout.lighting
        if sequence is None or not self.config.lighting_change:
            return base
        if sequence not in self._light:
            self._light[sequence] = _vary_lighting(base, self._rng(_STREAM_LIGHT, sequence), self.layout)
        return self._light[sequence]

    # --- rendering -------------------------------------------------------------------------------
    def _trace(self, pose_c2w: np.ndarray, sequence: int | None = None,
               colour: bool = True) -> tuple[Hits, np.ndarray | None]:
        """Cast (and shade) a full image. Returns the full-image Hits and the HxWx3 uint8 colour.

        Casts the whole image, then shades it in bands of 32k pixels: the ~100 numpy passes of shading
        then run on arrays that stay in the CPU cache (the texture lookup measured 1.5x faster than in
        whole-image passes; 16k and 32k bands were equal, a banded cast was slower).
        Colour is round(255 * c) clipped, computed as floor(255 * c + 0.5)."""
        pose = _check_pose(pose_c2w)
        c = self.config
        H, W = c.height, c.width
        scene = self.layout.scene
        dirs = world_dirs(pose[:3, :3], *self._rays)
        crops = scene.crops(pose, self.K, W, H)
        light = self.lighting(sequence)
        hits = scene.cast(pose[:3, 3], dirs, crops)
        if not colour:
            return hits, None
        planar = np.empty((3, H, W), np.uint8)
        step = max(1, _BAND_PIXELS // W)
        for v0 in range(0, H, step):
            sl = slice(v0, min(H, v0 + step))
            band = Hits(depth=hits.depth[sl], face=hits.face[sl], dirs=dirs[:, sl], origin=hits.origin)
            for i, ch in enumerate(scene.shade(band, light, scale=255.0, bias=0.5, pixel_angle=self._pixel_angle)):
                np.clip(ch, 0, 255, out=ch)
                planar[i, sl] = ch  # float -> uint8 truncates: floor(x + 0.5) for x >= 0
        return hits, np.ascontiguousarray(planar.transpose(1, 2, 0))

    def render(self, pose_c2w: np.ndarray, sequence: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Render the exact view from `pose_c2w` (4x4 camera-to-world) under the lighting of sequence
        index `sequence` (0-based; None = the base lighting).

        Returns (rgb HxWx3 uint8, depth HxW float32 metres of z, 0 = no surface (sky)). Noise-free.
        """
        hits, rgb = self._trace(pose_c2w, sequence)
        return rgb, hits.depth

    def render_points(self, pose_c2w: np.ndarray, uv: np.ndarray,
                      sequence: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Cast the rays through arbitrary (sub-)pixel positions uv (N, 2) = (u, v) of a camera at
        `pose_c2w`. Returns (rgb (N, 3) float32 on the 0..255 scale before rounding, depth (N,) z)."""
        pose = _check_pose(pose_c2w)
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        x = ((uv[:, 0] - self.K[0, 2]) / self.K[0, 0])
        y = ((uv[:, 1] - self.K[1, 2]) / self.K[1, 1])
        dirs = (pose[:3, :3] @ np.stack([x, y, np.ones_like(x)])).astype(np.float32)
        hits = self.layout.scene.cast(pose[:3, 3], dirs)
        r, g, b = self.layout.scene.shade(hits, self.lighting(sequence), pixel_angle=self._pixel_angle)
        rgb = np.clip(np.stack([r, g, b], axis=1) * np.float32(255.0), 0, 255)
        return rgb.astype(np.float32), hits.depth

    def frame(self, sequence: int, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """What write_scene writes for frame `index` of sequence index `sequence` (0-based):
        (rgb HxWx3 uint8, sensor depth HxW float32 m (0 = none), pose 4x4 camera-to-world)."""
        traj = self._trajectory(sequence)
        if not 0 <= index < len(traj):
            raise ConfigError(f"frame {index} outside 0..{len(traj) - 1}")
        pose = traj[index]
        hits, rgb = self._trace(pose, sequence, colour=not self.config.readout_s)
        if self.config.readout_s:
            rgb = self.render_rolling(traj, index, sequence)
        depth = self.sensor_depth(hits, pose, sequence, index)
        return rgb, depth, pose.copy()

    def render_rolling(self, trajectory: np.ndarray, index: int, sequence: int | None = None) -> np.ndarray:
        """Frame `index` of `trajectory` (Nx4x4 camera-to-world, FPS frames a second) seen by a rolling shutter of
        config.readout_s: each band of ROLLING_BAND rows from the pose at its own instant (position linear, rotation
        Slerp between the frames', held at the ends) -> HxWx3 uint8 RGB (rounded as _trace rounds)."""
        from photoloc.poses import interpolate_poses

        c = self.config
        H, W = c.height, c.width
        times = np.arange(len(trajectory)) / FPS
        u = np.arange(W, dtype=np.float64)
        out = np.empty((H, W, 3), np.uint8)
        for v0 in range(0, H, ROLLING_BAND):
            v1 = min(H, v0 + ROLLING_BAND)
            instant = index / FPS + c.readout_s * ((v0 + v1 - 1) / 2 - (H - 1) / 2) / H
            _, at = interpolate_poses(times, trajectory, np.clip([instant], times[0], times[-1]))
            uv = np.stack(np.broadcast_arrays(u[None], np.arange(v0, v1, dtype=np.float64)[:, None]), -1)
            rgb, _ = self.render_points(at[0], uv.reshape(-1, 2), sequence)
            out[v0:v1] = np.floor(rgb + 0.5).clip(0, 255).astype(np.uint8).reshape(v1 - v0, W, 3)
        return out

    def _trajectory(self, sequence: int) -> np.ndarray:
        if self._traj is None:
            self.trajectories()
        if not 0 <= sequence < len(self._traj):
            raise ConfigError(f"sequence index {sequence} outside 0..{len(self._traj) - 1}")
        return self._traj[sequence]

    def sensor_depth(self, hits: Hits, pose: np.ndarray, sequence: int, index: int) -> np.ndarray:
        """The depth the configured sensor measures: exact z, Kinect-like, or LIDAR (outdoor)."""
        c = self.config
        rng = self._rng(_STREAM_SENSOR, sequence, index)
        if c.outdoor:
            return c.lidar.depth(self.layout.scene, pose, self.K, c.width, c.height, rng)
        if c.kinect_depth:
            return c.kinect.apply(hits.depth, self.layout.scene.incidence_cos(hits), rng)
        return hits.depth


def _vary_lighting(base: Lighting, rng: np.random.Generator, layout: Layout) -> Lighting:
    """A random lighting for one sequence: gain 0.65-1.35, a colour cast of up to +-15 % per channel,
    another sun direction and strength, and (indoor) the lamp moved and dimmed or brightened."""
    wb = 1.0 + rng.uniform(-0.15, 0.15, 3)
    wb = tuple(float(v) for v in wb / wb.mean())
    az = rng.uniform(-np.pi, np.pi)
    el = rng.uniform(np.deg2rad(15), np.deg2rad(70))
    sun = (float(np.cos(el) * np.cos(az)), float(np.cos(el) * np.sin(az)), float(-np.sin(el)))
    kw = dict(gain=float(rng.uniform(0.65, 1.35)), white_balance=wb, sun_dir=sun,
              sun_power=float(base.sun_power * rng.uniform(0.5, 1.5)),
              ambient=float(base.ambient * rng.uniform(0.7, 1.2)))
    if base.point_power > 0:
        lo, hi = layout.region
        kw["point_pos"] = (float(rng.uniform(lo[0], hi[0])), float(rng.uniform(lo[1], hi[1])),
                           float(base.point_pos[2]))
        kw["point_power"] = float(base.point_power * rng.uniform(0.4, 1.6))
    if layout.outdoor:
        warm = rng.uniform(0, 1)
        kw["sky_horizon"] = (0.85 + 0.1 * warm, 0.85 - 0.1 * warm, 0.9 - 0.3 * warm)
    return dataclasses.replace(base, **kw)


def _check_pose(pose: np.ndarray) -> np.ndarray:
    P = np.asarray(pose, np.float64)
    if P.shape != (4, 4) or not np.all(np.isfinite(P)):
        raise DataError(f"pose must be a finite 4x4 camera-to-world matrix, got shape {P.shape}")
    R = P[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or abs(np.linalg.det(R) - 1.0) > 1e-6:
        raise DataError("pose rotation is not a rotation matrix")
    return P


def write_pose(path: Path, pose: np.ndarray) -> None:
    """4x4 pose in the 7-Scenes text format (4 lines of 4 '%.18e' numbers, as numpy.savetxt)."""
    np.savetxt(path, pose, fmt="%.18e")


def write_scene(root: str | os.PathLike, name: str, config: SynthConfig | None = None, seed: int = 0, *,
                overwrite: bool = False, progress: Callable[[int, int], None] | None = None) -> Path:
    """Render a scene and write it as ROOT/NAME in the 7-Scenes layout (see the module docstring).

    The scene is written to a temporary folder next to the target (ROOT/.NAME.partial-HOST-PID, removed on
    any failure, and by the next call when its process was killed) and renamed when complete. A full disk ->
    DataError naming ROOT, the estimated size of the scene and the free space.
    An existing ROOT/NAME is an error unless `overwrite`; even then only a folder made by this function
    (it holds synth.json) is replaced. `progress(done, total)` is called after each frame.
    Returns the scene folder.
    """
    config = config or SynthConfig()
    if not name or "/" in name or "\\" in name or name in (".", ".."):
        raise ConfigError(f"synth scene name must be a plain folder name, got {name!r}")
    root = Path(root)
    target = root / name
    if target.exists():
        if not overwrite:
            raise DataError("already exists; pass overwrite=True (photoloc synth --overwrite) to replace it",
                            target)
        if not (target / SYNTH_JSON).is_file() and (not target.is_dir() or any(target.iterdir())):
            raise DataError(f"exists and was not made by photoloc synth (no {SYNTH_JSON}); not replacing it",
                            target)
    scene = SyntheticScene(config, seed)
    trajs = scene.trajectories()
    train, test = scene.split()
    total = sum(len(t) for t in trajs)
    level = config.png_compress_level

    def write(tmp: Path) -> None:
        (tmp / "TrainSplit.txt").write_text("".join(f"sequence{s}\n" for s in train))
        (tmp / "TestSplit.txt").write_text("".join(f"sequence{s}\n" for s in test))
        save_calibration(scene.calibration, tmp)
        done = 0
        # depth conversion, PNG encoding and file writes run in a writer thread while the next frame
        # renders (zlib and numpy's loops release the GIL); at most 2 frames wait in the queue
        with ThreadPoolExecutor(max_workers=1) as pool:
            pending: list = []
            valid = [0] * len(trajs)

            def collect(future) -> None:
                k_, n_ = future.result()
                valid[k_] += n_

            for k, traj in enumerate(trajs):
                seq_dir = tmp / f"seq-{k + 1:02d}"
                seq_dir.mkdir()
                for i in range(len(traj)):
                    rgb, depth, pose = scene.frame(k, i)
                    pending.append(pool.submit(_write_frame, seq_dir / f"frame-{i:06d}", k, rgb, depth, pose,
                                               level))
                    if len(pending) > 2:
                        collect(pending.pop(0))
                    done += 1
                    if progress is not None:
                        progress(done, total)
            for future in pending:
                collect(future)
        stats = [{"sequence": f"sequence{k + 1}", "folder": f"seq-{k + 1:02d}",
                  "split": "test" if (k + 1) in test else "train", "frames": len(traj),
                  "depth_coverage": round(valid[k] / (len(traj) * config.width * config.height), 6)}
                 for k, traj in enumerate(trajs)]
        info = {"generator": "photoloc.data.synth", "format": 1, "seed": scene.seed,
                "config": config.to_dict(), "intrinsics": scene.intrinsics.to_dict(),
                "world": "metres, z up; poses camera-to-world, OpenCV camera axes",
                "sequences": stats}
        (tmp / SYNTH_JSON).write_text(json.dumps(info, indent=2) + "\n")

    return write_folder_atomic(target, write, f"the scene {name} ({total} frames)",
                               needed=lambda tmp: _estimate_bytes(tmp, total))


def _estimate_bytes(tmp: Path, total_frames: int) -> int | None:
    """Bytes the whole scene would take, extrapolated from the frames written into `tmp` so far."""
    try:
        files = [f for f in tmp.rglob("*") if f.is_file()]
        written = sum(f.stat().st_size for f in files)
        frames = sum(1 for f in files if f.name.endswith(".depth.png"))
    except OSError:
        return None
    return int(written * total_frames / frames) if frames else None


def _write_frame(stem: Path, sequence: int, rgb: np.ndarray, depth: np.ndarray, pose: np.ndarray,
                 level: int) -> tuple[int, int]:
    """Write one frame's three files; returns (sequence, number of valid depth pixels)."""
    mm = depth_m_to_mm(depth)
    write_pose(Path(f"{stem}.pose.txt"), pose)
    write_png(Path(f"{stem}.color.png"), rgb, level)
    write_png(Path(f"{stem}.depth.png"), mm, level)
    return sequence, int(np.count_nonzero(mm))


def read_synth_info(scene_dir: str | os.PathLike) -> dict:
    """The synth.json of a scene made by write_scene (DataError naming the file if absent/corrupt)."""
    path = Path(scene_dir) / SYNTH_JSON
    try:
        return json.loads(path.read_text())
    except OSError as exc:
        raise DataError(f"cannot read ({exc.strerror or exc})", path) from None
    except json.JSONDecodeError as exc:
        raise DataError(f"not valid JSON: {exc.msg}", path) from None
