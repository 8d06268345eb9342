"""Scene layouts of the synthetic generator: an indoor kitchen/office room and an outdoor street loop.

World frame: metres, z up. Each builder draws its random choices (furniture sizes and positions,
textures, colours) from the generator it is given, so a seed fixes the scene.

Indoor: a 4 x 3 x 2.5 m room (x in [-2, 2], y in [-1.5, 1.5], z in [0, 2.5]; RedKitchen is about
4 x 3 x 1.5 m of camera motion) with a kitchen counter and wall cabinets, a fridge, a bookshelf with
books, a desk with a monitor, a chair, posters (real photographs), a door, a rug and a plant. Walls,
floor and furniture mix real photographs, procedural textures and weakly textured paint (ceiling,
cabinets, fridge, one wall). The camera region (`Layout.region`) is a free box in the middle of the room.

Outdoor: a rectangular city block with rounded corners driven around on a loop road; facades with
windows, brick and plaster, shop posters, parked cars, poles, trees and bins on a large ground plane;
the sky is empty (no depth).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from photoloc.data.synth import textures as tx
from photoloc.data.synth.render import BoxScene, Lighting, Material


@dataclass
class Layout:
    """A built scene: the boxes, the base lighting and where cameras may go.

    Indoor: `region` = (lo, hi) of the free box for camera centres. Outdoor: `route` = (N, 2) closed
    polyline of the road centre (x, y), `lane_offset` metres to the right of it, `camera_height`."""

    scene: BoxScene
    lighting: Lighting
    region: tuple[np.ndarray, np.ndarray] | None = None
    route: np.ndarray | None = None
    lane_offset: float = 0.0
    camera_height: float = 1.5
    outdoor: bool = False


def _colour(rng: np.random.Generator, lo: float = 0.2, hi: float = 0.9) -> np.ndarray:
    return rng.uniform(lo, hi, 3).astype(np.float32)


def _pastel(rng: np.random.Generator) -> np.ndarray:
    base = rng.uniform(0.7, 0.95)
    return np.clip(base + rng.uniform(-0.08, 0.08, 3), 0, 1).astype(np.float32)


class _Kit:
    """The textures of one scene, added to the atlas on first use."""

    def __init__(self, rng: np.random.Generator, atlas: tx.TextureAtlas):
        self.rng = rng
        self.atlas = atlas
        self.aspect: dict[int, float] = {}
        self.photos = [self._add_photo(n) for n in tx.COLOUR_PHOTOS]
        self.grey_photos = [self._add_photo(n) for n in tx.GREY_PHOTOS]
        rng.shuffle(self.photos)
        rng.shuffle(self.grey_photos)
        self._next_photo = 0
        self._next_grey = 0

    def _add_photo(self, name: str) -> int:
        img, aspect = tx.photo(name)
        tid = self.atlas.add(img)
        self.aspect[tid] = aspect
        return tid

    def photo(self) -> int:
        tid = self.photos[self._next_photo % len(self.photos)]
        self._next_photo += 1
        return tid

    def grey_photo(self) -> int:
        tid = self.grey_photos[self._next_grey % len(self.grey_photos)]
        self._next_grey += 1
        return tid

    def add(self, tex: np.ndarray) -> int:
        return self.atlas.add(tex)


def _six(default: Material, **faces: Material) -> list[Material]:
    """Six face materials (-x, +x, -y, +y, -z, +z) from a default and overrides like px=..., my=..."""
    names = ("mx", "px", "my", "py", "mz", "pz")
    return [faces.get(n, default) for n in names]


def _jitter(rng: np.random.Generator):
    """Small placement jitter: j(s) is uniform in [-s, s] (s = 0.05 m by default), drawn from rng."""
    return lambda s=0.05: float(rng.uniform(-s, s))


def _room_textures(rng: np.random.Generator, kit: _Kit) -> dict:
    """The room's textures by name, added to the atlas in a fixed order (the layout is a function of the seed)."""
    paint = kit.add(tx.plain_texture(rng, _pastel(rng)))                       # weak: one wall
    ceiling = kit.add(tx.plain_texture(rng, np.array([0.93, 0.93, 0.9], np.float32)))
    wallpaper = kit.add(tx.stripes_texture(rng, [_pastel(rng), _pastel(rng) * 0.9, _pastel(rng)]))
    brick = kit.add(tx.tinted_grey_tile("brick", np.array([0.75, 0.45, 0.35]), contrast=1.6))
    plaster = kit.add(tx.noise_texture(rng, _pastel(rng) * 0.95, _pastel(rng), beta=1.8))
    floor = kit.add(tx.wood_texture(rng, [0.75, 0.55, 0.35], [0.45, 0.28, 0.15], rings=12)
                    if rng.random() < 0.5 else
                    tx.checker_texture(rng, [0.85, 0.85, 0.82], [0.25, 0.25, 0.3], squares=8))
    wood_dark = kit.add(tx.wood_texture(rng, [0.55, 0.36, 0.2], [0.3, 0.18, 0.1]))
    wood_light = kit.add(tx.wood_texture(rng, [0.85, 0.7, 0.5], [0.6, 0.42, 0.25], rings=6))
    granite = kit.add(tx.noise_texture(rng, [0.15, 0.15, 0.17], [0.7, 0.68, 0.66], beta=1.0, amount=1.6))
    splash = kit.add(tx.tiles_texture(rng, _colour(rng, 0.4, 0.9), [0.9, 0.9, 0.88], tiles=4))
    cabinet = kit.add(tx.plain_texture(rng, _pastel(rng)))                     # weak
    fridge = kit.add(tx.plain_texture(rng, np.array([0.82, 0.83, 0.85], np.float32)))  # weak
    black = kit.add(tx.plain_texture(rng, np.array([0.08, 0.08, 0.09], np.float32), amount=0.05))
    rug = kit.add(tx.stripes_texture(rng, [_colour(rng), _colour(rng), _colour(rng), _colour(rng)], stripes=12))
    gravel = kit.add(tx.tinted_grey_tile("gravel", np.array([0.5, 0.45, 0.4])))
    leaves = kit.add(tx.tinted_grey_tile("grass", np.array([0.25, 0.55, 0.2]), contrast=1.5))
    book_tex = [kit.add(tx.plain_texture(rng, _colour(rng, 0.1, 0.9), amount=0.05)) for _ in range(6)]
    book_tex += [kit.add(tx.stripes_texture(rng, [_colour(rng), _colour(rng)], size=64, stripes=4))
                 for _ in range(3)]
    return {"paint": paint, "ceiling": ceiling, "wallpaper": wallpaper, "brick": brick, "plaster": plaster,
            "floor": floor, "wood_dark": wood_dark, "wood_light": wood_light, "granite": granite, "splash": splash,
            "cabinet": cabinet, "fridge": fridge, "black": black, "rug": rug, "gravel": gravel, "leaves": leaves,
            "book_tex": book_tex}


