"""The focal length from EXIF (`service.maps.exif` through `service.maps.pipeline.decode`), on real KITTI frames
written as JPEGs with lens tags: both formulas, orientation 6, and broken tags that fall back with a warning."""

from __future__ import annotations

import io
import logging

import numpy as np
import pytest
from PIL import Image
from PIL.TiffImagePlugin import IFDRational

from service.maps.exif import (
    TAG_FOCAL_LENGTH,
    TAG_FOCAL_LENGTH_35MM,
    TAG_FOCAL_PLANE_RESOLUTION_UNIT,
    TAG_FOCAL_PLANE_X_RESOLUTION,
    FocalTags,
    focal_px_from_tags,
)
from service.maps.pipeline import decode
from tests.service.exif import (
    F35,
    PLANE_CM,
    PLANE_INCH,
    PLANE_PX,
    f35_px,
    jpeg_with_exif,
    kitti_rgb,
    shown_rgb,
)

MAX_PIXELS = 10_000_000


def test_35mm_focal_of_a_landscape_frame_uses_the_diagonal() -> None:
    decoded = decode(jpeg_with_exif(kitti_rgb(), F35), max_pixels=MAX_PIXELS)
    assert decoded.image.shape == (375, 1242, 3)
    assert decoded.exif_focal_px == pytest.approx(28 * np.hypot(1242, 375) / np.hypot(36, 24), rel=1e-12)


def test_orientation_6_portrait_swaps_the_sides_and_keeps_the_focal() -> None:
    data = jpeg_with_exif(kitti_rgb(), F35, orientation=6)
    decoded = decode(data, max_pixels=MAX_PIXELS)
    assert decoded.image.shape == (1242, 375, 3)  # shown as portrait
    np.testing.assert_array_equal(decoded.image, shown_rgb(data))
    assert decoded.exif_focal_px == pytest.approx(f35_px(28, 375, 1242), rel=1e-12)


@pytest.mark.parametrize("lens", [PLANE_CM, PLANE_INCH], ids=["cm", "inch-by-default"])
@pytest.mark.parametrize("orientation", [None, 6])
def test_focal_length_with_the_focal_plane_resolution(
    lens: dict[int, object], orientation: int | None
) -> None:
    decoded = decode(jpeg_with_exif(kitti_rgb(), lens, orientation), max_pixels=MAX_PIXELS)
    assert decoded.exif_focal_px == pytest.approx(PLANE_PX, rel=1e-9)


def test_the_35mm_tag_wins_over_the_focal_plane() -> None:
    decoded = decode(jpeg_with_exif(kitti_rgb(), {**PLANE_CM, **F35}), max_pixels=MAX_PIXELS)
    assert decoded.exif_focal_px == pytest.approx(f35_px(28, 1242, 375))


def test_a_broken_35mm_tag_falls_back_to_the_focal_plane() -> None:
    lens = {**PLANE_CM, TAG_FOCAL_LENGTH_35MM: 0}
    assert decode(jpeg_with_exif(kitti_rgb(), lens), max_pixels=MAX_PIXELS).exif_focal_px == pytest.approx(
        900
    )


_PLANE = {TAG_FOCAL_PLANE_X_RESOLUTION: 2000.0, TAG_FOCAL_PLANE_RESOLUTION_UNIT: 3}
BROKEN = {
    "35mm zero": {TAG_FOCAL_LENGTH_35MM: 0},
    "35mm negative": {TAG_FOCAL_LENGTH_35MM: -5},
    "35mm 1e9": {TAG_FOCAL_LENGTH_35MM: 10**9},
    "35mm text": {TAG_FOCAL_LENGTH_35MM: "abc"},
    "focal NaN": {TAG_FOCAL_LENGTH: float("nan"), **_PLANE},
    "focal 1/0": {TAG_FOCAL_LENGTH: IFDRational(1, 0), **_PLANE},
    "focal 1e9": {TAG_FOCAL_LENGTH: 1e9, **_PLANE},
    "focal negative": {TAG_FOCAL_LENGTH: -4.5, **_PLANE},
    "focal pair": {TAG_FOCAL_LENGTH: (4.5, 3.0), **_PLANE},
    "resolution bytes": {TAG_FOCAL_LENGTH: 4.5, TAG_FOCAL_PLANE_X_RESOLUTION: b"xx"},
    "resolution zero": {TAG_FOCAL_LENGTH: 4.5, TAG_FOCAL_PLANE_X_RESOLUTION: 0.0},
    "unit 9": {
        TAG_FOCAL_LENGTH: 4.5,
        TAG_FOCAL_PLANE_X_RESOLUTION: 2000.0,
        TAG_FOCAL_PLANE_RESOLUTION_UNIT: 9,
    },
}


@pytest.mark.parametrize("lens", BROKEN.values(), ids=BROKEN.keys())
def test_broken_or_absurd_tags_give_no_focal_and_one_warning(
    lens: dict[int, object], caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.WARNING, logger="service.maps.exif"):
        decoded = decode(jpeg_with_exif(kitti_rgb(), lens), max_pixels=MAX_PIXELS)
    assert decoded.exif_focal_px is None
    np.testing.assert_array_equal(decoded.image.shape, (375, 1242, 3))  # the pixels are served all the same
    assert len(caplog.records) == 1 and "ignoring" in caplog.records[0].getMessage()


def test_a_garbage_exif_block_is_ignored() -> None:
    buffer = io.BytesIO()
    Image.fromarray(kitti_rgb()).save(buffer, format="JPEG", exif=b"Exif\x00\x00MM\x00*\xff\xff\xff\xff junk")
    decoded = decode(buffer.getvalue(), max_pixels=MAX_PIXELS)
    assert decoded.exif_focal_px is None and decoded.image.shape == (375, 1242, 3)


def test_no_lens_tags_no_focal_and_no_warning(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="service.maps.exif"):
        assert (
            decode(jpeg_with_exif(kitti_rgb(), {}, orientation=6), max_pixels=MAX_PIXELS).exif_focal_px
            is None
        )
        assert focal_px_from_tags(FocalTags(), 1242, 375) is None
    assert caplog.records == []


def test_the_accepted_range_is_0_2_to_20_times_the_longer_side() -> None:
    def focal(px_per_cm: float) -> float | None:  # 10 mm lens: f_px = px_per_cm
        return focal_px_from_tags(FocalTags(None, 10.0, px_per_cm, 3), 1000, 500)

    assert focal(200.0) == pytest.approx(200.0) and focal(20_000.0) == pytest.approx(20_000.0)
    assert focal(199.0) is None and focal(20_001.0) is None


def test_a_png_with_an_exif_chunk_gives_its_focal_too() -> None:
    exif = Image.Exif()
    exif[0x0112] = 6
    exif.get_ifd(0x8769).update(F35)
    buffer = io.BytesIO()
    Image.fromarray(kitti_rgb()).save(buffer, format="PNG", exif=exif.tobytes())
    decoded = decode(buffer.getvalue(), max_pixels=MAX_PIXELS)
    assert decoded.image.shape == (1242, 375, 3)
    assert decoded.exif_focal_px == pytest.approx(f35_px(28, 375, 1242))
