"""The way out of the aspect warning (docs/camera.md): an export at the camera's aspect. `mrm-export
--random-init --net-size 192x256` (4:3) serves a 4:3 KITTI crop through a real `mrm-serve` with stretch 1 and no
aspect warning (tests/service/http/test_camera.py: a KITTI-aspect model warns for the same crop)."""

from __future__ import annotations

import io
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from PIL import Image

from service.contract import UNTRAINED_WARNING
from tests.conftest import KITTI_LEFT, ModuleDir
from tests.service.conftest import ready_server

EXPORT = Path(sys.executable).with_name("mrm-export")


def _four_three_png() -> bytes:
    buffer = io.BytesIO()
    Image.open(KITTI_LEFT).convert("RGB").crop((100, 0, 600, 375)).save(buffer, format="PNG")  # 500 x 375
    return buffer.getvalue()


@pytest.fixture(scope="module")
def four_three_model(module_dir: ModuleDir) -> Path:
    folder = module_dir("aspect")
    (folder / "verify").mkdir()
    (folder / "verify" / "crop.png").write_bytes(_four_three_png())
    shutil.copy(KITTI_LEFT, folder / "verify" / KITTI_LEFT.name)
    path = folder / "four_three.onnx"
    command = [str(EXPORT), "--random-init", "--net-size", "192x256", "--output", str(path)]
    done = subprocess.run(
        [*command, "--verify-images", str(folder / "verify")], capture_output=True, text=True, timeout=900
    )
    assert done.returncode == 0 and path.is_file(), f"mrm-export failed:\n{done.stderr[-3000:]}"
    return path


def test_an_export_at_4_3_serves_a_4_3_image_without_stretch(four_three_model: Path, tmp_path: Path) -> None:
    with ready_server(
        tmp_path, "--model", str(four_three_model), "--provider", "cpu", "--threads", "1"
    ) as proc:
        response = httpx.post(
            f"{proc.base_url}/v1/depth?quantity=depth&format=png",
            content=_four_three_png(),
            headers={"content-type": "image/png"},
            timeout=120,
        )
    assert response.status_code == 200, response.text
    assert response.headers["x-mrm-aspect-stretch"] == "1"
    assert response.headers["x-mrm-warning"] == UNTRAINED_WARNING  # the model's own, and no aspect warning