def _room_shell(scene: BoxScene, kit: _Kit, rng: np.random.Generator, t: dict) -> None:
    """The room's six faces (-x, +x, -y, +y, floor, ceiling); one wall plain paint (weakly textured)."""
    paint, ceiling, wallpaper, brick, plaster, floor = (t[n] for n in ("paint", "ceiling", "wallpaper", "brick",
                                                                    "plaster", "floor"))
    M = Material
    walls = [wallpaper, brick, plaster]
    rng.shuffle(walls)
    # room faces (-x, +x, -y, +y, floor, ceiling); one wall plain paint (weakly textured)
    scene.set_room([-2.0, -1.5, 0.0], [2.0, 1.5, 2.5], [
        M(walls[0], 200.0), M(paint, 60.0), M(walls[1], 200.0), M(walls[2], 200.0),
        M(floor, 220.0), M(ceiling, 60.0)])


def _room_kitchen(scene: BoxScene, kit: _Kit, rng: np.random.Generator, t: dict) -> None:
    """The kitchen counter, its top, splash-back and wall cabinets along the +y wall, things on it."""
    wood_dark, granite, splash, cabinet, book_tex = (t[n] for n in ("wood_dark", "granite", "splash", "cabinet",
                                                                   "book_tex"))
    M = Material
    j = _jitter(rng)
    cx1 = 0.6 + j(0.15)
    scene.add_box([-1.95, 0.95, 0.0], [cx1, 1.5, 0.88], _six(M(wood_dark, 256.0), my=M(wood_dark, 256.0)))
    scene.add_box([-1.97, 0.9, 0.88], [cx1 + 0.03, 1.5, 0.92], M(granite, 300.0))
    scene.add_box([-1.95, 1.48, 0.92], [cx1, 1.5, 1.45], M(splash, 300.0))
    x = -1.95
    while x < cx1 - 0.3:
        w = float(rng.uniform(0.45, 0.7))
        x1 = min(x + w, cx1)
        scene.add_box([x, 1.15, 1.6], [x1 - 0.01, 1.5, 2.2 + j(0.05)], M(cabinet, 60.0))
        x = x1
    # things on the counter: a cereal box (photo), jars, a kettle
    bx = float(rng.uniform(-1.7, -1.0))
    scene.add_box([bx, 1.2, 0.92], [bx + 0.2, 1.28, 1.22], _six(M(book_tex[0], 200.0), my=M(kit.photo(), None)))
    for _ in range(3):
        jx = float(rng.uniform(-0.8, cx1 - 0.2))
        h = float(rng.uniform(0.1, 0.25))
        scene.add_box([jx, 1.1 + j(0.05), 0.92], [jx + 0.12, 1.22 + j(0.05), 0.92 + h],
                      M(book_tex[int(rng.integers(len(book_tex)))], 300.0))


