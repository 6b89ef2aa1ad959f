"""`mrm-predict` says where the focal of its maps came from, and uses the EXIF focal for depth (real JPEGs with
EXIF, a real onnxruntime session of tests/tiny_onnx.py's graph)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.offline.predict import main
from tests.service.exif import PLANE_CM, PLANE_PX, kitti_rgb, shown_rgb, write_jpeg
from tests.tiny_onnx import tiny_disparity, write_tiny_model


@pytest.fixture()
def photos(tmp_path: Path) -> Path:
    folder = tmp_path / "photos"
    folder.mkdir()
    write_jpeg(folder / "exif.jpg", kitti_rgb(), PLANE_CM)
    write_jpeg(folder / "plain.jpg", kitti_rgb(), {})
    return folder


def _predict(tmp_path: Path, photos: Path, *extra: str) -> Path:
    model = write_tiny_model(tmp_path / "tiny.onnx")
    out = tmp_path / "out"
    argv = [str(photos), "--model", str(model), "--output-dir", str(out), "--provider", "cpu", *extra]
    assert main([*argv, "--quantity", "depth", "--format", "npy"]) == 0
    return out


def test_the_summary_counts_the_focal_sources_and_depth_uses_exif(
    tmp_path: Path, photos: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = _predict(tmp_path, photos)
    summary = capsys.readouterr().err.strip().splitlines()[-1]
    assert "wrote 2 of 2 maps" in summary and "(focal: 1 assumed, 1 exif)" in summary
    shown = shown_rgb((photos / "exif.jpg").read_bytes())
    expected = np.float32(PLANE_PX * 0.54) / tiny_disparity(shown[None])[0]
    np.testing.assert_allclose(np.load(out / "exif_depth.npy"), expected, rtol=1e-6)


def test_a_given_focal_is_the_request_for_every_map(
    tmp_path: Path, photos: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _predict(tmp_path, photos, "--focal-px", "700")
    assert "(focal: 2 request)" in capsys.readouterr().err.strip().splitlines()[-1]
