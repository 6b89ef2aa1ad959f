"""Decode uploaded image bytes to RGB uint8, and encode a float map to a response body.

Shared by the HTTP service and `mrm-predict`. Pure functions of bytes and arrays; no HTTP, no onnxruntime.
"""

from __future__ import annotations

import base64
import io
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum

import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from service.errors import (
    CorruptImageError,
    EmptyImageError,
    ImageError,
    ImageTooLargeError,
    ImageTooSmallError,
    UnsupportedImageError,
)
from service.maps.exif import FocalTags, read_focal_tags
from service.maps.png16 import png16_bytes
from service.maps.png_rgb import decode_plain_png
from service.maps.pointcloud import max_ply_bytes
from service.maps.quantity import Quantity

# Pillow's JPEG opener also covers multi-picture (MPO) JPEGs from phones.
SUPPORTED_FORMATS = ("JPEG", "PNG", "WEBP", "BMP", "TIFF")
MIN_SIDE_PX = 16
PNG_SCALE = 256  # KITTI convention: stored value = quantity * 256, 0 = invalid
_PNG_MAX = np.iinfo(np.uint16).max
_NPY_HEADER_BYTES = 128  # numpy's format 1.0 header of a 2-D float32 array, padded to 64 bytes
_JSON_FIELDS_BYTES = 1024  # everything in the JSON document but the base64 data, with room to spare
_16BIT_GREY_MODES = ("I;16", "I;16L", "I;16B", "I;16N", "I")

# Magma as a degree-6 polynomial per channel (t in [0, 1] -> RGB in [0, 1]), lowest power first: a close fit
# of matplotlib's table. The colormap is a preview for eyes only, so a fit beats shipping the 256-entry table.
_MAGMA_COEFFS = np.array(
    [
        [-0.002136485053939582, -0.000749655052795221, -0.005386127855323933],
        [0.2516605407371642, 0.6775232436837668, 2.494026599312351],
        [8.353717279216625, -3.577719514958484, 0.3144679030132573],
        [-27.66873308576866, 14.26473078096533, -13.64921318813922],
        [52.17613981234068, -27.94360607168351, 12.94416944238394],
        [-50.76852536473588, 29.04658282127291, 4.23415299384598],
        [18.65570506591883, -11.48977351997711, -5.601961508734096],
    ]
)


class OutputFormat(str, Enum):
    """How a map is encoded: 16-bit PNG (x256), float32 .npy, JSON (stats + base64 float32), magma preview, or
    a binary PLY point cloud (`service.maps.pointcloud`: needs the image too, so not an `encode_map` format)."""

    PNG = "png"
    NPY = "npy"
    JSON = "json"
    COLORMAP = "colormap"
    PLY = "ply"


@dataclass(frozen=True)
class EncodedMap:
    """A response body, its media type and the file extension `mrm-predict` gives it."""

    body: bytes
    media_type: str
    extension: str


def decode_image(data: bytes, *, max_pixels: int, min_side_px: int = MIN_SIDE_PX) -> np.ndarray:
    """Decode JPEG/PNG/WebP/BMP/TIFF bytes to an (H, W, 3) uint8 RGB array, EXIF orientation applied.

    The size is checked from the header, before any pixel is decoded (decompression bombs): more than
    `max_pixels` raises ImageTooLargeError, a side under `min_side_px` ImageTooSmallError. Grey, palette,
    RGBA (alpha dropped), CMYK and 16-bit images (high byte kept) become RGB. Not an image ->
    UnsupportedImageError; a broken or truncated file -> CorruptImageError. Error details name the format
    and the problem, never the decoder's own message (it exposes library internals).
    """
    return decode_image_and_tags(data, max_pixels=max_pixels, min_side_px=min_side_px)[0]


def decode_image_and_tags(
    data: bytes, *, max_pixels: int, min_side_px: int = MIN_SIDE_PX
) -> tuple[np.ndarray, FocalTags]:
    """`decode_image`'s RGB array, and the lens tags of the file's EXIF (`service.maps.exif`), read before the
    orientation is applied (applying it drops the orientation tag). The same checks and errors.

    A plain 8-bit RGB(A) PNG is decoded by `service.maps.png_rgb` (ISA-L and numpy, or libspng: the same
    pixels, faster), any other image by Pillow."""
    with _open_checked(data, max_pixels, min_side_px) as image:
        if image.format == "PNG" and (rgb := decode_plain_png(data)) is not None:
            return rgb, FocalTags()  # no chunk that could hold EXIF: no tags, no orientation
        try:
            image.load()
            tags = read_focal_tags(image)  # after load: a PNG may keep its eXIf chunk after the pixels
            # in place: without an orientation tag, a copy would be made of the whole image for nothing
            ImageOps.exif_transpose(image, in_place=True)
        except Exception as exc:  # Pillow's decoders raise many types on truncated or fuzzed data
            raise CorruptImageError(f"corrupt or truncated {image.format} image") from exc
        return _to_rgb(image), tags