def _room_fridge(scene: BoxScene, kit: _Kit, rng: np.random.Generator, t: dict) -> None:
    """The fridge in the +x/+y corner, with a photo magnet / poster."""
    fridge = t["fridge"]
    M = Material
    j = _jitter(rng)
    fx0 = 1.25 + j(0.05)
    scene.add_box([fx0, 0.85, 0.0], [1.95, 1.5, 1.85], M(fridge, 60.0))
    scene.add_box([fx0 + 0.15, 0.83, 1.1], [fx0 + 0.5, 0.85, 1.55], _six(M(fridge, 60.0), my=M(kit.photo(), None)))


def _room_bookshelf(scene: BoxScene, kit: _Kit, rng: np.random.Generator, t: dict) -> None:
    """The bookshelf on the -x wall, its shelves filled with books."""
    wood_light, gravel, book_tex = t["wood_light"], t["gravel"], t["book_tex"]
    M = Material
    j = _jitter(rng)
    y0, y1 = -1.0 + j(0.1), 0.4 + j(0.1)
    x0, x1, top = -2.0, -1.62, 1.95 + j(0.05)
    wl = M(wood_light, 256.0)
    scene.add_box([x0, y0, 0.0], [x1, y0 + 0.03, top], wl)
    scene.add_box([x0, y1 - 0.03, 0.0], [x1, y1, top], wl)
    scene.add_box([x0, y0, top - 0.03], [x1, y1, top], wl)
    scene.add_box([x0, y0, 0.0], [x1, y1, 0.08], wl)
    scene.add_box([x0, y0, 0.0], [x0 + 0.02, y1, top], M(gravel, 256.0))  # back panel
    levels = np.linspace(0.08, top - 0.03, 5)
    for zlo, zhi in zip(levels[:-1], levels[1:]):
        scene.add_box([x0, y0, zlo], [x1, y1, zlo + 0.025], wl)
        y = y0 + 0.03 + float(rng.uniform(0.0, 0.1))
        while True:
            w = float(rng.uniform(0.03, 0.08))
            if y + w > y1 - 0.05:
                break
            h = float(rng.uniform(0.55, 0.9)) * (zhi - zlo - 0.025)
            depth = float(rng.uniform(0.15, 0.3))
            spine = M(book_tex[int(rng.integers(len(book_tex)))], 300.0)
            scene.add_box([x0 + 0.02, y, zlo + 0.025], [x0 + 0.02 + depth, y + w, zlo + 0.025 + h], spine)
            y += w + (float(rng.uniform(0.05, 0.2)) if rng.random() < 0.1 else 0.002)


