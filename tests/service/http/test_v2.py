"""The Open Inference Protocol (v2) through the real `tritonclient[http]` against a real `mrm-serve` on 127.0.0.1."""

from __future__ import annotations

import asyncio
import base64
import io
import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import onnxruntime as ort
import pytest
import tritonclient.http as triton
from PIL import Image
from tritonclient.utils import InferenceServerException

from tests.conftest import KITTI_LEFT, ModuleDir
from tests.service.conftest import (
    ServerProcess,
    png_bomb_header,
    ready_server,
    reference_disparity,
    start_server,
)

MODEL = "monoresmatch"
UPLOAD_LIMIT = 4 * 1024 * 1024
MAX_PIXELS = 600_000  # the KITTI frame (465,750 px) fits; an 800x800 image does not


@pytest.fixture(scope="module")
def v2_server(module_dir: ModuleDir, model_path: Path) -> Iterator[ServerProcess]:
    """A ready `mrm-serve` (CPU provider, JSON logs, a 1-run + 1-waiting queue, a small pixel cap)."""
    with ready_server(
        module_dir("v2"),
        *("--model", str(model_path), "--provider", "cpu", "--max-upload-bytes", str(UPLOAD_LIMIT)),
        *("--max-pixels", str(MAX_PIXELS), "--max-concurrency", "1", "--queue-size", "1"),
        env={"MRM_LOG_FORMAT": "json", "MRM_DOCS": "true"},
    ) as proc:
        yield proc


@pytest.fixture()
def client(v2_server: ServerProcess) -> Iterator[triton.InferenceServerClient]:
    with triton.InferenceServerClient(v2_server.base_url.removeprefix("http://"), network_timeout=120) as c:
        yield c


@pytest.fixture(scope="module")
def kitti_rgb() -> np.ndarray:
    return np.asarray(Image.open(KITTI_LEFT).convert("RGB"))


@pytest.fixture(scope="module")
def crop_rgb(kitti_rgb: np.ndarray) -> np.ndarray:
    """A 96x160 piece of the KITTI frame: small enough to send as JSON numbers under the upload limit."""
    return np.ascontiguousarray(kitti_rgb[150:246, 400:560])


def _png(rgb: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="PNG")
    return buffer.getvalue()


def _v1_disparity(server: ServerProcess, png: bytes) -> np.ndarray:
    response = httpx.post(
        f"{server.base_url}/v1/depth?format=npy",
        content=png,
        headers={"content-type": "image/png"},
        timeout=60,
    )
    assert response.status_code == 200, response.text
    return np.load(io.BytesIO(response.content), allow_pickle=False)


def _input(kind: str, rgb: np.ndarray, binary: bool) -> triton.InferInput:
    """The image as input `image` (raw UINT8 pixels) or `image_bytes` (its PNG file; base64 when JSON)."""
    if kind == "image":
        tensor = triton.InferInput("image", [1, *rgb.shape], "UINT8")
        return tensor.set_data_from_numpy(rgb[None], binary_data=binary)
    png = _png(rgb)
    tensor = triton.InferInput("image_bytes", [1], "BYTES")
    return tensor.set_data_from_numpy(
        np.array([png if binary else base64.b64encode(png)], dtype=object), binary
    )


def test_server_and_model_health_and_metadata(client: triton.InferenceServerClient) -> None:
    assert client.is_server_live() and client.is_server_ready()
    assert client.is_model_ready(MODEL)
    assert not client.is_model_ready("another-model")
    server = client.get_server_metadata()
    assert server["name"] == MODEL and "binary_tensor_data" in server["extensions"]
    metadata = client.get_model_metadata(MODEL)
    version = metadata["versions"][0]
    assert client.is_model_ready(MODEL, model_version=version)
    assert not client.is_model_ready(MODEL, model_version="999")
    assert client.get_model_metadata(MODEL, model_version=version) == metadata
    assert metadata["platform"] == "onnxruntime_onnx"
    assert metadata["inputs"] == [
        {"name": "image", "datatype": "UINT8", "shape": [1, -1, -1, 3]},
        {"name": "image_bytes", "datatype": "BYTES", "shape": [1]},
    ]
    assert {"name": "disparity", "datatype": "FP32", "shape": [1, -1, -1]} in metadata["outputs"]
    with pytest.raises(InferenceServerException) as unknown:
        client.get_model_metadata("another-model")
    assert unknown.value.status() == "404" and "another-model" in unknown.value.message()


