"""The Python API (`service.DepthModel`) on a real onnxruntime session of tests/tiny_onnx.py's graph, and the
example of docs/camera.md, extracted from the document and run as it is written."""

from __future__ import annotations

import io
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import service
from service import DepthModel
from service.errors import ImageError, ModelLoadError, UnsupportedImageError, UnsupportedParameterError
from service.maps.pipeline import FocalSource
from tests.conftest import REPO, ModuleDir
from tests.service.exif import F35, f35_px, jpeg_with_exif, kitti_rgb, shown_rgb, write_jpeg
from tests.tiny_onnx import tiny_disparity, tiny_uncertainty, write_tiny_model

BASELINE_M = 0.54
CAMERA_DOC = REPO / "docs" / "camera.md"


@pytest.fixture(scope="module")
def model(module_dir: ModuleDir) -> DepthModel:
    path = write_tiny_model(module_dir("api") / "tiny.onnx", (384, 1280))
    return DepthModel.open(path, provider="cpu", threads=1)


def test_a_path_with_exif_gives_exact_depth_points_and_uncertainty(model: DepthModel, tmp_path: Path) -> None:
    path = write_jpeg(tmp_path / "photo.jpg", kitti_rgb(), F35, orientation=6)
    shown = shown_rgb(path.read_bytes())
    result = model.predict(path)
    focal = f35_px(28, 375, 1242)
    assert result.focal_source is FocalSource.EXIF and result.focal_px == pytest.approx(focal)
    disparity = tiny_disparity(shown[None])[0]
    np.testing.assert_array_equal(result.disparity, disparity)
    np.testing.assert_allclose(result.depth, np.float32(focal * BASELINE_M) / disparity, rtol=1e-6)
    assert result.uncertainty is not None
    np.testing.assert_array_equal(result.uncertainty, tiny_uncertainty(shown[None])[0])
    assert result.depth.dtype == np.float32 and result.depth.shape == (1242, 375)
    points = result.points()
    keep = result.depth <= 80
    np.testing.assert_allclose(points["z"], result.depth[keep], rtol=1e-6)
    assert result.aspect_stretch == pytest.approx((1280 / 375) / (384 / 1242))
    assert result.warning is not None and "metric depth is unreliable" in result.warning


def test_a_pil_image_an_array_and_a_requested_focal(model: DepthModel) -> None:
    data = jpeg_with_exif(kitti_rgb(), F35)
    from_pil = model.predict(Image.open(io.BytesIO(data)))
    assert from_pil.focal_source is FocalSource.EXIF
    np.testing.assert_array_equal(from_pil.disparity, tiny_disparity(shown_rgb(data)[None])[0])
    from_array = model.predict(kitti_rgb())
    assert from_array.focal_source is FocalSource.ASSUMED and from_array.focal_px == pytest.approx(
        0.58 * 1242
    )
    requested = model.predict(kitti_rgb(), focal_px=700.0)
    assert requested.focal_source is FocalSource.REQUEST
    np.testing.assert_allclose(requested.depth, from_array.depth * np.float32(700 / (0.58 * 1242)), rtol=1e-5)


def test_a_model_without_flip_has_no_uncertainty(tmp_path: Path) -> None:
    noflip = DepthModel.open(
        write_tiny_model(tmp_path / "noflip.onnx", flip=False), provider="cpu", threads=1
    )
    assert noflip.predict(kitti_rgb()).uncertainty is None


@pytest.mark.parametrize(
    ("image", "focal_px", "error", "words"),
    [
        (np.zeros((20, 20), np.uint8), None, UnsupportedImageError, "uint8 (H, W, 3)"),
        (np.zeros((20, 20, 3), np.float32), None, UnsupportedImageError, "uint8 (H, W, 3)"),
        (np.zeros((8, 20, 3), np.uint8), None, ImageError, "at least 16 px"),
        ("no/such/photo.jpg", None, ImageError, "cannot read"),
        (b"bytes", None, UnsupportedImageError, "not bytes"),
        (np.zeros((20, 20, 3), np.uint8), -1.0, UnsupportedParameterError, "focal_px"),
        (np.zeros((20, 20, 3), np.uint8), float("nan"), UnsupportedParameterError, "focal_px"),
    ],
)
def test_bad_input_raises_the_services_one_line_errors(
    model: DepthModel, image: object, focal_px: float | None, error: type[Exception], words: str
) -> None:
    with pytest.raises(error) as raised:
        model.predict(image, focal_px)  # type: ignore[arg-type]
    assert words in str(raised.value) and "\n" not in str(raised.value)


def test_an_undecodable_file_and_a_missing_model(model: DepthModel, tmp_path: Path) -> None:
    text = tmp_path / "notes.jpg"
    text.write_text("not an image")
    with pytest.raises(UnsupportedImageError):
        model.predict(text)
    with pytest.raises(ModelLoadError, match="not found"):
        DepthModel.open(tmp_path / "missing.onnx")


def test_points_refuse_bad_camera_values(model: DepthModel) -> None:
    with pytest.raises(UnsupportedParameterError, match="max_depth"):
        model.predict(kitti_rgb()).points(max_depth_m=-1.0)


def test_importing_service_contract_stays_light() -> None:
    probe = "import sys, service.contract; print(sorted(m for m in ('numpy', 'onnxruntime', 'PIL') if m in sys.modules))"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert done.returncode == 0 and done.stdout.strip() == "[]", done.stderr
    assert service.DepthModel is DepthModel


def test_the_camera_doc_example_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    (block,) = re.findall(r"```python\n(.*?)```", CAMERA_DOC.read_text(), flags=re.DOTALL)
    (tmp_path / "models").mkdir()
    write_tiny_model(tmp_path / "models" / "cs_kitti.onnx", (384, 1280))
    write_jpeg(tmp_path / "photo.jpg", kitti_rgb(), F35)
    done = subprocess.run(
        [sys.executable, "-c", block],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"},
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    assert f"focal {f35_px(28, 1242, 375):.1f} px from exif" in done.stdout