def _room_desk(scene: BoxScene, kit: _Kit, rng: np.random.Generator, t: dict) -> None:
    """The desk with a monitor and a keyboard, and a chair, along the -y wall."""
    wood_light, black, rug = t["wood_light"], t["black"], t["rug"]
    M = Material
    j = _jitter(rng)
    dx0, dx1 = -0.8 + j(0.1), 0.8 + j(0.1)
    scene.add_box([dx0, -1.5, 0.72], [dx1, -0.9, 0.76], M(wood_light, 256.0))
    for lx in (dx0, dx1 - 0.05):
        for ly in (-1.45, -0.95):
            scene.add_box([lx, ly, 0.0], [lx + 0.05, ly + 0.05, 0.72], M(black, 100.0))
    mx = float(rng.uniform(dx0 + 0.1, dx1 - 0.7))
    scene.add_box([mx, -1.36, 0.84], [mx + 0.6, -1.3, 1.2], _six(M(black, 100.0), py=M(kit.photo(), None)))
    scene.add_box([mx + 0.27, -1.4, 0.76], [mx + 0.33, -1.36, 0.84], M(black, 100.0))
    scene.add_box([mx + 0.1, -1.2, 0.76], [mx + 0.55, -1.05, 0.78], M(kit.grey_photo(), None))
    chx = float(rng.uniform(dx0, dx1 - 0.45))
    scene.add_box([chx, -1.0, 0.42], [chx + 0.45, -0.6, 0.47], M(rug, 200.0))
    scene.add_box([chx, -0.64, 0.47], [chx + 0.45, -0.6, 0.95], M(rug, 200.0))
    for lx in (chx, chx + 0.41):
        for ly in (-1.0, -0.64):
            scene.add_box([lx, ly, 0.0], [lx + 0.04, ly + 0.04, 0.42], M(black, 100.0))


def _room_decor(scene: BoxScene, kit: _Kit, rng: np.random.Generator, t: dict) -> None:
    """Posters (real photographs, sized to their aspect) on the walls, the door, the rug, the plant."""
    wood_dark, granite, black, rug, leaves = t["wood_dark"], t["granite"], t["black"], t["rug"], t["leaves"]
    M = Material
    j = _jitter(rng)
    def poster(tid: int, height: float) -> tuple[float, float]:
        return min(0.9, height * kit.aspect[tid]), height

    for xc in (float(rng.uniform(-0.3, 0.2)), float(rng.uniform(0.85, 1.3))):
        tid = kit.photo()
        w, h = poster(tid, float(rng.uniform(0.4, 0.6)))
        z0 = float(rng.uniform(1.35, 1.55))
        scene.add_box([xc - w / 2, -1.5, z0], [xc + w / 2, -1.48, z0 + h],
                      _six(M(black, 100.0), py=M(tid, None)))
    for yc in (float(rng.uniform(-0.2, 0.05)), float(rng.uniform(0.4, 0.6))):
        tid = kit.photo() if rng.random() < 0.7 else kit.grey_photo()
        w, h = poster(tid, float(rng.uniform(0.35, 0.55)))
        z0 = float(rng.uniform(1.1, 1.5))
        scene.add_box([1.98, yc - w / 2, z0], [2.0, yc + w / 2, z0 + h], _six(M(black, 100.0), mx=M(tid, None)))
    scene.add_box([1.97, -1.25, 0.0], [2.0, -0.45, 2.05], _six(M(wood_dark, 256.0), mx=M(wood_dark, None)))
    scene.add_box([-1.0 + j(), -0.7 + j(), 0.0], [1.0 + j(), 0.6 + j(), 0.012], M(rug, 150.0))
    scene.add_box([-1.95, -1.45, 0.0], [-1.65, -1.15, 0.35], M(granite, 300.0))          # pot
    scene.add_box([-2.0, -1.5, 0.35], [-1.55, -1.05, 1.2 + j(0.1)], M(leaves, 300.0))   # foliage
    scene.add_box([-1.4, -1.5, 1.5], [-0.9, -1.48, 2.1], _six(M(black, 100.0), py=M(kit.grey_photo(), None)))


