"""A vectorised ray caster for scenes made of axis-aligned boxes (numpy, float32).

World frame: metres, z up. Cameras follow OpenCV: x right, y down, z forward; poses are camera-to-world.
For pixel (u, v) the ray direction is d = R ((u - cx) / fx, (v - cy) / fy, 1): its camera-frame z
component is 1, so the ray parameter t of a hit IS the depth z (not the ray length), and the hit point
is o + t d exactly.

Why by hand: no installed library ray-casts textured boxes on a CPU in numpy/torch (kornia and
torchvision do image warps, not scene rendering; pyrender/Open3D need an OpenGL context and are not
in the environment). The scene here is tiny (a room box seen from inside plus tens of solid boxes),
so a slab test per box restricted to the box's screen-space bounding rectangle is fast enough.

Colour is view-independent: albedo (bilinear texture lookup) times Lambertian shading from a
directional and a point light (fixed per sequence) times white balance. A surface point therefore has
the same colour from every view, which is what the photometric constraint of the paper assumes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from photoloc.data.synth.textures import TextureAtlas
from photoloc.errors import ConfigError

NEAR = 0.02  # metres: hits nearer than this (camera-frame z) are ignored

# the 12 edges of a box as pairs of corner indices; corner i has bits (x, y, z) = (i & 1, i >> 1 & 1, i >> 2)
_EDGES = np.array([(0, 1), (2, 3), (4, 5), (6, 7), (0, 2), (1, 3), (4, 6), (5, 7), (0, 4), (1, 5),
                   (2, 6), (3, 7)])
_CORNER_BITS = np.array([[i & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], np.float64)


@dataclass(frozen=True)
class Material:
    """How a face is textured. `tex`: atlas id. `texels_per_m`: tiling density (texels per metre), or
    None to stretch the texture once over the face (posters, screens). `shift`: texel offset (s, t)."""

    tex: int
    texels_per_m: float | None = 256.0
    shift: tuple[float, float] = (0.0, 0.0)


@dataclass(frozen=True)
class Lighting:
    """View-independent lighting. Intensity at a surface point p with normal n (facing the viewer):
    ambient + sun_power * max(0, n . -sun_dir) + point_power * max(0, n . (L - p)) / |L - p|^3,
    then times `gain * white_balance` per channel. `sky_*`: colours of rays that hit nothing."""

    ambient: float = 0.45
    sun_dir: tuple[float, float, float] = (0.3, 0.5, -0.8)
    sun_power: float = 0.25
    point_pos: tuple[float, float, float] = (0.0, 0.0, 2.3)
    point_power: float = 1.2
    gain: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    sky_horizon: tuple[float, float, float] = (0.85, 0.88, 0.92)
    sky_zenith: tuple[float, float, float] = (0.35, 0.55, 0.85)


@dataclass
class Hits:
    """Result of casting an image (or a list) of rays: depth z (0 = no hit), face id (-1 = no hit), the
    ray directions (3 x shape, camera z = 1) and the origin."""

    depth: np.ndarray
    face: np.ndarray
    dirs: np.ndarray
    origin: np.ndarray


@dataclass
class BoxScene:
    """Axis-aligned boxes with a material per face. An optional `room` box is seen from inside (every
    ray starting in it hits one of its faces); all other boxes are solid, seen from outside.

    Face ids: 6 * box + 2 * axis + side, side 0 = the box's low plane on `axis`, 1 = its high plane;
    the room, if any, is box 0.
    """

    atlas: TextureAtlas
    lo: list[np.ndarray] = field(default_factory=list)
    hi: list[np.ndarray] = field(default_factory=list)
    materials: list[list[Material]] = field(default_factory=list)
    has_room: bool = False

    def set_room(self, lo, hi, materials: list[Material]) -> None:
        if self.lo:
            raise ConfigError("set_room must be called before add_box")
        self.has_room = True
        self._append(lo, hi, materials)

    def add_box(self, lo, hi, materials: Material | list[Material]) -> int:
        """Add a solid box [lo, hi] (metres). `materials`: one for all faces or six, ordered
        (-x, +x, -y, +y, -z, +z). Returns the box index."""
        return self._append(lo, hi, materials)

    def _append(self, lo, hi, materials) -> int:
        lo = np.asarray(lo, np.float64)
        hi = np.asarray(hi, np.float64)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
            raise ConfigError(f"box needs lo < hi on every axis, got lo={lo}, hi={hi}")
        mats = [materials] * 6 if isinstance(materials, Material) else list(materials)
        if len(mats) != 6:
            raise ConfigError("a box needs one material or six")
        self.lo.append(lo)
        self.hi.append(hi)
        self.materials.append(mats)
        return len(self.lo) - 1

    # --- tables ----------------------------------------------------------------------------------
    def freeze(self) -> None:
        """Build the per-face tables (call once after the last add_box, and after atlas.freeze())."""
        self.LO = np.array(self.lo)
        self.HI = np.array(self.hi)
        self.n_boxes = len(self.lo)
        F = 6 * self.n_boxes
        self.face_axis = np.zeros(F, np.int64)
        self.face_sign = np.zeros(F, np.float64)   # normal towards the viewer = sign * e_axis
        self.face_plane = np.zeros(F, np.float64)  # coordinate of the face plane on its axis
        su = np.zeros((F, 4), np.float64)          # s = su[:3] . p + su[3] (texels)
        sv = np.zeros((F, 4), np.float64)
        tex_id = np.zeros(F, np.int64)
        a = self.atlas
        for b in range(self.n_boxes):
            lo, hi = self.LO[b], self.HI[b]
            inside = self.has_room and b == 0
            for axis in range(3):
                for side in range(2):
                    f = 6 * b + 2 * axis + side
                    outward = 1.0 if side == 1 else -1.0
                    sign = -outward if inside else outward
                    self.face_axis[f] = axis
                    self.face_sign[f] = sign
                    self.face_plane[f] = hi[axis] if side else lo[axis]
                    right, down = _face_frame(axis, sign)
                    m = self.materials[b][2 * axis + side]
                    W, H = int(a.width[m.tex]), int(a.height[m.tex])
                    ext_u = float(np.abs(right) @ (hi - lo))
                    ext_v = float(np.abs(down) @ (hi - lo))
                    # the face corner where (right . p, down . p) is smallest
                    corner = np.where(right + down > 0, lo, hi)
                    corner[axis] = self.face_plane[f]
                    ku = W / ext_u if m.texels_per_m is None else m.texels_per_m
                    kv = H / ext_v if m.texels_per_m is None else m.texels_per_m
                    su[f, :3] = ku * right
                    su[f, 3] = -ku * (right @ corner) + m.shift[0] - 0.5
                    sv[f, :3] = kv * down
                    sv[f, 3] = -kv * (down @ corner) + m.shift[1] - 0.5
                    tex_id[f] = m.tex
        # texel centres at integers: s = 0 at the first texel centre, hence the -0.5 above
        self.su = su.astype(np.float32)
        self.sv = sv.astype(np.float32)
        self.tex_id = tex_id
        # texels per metre on each face (the larger of the two texture axes), for the mip level
        self.face_density = np.maximum(np.linalg.norm(su[:, :3], axis=1),
                                       np.linalg.norm(sv[:, :3], axis=1)).astype(np.float32)
        corners = self.LO[:, None, :] + _CORNER_BITS[None] * (self.HI - self.LO)[:, None, :]
        self.corners = corners  # (B, 8, 3)

    def face_light(self, light: Lighting) -> tuple[np.ndarray, np.ndarray]:
        """Per-face shading constants (A_f, B_f): intensity = A_f + B_f / |L - p|^3 (see Lighting)."""
        cache = self.__dict__.setdefault("_light_cache", {})
        if light in cache:
            return cache[light]
        if len(cache) > 64:
            cache.clear()
        n = np.zeros((6 * self.n_boxes, 3))
        n[np.arange(n.shape[0]), self.face_axis] = self.face_sign
        sun = -np.asarray(light.sun_dir, np.float64)
        sun /= np.linalg.norm(sun)
        A = light.ambient + light.sun_power * np.maximum(0.0, n @ sun)
        L = np.asarray(light.point_pos, np.float64)
        B = light.point_power * np.maximum(0.0, self.face_sign * (L[self.face_axis] - self.face_plane))
        cache[light] = (A.astype(np.float32), B.astype(np.float32))
        return cache[light]

    # --- casting ---------------------------------------------------------------------------------
    def crops(self, pose: np.ndarray, K: np.ndarray, width: int, height: int) -> np.ndarray:
        """Screen-space bounding rectangles (u0, u1, v0, v1), end-exclusive, of every solid box;
        u0 >= u1 for boxes entirely behind the camera or off-screen."""
        Rt = pose[:3, :3].T
        cam = (self.corners - pose[:3, 3]) @ Rt.T          # (B, 8, 3) camera frame
        z = cam[..., 2]
        front = z > NEAR
        p0, p1 = cam[:, _EDGES[:, 0]], cam[:, _EDGES[:, 1]]  # (B, 12, 3)
        z0, z1 = p0[..., 2], p1[..., 2]
        cross = (z0 > NEAR) != (z1 > NEAR)
        with np.errstate(divide="ignore", invalid="ignore"):
            w = np.where(cross, (NEAR - z0) / np.where(cross, z1 - z0, 1.0), 0.0)
        inter = p0 + w[..., None] * (p1 - p0)              # points on the near plane (where cross)
        pts = np.concatenate([cam, inter], axis=1)          # (B, 20, 3)
        ok = np.concatenate([front, cross], axis=1)
        zz = np.where(ok, np.maximum(pts[..., 2], NEAR), 1.0)
        u = K[0, 0] * pts[..., 0] / zz + K[0, 2]
        v = K[1, 1] * pts[..., 1] / zz + K[1, 2]
        big = 1e9
        u0 = np.where(ok, u, big).min(axis=1)
        u1 = np.where(ok, u, -big).max(axis=1)
        v0 = np.where(ok, v, big).min(axis=1)
        v1 = np.where(ok, v, -big).max(axis=1)
        out = np.empty((self.n_boxes, 4), np.int64)
        out[:, 0] = np.clip(np.floor(u0) - 1, 0, width)
        out[:, 1] = np.clip(np.ceil(u1) + 2, 0, width)
        out[:, 2] = np.clip(np.floor(v0) - 1, 0, height)
        out[:, 3] = np.clip(np.ceil(v1) + 2, 0, height)
        none = ~ok.any(axis=1)
        out[none, 1] = out[none, 0]
        return out

    def _room_exit(self, o: np.ndarray, inv: np.ndarray, max_t: float | None) -> tuple[np.ndarray, np.ndarray]:
        """Where each ray leaves the room box (box 0, seen from inside): (t float32, face int64; -1 beyond max_t)."""
        lo = (self.LO[0] - o).astype(np.float32)
        hi = (self.HI[0] - o).astype(np.float32)
        texit = None
        for k in range(3):
            tk = np.maximum(inv[k] * lo[k], inv[k] * hi[k])
            side = inv[k] > 0  # leaving through the high plane when moving up the axis
            fk = 2 * k + side.astype(np.int64)
            if texit is None:
                texit, face = tk, fk
            else:
                better = tk < texit
                texit = np.where(better, tk, texit)
                face = np.where(better, fk, face)
        t_best = texit.astype(np.float32)
        if max_t is not None:
            far = t_best > max_t
            face = np.where(far, -1, face)
            t_best[far] = max_t
        return t_best, face

    def _candidate_boxes(self, o: np.ndarray, shape: tuple, first: int, crops: np.ndarray | None, row0: int,
                         max_t: float | None) -> np.ndarray:
        """The boxes (indices from `first`) a cast must test: those whose crop rectangle meets rows row0 ..
        row0 + shape[0] (with crops), else all within max_t of the origin."""
        if crops is None:
            boxes = np.arange(first, self.n_boxes)
            if max_t is not None:  # distance from the origin to each box
                gap = np.maximum(np.maximum(self.LO[first:] - o, o - self.HI[first:]), 0.0)
                boxes = boxes[np.linalg.norm(gap, axis=1) < max_t]
            return boxes
        act = (crops[:, 0] < crops[:, 1]) & (crops[:, 2] < row0 + shape[0]) & (crops[:, 3] > row0)
        act[:first] = False
        return np.flatnonzero(act)

    def cast(self, origin: np.ndarray, dirs: np.ndarray, crops: np.ndarray | None = None,
             row0: int = 0, max_t: float | None = None) -> Hits:
        """Cast rays from `origin` (3,) along `dirs` (3 x ... float32 world directions). The hit depth
        is the ray parameter t (hit = origin + t dir): the camera z for camera rays with z = 1, the range
        for unit directions. `crops`: per-box pixel rectangles limiting the test (from crops(); dirs must
        then be 3 x h x W, the image rows row0 .. row0 + h) or None to test every ray against every box.
        `max_t`: ignore hits beyond it (and boxes farther than it from the origin); with unit directions
        a range limit."""
        o = np.asarray(origin, np.float64)
        shape = dirs.shape[1:]
        d = np.where(np.abs(dirs) < 1e-12, np.float32(1e-12), dirs)
        inv = np.float32(1.0) / d
        t_best = np.full(shape, np.inf if max_t is None else max_t, np.float32)
        face = np.full(shape, -1, np.int64)
        first = 0
        if self.has_room:
            first = 1
            t_best, face = self._room_exit(o, inv, max_t)
        boxes = self._candidate_boxes(o, shape, first, crops, row0, max_t)
        full = (slice(None),) * len(shape)
        for b in boxes:
            lo = (self.LO[b] - o).astype(np.float32)
            hi = (self.HI[b] - o).astype(np.float32)
            if crops is not None:
                u0, u1, v0, v1 = crops[b]
                r0, r1 = max(v0 - row0, 0), min(v1 - row0, shape[0])
                sl = (slice(r0, r1), slice(u0, u1))
                # each direction component is affine in (u, v), so its sign over the rectangle is that
                # of the 4 corner rays; with constant signs the entry/exit planes are known per axis
                corner = dirs[:, [r0, r0, r1 - 1, r1 - 1], [u0, u1 - 1, u0, u1 - 1]]
                pos = (corner > 0).all(axis=1)
                neg = (corner < 0).all(axis=1)
                if (pos | neg).all():
                    ic = inv[(slice(None),) + sl]
                    near = [ic[k] * (lo[k] if pos[k] else hi[k]) for k in range(3)]
                    tn = np.maximum(np.maximum(near[0], near[1]), near[2])
                    tf = np.minimum(np.minimum(ic[0] * (hi[0] if pos[0] else lo[0]),
                                               ic[1] * (hi[1] if pos[1] else lo[1])),
                                    ic[2] * (hi[2] if pos[2] else lo[2]))
                    tb = t_best[sl]
                    hit = (tn <= tf) & (tn > NEAR) & (tn < tb)
                    if not hit.any():
                        continue
                    f = [6 * b + 2 * k + int(neg[k]) for k in range(3)]  # entry face per axis
                    fid = np.where(tn == near[0], f[0], np.where(tn == near[1], f[1], f[2]))
                    np.copyto(tb, tn, where=hit)
                    np.copyto(face[sl], fid, where=hit)
                    continue
            else:
                sl = full
            ic = inv[(slice(None),) + sl]
            tn = tf = None
            tmins = []
            for k in range(3):
                a_ = ic[k] * lo[k]
                b_ = ic[k] * hi[k]
                mn = np.minimum(a_, b_)
                mx = np.maximum(a_, b_)
                tmins.append(mn)
                tn = mn if tn is None else np.maximum(tn, mn)
                tf = mx if tf is None else np.minimum(tf, mx)
            tb = t_best[sl]
            hit = (tn <= tf) & (tn > NEAR) & (tn < tb)
            if not hit.any():
                continue
            # entry axis: the slab whose entry parameter is the largest; side: low plane when moving up
            axis = np.where(tn == tmins[0], 0, np.where(tn == tmins[1], 1, 2))
            neg_ = np.where(axis == 0, ic[0] < 0, np.where(axis == 1, ic[1] < 0, ic[2] < 0))
            fid = 6 * b + 2 * axis + neg_
            np.copyto(tb, tn, where=hit)
            np.copyto(face[sl], fid, where=hit)
        depth = np.where(face >= 0, t_best, np.float32(0)).astype(np.float32)
        return Hits(depth=depth, face=face, dirs=dirs, origin=o)

    # --- shading ---------------------------------------------------------------------------------
    def shade(self, hits: Hits, light: Lighting, scale: float = 1.0, bias: float = 0.0,
              pixel_angle: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Linear RGB of cast rays: three float32 arrays of the ray shape, `scale * colour + bias`
        (colour 0..1 before clipping; render uses scale 255 and bias 0.5 to round by truncation).

        pixel_angle: 1 / focal length (radians per pixel) of the camera the rays belong to. Given, the
        texture is mip-mapped (trilinear) with level of detail log2(texels per pixel), the pixel's
        footprint being z * pixel_angle / sqrt(cos incidence) metres (z: hits.depth, the camera z for
        rays with camera-frame z = 1; the square root is a compromise between the footprint's short
        and long axes). None: plain bilinear lookup in the full-resolution texture, so the colour is a
        function of the surface point alone, exactly the same from every view."""
        A, B = self.face_light(light)
        f = hits.face
        hit = f >= 0
        all_hit = bool(hit.all())
        fi = f if all_hit else np.where(hit, f, 0)
        t = hits.depth
        px, py, pz = (hits.origin[i].astype(np.float32) + t * hits.dirs[i] for i in range(3))
        su, sv = self.su, self.sv
        s = su[:, 0].take(fi) * px + su[:, 1].take(fi) * py + su[:, 2].take(fi) * pz + su[:, 3].take(fi)
        tt = sv[:, 0].take(fi) * px + sv[:, 1].take(fi) * py + sv[:, 2].take(fi) * pz + sv[:, 3].take(fi)
        tex = self.tex_id.take(fi)
        if pixel_angle is None:
            r, g, b = self.atlas.sample(tex, 0, s, tt)
        else:
            d = hits.dirs
            axis = self.face_axis.take(fi)
            comp = np.abs(np.where(axis == 0, d[0], np.where(axis == 1, d[1], d[2])))
            norm2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            cos = np.maximum(comp / np.sqrt(norm2), np.float32(0.05))
            rho = self.face_density.take(fi) * t * np.float32(pixel_angle) / np.sqrt(cos)
            lod = np.log2(np.maximum(rho, np.float32(1e-6)))
            r, g, b = self.atlas.sample_trilinear(tex, lod, s, tt)
        inten = A.take(fi)
        if light.point_power > 0:
            L = np.asarray(light.point_pos, np.float32)
            px -= L[0]
            py -= L[1]
            pz -= L[2]
            d2 = px * px
            d2 += py * py
            d2 += pz * pz
            d2 += np.float32(0.01)
            inten += B.take(fi) / (d2 * np.sqrt(d2))
        inten *= np.float32(light.gain * scale)
        wb = np.asarray(light.white_balance, np.float32)
        chans = []
        for ch, w in zip((r, g, b), wb):
            ch *= inten
            if w != 1.0:
                ch *= w
            if bias:
                ch += np.float32(bias)
            chans.append(ch)
        if not all_hit:
            d = hits.dirs
            nrm = np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
            e = np.clip(d[2] / nrm, 0.0, 1.0) ** 0.5
            h, zc = np.asarray(light.sky_horizon, np.float32), np.asarray(light.sky_zenith, np.float32)
            k = np.float32(light.gain * scale)
            for c in range(3):
                sky = (h[c] + (zc[c] - h[c]) * e) * k * wb[c] + np.float32(bias)
                chans[c] = np.where(hit, chans[c], sky)
        return chans[0], chans[1], chans[2]

    def incidence_cos(self, hits: Hits) -> np.ndarray:
        """|cos| of the angle between each ray and the normal of the face it hit (0 where no hit)."""
        f = hits.face
        axis = self.face_axis.take(np.where(f >= 0, f, 0))
        d = hits.dirs
        nrm = np.sqrt(d[0] ** 2 + d[1] ** 2 + d[2] ** 2)
        comp = np.where(axis == 0, d[0], np.where(axis == 1, d[1], d[2]))
        return np.where(f >= 0, np.abs(comp) / nrm, 0).astype(np.float32)


