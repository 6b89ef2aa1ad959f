"""Disparity PNG / PFM / image I/O (model/disp_io.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from model.disp_io import (
    MAX_STORABLE_DISP_PX,
    encode_disparity,
    read_disparity_png,
    read_pfm,
    read_rgb,
    read_stereo_image,
    write_disparity_png,
)
from tests.conftest import DATA


def test_encode_rounds_clips_and_marks_invalid() -> None:
    disp = np.array([[0.0, 1.5, 1.0 / 256 * 2.6, -3.0], [np.nan, np.inf, 1e-4, 300.0]], np.float32)
    np.testing.assert_array_equal(encode_disparity(disp), [[0, 384, 3, 0], [0, 0, 1, 65535]])


def test_png_round_trip_is_16_bit_and_within_half_a_step(tmp_path: Path) -> None:
    disp = np.random.default_rng(0).uniform(0, 200, (17, 33)).astype(np.float32)
    disp[3, :] = 0.0
    path = tmp_path / "a" / "b" / "d.png"
    write_disparity_png(path, disp)
    with Image.open(path) as img:
        assert img.format == "PNG" and img.mode == "I;16" and img.size == (33, 17)
    back = read_disparity_png(path)
    assert back.dtype == np.float32 and back.shape == disp.shape
    assert np.abs(back - disp).max() <= 0.5 / 256 + 1e-6
    assert (back[3] == 0).all() and (back[disp > 0] > 0).all()
    assert sorted(p.name for p in path.parent.iterdir()) == ["d.png"]  # no temporary file left
    assert abs(MAX_STORABLE_DISP_PX - 255.996) < 1e-3


def test_reads_kitti_ground_truth() -> None:
    gt = read_disparity_png(DATA / "kitti2015_stereo_sample/training/disp_occ_0/000046_10.png")
    valid = gt > 0
    assert gt.shape == (375, 1242) and valid.sum() == 55068
    assert gt[valid].min() == pytest.approx(4.871, abs=1e-3) and gt[valid].max() == pytest.approx(
        65.738, abs=1e-3
    )


def test_failed_write_keeps_the_old_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "d.png"
    write_disparity_png(path, np.full((4, 5), 2.0, np.float32))

    def boom(*args: object, **kwargs: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(Image.Image, "save", boom)
    with pytest.raises(OSError, match="disk full"):
        write_disparity_png(path, np.full((4, 5), 9.0, np.float32))
    monkeypatch.undo()
    np.testing.assert_array_equal(read_disparity_png(path), np.full((4, 5), 2.0, np.float32))
    assert [p.name for p in tmp_path.iterdir()] == ["d.png"]


def test_read_rejects_8_bit_png(tmp_path: Path) -> None:
    Image.fromarray(np.zeros((3, 3), np.uint8)).save(tmp_path / "x.png")
    with pytest.raises(ValueError, match="16-bit"):
        read_disparity_png(tmp_path / "x.png")


def test_read_pfm_matches_the_documented_sample() -> None:
    disp = read_pfm(DATA / "sceneflow_flyingthings3d_sample/disparity/left/A-0032-0006.pfm")
    assert disp.shape == (540, 960) and disp.dtype == np.float32
    assert disp.min() == pytest.approx(1.21, abs=0.01) and disp.max() == pytest.approx(130.36, abs=0.01)


def test_read_pfm_flips_rows_and_honours_byte_order(tmp_path: Path) -> None:
    rows = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], np.float32)  # top row first
    for scale, dtype in ((-1.0, "<f4"), (1.0, ">f4")):
        path = tmp_path / "x.pfm"
        path.write_bytes(b"Pf\n3 2\n%.1f\n" % scale + np.flipud(rows).astype(dtype).tobytes())
        np.testing.assert_array_equal(read_pfm(path), rows)
    path.write_bytes(b"Pf\n3 2\n-1.0\n" + b"\0" * 8)
    with pytest.raises(ValueError, match="expected 6 values"):
        read_pfm(path)


def test_read_stereo_image_modes(tmp_path: Path) -> None:
    rgba = np.random.default_rng(1).integers(0, 256, (4, 6, 4)).astype(np.uint8)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    np.testing.assert_array_equal(read_stereo_image(tmp_path / "a.png"), rgba[..., :3])
    deep = np.arange(24, dtype=np.uint16).reshape(4, 6) * 1000
    Image.fromarray(deep).save(tmp_path / "d.png")
    got = read_stereo_image(tmp_path / "d.png")
    assert got.dtype == np.uint16
    np.testing.assert_array_equal(got, deep)
    assert read_stereo_image(DATA / "middlebury2003_cones_Q/left.png").shape == (375, 450)


def test_read_rgb_drops_alpha_and_expands_grey(tmp_path: Path) -> None:
    rgba = np.zeros((4, 5, 4), np.uint8)
    rgba[..., 0], rgba[..., 3] = 200, 10
    Image.fromarray(rgba).save(tmp_path / "rgba.png")
    Image.fromarray(np.full((4, 5), 77, np.uint8)).save(tmp_path / "grey.png")
    assert read_rgb(tmp_path / "rgba.png").tolist() == np.tile([200, 0, 0], (4, 5, 1)).tolist()
    grey = read_rgb(tmp_path / "grey.png")
    assert grey.shape == (4, 5, 3) and grey.dtype == np.uint8 and (grey == 77).all()