def build_room(rng: np.random.Generator) -> Layout:
    """The indoor scene (see the module docstring): its textures, then the shell, kitchen, fridge, bookshelf,
    desk and decor, each drawn from rng in that order."""
    atlas = tx.TextureAtlas()
    kit = _Kit(rng, atlas)
    scene = BoxScene(atlas)
    t = _room_textures(rng, kit)
    for step in (_room_shell, _room_kitchen, _room_fridge, _room_bookshelf, _room_desk, _room_decor):
        step(scene, kit, rng, t)

    atlas.freeze()
    scene.freeze()
    lighting = Lighting(ambient=0.5, sun_dir=(-0.4, 0.3, -0.6), sun_power=0.25,
                        point_pos=(float(rng.uniform(-0.5, 0.5)), float(rng.uniform(-0.5, 0.5)), 2.4),
                        point_power=1.0)
    region = (np.array([-0.9, -0.45, 1.1]), np.array([0.9, 0.45, 1.6]))
    return Layout(scene=scene, lighting=lighting, region=region)


#: The street loop: half extents of its centre line (m), corner radius, road half-width, sidewalk width.
_HX, _HY, _RC, _ROAD_HALF, _WALK = 30.0, 18.0, 7.0, 4.0, 3.5
#: Road edges outside and inside the loop (m).
_OUTER_X, _OUTER_Y, _INNER_X, _INNER_Y = _HX + _ROAD_HALF, _HY + _ROAD_HALF, _HX - _ROAD_HALF, _HY - _ROAD_HALF


def _street_textures(rng: np.random.Generator, kit: _Kit) -> dict:
    """The street's textures by name, added to the atlas in a fixed order."""
    asphalt = kit.add(tx.noise_texture(rng, [0.22, 0.22, 0.23], [0.42, 0.41, 0.4], beta=1.2, amount=1.4))
    paving = kit.add(tx.tiles_texture(rng, [0.6, 0.58, 0.55], [0.35, 0.34, 0.33], tiles=8))
    white = kit.add(tx.plain_texture(rng, np.array([0.9, 0.9, 0.88], np.float32), amount=0.05))
    facades = [kit.add(tx.windows_texture(rng, _colour(rng, 0.45, 0.9), [0.25, 0.32, 0.4],
                                          cols=int(rng.integers(3, 6)), rows=int(rng.integers(3, 5))))
               for _ in range(5)]
    facades += [kit.add(tx.tinted_grey_tile("brick", _colour(rng, 0.4, 0.8), contrast=1.5)) for _ in range(2)]
    facades += [kit.add(tx.noise_texture(rng, _pastel(rng) * 0.8, _pastel(rng), beta=1.8)) for _ in range(2)]
    roofs = kit.add(tx.noise_texture(rng, [0.3, 0.28, 0.27], [0.5, 0.45, 0.42], beta=2.0))
    leaves = kit.add(tx.tinted_grey_tile("grass", np.array([0.22, 0.5, 0.18]), contrast=1.6))
    bark = kit.add(tx.tinted_grey_tile("gravel", np.array([0.4, 0.3, 0.22])))
    metal = kit.add(tx.plain_texture(rng, np.array([0.35, 0.37, 0.4], np.float32), amount=0.05))
    glass = kit.add(tx.plain_texture(rng, np.array([0.12, 0.15, 0.2], np.float32), amount=0.1))
    car_paint = [kit.add(tx.plain_texture(rng, _colour(rng, 0.1, 0.9), amount=0.04)) for _ in range(6)]
    return {"asphalt": asphalt, "paving": paving, "white": white, "facades": facades, "roofs": roofs,
            "leaves": leaves, "bark": bark, "metal": metal, "glass": glass, "car_paint": car_paint}


def _street_ground(scene: BoxScene, kit: _Kit, rng: np.random.Generator, t: dict) -> None:
    """The ground plane, sidewalks (kerbs 12 cm high) and the dashed centre line on the straight parts."""
    asphalt, paving, white = t["asphalt"], t["paving"], t["white"]
    M = Material
    hx, hy, rc, ow = _HX, _HY, _RC, _WALK
    outer_x, outer_y, inner_x, inner_y = _OUTER_X, _OUTER_Y, _INNER_X, _INNER_Y
    scene.add_box([-150.0, -150.0, -1.0], [150.0, 150.0, 0.0], M(asphalt, 48.0))
    for sx in (-1, 1):   # outer sidewalks along x = +-, and along y = +-
        x0, x1 = sorted((sx * outer_x, sx * (outer_x + ow)))
        scene.add_box([x0, -outer_y - ow, 0.0], [x1, outer_y + ow, 0.12], M(paving, 64.0))
    for sy in (-1, 1):
        y0, y1 = sorted((sy * outer_y, sy * (outer_y + ow)))
        scene.add_box([-outer_x, y0, 0.0], [outer_x, y1, 0.12], M(paving, 64.0))
    scene.add_box([-inner_x, -inner_y, 0.0], [inner_x, inner_y, 0.12], M(paving, 64.0))  # inner block
    # dashed centre line on the straight parts
    for x in np.arange(-hx + rc + 1.0, hx - rc - 3.0, 6.0):
        for y in (-hy, hy):
            scene.add_box([x, y - 0.08, 0.0], [x + 3.0, y + 0.08, 0.01], M(white, 64.0))
    for y in np.arange(-hy + rc + 1.0, hy - rc - 3.0, 6.0):
        for x in (-hx, hx):
            scene.add_box([x - 0.08, y, 0.0], [x + 0.08, y + 3.0, 0.01], M(white, 64.0))


