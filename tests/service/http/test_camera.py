"""Focal source and aspect stretch through a real `mrm-serve` on 127.0.0.1: /v1 headers and JSON, the point
cloud, and v2 (through the real `tritonclient[http]`), on real KITTI frames written as JPEGs with EXIF. The model
is tests/tiny_onnx.py's graph exported at KITTI's network size (384 x 1280), so its disparity is known."""

from __future__ import annotations

import base64
import io
import json
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import tritonclient.http as triton

from service.contract import UNTRAINED_WARNING
from service.maps.pointcloud import PLY_VERTEX_DTYPE
from tests.conftest import ModuleDir
from tests.service.conftest import ServerProcess, ready_server
from tests.service.exif import F35, PLANE_CM, PLANE_PX, f35_px, jpeg_with_exif, kitti_rgb, shown_rgb
from tests.service.maps.test_exif import BROKEN
from tests.tiny_onnx import tiny_disparity, tiny_uncertainty, write_tiny_model

BASELINE_M = 0.54
KITTI_NET = (384, 1280)
FOUR_THREE = (100, 0, 600, 375)  # a 500 x 375 crop of the KITTI frame


@pytest.fixture(scope="module")
def server(module_dir: ModuleDir) -> Iterator[ServerProcess]:
    folder = module_dir("camera")
    model = write_tiny_model(folder / "kitti_net.onnx", KITTI_NET, flip=True)
    with ready_server(folder, "--model", str(model), "--provider", "cpu", "--threads", "1") as proc:
        yield proc


def _post(server: ServerProcess, data: bytes, query: str) -> httpx.Response:
    response = httpx.post(
        f"{server.base_url}/v1/depth?{query}",
        content=data,
        headers={"content-type": "image/jpeg"},
        timeout=60,
    )
    assert response.status_code == 200, response.text
    return response


@pytest.mark.parametrize("orientation", [None, 6])
def test_v1_depth_takes_the_exif_focal_and_says_so(server: ServerProcess, orientation: int | None) -> None:
    data = jpeg_with_exif(kitti_rgb(), F35, orientation)
    shown = shown_rgb(data)
    height, width = shown.shape[:2]
    response = _post(server, data, "quantity=depth&format=npy")
    focal = f35_px(28, width, height)
    assert response.headers["x-mrm-focal-source"] == "exif"
    assert response.headers["x-mrm-focal-px"] == f"{focal:.6g}"
    stretch = (KITTI_NET[1] / width) / (KITTI_NET[0] / height)
    assert response.headers["x-mrm-aspect-stretch"] == f"{stretch:.6g}"
    expected = np.float32(focal * BASELINE_M) / tiny_disparity(shown[None])[0]
    np.testing.assert_allclose(np.load(io.BytesIO(response.content)), expected, rtol=1e-6)


def test_v1_the_request_wins_over_exif_and_exif_over_the_default(server: ServerProcess) -> None:
    data = jpeg_with_exif(kitti_rgb(), PLANE_CM)
    requested = _post(server, data, "quantity=depth&format=json&focal_px=700")
    by_exif = _post(server, data, "quantity=depth&format=json")
    assumed = _post(server, jpeg_with_exif(kitti_rgb(), {}), "quantity=depth&format=json")
    sources = [json.loads(r.content)["focal_source"] for r in (requested, by_exif, assumed)]
    assert sources == ["request", "exif", "assumed"]
    assert [r.headers["x-mrm-focal-source"] for r in (requested, by_exif, assumed)] == sources
    assert json.loads(by_exif.content)["focal_px"] == pytest.approx(PLANE_PX)
    assert json.loads(assumed.content)["focal_px"] == pytest.approx(0.58 * 1242)
    assert json.loads(assumed.content)["aspect_stretch"] == pytest.approx((1280 / 1242) / (384 / 375))


def test_v1_point_cloud_uses_the_exif_focal(server: ServerProcess) -> None:
    data = jpeg_with_exif(kitti_rgb(), PLANE_CM, orientation=6)
    response = _post(server, data, "format=ply")
    header, body = response.content.split(b"end_header\n", 1)
    assert response.headers["x-mrm-focal-source"] == "exif" and f"fx {PLANE_PX:.9g}".encode() in header
    vertices = np.frombuffer(body, PLY_VERTEX_DTYPE)
    shown = shown_rgb(data)
    z = np.float32(PLANE_PX * BASELINE_M) / tiny_disparity(shown[None])[0]
    np.testing.assert_allclose(vertices["z"], z[z <= 80], rtol=1e-6)
    assert int(response.headers["x-mrm-points"]) == len(vertices)


@pytest.mark.parametrize("name", ["35mm zero", "35mm 1e9", "focal 1/0", "focal NaN", "unit 9"])
def test_v1_broken_exif_falls_back_to_assumed_and_logs_a_warning(server: ServerProcess, name: str) -> None:
    before = server.log().count("ignoring")
    response = _post(server, jpeg_with_exif(kitti_rgb(), BROKEN[name]), "quantity=depth&format=npy")
    assert response.headers["x-mrm-focal-source"] == "assumed"
    assert response.headers["x-mrm-focal-px"] == f"{0.58 * 1242:.6g}"
    assert server.log().count("ignoring") == before + 1  # one warning line per broken tag


