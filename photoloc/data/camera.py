"""Camera models: pinhole intrinsics, the depth-to-colour calibration of an RGB-D camera, camera.json.

Conventions (docs/architecture.md): pixel (u, v) = (column, row), the centre of the top-left pixel is
(0, 0); resizing by a factor s maps u -> (u + 0.5) * s - 0.5. Transforms are 4x4 float64, metres.

`<scene>/camera.json` (optional; without it the 7-Scenes calibration is used), schema version 1:

    {
      "version": 1,                                  optional, must be 1
      "color": {"fx": 525.0, "fy": 525.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480},
      "depth": {"fx": 585.0, "fy": 585.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480},
      "depth_to_color": [[r00, r01, r02, tx], [r10, r11, r12, ty], [r20, r21, r22, tz], [0, 0, 0, 1]],
      "depth_registered": false                      optional, default false
    }

`color` is required. `depth_to_color` is the rigid transform with X_color = T @ X_depth (metres).
`depth_registered: true` says the depth images are already in the colour camera (synthetic scenes):
then `depth` and `depth_to_color` may be left out (they default to the colour intrinsics and the
identity) and, if given, must agree with that. Without `depth_registered`, `depth` and
`depth_to_color` are required. Unknown keys are errors (they are usually typos).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from photoloc.errors import DataError

CAMERA_JSON = "camera.json"
CAMERA_JSON_VERSION = 1

#: Rigidity tolerance: max |R^T R - I| and |det R - 1|. The 7-Scenes (KinectFusion) poses of the sample
#: deviate by up to 3.6e-4, so a tight 1e-6 would reject real data; 1e-2 still rejects any visible scale
#: or shear.
RIGID_TOL = 1e-2
#: Largest translation accepted in a pose or transform (metres): 100 km holds any recording (RobotCar's
#: traversals span ~10 km); 1e12 is a damaged file, and its squares overflow float32 downstream.
MAX_TRANSLATION_M = 1e5
#: Widest field of view accepted for a pinhole camera (degrees); the narrowest is 1 degree.
MAX_FOV_DEG = 170.0


def check_translation(translation: object, what: str = "transform", path: object = None) -> None:
    """The one translation check of every reader (7-Scenes, TUM, ScanNet, nerfstudio, ROS bags: Recording): a
    translation (3,) in metres whose largest |component| exceeds MAX_TRANSLATION_M -> DataError naming `what`
    (and `path`). NaN passes here (a pose without a value is the caller's case)."""
    t = np.asarray(translation, dtype=np.float64).reshape(-1)
    if t.size and np.nanmax(np.abs(t), initial=0.0) > MAX_TRANSLATION_M:
        raise DataError(f"{what} translation {t.tolist()} is beyond {MAX_TRANSLATION_M:g} m (a damaged file?)", path)


def validate_rigid(matrix: object, what: str = "transform", tol: float = RIGID_TOL) -> np.ndarray:
    """Check that `matrix` is a finite rigid 4x4 transform and return it as float64 (4, 4).

    Rigid: R^T R = I and det R = +1 within `tol`, last row exactly (0, 0, 0, 1), translation within
    MAX_TRANSLATION_M.
    Raises DataError (without a path; callers re-raise with the file) naming `what` and the problem.
    """
    try:
        T = np.array(matrix, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{what} is not a numeric 4x4 matrix ({exc})") from None
    if T.shape != (4, 4):
        raise DataError(f"{what} must be 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise DataError(f"{what} contains NaN or infinite values")
    if not np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise DataError(f"{what} last row must be 0 0 0 1, got {T[3].tolist()}")
    check_translation(T[:3, 3], what)
    R = T[:3, :3]
    ortho = float(np.abs(R.T @ R - np.eye(3)).max())
    if ortho > tol:
        raise DataError(f"{what} is not rigid: max |R^T R - I| = {ortho:.3g} > {tol:g}")
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > tol:
        raise DataError(f"{what} is not a rotation: det R = {det:.6g} (must be +1)")
    return T


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a `width` x `height` image, in pixels (pixel-centre convention above)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        for name in ("fx", "fy", "cx", "cy"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise DataError(f"intrinsics {name} must be a number, got {value!r}")
            if not math.isfinite(float(value)):
                raise DataError(f"intrinsics {name} must be finite, got {value!r}")
            object.__setattr__(self, name, float(value))
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value <= 0:
                raise DataError(f"intrinsics {name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        if self.fx <= 0 or self.fy <= 0:
            raise DataError(f"intrinsics focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        for f, c, size, axis in (("fx", "cx", self.width, "width"), ("fy", "cy", self.height, "height")):
            value, centre = getattr(self, f), getattr(self, c)
            # a field of view outside 1..170 degrees is a typo (e.g. focal length in mm, not pixels)
            lo, hi = size / (2 * math.tan(math.radians(MAX_FOV_DEG / 2))), size / (2 * math.tan(math.radians(0.5)))
            if not lo <= value <= hi:
                raise DataError(f"intrinsics {f} = {value:g} px gives a field of view outside 1..{MAX_FOV_DEG:g} "
                                f"degrees for {axis} {size} (expected {lo:.1f} .. {hi:.0f} px)")
            if not -0.5 <= centre <= size - 0.5:
                raise DataError(f"intrinsics {c} = {centre:g} lies outside the image (-0.5 .. {size - 0.5:g} for "
                                f"{axis} {size}): the principal point must be inside it")

    def matrix(self) -> np.ndarray:
        """The 3x3 float64 camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """The intrinsics of this image resized to `width` x `height`.

        With s = width / self.width (and likewise for v): fx' = s fx, cx' = (cx + 0.5) s - 0.5.
        """
        sx = width / self.width
        sy = height / self.height
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=width,
            height=height,
        )

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels."""
        return (self.width, self.height)

    def to_dict(self) -> dict[str, float | int]:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy,
                "width": self.width, "height": self.height}

    @classmethod
    def from_dict(cls, data: object, what: str = "intrinsics") -> "Intrinsics":
        """Build from a camera.json intrinsics object; DataError (no path) on missing/unknown keys."""
        if not isinstance(data, dict):
            raise DataError(f"'{what}' must be an object with fx, fy, cx, cy, width, height")
        keys = ("fx", "fy", "cx", "cy", "width", "height")
        missing = [k for k in keys if k not in data]
        unknown = sorted(set(data) - set(keys))
        if missing:
            raise DataError(f"'{what}' lacks {', '.join(missing)}")
        if unknown:
            raise DataError(f"'{what}' has unknown keys {unknown} (allowed: {list(keys)})")
        try:
            return cls(**{k: data[k] for k in keys})
        except DataError as exc:
            raise DataError(f"'{what}': {exc}") from None


@dataclass(frozen=True, eq=False)
class Calibration:
    """An RGB-D camera: colour and depth intrinsics and the rigid depth-to-colour transform.

    `depth_to_color` (4x4 float64, read-only) maps depth-camera points to colour-camera points:
    X_color = depth_to_color @ X_depth. `depth_registered` says the depth images already are in the
    colour camera (then depth == color and depth_to_color == I).
    """

    color: Intrinsics
    depth: Intrinsics
    depth_to_color: np.ndarray = field(default_factory=lambda: np.eye(4))
    depth_registered: bool = False

    def __post_init__(self) -> None:
        T = validate_rigid(self.depth_to_color, "depth_to_color").copy()
        T.setflags(write=False)
        object.__setattr__(self, "depth_to_color", T)
        if self.depth_registered:
            if self.depth != self.color:
                raise DataError("depth_registered is true but the depth intrinsics differ from the colour ones")
            if not np.allclose(T, np.eye(4), atol=1e-9):
                raise DataError("depth_registered is true but depth_to_color is not the identity")

    @classmethod
    def registered(cls, color: Intrinsics) -> "Calibration":
        """A camera whose depth is already registered to colour (identity transform), e.g. synthetic."""
        return cls(color=color, depth=color, depth_to_color=np.eye(4), depth_registered=True)

    def to_dict(self) -> dict[str, Any]:
        """The camera.json object (schema in the module docstring)."""
        return {
            "version": CAMERA_JSON_VERSION,
            "color": self.color.to_dict(),
            "depth": self.depth.to_dict(),
            "depth_to_color": self.depth_to_color.tolist(),
            "depth_registered": bool(self.depth_registered),
        }

    @classmethod
    def from_dict(cls, data: object) -> "Calibration":
        """Parse a camera.json object; DataError (no path) naming the problem."""
        if not isinstance(data, dict):
            raise DataError("camera.json must hold a JSON object")
        allowed = {"version", "color", "depth", "depth_to_color", "depth_registered"}
        unknown = sorted(set(data) - allowed)
        if unknown:
            raise DataError(f"unknown keys {unknown} (allowed: {sorted(allowed)})")
        version = data.get("version", CAMERA_JSON_VERSION)
        if version != CAMERA_JSON_VERSION:
            raise DataError(f"unsupported version {version!r} (this photoloc reads version {CAMERA_JSON_VERSION})")
        registered = data.get("depth_registered", False)
        if not isinstance(registered, bool):
            raise DataError(f"'depth_registered' must be true or false, got {registered!r}")
        if "color" not in data:
            raise DataError("'color' intrinsics are required")
        color = Intrinsics.from_dict(data["color"], "color")
        if registered:
            depth = Intrinsics.from_dict(data["depth"], "depth") if "depth" in data else color
            T = data.get("depth_to_color", np.eye(4))
        else:
            missing = [k for k in ("depth", "depth_to_color") if k not in data]
            if missing:
                raise DataError(f"{' and '.join(repr(m) for m in missing)} required unless depth_registered is true")
            depth = Intrinsics.from_dict(data["depth"], "depth")
            T = data["depth_to_color"]
        return cls(color=color, depth=depth, depth_to_color=T, depth_registered=registered)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Calibration):
            return NotImplemented
        return (self.color == other.color and self.depth == other.depth
                and self.depth_registered == other.depth_registered
                and np.array_equal(self.depth_to_color, other.depth_to_color))

    __hash__ = None  # type: ignore[assignment]  # mutable-looking array field: not hashable


#: Microsoft 7-Scenes (Kinect v1), from the sample's README: depth f = 585 px, colour f = 525 px, both
#: principal points (320, 240) at 640x480, and the LIRIS Kinect depth-to-colour transform.
SEVEN_SCENES_CALIBRATION = Calibration(
    color=Intrinsics(525.0, 525.0, 320.0, 240.0, 640, 480),
    depth=Intrinsics(585.0, 585.0, 320.0, 240.0, 640, 480),
    depth_to_color=np.array([
        [0.99996518012567637, 0.0026765126468950343, -0.0079041012313000904, -0.025558943178152542],
        [-0.0027409311281316700, 0.99996302803027592, -0.0081504520778013286, 0.00010109636268061706],
        [0.0078819942130445332, 0.0081718328771890631, 0.99993554558014031, 0.0020318321729487039],
        [0.0, 0.0, 0.0, 1.0],
    ]),
    depth_registered=False,
)


def read_calibration_json(path: str | os.PathLike) -> Calibration:
    """Read one camera.json file. Unreadable, malformed or invalid -> DataError naming the file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")  # a UTF-8 byte-order mark is accepted
    except OSError as exc:
        raise DataError(f"cannot read camera calibration ({exc.strerror or exc})", path) from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DataError(f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}", path) from None
    try:
        return Calibration.from_dict(data)
    except DataError as exc:
        raise DataError(str(exc), path) from None


def load_calibration(scene_dir: str | os.PathLike) -> Calibration:
    """The calibration of a scene: `<scene_dir>/camera.json` if present, else SEVEN_SCENES_CALIBRATION."""
    path = Path(scene_dir) / CAMERA_JSON
    if path.exists():
        return read_calibration_json(path)
    return SEVEN_SCENES_CALIBRATION


def save_calibration(calibration: Calibration, scene_dir: str | os.PathLike) -> Path:
    """Write `calibration` as `<scene_dir>/camera.json` (or to `scene_dir` itself if it ends in .json).

    The write is atomic (temporary file + rename). Returns the path written.
    """
    target = Path(scene_dir)
    if target.suffix != ".json":
        target = target / CAMERA_JSON
    target.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(calibration.to_dict(), indent=2) + "\n"
    fd, tmp = tempfile.mkstemp(prefix=".camera-", suffix=".json.tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target