def _street_buildings(scene: BoxScene, kit: _Kit, rng: np.random.Generator, t: dict) -> None:
    """Rows of buildings on both sides of the road, shop posters (real photographs) on some facades."""
    facades, roofs, metal = t["facades"], t["roofs"], t["metal"]
    M = Material
    outer_x, outer_y, inner_x, inner_y, ow = _OUTER_X, _OUTER_Y, _INNER_X, _INNER_Y, _WALK

    def building(x0, y0, x1, y1, h):
        f = M(facades[int(rng.integers(len(facades)))], 24.0, (float(rng.uniform(0, 256)), 0.0))
        scene.add_box([x0, y0, 0.0], [x1, y1, h], _six(f, pz=M(roofs, 16.0)))

    def row(a0, a1, along_x, c_front, c_back):
        """Buildings along one side: from a0 to a1 on the along axis, between c_front and c_back."""
        a = a0
        while a < a1 - 4.0:
            w = float(min(rng.uniform(8.0, 18.0), a1 - a))
            h = float(rng.uniform(6.0, 18.0))
            lo_c, hi_c = sorted((c_front, c_back))
            if along_x:
                building(a, lo_c, a + w, hi_c, h)
            else:
                building(lo_c, a, hi_c, a + w, h)
            # a shop poster (real photograph) at street level on some facades
            if rng.random() < 0.6:
                tid = kit.photo()
                pw = min(4.0, 2.0 * kit.aspect[tid])
                p0 = a + float(rng.uniform(1.0, max(1.1, w - pw - 1.0)))
                face = c_front
                sgn = 1.0 if c_back > c_front else -1.0  # building lies on the +sgn side of its face
                if along_x:
                    lo_, hi_ = sorted((face - sgn * 0.05, face))
                    mats = _six(M(metal, 32.0), my=M(tid, None)) if sgn > 0 else _six(M(metal, 32.0), py=M(tid, None))
                    scene.add_box([p0, lo_, 0.8], [p0 + pw, hi_, 2.8], mats)
                else:
                    lo_, hi_ = sorted((face - sgn * 0.05, face))
                    mats = _six(M(metal, 32.0), mx=M(tid, None)) if sgn > 0 else _six(M(metal, 32.0), px=M(tid, None))
                    scene.add_box([lo_, p0, 0.8], [hi_, p0 + pw, 2.8], mats)
            a += w + float(rng.uniform(0.0, 3.0))

    fo_x, fo_y = outer_x + ow, outer_y + ow        # outer facades
    fi_x, fi_y = inner_x - 2.5, inner_y - 2.5      # inner facades (behind the inner sidewalk)
    row(-fo_x, fo_x, True, fo_y, fo_y + 10.0)
    row(-fo_x, fo_x, True, -fo_y, -fo_y - 10.0)
    row(-fo_y, fo_y, False, fo_x, fo_x + 10.0)
    row(-fo_y, fo_y, False, -fo_x, -fo_x - 10.0)
    row(-fi_x, fi_x, True, fi_y, fi_y - 7.0)
    row(-fi_x, fi_x, True, -fi_y, -fi_y + 7.0)
    row(-fi_y + 7.0, fi_y - 7.0, False, fi_x, fi_x - 7.0)
    row(-fi_y + 7.0, fi_y - 7.0, False, -fi_x, -fi_x + 7.0)


