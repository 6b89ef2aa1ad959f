"""The fast decoders of plain 8-bit RGB(A) PNG uploads, with Pillow's pixels bit for bit.

Why: the upload's decode is the largest step of a request outside the model (`python -m benchmarks.codec`,
docs/benchmarks.md). Two paths, tried in this order:

- rows filtered None, Sub or Up only (KITTI's frames and every PNG OpenCV writes use Sub throughout): ISA-L's
  inflate (`service.maps.png16`'s deflate module: zlib without the `isal` wheel) and the filters undone in numpy;
- any other such PNG (Average or Paeth rows, as Pillow and libpng's adaptive filtering write): libspng, the
  `pyspng` wheel, where it is installed.

A PNG is plain when its answer is Pillow's, bit for bit:

- 8-bit truecolour (colour type 2) or truecolour with alpha (6, the alpha dropped as Pillow's RGB conversion
  drops it), not interlaced;
- no chunk that could carry EXIF or XMP (an orientation or lens tags Pillow would read) or that Pillow reads
  otherwise: every chunk is one of `PLAIN_CHUNKS`;
- every chunk's CRC right. pyspng checks neither them nor the deflate stream's Adler-32, so without this a
  flipped byte in the pixel data would decode to wrong pixels instead of failing.

Anything else is None, and the caller decodes with Pillow, which gives the error a broken file deserves.
"""

from __future__ import annotations

import importlib
import struct
import types
import zlib
from dataclasses import dataclass

import numpy as np

from service.maps.png16 import PNG_SIGNATURE, deflate


def _import_spng() -> types.ModuleType | None:
    try:
        return importlib.import_module("pyspng")
    except ImportError:  # no pyspng wheel for this platform: Pillow decodes what numpy does not
        return None


spng = _import_spng()

#: Chunks whose presence leaves Pillow's RGB pixels and EXIF alone: the critical ones and the colour, gamma,
#: background, size and time hints (Pillow applies none of them to the pixels). Text (tEXt/zTXt/iTXt: EXIF
#: as a "Raw profile", XMP), eXIf and animation chunks are not here.
PLAIN_CHUNKS = frozenset(
    b"IHDR PLTE IDAT IEND tRNS gAMA cHRM sRGB iCCP sBIT bKGD pHYs hIST sPLT tIME".split()
)
_CHANNELS = {2: 3, 6: 4}  # IHDR colour type -> samples per pixel: RGB, RGBA
_FILTER_SUB, _FILTER_UP = 1, 2  # PNG row filters; 0 is None, 3 Average, 4 Paeth
#: Rows inflated first to look at their filters: an adaptively filtered PNG has Average or Paeth rows from its
#: second row on, so it goes to libspng after a few rows' inflate rather than the whole image's.
_PROBE_ROWS = 8
_CHUNK_HEAD = struct.Struct(">I4s")
_IHDR = struct.Struct(">IIBBBBB")  # width, height, bit depth, colour type, compression, filter, interlace
_IHDR_START = len(PNG_SIGNATURE) + _CHUNK_HEAD.size
_CRC = struct.Struct(">I")  # of the chunk type and payload


@dataclass(frozen=True)
class _PlainPng:
    """What the header and the chunk walk found: the image's size and its pixel data, still deflated."""

    height: int
    width: int
    channels: int
    idat: list[memoryview]


#: Rows of the Sub filter's running sum at a time: for a 1242-pixel RGB row its two scratch blocks (2 x 238 KB) fit
#: in a core's L2 cache.
_SCAN_ROWS = 64


def decode_plain_png(data: bytes) -> np.ndarray | None:
    """(H, W, 3) uint8 RGB of a plain 8-bit RGB(A) PNG (module docstring), or None: not such a PNG, a chunk
    outside `PLAIN_CHUNKS`, a CRC error, a broken stream, or Average/Paeth rows without pyspng. Never raises."""
    png = _read_plain(data)
    if png is None:
        return None
    rgb = _decode_simple_filters(png)
    if rgb is None and spng is not None:
        try:
            rgb = spng.load(data, format="RGB")
        except RuntimeError:  # pyspng's one error type: a broken stream (Pillow then says which)
            return None
    return None if rgb is None else np.ascontiguousarray(rgb)


