"""Textures of the synthetic scenes: real photographs shipped with scikit-image and procedural patterns.

Every texture is an HxWx3 float32 RGB albedo in [0, 1]. Tiled textures are periodic (their last column
continues into their first) so walls and floors show no seams; photographs are used "fitted" (stretched
once over a face: posters, screens, book covers) or mirror-tiled (grey photos of brick, grass, gravel).
All textures are band-limited (Gaussian pre-filter of ~1 texel) so that bilinear lookup does not alias
at the viewing distances of the trajectories (about one texel per image pixel).

The photographs come from skimage.data and are all part of the scikit-image wheel (no download).
"""

from __future__ import annotations

import functools

import numpy as np
import skimage.data
from scipy import ndimage
from skimage.transform import resize

from photoloc.errors import ConfigError

#: skimage.data images that ship inside the scikit-image wheel (checked offline for 0.26; no pooch).
COLOUR_PHOTOS = (
    "astronaut", "coffee", "chelsea", "rocket", "hubble_deep_field", "immunohistochemistry",
    "retina", "colorwheel", "stereo_motorcycle", "cat",
)
GREY_PHOTOS = ("camera", "coins", "moon", "text", "page", "clock", "cell")
GREY_TILES = ("brick", "grass", "gravel")


@functools.lru_cache(maxsize=None)
def _load(name: str) -> np.ndarray:
    """A skimage.data image as float32 in [0, 1]; HxW (grey) or HxWx3. Cached, read-only."""
    try:
        fetch = getattr(skimage.data, name)
    except AttributeError:
        raise ConfigError(f"skimage.data has no image {name!r}") from None
    img = fetch()
    if isinstance(img, tuple):  # stereo_motorcycle-style returns
        img = img[0]
    img = np.asarray(img)
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    img = img.astype(np.float32)
    img = img / 255.0 if img.max() > 1.0 else img
    img.setflags(write=False)
    return img


def _pow2(n: float) -> int:
    return int(2 ** max(1, round(np.log2(max(n, 2.0)))))


@functools.lru_cache(maxsize=None)
def photo(name: str, max_side: int = 256) -> tuple[np.ndarray, float]:
    """A real photograph from skimage.data as RGB float32, resampled (anti-aliased) to power-of-two
    sides (longest = max_side), and its original aspect ratio width / height. Photos are stretched
    over a face ("fitted"), so the layout sizes that face with the returned aspect."""
    img = _load(name)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    h, w = img.shape[:2]
    s = max_side / max(h, w)
    size = (_pow2(h * s), _pow2(w * s))
    img = resize(img, size, order=1, anti_aliasing=True, preserve_range=True)
    img = np.clip(img, 0.0, 1.0).astype(np.float32)
    img.setflags(write=False)
    return img, w / h