def _street_furniture(scene: BoxScene, kit: _Kit, rng: np.random.Generator, t: dict) -> None:
    """Street furniture on the sidewalks (trees, signs, bins) and cars parked at the kerbs."""
    leaves, bark, metal, glass, car_paint = t["leaves"], t["bark"], t["metal"], t["glass"], t["car_paint"]
    M = Material
    outer_x, outer_y, inner_y = _OUTER_X, _OUTER_Y, _INNER_Y
    def car(x, y, along_x):
        L, Wd = float(rng.uniform(3.9, 4.7)), float(rng.uniform(1.7, 1.9))
        paint = M(car_paint[int(rng.integers(len(car_paint)))], 64.0)
        (dx, dy) = (L / 2, Wd / 2) if along_x else (Wd / 2, L / 2)
        scene.add_box([x - dx, y - dy, 0.25], [x + dx, y + dy, 0.95], paint)
        cx, cy = (dx * 0.55, dy * 0.9) if along_x else (dx * 0.9, dy * 0.55)
        scene.add_box([x - cx, y - cy, 0.95], [x + cx, y + cy, 1.45], _six(M(glass, 64.0), pz=paint))

    def furniture(x, y):
        kind = rng.random()
        if kind < 0.4:   # tree
            scene.add_box([x - 0.15, y - 0.15, 0.12], [x + 0.15, y + 0.15, 2.6], M(bark, 128.0))
            r = float(rng.uniform(1.0, 1.6))
            scene.add_box([x - r, y - r, 2.4], [x + r, y + r, 2.4 + 2 * r], M(leaves, 64.0))
        elif kind < 0.75:  # pole with a sign
            scene.add_box([x - 0.06, y - 0.06, 0.12], [x + 0.06, y + 0.06, 3.2], M(metal, 64.0))
            scene.add_box([x - 0.35, y - 0.35, 2.4], [x + 0.35, y + 0.35, 3.0],
                          M(kit.photo() if rng.random() < 0.5 else kit.grey_photo(), None))
        else:  # bin
            scene.add_box([x - 0.3, y - 0.3, 0.12], [x + 0.3, y + 0.3, 1.0],
                          M(car_paint[int(rng.integers(len(car_paint)))], 64.0))

    for side in (-1, 1):
        for x in np.arange(-outer_x + 4.0, outer_x - 4.0, float(rng.uniform(9.0, 13.0))):
            furniture(float(x + rng.uniform(-1, 1)), side * (outer_y + 1.0))
            if rng.random() < 0.4:
                furniture(float(x + rng.uniform(-1, 1)), side * (inner_y - 1.0))
            if rng.random() < 0.35:
                car(float(x + 3.0), side * (outer_y - 0.95), True)
        for y in np.arange(-outer_y + 4.0, outer_y - 4.0, float(rng.uniform(9.0, 13.0))):
            furniture(side * (outer_x + 1.0), float(y + rng.uniform(-1, 1)))
            if rng.random() < 0.35:
                car(side * (outer_x - 0.95), float(y + 3.0), False)


def build_street(rng: np.random.Generator) -> Layout:
    """The outdoor scene (see the module docstring): a 60 x 36 m loop road (centre line, corner radius
    7 m, ~180 m long) around a block, buildings on both sides, street furniture, parked cars; each part drawn
    from rng in that order."""
    from photoloc.data.synth.motion import rounded_rectangle

    atlas = tx.TextureAtlas()
    kit = _Kit(rng, atlas)
    scene = BoxScene(atlas)
    t = _street_textures(rng, kit)
    for step in (_street_ground, _street_buildings, _street_furniture):
        step(scene, kit, rng, t)
    hx, hy, rc = _HX, _HY, _RC

    atlas.freeze()
    scene.freeze()
    lighting = Lighting(ambient=0.55, sun_dir=(0.4, 0.3, -0.75), sun_power=0.55, point_power=0.0,
                        sky_horizon=(0.86, 0.89, 0.94), sky_zenith=(0.4, 0.6, 0.9))
    route = rounded_rectangle(hx, hy, rc)
    return Layout(scene=scene, lighting=lighting, route=route, lane_offset=1.0, camera_height=1.5,
                  outdoor=True)
