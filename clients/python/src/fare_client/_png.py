"""PNG encoding of HxWx3 uint8 views with numpy and zlib only.

Why not Pillow: the client needs one narrow thing, an 8-bit RGB PNG writer, which is a
signature, three chunks and a zlib stream. numpy builds the filtered scanlines and zlib (C)
compresses them, so it is as fast as Pillow's encoder at the same level, without a
dependency that ships its own native image libraries into a robot stack.

Each scanline uses filter type 1 (Sub: every byte minus the byte of the pixel to its left),
which shrinks camera images well for no measurable cost; any PNG decoder reads it.
"""

from __future__ import annotations

import struct
import zlib

import numpy as np

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_FILTER_SUB = 1


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def check_view(view: object, field: str) -> np.ndarray:
    """Returns ``view`` as a C-contiguous HxWx3 uint8 array, or raises ValueError naming
    ``field``. No conversion of values: a float or uint16 image is an error, not a guess."""
    a = np.asarray(view)
    if a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3 or a.shape[0] == 0 or a.shape[1] == 0:
        raise ValueError(
            f"{field}: expected an HxWx3 uint8 array (RGB), got dtype={a.dtype} shape={a.shape}")
    return np.ascontiguousarray(a)


def encode_png(view: np.ndarray, level: int = 1) -> bytes:
    """Encodes an HxWx3 uint8 RGB array as an 8-bit RGB PNG (zlib ``level`` 0-9)."""
    a = check_view(view, "view")
    h, w, _ = a.shape
    rows = a.reshape(h, w * 3)
    raw = np.empty((h, 1 + w * 3), dtype=np.uint8)
    raw[:, 0] = _FILTER_SUB
    raw[:, 1:4] = rows[:, :3]
    # uint8 arithmetic wraps modulo 256, as the Sub filter requires.
    np.subtract(rows[:, 3:], rows[:, :-3], out=raw[:, 4:])
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # 8-bit, colour type 2 (RGB)
    return (_SIGNATURE + _chunk(b"IHDR", ihdr) + _chunk(b"IDAT", zlib.compress(raw.tobytes(), level))
            + _chunk(b"IEND", b""))