def _face_frame(axis: int, sign: float) -> tuple[np.ndarray, np.ndarray]:
    """Texture axes of a face with normal sign * e_axis (towards the viewer): `right` (texture columns)
    and `down` (texture rows), so a photo reads upright and unmirrored from the viewing side."""
    e = np.eye(3)
    if axis == 2:  # floor / ceiling / table top: columns along +x; rows along -y seen from above
        return e[0].copy(), (-sign * e[1]).copy()
    if axis == 0:  # normal +-x: viewer's right is +-y
        return (sign * e[1]).copy(), -e[2].copy()
    return (-sign * e[0]).copy(), -e[2].copy()  # normal +-y: viewer's right is -+x


def camera_rays(K: np.ndarray, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame ray components of all pixel centres: x (W,), y (H,) with z = 1 (float32)."""
    x = ((np.arange(width) - K[0, 2]) / K[0, 0]).astype(np.float32)
    y = ((np.arange(height) - K[1, 2]) / K[1, 1]).astype(np.float32)
    return x, y


def world_dirs(R: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """3 x H x W world ray directions R (x, y, 1) from the per-column x and per-row y components."""
    R = R.astype(np.float32)
    out = np.empty((3, y.size, x.size), np.float32)
    for i in range(3):
        np.add(R[i, 0] * x[None, :], (R[i, 1] * y + R[i, 2])[:, None], out=out[i])
    return out