@pytest.mark.parametrize("binary", [False, True], ids=["json", "binary"])
@pytest.mark.parametrize("kind", ["image", "image_bytes"])
def test_infer_equals_v1_on_the_same_image(
    v2_server: ServerProcess,
    client: triton.InferenceServerClient,
    reference_session: ort.InferenceSession,
    crop_rgb: np.ndarray,
    kind: str,
    binary: bool,
) -> None:
    result = client.infer(
        MODEL,
        [_input(kind, crop_rgb, binary)],
        request_id=f"req-{kind}-{binary}",
        outputs=[triton.InferRequestedOutput("disparity", binary_data=binary)],
    )
    response = result.get_response()
    assert response["id"] == f"req-{kind}-{binary}" and response["model_name"] == MODEL
    (output,) = response["outputs"]
    assert output["datatype"] == "FP32" and output["shape"] == [1, *crop_rgb.shape[:2]]
    assert ("binary_data_size" in output["parameters"]) is binary and ("data" in output) is not binary
    disp_px = result.as_numpy("disparity")
    assert disp_px.dtype == np.float32 and disp_px.shape == (1, *crop_rgb.shape[:2])
    np.testing.assert_array_equal(disp_px[0], _v1_disparity(v2_server, _png(crop_rgb)))
    np.testing.assert_allclose(
        disp_px[0], reference_disparity(reference_session, crop_rgb), rtol=1e-5, atol=1e-5
    )


def test_full_frame_binary_and_depth_outputs_with_focal_px(
    v2_server: ServerProcess, client: triton.InferenceServerClient, kitti_rgb: np.ndarray
) -> None:
    result = client.infer(
        MODEL,
        [_input("image", kitti_rgb, binary=True)],
        outputs=[
            triton.InferRequestedOutput("disparity", binary_data=True),
            triton.InferRequestedOutput("depth", binary_data=False),
        ],
        parameters={"focal_px": 700.0},
    )
    disp_px, depth_m = result.as_numpy("disparity")[0], result.as_numpy("depth")[0]
    np.testing.assert_array_equal(disp_px, _v1_disparity(v2_server, KITTI_LEFT.read_bytes()))
    parameters = result.get_response()["parameters"]
    assert parameters["focal_px"] == 700.0 and parameters["trained"] is False and parameters["warning"]
    valid = disp_px > 0
    expected = np.where(valid, 700.0 * parameters["baseline_m"] / np.where(valid, disp_px, 1), 0)
    np.testing.assert_allclose(depth_m, expected, rtol=1e-5)
    only_depth = client.infer(
        MODEL, [_input("image_bytes", kitti_rgb, True)], parameters={"quantity": "depth"}
    )
    assert [o["name"] for o in only_depth.get_response()["outputs"]] == ["depth"]
    default_focal = only_depth.get_response()["parameters"]["focal_px"]
    np.testing.assert_allclose(only_depth.as_numpy("depth")[0], expected * default_focal / 700.0, rtol=1e-5)


def _bad_cases(
    kitti_png: bytes, crop: np.ndarray
) -> list[tuple[str, list[triton.InferInput], dict[str, Any]]]:
    def encoded(data: bytes) -> triton.InferInput:
        tensor = triton.InferInput("image_bytes", [1], "BYTES")
        return tensor.set_data_from_numpy(np.array([data], dtype=object), binary_data=True)

    def raw(name: str, array: np.ndarray, datatype: str) -> triton.InferInput:
        return triton.InferInput(name, list(array.shape), datatype).set_data_from_numpy(array)

    return [
        ("corrupt", [encoded(kitti_png[:20000])], {}),
        ("not an image", [encoded(b"just some text")], {}),
        ("too many pixels (header)", [encoded(png_bomb_header(40000, 40000))], {}),
        ("too many pixels (raw)", [raw("image", np.zeros((1, 800, 800, 3), np.uint8), "UINT8")], {}),
        ("side under 16 px", [raw("image", np.zeros((1, 8, 64, 3), np.uint8), "UINT8")], {}),
        ("FP32 image", [raw("image", crop[None].astype(np.float32), "FP32")], {}),
        ("no batch axis", [raw("image", crop, "UINT8")], {}),
        ("four channels", [raw("image", np.zeros((1, 32, 32, 4), np.uint8), "UINT8")], {}),
        ("both inputs", [raw("image", crop[None], "UINT8"), encoded(kitti_png)], {}),
        ("neither input", [], {}),
        ("unknown input", [raw("pixels", crop[None], "UINT8")], {}),
        ("bad quantity", [encoded(kitti_png)], {"parameters": {"quantity": "height"}}),
        ("bad focal_px", [encoded(kitti_png)], {"parameters": {"focal_px": -3.0}}),
        ("unknown output", [encoded(kitti_png)], {"outputs": [triton.InferRequestedOutput("normals")]}),
    ]