def test_v1_a_kitti_frame_has_no_aspect_warning(server: ServerProcess) -> None:
    response = _post(server, jpeg_with_exif(kitti_rgb(), F35), "quantity=depth&format=png")
    assert response.headers["x-mrm-aspect-stretch"] == "1.00644"
    assert response.headers["x-mrm-warning"] == UNTRAINED_WARNING


def test_v1_a_4_3_frame_warns_for_depth_and_points_only(server: ServerProcess) -> None:
    data = jpeg_with_exif(kitti_rgb(FOUR_THREE), F35)
    for query in ("quantity=depth&format=png", "format=ply"):
        response = _post(server, data, query)
        assert response.headers["x-mrm-aspect-stretch"] == f"{(1280 / 500) / (384 / 375):.6g}"
        warning = response.headers["x-mrm-warning"]
        assert warning.startswith(UNTRAINED_WARNING + "; metric depth is unreliable at this aspect")
        assert "mrm-export --net-size 960x1280" in warning
    assert _post(server, data, "quantity=disparity&format=png").headers["x-mrm-warning"] == UNTRAINED_WARNING


@pytest.fixture()
def client(server: ServerProcess) -> Iterator[triton.InferenceServerClient]:
    with triton.InferenceServerClient(server.base_url.removeprefix("http://"), network_timeout=120) as c:
        yield c


def _jpeg_input(data: bytes) -> triton.InferInput:
    tensor = triton.InferInput("image_bytes", [1], "BYTES")
    return tensor.set_data_from_numpy(np.array([base64.b64encode(data)], dtype=object), binary_data=False)


def test_v2_gives_the_uncertainty_and_the_exif_focal(client: triton.InferenceServerClient) -> None:
    data = jpeg_with_exif(kitti_rgb(FOUR_THREE), PLANE_CM)
    shown = shown_rgb(data)
    outputs = [
        triton.InferRequestedOutput(name, binary_data=True) for name in ("disparity", "depth", "uncertainty")
    ]
    result = client.infer("monoresmatch", [_jpeg_input(data)], outputs=outputs)
    parameters = result.get_response()["parameters"]
    assert parameters["focal_source"] == "exif" and parameters["focal_px"] == pytest.approx(PLANE_PX)
    assert parameters["aspect_stretch"] == pytest.approx((1280 / 500) / (384 / 375))
    assert "metric depth is unreliable" in parameters["warning"] and "untrained" in parameters["warning"]
    disparity = tiny_disparity(shown[None])
    np.testing.assert_allclose(result.as_numpy("disparity"), disparity, rtol=1e-6)
    np.testing.assert_allclose(
        result.as_numpy("depth"), np.float32(PLANE_PX * BASELINE_M) / disparity, rtol=1e-6
    )
    np.testing.assert_allclose(result.as_numpy("uncertainty"), tiny_uncertainty(shown[None]), rtol=1e-6)
    assert {"name": "uncertainty", "datatype": "FP32", "shape": [1, -1, -1]} in client.get_model_metadata(
        "monoresmatch"
    )["outputs"]


def test_v2_raw_pixels_and_a_requested_focal(client: triton.InferenceServerClient) -> None:
    rgb = np.ascontiguousarray(kitti_rgb()[:96, :160])
    tensor = triton.InferInput("image", [1, *rgb.shape], "UINT8").set_data_from_numpy(
        rgb[None], binary_data=True
    )
    assumed = client.infer("monoresmatch", [tensor], outputs=[triton.InferRequestedOutput("disparity")])
    assert assumed.get_response()["parameters"]["focal_source"] == "assumed"
    quantity = client.infer(
        "monoresmatch", [tensor], parameters={"quantity": "uncertainty", "focal_px": 500.0}
    )
    assert quantity.get_response()["parameters"]["focal_source"] == "request"
    np.testing.assert_allclose(quantity.as_numpy("uncertainty"), tiny_uncertainty(rgb[None]), rtol=1e-6)


def test_v2_uncertainty_of_a_model_without_it_is_a_400(tmp_path: Path) -> None:
    model = write_tiny_model(tmp_path / "noflip.onnx", (128, 256), flip=False)
    with ready_server(tmp_path, "--model", str(model), "--provider", "cpu", "--threads", "1") as proc:
        body = {
            "inputs": [{"name": "image", "shape": [1, 16, 16, 3], "datatype": "UINT8", "data": [0] * 768}],
            "outputs": [{"name": "uncertainty"}],
        }
        response = httpx.post(f"{proc.base_url}/v2/models/monoresmatch/infer", json=body, timeout=60)
    assert response.status_code == 400 and "no uncertainty output" in response.json()["error"]
