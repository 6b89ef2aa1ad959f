"""The fast paths for plain 8-bit RGB(A) PNGs (numpy for None/Sub/Up rows, libspng for the rest): taken for them
with Pillow's pixels bit for bit, refused for every PNG Pillow would read differently (other layouts, EXIF or
text chunks, a wrong CRC, a stream of the wrong length), and decode_image's answers and errors unchanged."""

from __future__ import annotations

import io
import struct
import zlib

import numpy as np
import pytest
from PIL import Image, PngImagePlugin

from service.errors import CorruptImageError
from service.maps import png_rgb
from service.maps.codec import decode_image
from service.maps.png_rgb import decode_plain_png
from tests.conftest import KITTI_LEFT
from tests.service.conftest import PNG_SIGNATURE, Variant, png_chunk

MAX_PIXELS = 40_000_000


def _pillow_rgb(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def _first_idat_payload(data: bytes) -> int:
    offset = 8
    while True:
        length, kind = struct.unpack_from(">I4s", data, offset)
        if kind == b"IDAT":
            return offset + 8
        offset += 12 + length


@pytest.mark.parametrize("name", ["kitti.png", "kitti_rgba.png", "kitti_object_000001.png"])
def test_plain_truecolour_pngs_decode_to_pillows_pixels(variants: dict[str, Variant], name: str) -> None:
    data = variants[name].path.read_bytes()
    rgb = decode_plain_png(data)
    assert rgb is not None and rgb.dtype == np.uint8 and rgb.flags.c_contiguous
    np.testing.assert_array_equal(rgb, _pillow_rgb(data))
    np.testing.assert_array_equal(decode_image(data, max_pixels=MAX_PIXELS), rgb)


@pytest.mark.parametrize(
    "name", ["kitti_rgb16.png", "kitti_grey16.png", "kitti_grey.png", "kitti_palette.png", "kitti_exif6.png"]
)
def test_other_pngs_are_left_to_pillow(variants: dict[str, Variant], name: str) -> None:
    assert decode_plain_png(variants[name].path.read_bytes()) is None


def test_an_orientation_in_a_text_chunk_is_applied() -> None:
    """Pillow reads EXIF from a "Raw profile type exif" text chunk too: a PNG with any text goes to Pillow."""
    exif = Image.Exif()
    exif[0x0112] = 6  # shown rotated 90 degrees clockwise
    raw = exif.tobytes()
    info = PngImagePlugin.PngInfo()
    info.add_text("Raw profile type exif", f"\nexif\n{len(raw):8d}\n{raw.hex()}\n")
    buffer = io.BytesIO()
    stored = _pillow_rgb(KITTI_LEFT.read_bytes())
    Image.fromarray(stored).save(buffer, format="PNG", pnginfo=info)
    data = buffer.getvalue()
    assert decode_plain_png(data) is None
    np.testing.assert_array_equal(decode_image(data, max_pixels=MAX_PIXELS), np.rot90(stored, k=-1))


@pytest.mark.parametrize("position", [5000, 7750])
def test_a_flipped_pixel_byte_is_corrupt_not_wrong_pixels(position: int) -> None:
    """libspng checks neither the chunks' CRCs nor the stream's Adler-32: at these offsets into the first IDAT
    it decodes the file without an error, to other pixels. The CRC walk is what catches them."""
    data = bytearray(KITTI_LEFT.read_bytes())
    data[_first_idat_payload(bytes(data)) + position] ^= 0x55
    assert decode_plain_png(bytes(data)) is None
    with pytest.raises(CorruptImageError):
        decode_image(bytes(data), max_pixels=MAX_PIXELS)


def test_a_chunk_past_the_end_of_the_file_is_refused() -> None:
    data = KITTI_LEFT.read_bytes()
    assert decode_plain_png(data[: len(data) - 6]) is None  # IEND's CRC cut


def _png(pixels: np.ndarray, filters: list[int], extra: bytes = b"") -> bytes:
    """(H, W, C) uint8 -> an 8-bit RGB (C=3) or RGBA (C=4) PNG with the given row filters (0 None, 1 Sub, 2
    Up, 4 Paeth; uint8 differences, modulo 256), its pixel data deflated by zlib; `extra` bytes after the last
    row, inside the stream."""
    height, width, channels = pixels.shape
    samples = pixels.reshape(height, width * channels)
    above = np.vstack([np.zeros_like(samples[:1]), samples[:-1]])
    left = np.hstack([np.zeros_like(samples[:, :channels]), samples[:, :-channels]])
    upper_left = np.hstack([np.zeros_like(above[:, :channels]), above[:, :-channels]])
    filtered = {
        0: samples,
        1: samples - left,
        2: samples - above,
        4: samples - _paeth(left, above, upper_left),
    }
    raw = b"".join(bytes([kind]) + filtered[kind][row].tobytes() for row, kind in enumerate(filters))
    header = struct.pack(">IIBBBBB", width, height, 8, {3: 2, 4: 6}[channels], 0, 0, 0)
    return (
        PNG_SIGNATURE
        + png_chunk(b"IHDR", header)
        + png_chunk(b"IDAT", zlib.compress(raw + extra))
        + png_chunk(b"IEND", b"")
    )


def _paeth(left: np.ndarray, above: np.ndarray, upper_left: np.ndarray) -> np.ndarray:
    """The PNG spec's Paeth predictor of every sample from its original neighbours."""
    a, b, c = (x.astype(np.int16) for x in (left, above, upper_left))
    p = a + b - c
    pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
    return np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c)).astype(np.uint8)


