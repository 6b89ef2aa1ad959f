"""Real JPEGs with EXIF lens tags, written with Pillow into real KITTI frames, and the focal they should give."""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np
from PIL import ExifTags, Image, ImageOps

from service.maps.exif import (
    TAG_FOCAL_LENGTH,
    TAG_FOCAL_LENGTH_35MM,
    TAG_FOCAL_PLANE_RESOLUTION_UNIT,
    TAG_FOCAL_PLANE_X_RESOLUTION,
)
from tests.conftest import KITTI_LEFT

ORIENTATION = 0x0112


def kitti_rgb(box: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """The KITTI frame (1242 x 375) as RGB, or its crop `box` = (left, top, right, bottom)."""
    image = Image.open(KITTI_LEFT).convert("RGB")
    return np.asarray(image if box is None else image.crop(box))


def jpeg_with_exif(rgb: np.ndarray, lens: dict[int, object], orientation: int | None = None) -> bytes:
    """`rgb` as a quality-95 JPEG whose Exif IFD holds `lens` (tag -> value) and, if given, the orientation."""
    exif = Image.Exif()
    if orientation is not None:
        exif[ORIENTATION] = orientation
    ifd = exif.get_ifd(ExifTags.IFD.Exif)
    ifd.update(lens)
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="JPEG", quality=95, exif=exif.tobytes())
    return buffer.getvalue()


def write_jpeg(path: Path, rgb: np.ndarray, lens: dict[int, object], orientation: int | None = None) -> Path:
    path.write_bytes(jpeg_with_exif(rgb, lens, orientation))
    return path


def shown_rgb(data: bytes) -> np.ndarray:
    """The RGB pixels of an encoded image as shown (what the service decodes): EXIF orientation applied."""
    return np.asarray(ImageOps.exif_transpose(Image.open(io.BytesIO(data))).convert("RGB"))


def f35_px(f35_mm: float, width: int, height: int) -> float:
    """The focal in px that FocalLengthIn35mmFilm gives a W x H image (the diagonal form)."""
    return f35_mm * math.hypot(width, height) / math.hypot(36, 24)


#: A full-frame-equivalent 28 mm lens.
F35 = {TAG_FOCAL_LENGTH_35MM: 28}
#: A 4.5 mm lens on a sensor of 2000 px per cm (5 um pixels): 4.5 * 2000 / 10 = 900 px.
PLANE_CM = {TAG_FOCAL_LENGTH: 4.5, TAG_FOCAL_PLANE_X_RESOLUTION: 2000.0, TAG_FOCAL_PLANE_RESOLUTION_UNIT: 3}
#: The same lens and sensor in inches (5080 px per inch), the unit EXIF assumes when the tag is absent.
PLANE_INCH = {TAG_FOCAL_LENGTH: 4.5, TAG_FOCAL_PLANE_X_RESOLUTION: 5080.0}
PLANE_PX = 900.0
