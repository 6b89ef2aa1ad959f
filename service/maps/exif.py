"""The camera's focal length in pixels, from what an image's EXIF says about the lens.

Two ways, tried in this order (W x H: the image as shown, EXIF orientation applied; pixels are square):

- `FocalLengthIn35mmFilm` (f35, mm): the focal a full-frame camera (36 x 24 mm) with the same field of view
  would have, measured along the diagonal: `f_px = f35 * sqrt(W^2 + H^2) / sqrt(36^2 + 24^2)`.
- `FocalLength` (mm) with `FocalPlaneXResolution` (pixels per unit on the sensor) and `FocalPlaneResolutionUnit`
  (2 = inch, the EXIF default; 3 = cm; 4 = mm; 5 = um): `f_px = FocalLength * resolution / unit_mm`.

Both are invariant under the 90-degree rotations of the orientation tag, so they hold for a portrait photo
too. A value that is missing, of the wrong type, not finite, not positive, or that gives a focal outside
`MIN_FOCAL_RATIO`..`MAX_FOCAL_RATIO` times the longer side is not used (one logged warning): the caller then
falls back to its assumed focal. Why never an error: EXIF is written by thousands of firmwares and editors,
and a broken tag says nothing about whether the pixels are fine.
"""

from __future__ import annotations

import logging
import math
import numbers
from dataclasses import dataclass

from PIL import ExifTags, Image

log = logging.getLogger(__name__)

TAG_FOCAL_LENGTH = 0x920A
TAG_FOCAL_LENGTH_35MM = 0xA405
TAG_FOCAL_PLANE_X_RESOLUTION = 0xA20E
TAG_FOCAL_PLANE_RESOLUTION_UNIT = 0xA210
#: FocalPlaneResolutionUnit -> millimetres per unit (EXIF 2.3: 2 inch, 3 cm; 4 mm and 5 um from EXIF 2.3's
#: TIFF heritage, written by some cameras).
UNIT_MM = {2: 25.4, 3: 10.0, 4: 1.0, 5: 0.001}
DEFAULT_UNIT = 2
FULL_FRAME_DIAGONAL_MM = math.hypot(36.0, 24.0)
#: Accepted focal lengths, as a multiple of the image's longer side: a field of view across it from about
#: 136 degrees (0.2, wider than any rectilinear phone lens) down to about 2.9 degrees (20, a 1000 mm lens on
#: a full-frame camera is 14). Anything outside is a broken tag, not a lens.
MIN_FOCAL_RATIO = 0.2
MAX_FOCAL_RATIO = 20.0


@dataclass(frozen=True)
class FocalTags:
    """The lens tags of an image's EXIF as Pillow read them (None = absent); not yet checked."""

    focal_35mm: object = None
    focal_mm: object = None
    plane_x_resolution: object = None
    plane_unit: object = None


def read_focal_tags(image: Image.Image) -> FocalTags:
    """The lens tags of an opened image (its Exif IFD, or the main IFD where a TIFF keeps them there).

    Never raises: an EXIF block Pillow cannot parse gives empty tags and one logged warning.
    """
    try:
        exif = image.getexif()
        ifd = exif.get_ifd(ExifTags.IFD.Exif)
    except Exception as exc:  # Pillow raises many types on a fuzzed or truncated EXIF block
        log.warning("cannot read the image's EXIF (%s): the focal length is assumed", type(exc).__name__)
        return FocalTags()

    def tag(number: int) -> object:
        return ifd.get(number, exif.get(number))

    return FocalTags(
        focal_35mm=tag(TAG_FOCAL_LENGTH_35MM),
        focal_mm=tag(TAG_FOCAL_LENGTH),
        plane_x_resolution=tag(TAG_FOCAL_PLANE_X_RESOLUTION),
        plane_unit=tag(TAG_FOCAL_PLANE_RESOLUTION_UNIT),
    )


def focal_px_from_tags(tags: FocalTags, width: int, height: int) -> float | None:
    """The focal length in pixels of the (W, H) image as shown (module docstring), or None if no usable tag."""
    if tags.focal_35mm is not None:
        f35 = _positive(tags.focal_35mm, "FocalLengthIn35mmFilm")
        if f35 is not None:
            focal = _in_range(f35 * math.hypot(width, height) / FULL_FRAME_DIAGONAL_MM, width, height)
            if focal is not None:
                return focal
    if tags.focal_mm is None or tags.plane_x_resolution is None:
        return None
    focal_mm = _positive(tags.focal_mm, "FocalLength")
    resolution = _positive(tags.plane_x_resolution, "FocalPlaneXResolution")
    unit_mm = _unit_mm(DEFAULT_UNIT if tags.plane_unit is None else tags.plane_unit)
    if focal_mm is None or resolution is None or unit_mm is None:
        return None
    return _in_range(focal_mm * resolution / unit_mm, width, height)


def _positive(value: object, name: str) -> float | None:
    """`value` as a positive finite float (an int, float or EXIF rational), else None and a warning."""
    number = float(value) if isinstance(value, numbers.Real) and not isinstance(value, bool) else math.nan
    if math.isfinite(number) and number > 0:
        return number
    log.warning("ignoring EXIF %s=%.40r: not a positive finite number", name, value)
    return None


def _unit_mm(value: object) -> float | None:
    unit = value if isinstance(value, int) and not isinstance(value, bool) else None
    if unit in UNIT_MM:
        return UNIT_MM[unit]
    log.warning("ignoring EXIF FocalPlaneResolutionUnit=%.40r: not one of %s", value, sorted(UNIT_MM))
    return None


def _in_range(focal_px: float, width: int, height: int) -> float | None:
    longer = max(width, height)
    if MIN_FOCAL_RATIO * longer <= focal_px <= MAX_FOCAL_RATIO * longer:
        return focal_px
    log.warning(
        "ignoring the EXIF focal length of %.6g px for a %dx%d image: outside %g..%g x its longer side",
        focal_px,
        width,
        height,
        MIN_FOCAL_RATIO,
        MAX_FOCAL_RATIO,
    )
    return None
