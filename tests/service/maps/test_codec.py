"""Decoding every supported image layout to RGB uint8, and encoding maps, against independent references."""

from __future__ import annotations

import base64
import io
import json
import time

import numpy as np
import pytest
from PIL import Image

from service.errors import (
    CorruptImageError,
    EmptyImageError,
    ImageTooLargeError,
    ImageTooSmallError,
    UnsupportedImageError,
)
from service.maps.codec import (
    PNG_SCALE,
    OutputFormat,
    decode_image,
    encode_map,
    magma,
    map_stats,
)
from service.maps.quantity import Quantity, default_focal_px, disparity_to_depth, to_quantity
from tests.service.conftest import ODD_VALID_IMAGES, Variant, png_bomb_header

MAX_PIXELS = 40_000_000


def _encode(rgb: np.ndarray, fmt: str) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format=fmt)
    return buffer.getvalue()


@pytest.mark.parametrize(
    "name",
    ["kitti.png", *ODD_VALID_IMAGES, "kitti_object_000000.png"],
)
def test_decode_gives_the_expected_rgb(variants: dict[str, Variant], name: str) -> None:
    variant = variants[name]
    rgb = decode_image(variant.path.read_bytes(), max_pixels=MAX_PIXELS)
    assert rgb.dtype == np.uint8 and rgb.shape == (*variant.size_hw, 3)
    assert rgb.flags.c_contiguous
    np.testing.assert_array_equal(rgb, variant.expected_rgb)


def test_exif_rotation_swaps_the_sides(variants: dict[str, Variant]) -> None:
    stored = variants["kitti.png"].expected_rgb
    rotated = decode_image(variants["kitti_exif6.png"].path.read_bytes(), max_pixels=MAX_PIXELS)
    assert rotated.shape == (stored.shape[1], stored.shape[0], 3) == (1242, 375, 3)


def test_cmyk_jpeg_is_close_to_the_rgb_source(variants: dict[str, Variant]) -> None:
    rgb = decode_image(variants["kitti_cmyk.jpg"].path.read_bytes(), max_pixels=MAX_PIXELS)
    source = variants["kitti.png"].expected_rgb.astype(np.int16)
    assert np.abs(rgb.astype(np.int16) - source).mean() < 4.0  # JPEG loss only; no channel swap or inversion


def test_empty_bytes() -> None:
    with pytest.raises(EmptyImageError):
        decode_image(b"", max_pixels=MAX_PIXELS)


@pytest.mark.parametrize(
    "data", [b"hello, world\n", b"<!doctype html><html><body>hi</body></html>", b"\x00" * 64]
)
def test_not_an_image(data: bytes) -> None:
    with pytest.raises(UnsupportedImageError, match="not an image"):
        decode_image(data, max_pixels=MAX_PIXELS)


