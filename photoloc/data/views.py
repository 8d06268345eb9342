"""Novel views rendered from the training RGB-D frames, labelled with their (exact) new poses.

A view at a new camera-to-world pose is rendered from the k training frames nearest to it:

1. forward splatting: every valid depth pixel of the k sources is back-projected, moved into the new
   camera and z-buffered (`photoloc.data.depth.zbuffer`, nearest wins), each point on its 2x2 pixel
   footprint so that a view closer to the surface than the source has no cracks; the result is the new
   view's depth D (z, metres), small holes closed with a 3x3 morphological closing (OpenCV);
2. inverse warping: each pixel with depth is back-projected with D, projected into every source and
   its colour sampled bilinearly (cv2.remap) from the first source (nearest pose first) that sees the
   point (|z_projected - z_source| below `occlusion_tol` of z); pixels no source sees are holes.

Returns the colour (holes inpainted by OpenCV's Telea inpainting, so the network sees no black
patches), the rendered depth (0 at holes; it feeds L_P / L_S like a real depth map) and the valid mask.
Conventions as docs/architecture.md: poses camera-to-world 4x4 metres, pixel centres at integers, depth z.

`ViewPairs` renders, for every training pair (t-1, t), `per_pair` perturbed pairs: both poses moved by
one rigid motion about the camera centre of t (translation up to `max_translation_m`, rotation up to
`max_rotation_deg` about a random axis), so the relative pose of the pair, which L_P / L_S constrain,
is the real one. Rendered once (progress bar), kept in memory and, with a cache folder, in the
preprocessing cache next to the frames (`views-<key>.npz`, written atomically).
"""

from __future__ import annotations

import hashlib
import json
import os
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset
from tqdm import tqdm

from photoloc.data.cache import FrameStore, default_cache_dir
from photoloc.data.depth import zbuffer
from photoloc.errors import ConfigError, DataError
from photoloc.poses import quaternion_from_rotation

VIEWS_FORMAT_VERSION = 1


@dataclass(frozen=True)
class ViewSettings:
    """How novel views are sampled and rendered (the `data.views_*` settings)."""

    per_pair: int = 1  #: perturbed pairs rendered per training pair
    max_translation_m: float = 0.2  #: translation of the new pose: uniform in a ball of this radius
    max_rotation_deg: float = 10.0  #: rotation about a uniformly random axis, angle uniform in [0, this]
    sources: int = 3  #: nearest training frames splatted into each view
    occlusion_tol: float = 0.05  #: relative depth difference up to which a source sees a point
    seed: int = 0

    def __post_init__(self) -> None:
        if self.per_pair < 1:
            raise ConfigError(f"views per_pair must be >= 1, got {self.per_pair}")
        if self.max_translation_m < 0 or self.max_rotation_deg < 0 or self.max_rotation_deg > 90:
            raise ConfigError("views max_translation_m must be >= 0 and max_rotation_deg in [0, 90], got "
                              f"{self.max_translation_m}, {self.max_rotation_deg}")
        if self.sources < 1:
            raise ConfigError(f"views sources must be >= 1, got {self.sources}")
        if not 0 < self.occlusion_tol < 1:
            raise ConfigError(f"views occlusion_tol must be in (0, 1), got {self.occlusion_tol}")