def _read_plain(data: bytes) -> _PlainPng | None:
    """The header's size and the IDAT payloads, if the IHDR says 8-bit RGB or RGBA, standard compression and
    filtering, not interlaced, and every chunk up to IEND is in `PLAIN_CHUNKS`, fits and has the CRC it claims."""
    if not data.startswith(PNG_SIGNATURE) or len(data) < _IHDR_START + _IHDR.size:
        return None
    width, height, depth, colour, compression, filtering, interlace = _IHDR.unpack_from(data, _IHDR_START)
    if depth != 8 or colour not in _CHANNELS or compression or filtering or interlace:
        return None
    view = memoryview(data)
    idat: list[memoryview] = []
    offset = len(PNG_SIGNATURE)
    while offset + _CHUNK_HEAD.size <= len(data):
        length, kind = _CHUNK_HEAD.unpack_from(data, offset)
        start = offset + _CHUNK_HEAD.size
        end = start + length
        if kind not in PLAIN_CHUNKS or end + _CRC.size > len(data):
            return None
        if zlib.crc32(view[offset + 4 : end]) != _CRC.unpack_from(data, end)[0]:
            return None
        if kind == b"IEND":
            return _PlainPng(height, width, _CHANNELS[colour], idat)
        if kind == b"IDAT":
            idat.append(view[start:end])
        offset = end + _CRC.size
    return None


def _decode_simple_filters(png: _PlainPng) -> np.ndarray | None:
    """(H, W, 3) RGB, or None where a row is filtered Average or Paeth (sequential along the row: no numpy
    form) or the stream is broken or of the wrong length. The inflate stops one byte past the expected size, so
    a stream that would inflate to more is refused without inflating it; it starts with `_PROBE_ROWS` rows."""
    row_bytes = 1 + png.channels * png.width
    expected = png.height * row_bytes
    inflater = deflate.decompressobj()
    try:
        head = inflater.decompress(b"".join(png.idat), min(_PROBE_ROWS, png.height) * row_bytes)
        if max(head[::row_bytes], default=0) > _FILTER_UP:  # adaptive filtering: Paeth from row 1 on
            return None
        raw = head + inflater.decompress(inflater.unconsumed_tail, expected + 1 - len(head))
    except deflate.error:
        return None
    if len(raw) != expected:
        return None
    rows = np.frombuffer(raw, np.uint8).reshape(png.height, row_bytes)
    filters = rows[:, 0]
    if int(filters.max()) > _FILTER_UP:
        return None
    pixels = rows[:, 1:].reshape(png.height, png.width, png.channels)  # (H, W, C)
    return _unfilter(pixels, filters)[..., :3]


def _unfilter(pixels: np.ndarray, filters: np.ndarray) -> np.ndarray:
    """(H, W, C) uint8 filtered samples and their (H,) filters (None, Sub or Up) -> the samples. uint8 sums
    wrap modulo 256, as the PNG filter arithmetic does: Sub is a running sum along the row, Up adds the row
    above once it is final (so the Up rows go last, top to bottom)."""
    height, width, channels = pixels.shape
    samples = pixels.reshape(height, width * channels)  # (H, W*C)
    sub = filters == _FILTER_SUB
    if sub.all():
        return _running_sum(samples, channels).reshape(pixels.shape)
    out = samples.copy()
    out[sub] = _running_sum(samples[sub], channels)
    for row in np.flatnonzero(filters == _FILTER_UP):
        if row:  # the first row's "row above" is zeros
            out[row] += out[row - 1]
    return out.reshape(pixels.shape)


def _running_sum(rows: np.ndarray, step: int) -> np.ndarray:
    """(N, L) uint8 -> (N, L) uint8 with out[:, i] = rows[:, i] + out[:, i - step] (mod 256; rows[:, i] where
    i < step): the Sub filter undone, `step` = bytes per pixel. `_SCAN_ROWS` rows at a time through `_scan`, so
    that its two scratch blocks stay in cache and are allocated once."""
    out = np.empty(rows.shape, np.uint8)
    scratch = np.empty((2, min(_SCAN_ROWS, len(rows)), rows.shape[1]), np.uint8)
    for start in range(0, len(rows), _SCAN_ROWS):
        block = rows[start : start + _SCAN_ROWS]
        out[start : start + len(block)] = _scan(block, scratch[:, : len(block)], step)
    return out


def _scan(block: np.ndarray, scratch: np.ndarray, step: int) -> np.ndarray:
    """(n, L) uint8 block -> its running sum along the rows with stride `step`, a view into `scratch` (2, n, L).
    A Hillis-Steele scan, ceil(log2(L / step)) whole-block adds, because numpy runs those in SIMD where
    `np.cumsum` along a row adds one sample at a time; exact, since sums modulo 256 are associative."""
    now, spare = scratch[0], scratch[1]
    now[...] = block
    shift = step
    while shift < block.shape[1]:
        spare[:, :shift] = now[:, :shift]
        np.add(now[:, shift:], now[:, :-shift], out=spare[:, shift:])
        now, spare = spare, now
        shift *= 2
    return now