def test_the_bad_inputs_of_v1_are_400_through_v2(
    v2_server: ServerProcess, client: triton.InferenceServerClient, crop_rgb: np.ndarray
) -> None:
    for label, inputs, kwargs in _bad_cases(KITTI_LEFT.read_bytes(), crop_rgb):
        with pytest.raises(InferenceServerException) as failure:
            client.infer(MODEL, inputs, **kwargs)
        assert failure.value.status() == "400", (label, failure.value.message())
        assert (
            failure.value.message() and "exception occurred in the client" not in failure.value.message()
        ), label
        assert client.is_server_ready(), label
    with pytest.raises(InferenceServerException) as unknown:
        client.infer("another-model", [_input("image", crop_rgb, True)])
    assert unknown.value.status() == "404"
    assert v2_server.process.poll() is None


def test_malformed_bodies_and_the_upload_limit_get_v2_error_objects(v2_server: ServerProcess) -> None:
    url = f"{v2_server.base_url}/v2/models/{MODEL}/infer"
    header = json.dumps({"inputs": [{"name": "image", "shape": [1, 16, 16, 3], "datatype": "UINT8",
                                     "parameters": {"binary_data_size": 768}}]}).encode()  # fmt: skip
    cases = [
        ("not JSON", b"{not json", {}, 400),
        ("no inputs field", b'{"id": "1"}', {}, 400),
        ("header length past the body", header, {"Inference-Header-Content-Length": "99999"}, 400),
        (
            "binary size mismatch",
            header + bytes(700),
            {"Inference-Header-Content-Length": str(len(header))},
            400,
        ),
        ("over max_upload_bytes", bytes(UPLOAD_LIMIT + 1), {}, 413),
    ]
    for label, body, headers, status in cases:
        response = httpx.post(url, content=body, headers=headers, timeout=60)
        assert response.status_code == status, (label, response.text)
        assert set(response.json()) == {"error"} and response.json()["error"], label
    ok = httpx.post(
        url, content=header + bytes(768), headers={"Inference-Header-Content-Length": str(len(header))}
    )
    assert ok.status_code == 200 and ok.headers["content-type"] == "application/json", ok.text
    assert httpx.get(f"{v2_server.base_url}/v2/nowhere").json() == {"error": "Not Found"}


def test_a_burst_gets_200_or_503_with_retry_after(v2_server: ServerProcess) -> None:
    """One run + one waiting are admitted (the fixture's queue); the rest are refused at once, as on /v1."""
    png = base64.b64encode(KITTI_LEFT.read_bytes()).decode()
    body = json.dumps({"inputs": [{"name": "image_bytes", "shape": [1], "datatype": "BYTES", "data": [png]}]})

    async def burst() -> list[httpx.Response]:
        limits = httpx.Limits(max_connections=32)
        async with httpx.AsyncClient(base_url=v2_server.base_url, timeout=120, limits=limits) as http:
            return list(
                await asyncio.gather(
                    *(http.post(f"/v2/models/{MODEL}/infer", content=body) for _ in range(16))
                )
            )

    responses = asyncio.run(burst())
    statuses = [response.status_code for response in responses]
    assert set(statuses) <= {200, 503} and 200 in statuses and 503 in statuses, statuses
    for response in responses:
        if response.status_code == 503:
            assert int(response.headers["retry-after"]) >= 1 and "busy" in response.json()["error"]
        else:
            assert response.json()["outputs"][0]["shape"] == [1, 375, 1242]


