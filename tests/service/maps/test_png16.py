"""service/maps/png16.py: the 16-bit PNG writer decodes, with Pillow's independent decoder, to exactly the values it
was given, and to the same values as Pillow's own encoder at any zlib level (the format is lossless: the filter
and the deflate level change the bytes, never the pixels). The serve extra installs ISA-L (`isal`), which
service/maps/png16.py then compresses with: checked here, so a lost dependency does not pass unnoticed."""

from __future__ import annotations

import io
import zlib

import numpy as np
import pytest
from PIL import Image

from service.maps.codec import encode_png16
from service.maps.png16 import PNG_SIGNATURE, png16_bytes
from tests.conftest import KITTI_LEFT


def _decode(data: bytes) -> np.ndarray:
    with Image.open(io.BytesIO(data)) as image:
        assert (image.format, image.mode) == ("PNG", "I;16")
        return np.asarray(image)


def _pillow_png(values: np.ndarray, level: int) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(values).save(buffer, format="PNG", compress_level=level)
    return buffer.getvalue()


def _kitti_map() -> np.ndarray:
    """A real 1242x375 image's structure as 16-bit values: the green channel x 200 plus a row ramp."""
    rgb = np.asarray(Image.open(KITTI_LEFT).convert("RGB"))
    ramp = np.arange(rgb.shape[0], dtype=np.uint32)[:, None] * 7
    return np.clip(rgb[..., 1].astype(np.uint32) * 200 + ramp, 0, 65535).astype(np.uint16)


@pytest.mark.parametrize(
    "values",
    [
        _kitti_map(),
        np.random.default_rng(0).integers(0, 65536, size=(37, 53), dtype=np.uint16),  # every byte wraps
        np.array([[0, 65535, 0, 65535], [65535, 0, 1, 256]], dtype=np.uint16),
        np.array([[12345]], dtype=np.uint16),
        np.arange(20, dtype=np.uint16).reshape(20, 1) * 3000,
    ],
    ids=["kitti", "random", "extremes", "one-pixel", "one-column"],
)
def test_decodes_to_the_same_values_as_given_and_as_pillows_encoder(values: np.ndarray) -> None:
    ours = png16_bytes(values)
    assert ours.startswith(PNG_SIGNATURE)
    np.testing.assert_array_equal(_decode(ours), values)
    for level in (1, 6):
        np.testing.assert_array_equal(_decode(_pillow_png(values, level)), _decode(ours))
    np.testing.assert_array_equal(_decode(png16_bytes(values, level=3)), values)  # ISA-L's highest level
    np.testing.assert_array_equal(
        _decode(png16_bytes(values, compress=zlib.compress)), values
    )  # the fallback


def test_encode_png16_keeps_its_values_and_is_no_larger_than_before() -> None:
    disp = _kitti_map().astype(np.float32) / 256 + 0.001  # 1/256 px steps, like a disparity map
    disp[0, :10] = np.nan  # invalid -> 0
    disp[1, :10] = -1.0
    body = encode_png16(disp)
    expected = np.rint(np.clip(np.where(np.isfinite(disp) & (disp > 0), disp, 0) * 256, 0, 65535))
    np.testing.assert_array_equal(_decode(body), expected.astype(np.uint16))
    assert len(body) <= len(_pillow_png(expected.astype(np.uint16), 1))


def test_the_serve_extra_compresses_with_isal() -> None:
    from isal import isal_zlib

    from service.maps import png16

    assert png16.deflate is isal_zlib


@pytest.mark.parametrize(
    "bad", [np.zeros((4, 4), np.uint8), np.zeros((4, 4, 1), np.uint16), np.zeros((0, 4), np.uint16)]
)
def test_rejects_what_is_not_a_non_empty_2d_uint16_array(bad: np.ndarray) -> None:
    with pytest.raises(ValueError, match="uint16"):
        png16_bytes(bad)