@pytest.mark.parametrize("channels", [3, 4])
def test_rows_filtered_none_sub_and_up_are_undone_in_numpy(
    channels: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(png_rgb, "spng", None)  # so that only the numpy path can answer
    pixels = np.random.default_rng(channels).integers(0, 256, (9, 23, channels), dtype=np.uint8)
    data = _png(pixels, [2, 1, 2, 2, 0, 1, 1, 2, 0])  # Up first (above it: zeros), Up after Up, after Sub
    np.testing.assert_array_equal(_pillow_rgb(data), pixels[..., :3])  # the writer above is right
    np.testing.assert_array_equal(decode_plain_png(data), pixels[..., :3])


@pytest.mark.parametrize("channels", [3, 4])
@pytest.mark.parametrize("width", [1, 2, 3, 5, 8, 64, 1242])
def test_rows_all_filtered_sub_are_undone_at_every_width(
    channels: int, width: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The running sum's doubling steps end on, before and past the row's end (the KITTI frame: 1242)."""
    monkeypatch.setattr(png_rgb, "spng", None)
    pixels = np.random.default_rng(width).integers(0, 256, (3, width, channels), dtype=np.uint8)
    np.testing.assert_array_equal(decode_plain_png(_png(pixels, [1, 1, 1])), pixels[..., :3])


@pytest.mark.parametrize("filters", [[1] * 131, [1, 2] * 65 + [1]])
def test_sub_rows_across_blocks_of_the_running_sum(
    filters: list[int], monkeypatch: pytest.MonkeyPatch
) -> None:
    """131 rows: two full blocks of `_SCAN_ROWS` and a short one (all Sub), or Sub rows between Up rows."""
    monkeypatch.setattr(png_rgb, "spng", None)
    assert png_rgb._SCAN_ROWS == 64  # the row counts above straddle its blocks
    pixels = np.random.default_rng(len(set(filters))).integers(0, 256, (131, 37, 3), dtype=np.uint8)
    np.testing.assert_array_equal(decode_plain_png(_png(pixels, filters)), pixels)


@pytest.mark.parametrize("paeth_row", [1, 12])
def test_a_paeth_row_goes_to_libspng(paeth_row: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Row 1 is found by the first rows' probe, row 12 only once the whole stream is inflated."""
    pixels = np.random.default_rng(paeth_row).integers(0, 256, (16, 23, 3), dtype=np.uint8)
    filters = [1] * 16
    filters[paeth_row] = 4
    data = _png(pixels, filters)
    np.testing.assert_array_equal(_pillow_rgb(data), pixels)
    np.testing.assert_array_equal(decode_plain_png(data), pixels)  # by libspng
    monkeypatch.setattr(png_rgb, "spng", None)
    assert decode_plain_png(data) is None


def test_a_stream_longer_than_its_rows_is_not_decoded_in_numpy(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(png_rgb, "spng", None)
    pixels = np.random.default_rng(0).integers(0, 256, (9, 23, 3), dtype=np.uint8)
    assert decode_plain_png(_png(pixels, [1] * 9)) is not None
    assert decode_plain_png(_png(pixels, [1] * 9, extra=bytes(100))) is None


def test_without_pyspng_paeth_rows_go_to_pillow(
    variants: dict[str, Variant], monkeypatch: pytest.MonkeyPatch
) -> None:
    """Pillow's writer filters some rows Paeth: no numpy form, so without libspng Pillow decodes them; KITTI's
    Sub-filtered frame is still decoded in numpy."""
    monkeypatch.setattr(png_rgb, "spng", None)
    paeth = variants["kitti_rgba.png"].path.read_bytes()
    assert decode_plain_png(paeth) is None
    np.testing.assert_array_equal(
        decode_image(paeth, max_pixels=MAX_PIXELS), variants["kitti_rgba.png"].expected_rgb
    )
    kitti = variants["kitti.png"].path.read_bytes()
    np.testing.assert_array_equal(decode_plain_png(kitti), variants["kitti.png"].expected_rgb)
