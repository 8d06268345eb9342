"""The one reader of colour images, for training, evaluation and localisation (same rules everywhere).

`read_color(path)` -> HxWx3 uint8 RGB. 8-bit grey, palette and RGBA/LA images are converted to RGB; anything
else (16-bit greyscale such as a depth map, 32-bit integer or float, CMYK, bilevel) is refused, because a
conversion would clip or invert it into a valid-looking picture and give a confident wrong pose. Images with
more than `MAX_PIXELS` pixels (Pillow's decompression-bomb limit) are refused before decoding. Missing,
unreadable, corrupt and truncated files -> DataError naming the file. `open_image` holds these rules for
every image file (the depth reader uses it too). An EXIF orientation tag is not applied: the pixels are used
as stored (the sensor's grid, as COLMAP reads them and camera intrinsics are calibrated), with a warning naming
the file, since a phone's portrait photo then reaches the network lying on its side.

`decode_color(data, name)` applies the same rules to an encoded image in memory (an upload to `photoloc
serve`), trying only the JPEG and PNG decoders by default; Pillow reads the header (format, mode, size: the
rules), and an 8-bit PNG's pixels are then decoded by OpenCV (identical pixels, faster).

8-bit RGB and 16-bit greyscale PNGs (the RGB-D datasets' colour and depth) are decoded by OpenCV (`fast_png`:
Pillow reads the header and applies the rules above, OpenCV's libpng decodes the pixels ~25 % faster; PNG is
lossless, so the pixels are the same); any other file, or one with an EXIF block, goes through Pillow alone.

`read_colors(paths)` reads several files and returns the good images and the errors of the bad ones, so a
caller can answer for the good images and report the bad ones.
"""

from __future__ import annotations

import contextlib
import io
import os
import warnings
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
from PIL import Image, UnidentifiedImageError

from photoloc.errors import DataError

__all__ = ["COLOR_MODES", "MAX_PIXELS", "decode_color", "exif_orientation", "fast_png", "open_image", "read_color",
           "read_colors"]

# PIL modes that convert to 8-bit RGB without loss of meaning.
COLOR_MODES = frozenset({"RGB", "RGBA", "L", "LA", "P", "PA"})
_MODE_NAMES = {"I": "32-bit integer", "F": "32-bit float", "1": "1-bit bilevel", "CMYK": "CMYK"}
# Pillow's own decompression-bomb threshold (it only warns between 1x and 2x this): ~89 Mpixel, 268 MB as RGB.
MAX_PIXELS = Image.MAX_IMAGE_PIXELS or 89_478_485
_ORIENTATION = 0x0112  # EXIF tag: 1 = upright, 2-8 = mirrored and/or rotated by 90/180/270 degrees


def exif_orientation(img: Image.Image) -> int:
    """The EXIF orientation of an open image (1-8; 1 when absent or unreadable)."""
    try:
        value = img.getexif().get(_ORIENTATION, 1)
    except Exception:  # a broken EXIF block must not make a readable picture unreadable
        return 1
    return value if isinstance(value, int) and 1 <= value <= 8 else 1


@contextlib.contextmanager
def open_image(path: str | os.PathLike, kind: str = "image", formats: tuple[str, ...] | None = None
               ) -> Iterator[Image.Image]:
    """`with open_image(path) as img:` Image.open with the rules every image file of photoloc follows.

    More than MAX_PIXELS pixels is refused before decoding (Pillow itself only warns up to twice that); a
    missing, unreadable, corrupt or truncated file -> DataError naming it, also when raised in the body
    (img.load()). `kind` names the file in messages ("colour image", "depth image"); `formats` (Pillow format
    names, e.g. ("JPEG", "PNG")) limits the decoders tried (None: all).
    """
    path = Path(path)
    with _opened(path, path, kind, formats, MAX_PIXELS) as img:
        yield img