def peek_size(data: bytes, *, max_pixels: int, min_side_px: int = MIN_SIDE_PX) -> tuple[int, int]:
    """(width, height) as stored, read from the header only, with decode_image's checks and errors."""
    with _open_checked(data, max_pixels, min_side_px) as image:
        return image.size


def _open_checked(data: bytes, max_pixels: int, min_side_px: int) -> Image.Image:
    """The lazily opened image, once its header says it is a supported format of an acceptable size."""
    if not data:
        raise EmptyImageError("empty body: no image data")
    try:
        image = Image.open(io.BytesIO(data), formats=SUPPORTED_FORMATS)
    except Image.DecompressionBombError as exc:
        raise ImageTooLargeError("image too large: its header claims a decompression bomb's size") from exc
    except UnidentifiedImageError as exc:
        raise UnsupportedImageError(
            "not an image in a supported format (JPEG, PNG, WebP, BMP, TIFF)"
        ) from exc
    except Exception as exc:  # a plugin that recognised its magic bytes and then hit a broken header
        raise CorruptImageError("corrupt image header") from exc
    try:
        check_size(*image.size, max_pixels=max_pixels, min_side_px=min_side_px)
    except ImageError:
        image.close()
        raise
    return image


def check_size(width: int, height: int, *, max_pixels: int, min_side_px: int = MIN_SIDE_PX) -> None:
    """ImageTooLargeError over `max_pixels`, ImageTooSmallError for a side under `min_side_px`."""
    if width * height > max_pixels:
        raise ImageTooLargeError(
            f"image of {width}x{height} = {width * height} pixels exceeds max_pixels={max_pixels}"
        )
    if min(width, height) < min_side_px:
        raise ImageTooSmallError(f"image of {width}x{height}: each side must be at least {min_side_px} px")


def pillow_image_and_tags(
    image: Image.Image, *, max_pixels: int, min_side_px: int = MIN_SIDE_PX
) -> tuple[np.ndarray, FocalTags]:
    """`decode_image_and_tags` for an image Pillow already opened (left as it is: the orientation is applied
    to a copy)."""
    check_size(*image.size, max_pixels=max_pixels, min_side_px=min_side_px)
    tags = read_focal_tags(image)
    try:
        shown = ImageOps.exif_transpose(image)
    except Exception as exc:  # Pillow's decoders raise many types on truncated or fuzzed data
        raise CorruptImageError(f"corrupt or truncated {image.format or 'Pillow'} image") from exc
    return _to_rgb(shown), tags


def _to_rgb(image: Image.Image) -> np.ndarray:
    """Any decoded Pillow image -> (H, W, 3) uint8 RGB."""
    if image.mode in _16BIT_GREY_MODES:
        # Keep the high byte, which is what Pillow itself does when it opens 16-bit colour PNG/TIFF as RGB.
        grey16 = np.clip(np.asarray(image), 0, _PNG_MAX).astype(np.uint16)
        grey8 = (grey16 >> 8).astype(np.uint8)
        return np.ascontiguousarray(np.repeat(grey8[..., None], 3, axis=2))
    if image.mode == "F":
        raise UnsupportedImageError("floating-point images are not supported (no defined 0..255 range)")
    try:
        rgb = image if image.mode == "RGB" else image.convert("RGB")
    except ValueError as exc:
        raise UnsupportedImageError(f"unsupported pixel mode {image.mode!r}") from exc
    return np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8))


def encode_map(
    values: np.ndarray,
    fmt: OutputFormat,
    quantity: Quantity,
    summary: Mapping[str, float | str | None] | None = None,
) -> EncodedMap:
    """Encode an (H, W) float map of `quantity` (non-positive or non-finite = invalid) as `fmt`.

    `summary`: extra top-level fields of the JSON format (ignored by the others), e.g. the focal and its source. ValueError for `PLY`.
    """
    if values.ndim != 2:
        raise ValueError(f"expected an (H, W) map, got shape {values.shape}")
    if fmt is OutputFormat.PLY:
        raise ValueError("format=ply needs the image as well: see service.maps.pointcloud")
    values = np.asarray(values, dtype=np.float32)
    if fmt is OutputFormat.PNG:
        return EncodedMap(encode_png16(values), "image/png", ".png")
    if fmt is OutputFormat.NPY:
        return EncodedMap(encode_npy(values), "application/x-npy", ".npy")
    if fmt is OutputFormat.JSON:
        return EncodedMap(encode_json(values, quantity, summary), "application/json", ".json")
    return EncodedMap(encode_colormap(values), "image/png", ".png")