# --- poses ---------------------------------------------------------------------------------------------
def rotation_from_axis_angle(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """3x3 rotation about a unit axis (Rodrigues, OpenCV)."""
    return cv2.Rodrigues(np.asarray(axis, np.float64).reshape(3, 1) * float(angle_rad))[0]


def random_motion(rng: np.random.Generator, max_translation_m: float,
                  max_rotation_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """(R 3x3, t 3): a rotation about a uniform random axis by an angle uniform in [0, max], and a
    translation uniform in the ball of radius max_translation_m."""
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R = rotation_from_axis_angle(axis, np.deg2rad(rng.uniform(0.0, max_rotation_deg)))
    d = rng.normal(size=3)
    t = d / np.linalg.norm(d) * max_translation_m * rng.uniform() ** (1.0 / 3.0)
    return R, t


def perturb_about(poses: np.ndarray, centre: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Apply one world-frame rigid motion (rotation R about `centre`, then translation t) to Nx4x4
    camera-to-world poses: relative poses between them are unchanged."""
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = centre - R @ centre + t
    return M @ np.asarray(poses, np.float64)


def nearest_frames(poses: np.ndarray, target: np.ndarray, k: int, metres_per_radian: float = 0.5) -> np.ndarray:
    """Indices of the k poses nearest to `target` by translation + metres_per_radian * rotation angle."""
    dt = np.linalg.norm(poses[:, :3, 3] - target[:3, 3], axis=1)
    cos = (np.einsum("nij,ij->n", poses[:, :3, :3], target[:3, :3]) - 1.0) / 2.0
    angle = np.arccos(np.clip(cos, -1.0, 1.0))
    return np.argsort(dt + metres_per_radian * angle, kind="stable")[:k]


# --- rendering -----------------------------------------------------------------------------------------
def _pixel_rays(K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    x = (u - K[0, 2] - K[0, 1] * (v - K[1, 2]) / K[1, 1]) / K[0, 0]
    y = (v - K[1, 2]) / K[1, 1]
    return x, y


def _to_camera(points_world: np.ndarray, pose_c2w: np.ndarray) -> np.ndarray:
    R, c = pose_c2w[:3, :3], pose_c2w[:3, 3]
    return (points_world - c) @ R  # = R^T (X - c), row vectors


def _project(cam: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    z = cam[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = (K[0, 0] * cam[..., 0] + K[0, 1] * cam[..., 1]) / z + K[0, 2]
        v = K[1, 1] * cam[..., 1] / z + K[1, 2]
    return u, v, z


def render_view(pose_c2w: np.ndarray, K: np.ndarray, images: list[np.ndarray], depths: list[np.ndarray],
                poses: list[np.ndarray], occlusion_tol: float = 0.05, inpaint: bool = True
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Render the view at `pose_c2w` from source frames (module docstring), all at one resolution and K.

    images: HxWx3 uint8 each; depths: HxW float32 metres (0 = invalid); poses: 4x4 camera-to-world, most
    trusted (nearest) first. Returns (image HxWx3 uint8, depth HxW float32 metres with 0 at holes,
    valid HxW bool = pixels whose colour comes from a source).
    """
    if not images or not (len(images) == len(depths) == len(poses)):
        raise ConfigError("render_view needs as many images, depths and poses, at least one")
    H, W = depths[0].shape
    K = np.asarray(K, np.float64)
    pose = np.asarray(pose_c2w, np.float64)
    x, y = _pixel_rays(K, W, H)
    # 1. forward splat of every source's points into the new camera -> its depth
    us, vs, zs = [], [], []
    for depth, src_pose in zip(depths, poses):
        ok = depth > 0
        z = depth[ok].astype(np.float64)
        pts_cam = np.stack([x[ok] * z, y[ok] * z, z], axis=1)
        pts_world = pts_cam @ src_pose[:3, :3].T + src_pose[:3, 3]
        u, v, zt = _project(_to_camera(pts_world, pose), K)
        us.append(u), vs.append(v), zs.append(zt)
    u, v, z = np.concatenate(us), np.concatenate(vs), np.concatenate(zs)
    fu, fv = np.floor(u), np.floor(v)  # the 2x2 footprint: the four pixel centres around (u, v)
    D = zbuffer(np.concatenate([fu, fu + 1, fu, fu + 1]), np.concatenate([fv, fv, fv + 1, fv + 1]),
                np.tile(z, 4), W, H)
    closed = cv2.morphologyEx(D, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    D = np.where(D > 0, D, closed).astype(np.float32)
    # 2. inverse warp: colour of each pixel with depth from the first source that sees it
    has = D > 0
    Dz = D.astype(np.float64)
    world = np.stack([x * Dz, y * Dz, Dz], axis=-1) @ pose[:3, :3].T + pose[:3, 3]
    out = np.zeros((H, W, 3), np.float32)
    valid = np.zeros((H, W), bool)
    for image, depth, src_pose in zip(images, depths, poses):
        su, sv, sz = _project(_to_camera(world, src_pose), K)
        iu, iv = np.floor(su + 0.5), np.floor(sv + 0.5)
        inside = has & ~valid & (sz > 1e-3) & (iu >= 0) & (iu < W) & (iv >= 0) & (iv < H)
        d_src = np.zeros((H, W), np.float32)
        d_src[inside] = depth[iv[inside].astype(np.int64), iu[inside].astype(np.int64)]
        sees = inside & (d_src > 0) & (np.abs(sz - d_src) <= occlusion_tol * sz)
        if not sees.any():
            continue
        sampled = cv2.remap(image, su.astype(np.float32), sv.astype(np.float32), cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE)
        out[sees] = sampled[sees]
        valid |= sees
    result = np.clip(out + 0.5, 0, 255).astype(np.uint8)
    if inpaint and not valid.all():
        result = cv2.inpaint(result, (~valid).astype(np.uint8), 3, cv2.INPAINT_TELEA)
    return result, np.where(valid, D, 0).astype(np.float32), valid


# --- the dataset -------------------------------------------------------------------------------------
def _views_key(store: FrameStore, pairs: list[tuple[int, int]], settings: ViewSettings) -> str:
    base = str(store.cache_path) if store.cache_path is not None else repr(store.records[0].color_path)
    blob = json.dumps({"version": VIEWS_FORMAT_VERSION, "store": base, "n": len(store), "pairs": pairs,
                       "settings": asdict(settings)}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class ViewPairs(Dataset):
    """Rendered pairs around the training pairs of a PairDataset (module docstring), same sample dict
    as PairDataset (docs/architecture.md; index_* are -1), so both mix in one batch; `valid` (Mx2xHxW bool)
    holds which pixels a source saw (depth is 0 elsewhere, which keeps holes out of L_P / L_S).

    `pair_dataset`: a photoloc.data.pairs.PairDataset (its store and pairs); `cache_dir`: where the
    rendered arrays are kept (default: the frame cache's folder when the store is cached; None and an
    uncached store: render every time). `render_seconds` says what rendering cost (0 when loaded).
    """

    def __init__(self, pair_dataset, settings: ViewSettings = ViewSettings(), both_depths: bool = False,
                 cache_dir: str | os.PathLike | None = None, progress: bool = True):
        self.store: FrameStore = pair_dataset.store
        self.source_pairs: list[tuple[int, int]] = list(pair_dataset.pairs)
        self.settings = settings
        self.both_depths = bool(both_depths)
        self.render_seconds = 0.0
        if cache_dir is None and self.store.cache_path is not None:
            cache_dir = self.store.cache_path.parent
        if cache_dir is None and self.store.cache_path is None and os.environ.get("PHOTOLOC_CACHE"):
            cache_dir = default_cache_dir()
        path = None
        if cache_dir is not None:
            path = Path(cache_dir) / f"views-{_views_key(self.store, self.source_pairs, settings)}.npz"
        arrays = self._load(path) if path is not None else None
        if arrays is None:
            started = time.perf_counter()
            arrays = self._render(progress)
            self.render_seconds = time.perf_counter() - started
            if path is not None:
                self._save(path, arrays)
        self.images, self.depth_mm, self.valid, self.poses = (arrays["images"], arrays["depth_mm"],
                                                              arrays["valid"], arrays["poses"])
        self.K = self.store.frame(0).K.astype(np.float32)

    def _render(self, progress: bool) -> dict[str, np.ndarray]:
        s, store = self.settings, self.store
        n = len(store)
        frames = [store.frame(i) for i in range(n)]
        all_poses = np.stack([f.pose for f in frames])
        K = frames[0].K
        H, W = frames[0].depth.shape
        m = len(self.source_pairs) * s.per_pair
        images = np.zeros((m, 2, H, W, 3), np.uint8)
        depth_mm = np.zeros((m, 2, H, W), np.uint16)
        valid = np.zeros((m, 2, H, W), bool)
        poses = np.zeros((m, 2, 4, 4), np.float64)
        rng = np.random.default_rng([s.seed, 7919])
        with tqdm(total=m, desc=f"rendering {m} view pairs", unit="pair", disable=not progress) as bar:
            for j in range(m):
                i_prev, i_cur = self.source_pairs[j // s.per_pair]
                R, t = random_motion(rng, s.max_translation_m, s.max_rotation_deg)
                new = perturb_about(all_poses[[i_prev, i_cur]], all_poses[i_cur][:3, 3], R, t)
                for side in range(2):
                    src = nearest_frames(all_poses, new[side], s.sources)
                    img, dep, ok = render_view(new[side], K, [frames[i].image for i in src],
                                               [frames[i].depth for i in src], [all_poses[i] for i in src],
                                               occlusion_tol=s.occlusion_tol)
                    images[j, side], valid[j, side], poses[j, side] = img, ok, new[side]
                    depth_mm[j, side] = np.clip(np.rint(dep * 1000.0), 0, 65534).astype(np.uint16)
                bar.update()
        return {"images": images, "depth_mm": depth_mm, "valid": valid, "poses": poses}

    @staticmethod
    def _load(path: Path) -> dict[str, np.ndarray] | None:
        try:
            with np.load(path) as data:
                return {k: data[k] for k in ("images", "depth_mm", "valid", "poses")}
        except (OSError, KeyError, ValueError, EOFError):
            return None

    @staticmethod
    def _save(path: Path, arrays: dict[str, np.ndarray]) -> None:
        tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}.npz")
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            np.savez(tmp, **arrays)
            os.replace(tmp, path)
        except BaseException as exc:  # Ctrl-C included: no temporary left behind
            tmp.unlink(missing_ok=True)
            if isinstance(exc, OSError):
                raise DataError(f"cannot write the rendered views ({exc.strerror or exc})", path) from None
            raise

    def seen_share(self) -> float:
        """Median share of a rendered view's pixels that a source frame saw (the rest is inpainted): ~0.7 on
        7-Scenes, less from sparse (LIDAR) depth. Counted per view, without a float copy of `valid`."""
        per_view = self.valid.reshape(-1, self.valid.shape[-2] * self.valid.shape[-1])
        return float(np.median(np.count_nonzero(per_view, axis=1) / per_view.shape[1]))

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, k: int) -> dict[str, torch.Tensor]:
        if not 0 <= k < len(self):
            raise IndexError(f"view pair index {k} out of range for {len(self)} pairs")
        sample: dict[str, torch.Tensor] = {}
        for side, name in enumerate(("prev", "cur")):
            pose = self.poses[k, side]
            sample[f"image_{name}"] = torch.from_numpy(
                np.ascontiguousarray(self.images[k, side].transpose(2, 0, 1), dtype=np.float32) / np.float32(255.0))
            sample[f"pose_{name}"] = torch.from_numpy(pose.astype(np.float32))
            sample[f"position_{name}"] = torch.from_numpy(pose[:3, 3].astype(np.float32))
            sample[f"quaternion_{name}"] = torch.from_numpy(
                quaternion_from_rotation(pose[:3, :3]).astype(np.float32).reshape(4))
            sample[f"index_{name}"] = torch.tensor(-1, dtype=torch.int64)
        sample["depth_prev"] = torch.from_numpy(self.depth_mm[k, 0].astype(np.float32) / np.float32(1000.0))[None]
        if self.both_depths:
            sample["depth_cur"] = torch.from_numpy(self.depth_mm[k, 1].astype(np.float32) / np.float32(1000.0))[None]
        sample["K"] = torch.from_numpy(self.K)
        return sample


def mix_indices(indices: list[int], batch: int, n_views: int, n_real: int, share: float, seed: int,
                epoch: int) -> list[int]:
    """Replace round(share * batch) entries of every mini-batch of `indices` (real pair indices, in
    batches of `batch`) by view-pair indices n_real + j (j drawn without replacement per epoch, seeded by
    (seed, epoch)), for a ConcatDataset([real, views]). share = 0 returns the indices unchanged."""
    m = int(round(share * batch))
    if m == 0 or n_views == 0:
        return list(indices)
    rng = np.random.default_rng([int(seed), int(epoch), 104729])
    draws = rng.permutation(n_views)
    out, c = list(indices), 0
    for start in range(0, len(out) - batch + 1, batch):
        for p in range(batch - m, batch):
            out[start + p] = n_real + int(draws[c % n_views])
            c += 1
    return out


__all__ = ["ViewSettings", "ViewPairs", "render_view", "random_motion", "perturb_about", "nearest_frames",
           "mix_indices"]
