"""A minimal, fast PNG writer for the synthetic scenes (8-bit RGB/grey, 16-bit grey).

Why by hand: with Pillow, PNG writing cost almost as much as rendering a synthetic frame. Pillow's encoder (the
library used for reading everywhere else) chooses a PNG filter per row adaptively and does not run in
parallel in a second thread (16 frames on 2 threads: 0.8-1.0x the serial time's speed, vs 1.2x for
this writer, on the loaded 2-core machine). Here the PNG "Up" filter is one numpy subtraction and zlib
is compressed with ISA-L's deflate (the `isal` package: zlib-compatible streams, 4.5x faster than zlib
level 1 on these frames: 2.2 vs 10.1 ms, 3.5 % larger), which releases the GIL, so a writer thread
overlaps with rendering. Encoding a 640x480 RGB frame: see benchmarks/results/synth.md (this writer vs
Pillow at compress level 1).
The files are standard PNGs (signature, IHDR, one IDAT, IEND; CRCs from zlib) that Pillow reads back
bit-exactly (tests/test_synth.py).
"""

from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

import numpy as np
from isal import isal_zlib

from photoloc.errors import DataError

#: ISA-L deflate levels (0 = fastest, 3 = smallest); PNG readers see an ordinary zlib stream.
PNG_LEVELS = (0, 1, 2, 3)

_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF)


def encode_png(image: np.ndarray, level: int = 1) -> bytes:
    """PNG bytes of an HxW uint8/uint16 (grey) or HxWx3 uint8 (RGB) array; ISA-L deflate `level` 0-3."""
    if level not in PNG_LEVELS:
        raise DataError(f"PNG compression level must be one of {PNG_LEVELS}, got {level!r}")
    img = np.asarray(image)
    if img.ndim == 3 and img.shape[2] == 3 and img.dtype == np.uint8:
        colour_type, depth = 2, 8
    elif img.ndim == 2 and img.dtype == np.uint8:
        colour_type, depth = 0, 8
    elif img.ndim == 2 and img.dtype == np.uint16:
        colour_type, depth = 0, 16
    else:
        raise DataError(f"cannot write a PNG of shape {img.shape} and dtype {img.dtype}")
    h, w = img.shape[:2]
    if h == 0 or w == 0:
        raise DataError(f"cannot write an empty image ({w}x{h})")
    raw = (img.astype(">u2") if depth == 16 else np.ascontiguousarray(img)).view(np.uint8).reshape(h, -1)
    rows = np.empty((h, raw.shape[1] + 1), np.uint8)
    rows[:, 0] = 2  # filter type Up: byte minus the byte above (mod 256); the first row is unchanged
    rows[0, 1:] = raw[0]
    np.subtract(raw[1:], raw[:-1], out=rows[1:, 1:])
    ihdr = struct.pack(">IIBBBBB", w, h, depth, colour_type, 0, 0, 0)
    return b"".join([_SIGNATURE, _chunk(b"IHDR", ihdr), _chunk(b"IDAT", isal_zlib.compress(rows.tobytes(), level)),
                     _chunk(b"IEND", b"")])


def write_png(path: str | os.PathLike, image: np.ndarray, level: int = 1) -> None:
    """Write `image` (see encode_png) to `path`."""
    Path(path).write_bytes(encode_png(image, level))