def encode_png16(values: np.ndarray) -> bytes:
    """16-bit single-channel PNG: round(value * 256) clipped to 0..65535; invalid (<= 0, non-finite) -> 0."""
    valid = np.isfinite(values) & (values > 0)
    with np.errstate(over="ignore"):  # a value past 2^120 overflows to inf here, then clips like any other
        scaled = np.where(valid, values, 0.0) * PNG_SCALE
    png16 = np.rint(np.clip(scaled, 0, _PNG_MAX)).astype(np.uint16)
    return png16_bytes(png16)


def encode_npy(values: np.ndarray) -> bytes:
    """The map as a float32 (H, W) `.npy` file."""
    buffer = io.BytesIO()
    np.save(buffer, values.astype(np.float32), allow_pickle=False)
    return buffer.getvalue()


def map_stats(values: np.ndarray) -> dict[str, float | None]:
    """min/max/mean/median over valid (finite, > 0) pixels, and the fraction of valid pixels."""
    valid = values[np.isfinite(values) & (values > 0)]
    fraction = float(valid.size / values.size) if values.size else 0.0
    if valid.size == 0:
        return {"min": None, "max": None, "mean": None, "median": None, "valid_fraction": fraction}
    return {
        "min": float(valid.min()),
        "max": float(valid.max()),
        "mean": float(valid.mean(dtype=np.float64)),
        "median": float(np.median(valid)),
        "valid_fraction": fraction,
    }


def encode_json(
    values: np.ndarray, quantity: Quantity, summary: Mapping[str, float | str | None] | None = None
) -> bytes:
    """JSON: quantity, unit, shape, stats, the `summary` fields (e.g. `uncertainty_px_mean`), and the data as
    base64 little-endian float32, row-major (H, W).

    The base64 text is spliced in as bytes rather than through `json.dumps`: the same document, without
    three more copies of the largest part of it in memory.
    """
    height, width = values.shape
    document = {
        "quantity": quantity.value,
        "unit": quantity.unit,
        "height": height,
        "width": width,
        "dtype": "float32",
        "byte_order": "little",
        "layout": "row-major (height, width)",
        "stats": map_stats(values),
        **(summary or {}),
    }
    head = json.dumps(document)[:-1].encode("utf-8")
    data = base64.b64encode(np.ascontiguousarray(values, dtype="<f4").data)
    return b"".join((head, b', "data_base64": "', data, b'"}'))


def encoded_size(fmt: OutputFormat, height: int, width: int) -> int | None:
    """Bytes an (H, W) map takes as `fmt`: exact for npy, an upper bound for json and ply (every pixel a point),
    None for the PNG formats (compressed: no fixed size, at most a few bytes per pixel)."""
    if fmt is OutputFormat.PLY:
        return max_ply_bytes(height, width)
    if fmt is OutputFormat.NPY:
        return _NPY_HEADER_BYTES + 4 * height * width
    if fmt is OutputFormat.JSON:
        return _JSON_FIELDS_BYTES + 4 * math.ceil(4 * height * width / 3)
    return None


def magma(t: np.ndarray) -> np.ndarray:
    """t in [0, 1] (clipped) -> (..., 3) uint8 magma colours: black-purple at 0, pale yellow at 1."""
    t = np.clip(np.asarray(t, dtype=np.float64), 0.0, 1.0)[..., None]
    rgb = np.zeros((*t.shape[:-1], 3))
    for coeff in _MAGMA_COEFFS[::-1]:  # Horner's rule, highest power first
        rgb = rgb * t + coeff
    return np.rint(np.clip(rgb, 0.0, 1.0) * 255).astype(np.uint8)


def valid_range(values: np.ndarray) -> tuple[float, float] | None:
    """(min, max) of the map's valid (finite, > 0) values, None if there is none."""
    valid = values[np.isfinite(values) & (values > 0)]
    return (float(valid.min()), float(valid.max())) if valid.size else None


def colorize(values: np.ndarray, value_range: tuple[float, float] | None = None) -> np.ndarray:
    """(H, W) map -> (H, W, 3) uint8 RGB: magma over `value_range` (default: the map's valid (finite, > 0)
    min..max; values outside it take the end colours); invalid black."""
    valid = np.isfinite(values) & (values > 0)
    colours = np.zeros((*values.shape, 3), dtype=np.uint8)
    if valid.any():
        low, high = value_range if value_range is not None else (valid_range(values) or (0.0, 0.0))
        t = (values - low) / (high - low) if high > low else np.ones_like(values)
        colours[valid] = magma(t[valid])
    return colours


def encode_colormap(values: np.ndarray) -> bytes:
    """8-bit RGB PNG preview, for eyes only: `colorize`d."""
    buffer = io.BytesIO()
    Image.fromarray(colorize(values)).save(buffer, format="PNG", compress_level=1)
    return buffer.getvalue()
