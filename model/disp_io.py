"""Disparity PNG and stereo image file I/O (torch-free).

Disparity files follow the KITTI / monoResMatch convention (docs/network.md#proxy-labels): a 16-bit grayscale
PNG whose value is ``round(disp_px · 256)``, with 0 = invalid; the map is stored at the resolution of the
image it belongs to (any rescaling is the data loader's business).
"""

from __future__ import annotations

import os

import numpy as np
from PIL import Image

from model.atomic import atomic_path

#: Fixed-point scale of disparity PNGs: value = disp_px · 256.
DISP_SCALE = 256.0
#: Largest disparity a PNG can hold (px).
MAX_STORABLE_DISP_PX = 65535 / DISP_SCALE


def encode_disparity(disp_px: np.ndarray) -> np.ndarray:
    """``(H, W)`` disparity in px → uint16 ``round(disp_px · 256)``, 0 = invalid.

    Invalid inputs (≤ 0, NaN, ±inf) become 0; values above ``MAX_STORABLE_DISP_PX`` are clipped to 65535;
    a valid disparity below 1/512 px, which would round to 0, is stored as 1 so that it stays valid.
    """
    d = np.asarray(disp_px, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"expected a (H, W) disparity map, got shape {d.shape}")
    valid = np.isfinite(d) & (d > 0)
    fixed = np.clip(np.round(np.where(valid, d, 0.0) * DISP_SCALE), 1, 65535)
    return np.where(valid, fixed, 0).astype(np.uint16)


def decode_disparity(fixed: np.ndarray) -> np.ndarray:
    """uint16 PNG values → float32 disparity in px (0 stays 0 = invalid)."""
    return (np.asarray(fixed).astype(np.float32) / np.float32(DISP_SCALE)).astype(np.float32)


def write_disparity_png(path: str | os.PathLike[str], disp_px: np.ndarray) -> None:
    """Write ``disp_px`` (``(H, W)``, px, 0 = invalid) as a 16-bit PNG, atomically.

    Readers never see a partial file and an interrupted run leaves the old file or none
    (``model.atomic.atomic_path``); parent folders are created. See ``encode_disparity`` for the values.
    """
    fixed = encode_disparity(disp_px)
    with atomic_path(path) as tmp:
        Image.fromarray(fixed).save(tmp, format="PNG")


def read_disparity_png(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a 16-bit disparity PNG → float32 ``(H, W)`` in px, 0 = invalid.

    Raises ``ValueError`` for an image that is not single-channel 16-bit (e.g. an 8-bit PNG).
    """
    with Image.open(path) as img:
        if img.mode not in ("I;16", "I;16B", "I;16L", "I"):
            raise ValueError(f"{path}: expected a 16-bit grayscale PNG, got mode {img.mode}")
        fixed = np.array(img)
    if fixed.ndim != 2 or fixed.min(initial=0) < 0 or fixed.max(initial=0) > 65535:
        raise ValueError(f"{path}: not a 16-bit disparity map (shape {fixed.shape})")
    return decode_disparity(fixed)


def read_rgb(path: str | os.PathLike[str]) -> np.ndarray:
    """An image file as (H, W, 3) uint8 RGB (Pillow; alpha dropped, grey and palette expanded), as TF decodes
    it for the reference. OSError if it cannot be read. Why not the service's decoder: model/ may not import
    service/ (and needs no upload checks)."""
    with Image.open(path) as img:
        return np.asarray(img.convert("RGB"))


def read_stereo_image(path: str | os.PathLike[str]) -> np.ndarray:
    """Read an image for stereo matching: ``(H, W)`` gray or ``(H, W, 3)`` RGB, uint8 or uint16.

    Alpha is dropped and palette / other modes are converted to RGB; 16-bit gray stays uint16.
    """
    with Image.open(path) as img:
        if img.mode in ("L", "RGB", "I;16", "I;16B", "I;16L"):
            arr = np.array(img)
        elif img.mode == "I":
            arr = np.clip(np.array(img), 0, 65535).astype(np.uint16)
        else:
            arr = np.array(img.convert("RGB"))
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("="))
    return arr


def read_pfm(path: str | os.PathLike[str]) -> np.ndarray:
    """Read a PFM image (SceneFlow disparity) → float32 ``(H, W)`` or ``(H, W, 3)``, top row first.

    PFM stores rows bottom-to-top; the sign of the scale line gives the byte order (negative = little
    endian). Raises ``ValueError`` on a malformed header or a short file.
    """
    with open(path, "rb") as f:
        kind = f.readline().strip()
        if kind not in (b"Pf", b"PF"):
            raise ValueError(f"{path}: not a PFM file (header {kind[:8]!r})")
        try:
            width, height = (int(v) for v in f.readline().split())
            scale = float(f.readline().strip())
        except ValueError:
            raise ValueError(f"{path}: malformed PFM header") from None
        channels = 3 if kind == b"PF" else 1
        count = width * height * channels
        data = np.frombuffer(f.read(4 * count), dtype="<f4" if scale < 0 else ">f4")
    if data.size != count:
        raise ValueError(f"{path}: expected {count} values, found {data.size}")
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(np.flipud(data.reshape(shape)), dtype=np.float32)