@contextlib.contextmanager
def _opened(source: Path | io.BytesIO, label: object, kind: str, formats: tuple[str, ...] | None,
            max_pixels: int) -> Iterator[Image.Image]:
    """Image.open of a path or an in-memory file under open_image's rules; DataErrors name `label`."""
    try:
        with Image.open(source, formats=list(formats) if formats else None) as img:
            width, height = img.size
            if width * height > max_pixels:
                raise DataError(f"{kind} claims {width}x{height} = {width * height} pixels, more than the limit "
                                f"{max_pixels} (a possible decompression bomb); refused before decoding", label)
            yield img
    except DataError:
        raise
    except FileNotFoundError:
        raise DataError(f"no such {kind} file (not found)", label) from None
    except IsADirectoryError:
        raise DataError(f"is a folder, not an {kind} file" if kind[0] in "aeiou" else
                        f"is a folder, not a {kind} file", label) from None
    except Image.DecompressionBombError as exc:
        raise DataError(f"refused as a possible decompression bomb ({exc})", label) from None
    except PermissionError as exc:
        raise DataError(f"cannot read {kind} file ({exc.strerror})", label) from None
    except (OSError, SyntaxError, ValueError, EOFError) as exc:
        what = f"{'/'.join(formats)} " if formats else ""
        # in memory, Pillow's message would name the BytesIO object: say what it means instead
        detail = "unrecognised format" if isinstance(exc, UnidentifiedImageError) and not isinstance(source, Path) \
            else str(exc)
        raise DataError(f"not a readable {what}{kind}: corrupt, truncated or not an image ({type(exc).__name__}: "
                        f"{detail})", label) from None


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_pixels(data: bytes, max_pixels: int = MAX_PIXELS) -> np.ndarray | None:
    """The one PNG rule, for files and uploads alike: an 8-bit PNG in a COLOR_MODES mode as HxWx3 uint8 RGB
    (palette and grey expanded, alpha dropped: the same pixels as Pillow's convert("RGB")), a 16-bit greyscale
    PNG as HxW uint16; None for anything else (another format or layout, an EXIF block, more than max_pixels,
    corrupt or truncated data): the caller's Pillow path then reads it or raises its DataError. Pillow parses the
    header (mode, size, bit depth); the pixels: 8-bit RGB without a transparency key by libspng (pyspng: 640x480
    in 4.9 ms against OpenCV's 7.2 ms on the 2-core AMD EPYC), the other colour modes and 16-bit depth by OpenCV's
    libpng (no EXIF rotation). Both release the GIL."""
    if not data.startswith(_PNG_SIGNATURE) or b"eXIf" in data:  # EXIF: Pillow's path warns about orientation
        return None
    try:
        with Image.open(io.BytesIO(data), formats=["PNG"]) as img:
            width, height, mode = img.size[0], img.size[1], img.mode
            raw = img.tile[0][3] if len(img.tile) == 1 else None
            exif = "exif" in img.info
    except Exception:  # anything Pillow cannot parse: its own path says why
        return None
    if exif or width * height > max_pixels:
        return None
    import cv2

    buffer = np.frombuffer(data, np.uint8)
    if raw == "I;16B":
        pixels = cv2.imdecode(buffer, cv2.IMREAD_UNCHANGED)
        ok = pixels is not None and pixels.shape == (height, width) and pixels.dtype == np.uint16
        return pixels if ok else None
    if mode not in COLOR_MODES or data[24:25] != b"\x08":  # IHDR bit depth 8
        return None
    if raw == "RGB" and b"tRNS" not in data[:data.find(b"IDAT")]:  # no transparency key before the pixels
        import pyspng

        try:
            pixels = pyspng.load(data, "RGB")
        except RuntimeError:  # truncated or corrupt: Pillow's path names the problem
            return None
        return pixels if pixels.shape == (height, width, 3) and pixels.dtype == np.uint8 else None
    bgr = cv2.imdecode(buffer, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None or bgr.shape != (height, width, 3):
        return None
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def fast_png(path: str | os.PathLike) -> np.ndarray | None:
    """png_pixels of a file (None when it cannot be read: the caller's Pillow path names the problem)."""
    try:
        data = Path(path).read_bytes()
    except OSError:
        return None
    return png_pixels(data)


def read_depth_png(source: str | os.PathLike | bytes, label: object = None) -> np.ndarray:
    """The one depth-image reader: a 16-bit single-channel PNG (or a 32-bit integer image within 0..65535) as
    HxW uint16 units, as stored; from a file path or encoded bytes (label names them in errors). Colour, 8-bit,
    float, more than MAX_PIXELS, corrupt or missing -> DataError naming the source."""
    if isinstance(source, (bytes, bytearray, memoryview)):
        data, label = bytes(source), label or "depth image data"
        pixels = png_pixels(data)
        opened = _opened(io.BytesIO(data), label, "depth image", None, MAX_PIXELS)
    else:
        label = label or Path(source)
        pixels = fast_png(source)
        opened = None
    if pixels is not None and pixels.ndim == 2:
        return pixels
    with (opened if opened is not None else open_image(source, "depth image")) as img:
        if img.mode in ("I;16", "I;16L", "I;16B", "I;16N"):
            img.load()
            return np.array(img, dtype=np.uint16)
        if img.mode == "I":
            img.load()
            arr = np.asarray(img)
            if arr.min(initial=0) < 0 or arr.max(initial=0) > 65535:
                raise DataError("32-bit depth image with values outside 0..65535", label)
            return arr.astype(np.uint16)
        raise DataError(f"depth must be a 16-bit single-channel PNG, got PIL mode {img.mode} (a colour, 8-bit or "
                        "float image is not depth in units)", label)


def read_color(path: str | os.PathLike) -> np.ndarray:
    """An HxWx3 uint8 RGB array (a writable copy) from an image file (PNG, JPEG, or anything Pillow reads).

    DataError naming the file for: a missing or unreadable file, a corrupt/truncated/non-image file, a
    16-bit / 32-bit / float / CMYK / bilevel image (`COLOR_MODES` are accepted), more than `MAX_PIXELS` pixels.
    An EXIF orientation 2-8 is not applied (pixels as stored) and warns (UserWarning naming the file).
    8-bit RGB PNGs are decoded by OpenCV (fast_png; same pixels).
    """
    path = Path(path)
    pixels = fast_png(path)
    if pixels is not None and pixels.ndim == 3:
        return pixels
    with open_image(path) as img:
        return _color_pixels(img, path)


def decode_color(data: bytes, name: str = "upload", formats: tuple[str, ...] | None = ("JPEG", "PNG"),
                 max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """read_color for an encoded image in memory (an upload): the same rules, DataErrors naming `name`;
    only the decoders in `formats` are tried (default JPEG and PNG; None: all that Pillow has); more than
    `max_pixels` pixels (at most MAX_PIXELS) is refused before decoding."""
    if not data:
        raise DataError("empty image data (0 bytes)", name)
    max_pixels = min(int(max_pixels), MAX_PIXELS)
    if formats is None or "PNG" in formats:
        pixels = png_pixels(data, max_pixels)
        if pixels is not None and pixels.ndim == 3:
            return pixels
    with _opened(io.BytesIO(data), name, "image", formats, max_pixels) as img:
        return _color_pixels(img, name)


def _color_pixels(img: Image.Image, label: object) -> np.ndarray:
    """An open image -> HxWx3 uint8 RGB under read_color's rules (mode check, EXIF warning)."""
    if img.mode not in COLOR_MODES:
        what = ("16-bit greyscale (a depth map?)" if img.mode.startswith("I;16")
                else _MODE_NAMES.get(img.mode, img.mode))
        raise DataError(f"not an 8-bit colour image: {what} (PIL mode {img.mode}); save it as 8-bit "
                        "RGB or greyscale", label)
    img.load()
    orientation = exif_orientation(img)
    if orientation != 1:
        warnings.warn(f"{label}: EXIF orientation {orientation} ignored, pixels used as stored (the sensor's "
                      "grid); rotate the file itself if its intrinsics describe the displayed picture",
                      stacklevel=3)
    rgb = img if img.mode == "RGB" else img.convert("RGB")
    return np.array(rgb, dtype=np.uint8)


def read_colors(paths: Iterable[str | os.PathLike]) -> tuple[list[tuple[int, np.ndarray]], list[tuple[int, DataError]]]:
    """Read several images: (good, bad) where good = [(index in paths, HxWx3 uint8)] and bad = [(index,
    DataError naming the file)], both in the order of `paths`. Never raises for a bad file."""
    good: list[tuple[int, np.ndarray]] = []
    bad: list[tuple[int, DataError]] = []
    for i, path in enumerate(paths):
        try:
            good.append((i, read_color(path)))
        except DataError as exc:
            bad.append((i, exc))
    return good, bad
