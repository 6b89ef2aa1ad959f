"""Frames shipped as package data, and the one image reader of the export and the benchmarks.

Torch-free, so that the benchmarks and any installed tool read the shipped frames without the exporter. Why the
service's decoder (`service.maps.codec.decode_image`): what is verified, calibrated and timed is then exactly
what the service would see for the same file (EXIF orientation applied, alpha dropped, grey expanded).
"""

from __future__ import annotations

import importlib.resources
from pathlib import Path

import numpy as np

from export.errors import ExportError
from service.errors import ImageError
from service.maps.codec import decode_image

#: The KITTI frame shipped in `export/verify_data` (package data, source and licence in its README).
VERIFY_FRAME = "000046_10.png"
#: The package folder of the int8 calibration frames (README with source and licence beside them).
CALIBRATION_DATA = "calibration_data"
#: No pixel limit beyond Pillow's own decompression-bomb guard: these are local files, not uploads.
_MAX_PIXELS = 1 << 31


def packaged_calibration_images() -> list[Path]:
    """The int8 calibration frames shipped in `export/calibration_data` (KITTI object 000000-000002)."""
    folder = importlib.resources.files("export").joinpath(CALIBRATION_DATA)
    return sorted(Path(str(entry)) for entry in folder.iterdir() if entry.name.endswith(".png"))


def packaged_verify_frame() -> Path:
    """The shipped KITTI frame (`VERIFY_FRAME`, 1242x375) as a file inside the installed package."""
    return Path(str(importlib.resources.files("export").joinpath("verify_data").joinpath(VERIFY_FRAME)))


def decode_rgb(data: bytes) -> np.ndarray:
    """(H, W, 3) uint8 RGB, writable, of encoded image bytes, decoded as the service decodes an upload;
    ExportError (one line) if they are not a readable image."""
    try:
        # a writable copy: torch.from_numpy warns on the read-only array Pillow hands out
        return np.array(decode_image(data, max_pixels=_MAX_PIXELS, min_side_px=1))
    except ImageError as exc:
        raise ExportError(f"cannot decode image: {exc}") from exc


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file, decoded as the service decodes an upload; ExportError (one line)
    when the file is missing or not a readable image."""
    try:
        data = Path(path).read_bytes()
    except OSError as exc:
        raise ExportError(f"cannot read image {path}: {exc}") from exc
    try:
        return decode_rgb(data)
    except ExportError as exc:
        raise ExportError(f"cannot read image {path}: {exc.__cause__}") from exc.__cause__