def tinted_grey_tile(name: str, tint: np.ndarray, size: int = 256, contrast: float = 1.0) -> np.ndarray:
    """A grey skimage photo (brick, grass, gravel) as a seamless tile: resized, mirror-tiled, tinted."""
    g = _load(name)
    if g.ndim == 3:
        g = g.mean(axis=2)
    half = max(2, size // 2)
    g = resize(g, (half, half), order=1, anti_aliasing=True, preserve_range=True).astype(np.float32)
    g = np.concatenate([g, g[:, ::-1]], axis=1)
    g = np.concatenate([g, g[::-1, :]], axis=0)  # mirror tiling: periodic with no seam
    g = 0.5 + contrast * (g - g.mean())
    return _colourise(g, tint)


def _colourise(g: np.ndarray, tint: np.ndarray) -> np.ndarray:
    return np.clip(g[..., None] * (2.0 * np.asarray(tint, np.float32))[None, None, :], 0.0, 1.0).astype(
        np.float32)


def fractal_noise(rng: np.random.Generator, size: int, beta: float = 2.0, lowcut: float = 1.0) -> np.ndarray:
    """Periodic 1/f^beta noise (size x size), zero mean, unit std, float32. Periodic because it is made
    by filtering white noise in the Fourier domain."""
    white = rng.standard_normal((size, size))
    fy = np.fft.fftfreq(size)[:, None] * size
    fx = np.fft.rfftfreq(size)[None, :] * size
    f = np.sqrt(fx * fx + fy * fy)
    amp = 1.0 / np.maximum(f, lowcut) ** (beta / 2.0)
    amp[0, 0] = 0.0
    amp *= np.exp(-((f / (0.35 * size)) ** 2))  # band-limit: nothing above ~0.35 cycles/texel
    out = np.fft.irfft2(np.fft.rfft2(white) * amp, s=(size, size))
    out = (out - out.mean()) / (out.std() + 1e-12)
    return out.astype(np.float32)


def _blur(img: np.ndarray, sigma: float) -> np.ndarray:
    """Periodic Gaussian blur over the two image axes (wrap keeps tiles seamless)."""
    sig = (sigma, sigma, 0) if img.ndim == 3 else (sigma, sigma)
    return ndimage.gaussian_filter(img, sig, mode="wrap").astype(np.float32)


def noise_texture(rng: np.random.Generator, c0, c1, size: int = 256, beta: float = 2.0,
                  amount: float = 1.0) -> np.ndarray:
    """Blend between colours c0 and c1 driven by fractal noise (plaster, stone, concrete, foliage)."""
    n = fractal_noise(rng, size, beta)
    a = np.clip(0.5 + 0.25 * amount * n, 0.0, 1.0)[..., None]
    return ((1 - a) * np.asarray(c0, np.float32) + a * np.asarray(c1, np.float32)).astype(np.float32)


def plain_texture(rng: np.random.Generator, colour, size: int = 64, amount: float = 0.015) -> np.ndarray:
    """A weakly textured painted surface: one colour with ~1.5 % smooth brightness variation."""
    n = fractal_noise(rng, size, beta=3.0)
    return np.clip(np.asarray(colour, np.float32)[None, None, :] * (1 + amount * n[..., None]), 0, 1).astype(
        np.float32)


def checker_texture(rng: np.random.Generator, c0, c1, size: int = 256, squares: int = 8) -> np.ndarray:
    """Checkerboard (floor tiles) with slightly varied square brightness and soft (band-limited) edges."""
    cell = size // squares
    ij = np.arange(size) // cell
    board = ((ij[:, None] + ij[None, :]) % 2).astype(np.float32)
    var = rng.uniform(0.9, 1.1, (squares, squares)).astype(np.float32)[ij[:, None], ij[None, :]]
    img = (1 - board[..., None]) * np.asarray(c0, np.float32) + board[..., None] * np.asarray(c1, np.float32)
    img = img * var[..., None] * (1 + 0.04 * fractal_noise(rng, size)[..., None])
    return np.clip(_blur(img, 0.8), 0, 1)


def tiles_texture(rng: np.random.Generator, colour, grout, size: int = 256, tiles: int = 4) -> np.ndarray:
    """Square tiles with grout lines and per-tile colour variation (kitchen splash-back, pavement)."""
    cell = size // tiles
    ij = np.arange(size) // cell
    var = rng.uniform(0.85, 1.15, (tiles, tiles, 3)).astype(np.float32)[ij[:, None], ij[None, :]]
    img = np.asarray(colour, np.float32) * var * (1 + 0.05 * fractal_noise(rng, size)[..., None])
    line = (np.arange(size) % cell) < max(2, cell // 16)
    mask = (line[:, None] | line[None, :])[..., None]
    img = np.where(mask, np.asarray(grout, np.float32), img)
    return np.clip(_blur(img, 0.8), 0, 1)


def wood_texture(rng: np.random.Generator, c_light, c_dark, size: int = 256, rings: float = 9.0) -> np.ndarray:
    """Wood grain (furniture, doors, parquet): rings across the rows bent by smooth noise, plus fine
    streaks along the grain (white noise blurred much more along x than y). Periodic."""
    bend = fractal_noise(rng, size, beta=4.0)
    y = np.arange(size, dtype=np.float32)[:, None] / size
    g = 0.5 + 0.5 * np.sin(2 * np.pi * (rings * y + 0.8 * bend))
    streak = ndimage.gaussian_filter(rng.standard_normal((size, size)).astype(np.float32), (0.7, 10.0),
                                     mode="wrap")
    streak /= streak.std() + 1e-12
    a = np.clip(0.55 * g ** 2 + 0.25 + 0.12 * streak, 0, 1)[..., None]
    img = (1 - a) * np.asarray(c_light, np.float32) + a * np.asarray(c_dark, np.float32)
    return np.clip(_blur(img, 0.7), 0, 1)


def stripes_texture(rng: np.random.Generator, colours, size: int = 256, stripes: int = 8) -> np.ndarray:
    """Vertical stripes of the given colours (wallpaper, fabric), with fine noise."""
    cols = np.asarray(colours, np.float32)
    k = (np.arange(size) * stripes // size) % len(cols)
    img = np.broadcast_to(cols[k][None, :, :], (size, size, 3)).astype(np.float32)
    img = img * (1 + 0.06 * fractal_noise(rng, size, beta=1.5)[..., None])
    return np.clip(_blur(img, 1.0), 0, 1)


def windows_texture(rng: np.random.Generator, wall, glass, size: int = 256, cols: int = 4,
                    rows: int = 4) -> np.ndarray:
    """A building facade: wall colour with a grid of windows (glass with frames and random blinds)."""
    img = np.empty((size, size, 3), np.float32)
    img[:] = np.asarray(wall, np.float32)
    img *= 1 + 0.08 * fractal_noise(rng, size)[..., None]
    cw, rh = size // cols, size // rows
    for r in range(rows):
        for c in range(cols):
            y0, x0 = r * rh + rh // 5, c * cw + cw // 5
            y1, x1 = y0 + (rh * 3) // 5, x0 + (cw * 3) // 5
            g = np.asarray(glass, np.float32) * rng.uniform(0.6, 1.3)
            img[y0:y1, x0:x1] = g
            blind = int(rng.uniform(0, 0.7) * (y1 - y0))
            img[y0:y0 + blind, x0:x1] = np.asarray(wall, np.float32) * 0.9
            img[y0 - 2:y0, x0 - 2:x1 + 2] = 0.25  # frame top
            img[y1:y1 + 2, x0 - 2:x1 + 2] = 0.25
            img[y0:y1, x0 - 2:x0] = 0.25
            img[y0:y1, x1:x1 + 2] = 0.25
    return np.clip(_blur(img, 0.8), 0, 1)


def pad_periodic(tex: np.ndarray) -> np.ndarray:
    """Append the first row and column after the last: (H+1)x(W+1)x3, so a bilinear lookup at texel
    (x0, y0) can read (x0+1, y0+1) without a second modulo."""
    tex = np.concatenate([tex, tex[:1]], axis=0)
    return np.concatenate([tex, tex[:, :1]], axis=1)


#: Mip levels kept per texture: level l is the texture shrunk 2^l times (2x2 box filter), 0..MIP_LEVELS-1.
MIP_LEVELS = 6


def mip_pyramid(tex: np.ndarray, levels: int = MIP_LEVELS) -> list[np.ndarray]:
    """Level 0 = tex, each next level the 2x2 mean of the previous one (a side of 2 is kept)."""
    out = [tex]
    for _ in range(levels - 1):
        t = out[-1]
        if t.shape[0] > 2:
            t = 0.5 * (t[0::2] + t[1::2])
        if t.shape[1] > 2:
            t = 0.5 * (t[:, 0::2] + t[:, 1::2])
        out.append(t.astype(np.float32))
    return out


class TextureAtlas:
    """All textures of a scene, with their mip pyramids, in flat arrays for vectorised lookup.

    Texture sides must be powers of two, so that wrapping is a bitwise AND (a modulo per pixel costs
    more than the whole lookup otherwise). `add(tex)` returns a texture id; `width[id]`, `height[id]`
    are its level-0 size after `freeze()`. Lookups take texel coordinates of level 0 (s along columns,
    t along rows, texel centres at integers, wrapping) and a level of detail:
    `sample(tex, level, s, t)` is bilinear in one mip level, `sample_trilinear(tex, lod, s, t)` blends
    the two levels around a fractional `lod` (log2 of texels per pixel), as GPUs do, so a surface seen
    from afar is filtered instead of aliased.
    """

    def __init__(self) -> None:
        self._textures: list[np.ndarray] = []

    def add(self, tex: np.ndarray) -> int:
        tex = np.asarray(tex, np.float32)
        if tex.ndim != 3 or tex.shape[2] != 3 or min(tex.shape[:2]) < 2:
            raise ConfigError(f"texture must be HxWx3 with H, W >= 2, got {tex.shape}")
        if any(n & (n - 1) for n in tex.shape[:2]):
            raise ConfigError(f"texture sides must be powers of two, got {tex.shape[1]}x{tex.shape[0]}")
        self._textures.append(tex)
        return len(self._textures) - 1

    def __len__(self) -> int:
        return len(self._textures)

    def freeze(self) -> None:
        L = MIP_LEVELS
        n = len(self._textures)
        self.height = np.array([t.shape[0] for t in self._textures], np.int64)
        self.width = np.array([t.shape[1] for t in self._textures], np.int64)
        # per (texture, level), flattened as tex * L + level: block offset, size, scale from level 0
        self.lv_offset = np.zeros(n * L, np.int64)
        self.lv_width = np.zeros(n * L, np.int64)
        self.lv_height = np.zeros(n * L, np.int64)
        self.lv_sx = np.zeros(n * L, np.float32)
        self.lv_sy = np.zeros(n * L, np.float32)
        blocks = []
        start = 0
        for i, tex in enumerate(self._textures):
            for lvl, t in enumerate(mip_pyramid(tex)):
                k = i * L + lvl
                h, w = t.shape[:2]
                self.lv_offset[k], self.lv_width[k], self.lv_height[k] = start, w, h
                self.lv_sx[k], self.lv_sy[k] = w / tex.shape[1], h / tex.shape[0]
                padded = pad_periodic(t).reshape(-1, 3)
                blocks.append(padded)
                start += padded.shape[0]
        flat = np.concatenate(blocks, axis=0)
        self.r, self.g, self.b = (np.ascontiguousarray(flat[:, c]) for c in range(3))

    def sample(self, tex: np.ndarray, level: np.ndarray | int, s: np.ndarray,
               t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bilinear lookup with wrap-around in mip `level` (int or per-sample int64) of textures `tex`
        (per-sample int64 ids) at level-0 texel coordinates s, t (float32). Returns (r, g, b) float32."""
        key = tex * MIP_LEVELS + level
        width = self.lv_width.take(key)
        height = self.lv_height.take(key)
        if np.isscalar(level) and level == 0:
            ss, ts = s, t
        else:  # texel centres: (s + 0.5) * scale - 0.5
            ss = (s + np.float32(0.5)) * self.lv_sx.take(key) - np.float32(0.5)
            ts = (t + np.float32(0.5)) * self.lv_sy.take(key) - np.float32(0.5)
        x0f = np.floor(ss)
        y0f = np.floor(ts)
        fx = ss - x0f
        fy = ts - y0f
        x0 = x0f.astype(np.int64) & (width - 1)
        y0 = y0f.astype(np.int64) & (height - 1)
        stride = width + 1
        i00 = self.lv_offset.take(key) + y0 * stride + x0
        i10 = i00 + stride
        out = []
        for ch in (self.r, self.g, self.b):
            c00 = ch.take(i00)
            c01 = ch.take(i00 + 1)
            c10 = ch.take(i10)
            c11 = ch.take(i10 + 1)
            top = c00 + fx * (c01 - c00)
            bot = c10 + fx * (c11 - c10)
            out.append(top + fy * (bot - top))
        return out[0], out[1], out[2]

    def sample_trilinear(self, tex: np.ndarray, lod: np.ndarray, s: np.ndarray,
                         t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Trilinear lookup: `lod` (float32, log2 of level-0 texels per pixel) is clipped to
        [0, MIP_LEVELS - 1]; the bilinear samples of levels floor(lod) and floor(lod) + 1 are blended.

        Magnified pixels (lod <= 0, most of a 640x480 indoor frame) need only level 0, so the second
        level is sampled on the pixels that blend only (compacted), not on the whole array."""
        lod = np.clip(lod, np.float32(0.0), np.float32(MIP_LEVELS - 1))
        l0f = np.floor(lod)
        a = lod - l0f
        l0 = l0f.astype(np.int64)
        c0 = self.sample(tex, 0 if not l0.any() else l0, s, t)
        blend = np.flatnonzero(a.ravel() > 0)
        if blend.size == 0:
            return c0
        if blend.size > a.size // 2:
            c1 = self.sample(tex, np.minimum(l0 + 1, MIP_LEVELS - 1), s, t)
            return tuple(x + a * (y - x) for x, y in zip(c0, c1))  # type: ignore[return-value]
        sub = [x.ravel().take(blend) for x in (tex, l0, s, t, a)]
        c1 = self.sample(sub[0], np.minimum(sub[1] + 1, MIP_LEVELS - 1), sub[2], sub[3])
        out = []
        for x, y in zip(c0, c1):
            flat = x.reshape(-1)  # c0's arrays are fresh: blend in place
            x0 = flat.take(blend)
            flat[blend] = x0 + sub[4] * (y - x0)
            out.append(x)
        return out[0], out[1], out[2]
