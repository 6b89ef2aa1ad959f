"""A 16-bit greyscale PNG writer: numpy for the row filter, ISA-L (`isal`) for the deflate stream.

Why not Pillow's PNG encoder: it picks a filter per row by trying them all, which costs more than the
compression itself at zlib level 1. Depth and disparity maps are smooth along rows, so the one fixed filter
"Sub" (each sample minus its left neighbour) suits every row; the file decodes to the same values with any
PNG decoder (PNG is lossless whatever the filter, compressor and level). Why ISA-L: its level 1 writes a zlib
stream of about zlib level 1's size in a quarter of the time; where the `isal` wheel is not installed, zlib.
"""

from __future__ import annotations

import struct
import types
import zlib
from collections.abc import Callable

import numpy as np

deflate: types.ModuleType
try:
    from isal import isal_zlib as deflate
except ImportError:  # no isal wheel for this platform: the standard library's zlib, same format, slower
    deflate = zlib

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_FILTER_SUB = 1
_BYTES_PER_SAMPLE = 2  # 16-bit grey: the Sub filter subtracts the byte 2 to the left
#: deflate level of the pixel data: 1 is the fastest (ISA-L: 0..3; zlib: 0..9); higher levels shrink a map a
#: little for several times the time
ZLIB_LEVEL = 1


def _chunk(kind: bytes, payload: bytes) -> bytes:
    crc = zlib.crc32(payload, zlib.crc32(kind))
    return b"".join((struct.pack(">I", len(payload)), kind, payload, struct.pack(">I", crc)))


def png16_bytes(
    values: np.ndarray,
    level: int = ZLIB_LEVEL,
    compress: Callable[[memoryview, int], bytes] = deflate.compress,
) -> bytes:
    """(H, W) uint16 -> a greyscale 16-bit PNG file (big-endian samples, filter Sub on every row), the pixel
    data deflated by `compress(data, level)` (a zlib-format stream: ISA-L's by default, `zlib.compress` too).

    Raises ValueError for another dtype or rank, or an empty array.
    """
    if values.dtype != np.uint16 or values.ndim != 2 or values.size == 0:
        raise ValueError(f"expected a non-empty (H, W) uint16 array, got {values.dtype} {values.shape}")
    height, width = values.shape
    samples = values.astype(">u2").view(np.uint8).reshape(height, _BYTES_PER_SAMPLE * width)
    rows = np.empty((height, 1 + samples.shape[1]), dtype=np.uint8)
    rows[:, 0] = _FILTER_SUB
    rows[:, 1 : 1 + _BYTES_PER_SAMPLE] = samples[:, :_BYTES_PER_SAMPLE]
    # uint8 subtraction wraps modulo 256, as the PNG filter arithmetic does.
    np.subtract(samples[:, _BYTES_PER_SAMPLE:], samples[:, :-_BYTES_PER_SAMPLE], out=rows[:, 3:])
    header = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)  # 16-bit grey, deflate, no interlace
    return b"".join(
        (
            PNG_SIGNATURE,
            _chunk(b"IHDR", header),
            _chunk(b"IDAT", compress(rows.data, level)),
            _chunk(b"IEND", b""),
        )
    )