def test_inference_over_timeout_is_504_in_v2(tmp_path: Path, model_path: Path, kitti_rgb: np.ndarray) -> None:
    proc = start_server(tmp_path, "--model", str(model_path), "--provider", "cpu", "--timeout-s", "0.001")
    try:
        proc.wait_until("/readyz", 200)
        with triton.InferenceServerClient(proc.base_url.removeprefix("http://")) as slow:
            with pytest.raises(InferenceServerException) as timeout:
                slow.infer(MODEL, [_input("image", kitti_rgb, True)])  # the full frame: over 1 ms
            assert timeout.value.status() == "504" and "timeout_s=0.001" in timeout.value.message()
            assert slow.is_server_ready()
    finally:
        proc.stop()


def test_outputs_over_max_output_bytes_are_413_and_binary_outputs_fit(
    tmp_path: Path, model_path: Path, crop_rgb: np.ndarray
) -> None:
    """96x160 px as JSON numbers is ~246 KB (16 bytes a value) over a 100 KB cap: refused before inference;
    the same map as binary data (61 KB) passes."""
    proc = start_server(
        tmp_path, "--model", str(model_path), "--provider", "cpu", env={"MRM_MAX_OUTPUT_BYTES": "100000"}
    )
    try:
        proc.wait_until("/readyz", 200)
        with triton.InferenceServerClient(proc.base_url.removeprefix("http://")) as capped:
            as_json = [triton.InferRequestedOutput("disparity", binary_data=False)]
            with pytest.raises(InferenceServerException) as refused:
                capped.infer(MODEL, [_input("image", crop_rgb, True)], outputs=as_json)
            assert refused.value.status() == "413" and "max_output_bytes=100000" in refused.value.message()
            binary = [triton.InferRequestedOutput("disparity", binary_data=True)]
            answer = capped.infer(MODEL, [_input("image", crop_rgb, True)], outputs=binary)
            assert answer.as_numpy("disparity").shape == (1, *crop_rgb.shape[:2])
    finally:
        proc.stop()


def test_request_ids_are_echoed_or_generated_and_in_the_json_access_log(v2_server: ServerProcess) -> None:
    sent = httpx.get(f"{v2_server.base_url}/v2/health/ready", headers={"X-Request-Id": "trace-42"})
    assert sent.status_code == 200 and sent.headers["x-request-id"] == "trace-42"
    generated = httpx.get(f"{v2_server.base_url}/v1/nowhere")
    assert generated.status_code == 404 and re.fullmatch(r"[0-9a-f]{32}", generated.headers["x-request-id"])
    unsafe = httpx.get(f"{v2_server.base_url}/healthz", headers={"X-Request-Id": "has spaces"})
    assert re.fullmatch(r"[0-9a-f]{32}", unsafe.headers["x-request-id"])
    lines = [json.loads(line) for line in v2_server.log().splitlines() if line.strip()]  # all JSON
    access = [line for line in lines if line["logger"] == "uvicorn.access"]
    assert {"path": "/v2/health/ready", "status": 200, "request_id": "trace-42"}.items() <= next(
        line for line in access if line["request_id"] == "trace-42"
    ).items()
    assert any(line["request_id"] == generated.headers["x-request-id"] for line in access)
    assert all(set(line) >= {"time", "level", "logger", "message", "request_id"} for line in lines)


def test_the_openapi_at_docs_documents_v2(v2_server: ServerProcess) -> None:
    spec = httpx.get(f"{v2_server.base_url}/openapi.json").json()
    assert {"/v2", "/v2/health/ready", "/v2/models/{model_name}", "/v2/models/{model_name}/infer"} <= set(
        spec["paths"]
    )
    infer = spec["paths"]["/v2/models/{model_name}/infer"]["post"]
    body = infer["requestBody"]["content"]
    assert set(body) == {"application/json", "application/octet-stream"}
    request_schema = body["application/json"]["schema"]
    assert {"id", "parameters", "inputs", "outputs"} <= set(request_schema["properties"])
    assert "$ref" not in json.dumps(request_schema)  # inlined: it resolves inside the document
    assert {"400", "404", "413", "503", "504"} <= set(infer["responses"])
    assert httpx.get(f"{v2_server.base_url}/docs").status_code == 200