@pytest.mark.parametrize("name", ["kitti.png", "kitti.jpg"])
def test_truncated_files_are_corrupt(variants: dict[str, Variant], name: str) -> None:
    data = variants[name].path.read_bytes()
    with pytest.raises(CorruptImageError, match="truncated"):
        decode_image(data[: len(data) // 3], max_pixels=MAX_PIXELS)


@pytest.mark.parametrize(("width", "height"), [(40000, 40000), (8000, 6000)])
def test_pixel_limit_is_checked_from_the_header_before_decoding(width: int, height: int) -> None:
    data = png_bomb_header(width, height)  # no pixel data at all: decoding would fail, not answer 413
    start = time.perf_counter()
    with pytest.raises(ImageTooLargeError):
        decode_image(data, max_pixels=MAX_PIXELS)
    assert time.perf_counter() - start < 0.5


def test_pixel_limit_is_inclusive() -> None:
    rgb = np.zeros((20, 50, 3), np.uint8)
    assert decode_image(_encode(rgb, "PNG"), max_pixels=1000).shape == (20, 50, 3)
    with pytest.raises(ImageTooLargeError, match="max_pixels=999"):
        decode_image(_encode(rgb, "PNG"), max_pixels=999)


@pytest.mark.parametrize(("height", "width"), [(15, 64), (64, 15)])
def test_sides_under_16_px_are_rejected(height: int, width: int) -> None:
    with pytest.raises(ImageTooSmallError, match="at least 16 px"):
        decode_image(_encode(np.zeros((height, width, 3), np.uint8), "PNG"), max_pixels=MAX_PIXELS)


def test_16_px_is_enough() -> None:
    assert decode_image(_encode(np.zeros((16, 16, 3), np.uint8), "PNG"), max_pixels=MAX_PIXELS).shape == (
        16,
        16,
        3,
    )


def test_float_tiff_is_unsupported() -> None:
    buffer = io.BytesIO()
    Image.fromarray(np.ones((20, 20), np.float32)).save(buffer, format="TIFF")
    with pytest.raises(UnsupportedImageError, match="floating-point"):
        decode_image(buffer.getvalue(), max_pixels=MAX_PIXELS)


def test_gif_is_not_a_supported_format() -> None:
    with pytest.raises(UnsupportedImageError):
        decode_image(_encode(np.zeros((20, 20, 3), np.uint8), "GIF"), max_pixels=MAX_PIXELS)


# ---------------------------------------------------------------- encoding

RNG = np.random.default_rng(7)
VALUES = RNG.uniform(0.5, 90.0, size=(37, 53)).astype(np.float32)
VALUES[0, :5] = [0.0, -3.0, np.nan, np.inf, 300.0]  # invalid, invalid, invalid, invalid, clipped


def test_png16_is_value_times_256_with_zero_invalid_and_clipping() -> None:
    encoded = encode_map(VALUES, OutputFormat.PNG, Quantity.DISPARITY)
    assert encoded.media_type == "image/png"
    decoded = Image.open(io.BytesIO(encoded.body))
    assert decoded.mode == "I;16" and decoded.size == (53, 37)
    raw = np.asarray(decoded).astype(np.int64)
    expected = np.rint(np.clip(np.nan_to_num(VALUES, nan=0, posinf=0) * 256, 0, 65535)).astype(np.int64)
    expected[0, :4] = 0
    np.testing.assert_array_equal(raw, expected)
    assert raw[0, 4] == 65535
    valid = np.ones_like(VALUES, bool)
    valid[0, :5] = False
    assert np.abs(raw[valid] / PNG_SCALE - VALUES[valid]).max() <= 0.5 / PNG_SCALE


def test_npy_round_trips_exactly() -> None:
    encoded = encode_map(VALUES, OutputFormat.NPY, Quantity.DEPTH)
    loaded = np.load(io.BytesIO(encoded.body), allow_pickle=False)
    assert loaded.dtype == np.float32
    np.testing.assert_array_equal(loaded, VALUES)


def test_json_has_exact_data_and_stats_over_valid_pixels() -> None:
    encoded = encode_map(VALUES, OutputFormat.JSON, Quantity.DEPTH)
    document = json.loads(encoded.body)
    assert (document["quantity"], document["unit"]) == ("depth", "m")
    assert (document["height"], document["width"]) == VALUES.shape
    data = np.frombuffer(base64.b64decode(document["data_base64"]), dtype="<f4").reshape(VALUES.shape)
    np.testing.assert_array_equal(data, VALUES)
    valid = VALUES[np.isfinite(VALUES) & (VALUES > 0)]
    stats = document["stats"]
    assert stats["min"] == pytest.approx(valid.min())
    assert stats["max"] == pytest.approx(300.0)
    assert stats["mean"] == pytest.approx(valid.mean(dtype=np.float64), rel=1e-6)
    assert stats["median"] == pytest.approx(np.median(valid))
    assert stats["valid_fraction"] == pytest.approx(valid.size / VALUES.size)


def test_json_stats_of_an_all_invalid_map() -> None:
    assert map_stats(np.zeros((4, 4), np.float32)) == {
        "min": None,
        "max": None,
        "mean": None,
        "median": None,
        "valid_fraction": 0.0,
    }


def test_magma_matches_matplotlib_closely() -> None:
    import matplotlib  # the `dev` extra's oracle for the fitted table

    t = np.linspace(0, 1, 256)
    reference = matplotlib.colormaps["magma"](t)[:, :3] * 255
    assert np.abs(magma(t).astype(float) - reference).max() < 8  # a polynomial fit of the table


def test_colormap_is_rgb_normalised_per_image_with_black_invalid() -> None:
    ramp = np.tile(np.linspace(1.0, 2.0, 64, dtype=np.float32), (20, 1))
    ramp[:, 0] = 0.0  # invalid column
    encoded = encode_map(ramp, OutputFormat.COLORMAP, Quantity.DISPARITY)
    colours = np.asarray(Image.open(io.BytesIO(encoded.body)))
    assert colours.shape == (20, 64, 3) and colours.dtype == np.uint8
    assert (colours[:, 0] == 0).all()
    np.testing.assert_array_equal(colours[0, 1:], magma((ramp[0, 1:] - ramp[0, 1]) / (2.0 - ramp[0, 1])))
    luminance = colours[0, 1:].astype(float) @ [0.2126, 0.7152, 0.0722]
    assert (np.diff(luminance) >= -1).all() and luminance[-1] > 200  # magma brightens monotonically
    scaled = encode_map(ramp * 10, OutputFormat.COLORMAP, Quantity.DISPARITY)
    np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(scaled.body))), colours)


def test_depth_is_focal_times_baseline_over_disparity() -> None:
    disp = np.array([[10.0, 0.0, -1.0, np.nan], [2.5, 100.0, 1e-3, 50.0]], np.float32)
    depth = disparity_to_depth(disp, focal_px=720.0, baseline_m=0.54)
    expected = np.array([[38.88, 0, 0, 0], [155.52, 3.888, 388800.0, 7.776]], np.float32)
    np.testing.assert_allclose(depth, expected, rtol=1e-6)
    assert depth.dtype == np.float32
    np.testing.assert_array_equal(to_quantity(disp, Quantity.DISPARITY, 720.0, 0.54), disp)
    assert default_focal_px(0.58, 1242) == pytest.approx(720.36)
