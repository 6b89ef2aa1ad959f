"""The app through Starlette's TestClient, on the real exported model: every route, format and error."""

from __future__ import annotations

import base64
import io
import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import onnx
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from service.engine.session import DepthSession
from service.http.app import create_app, load_configured_session
from service.settings import Settings
from tests.service.conftest import (
    ODD_VALID_IMAGES,
    ReferenceDisparities,
    Variant,
    png_bomb_header,
    wait_ready,
)

UPLOAD_LIMIT = 4 * 1024 * 1024


@pytest.fixture(scope="module")
def client(model_path: Path) -> Iterator[TestClient]:
    settings = Settings(model_path=model_path, provider="cpu", max_upload_bytes=UPLOAD_LIMIT, docs=True)
    with TestClient(create_app(settings)) as test_client:
        wait_ready(test_client)
        yield test_client


def _post(client: TestClient, variant: Variant, query: str = "", multipart: bool = False) -> httpx.Response:
    data = variant.path.read_bytes()
    if multipart:
        return client.post(
            f"/v1/depth{query}", files={"image": (variant.path.name, data, variant.content_type)}
        )
    return client.post(f"/v1/depth{query}", content=data, headers={"content-type": variant.content_type})


def _decode_body(content: bytes, fmt: str) -> np.ndarray:
    if fmt == "png":
        image = Image.open(io.BytesIO(content))
        assert image.mode == "I;16"
        return np.asarray(image).astype(np.float64) / 256
    if fmt == "npy":
        return np.load(io.BytesIO(content), allow_pickle=False)
    if fmt == "json":
        document = json.loads(content)
        shape = (document["height"], document["width"])
        return np.frombuffer(base64.b64decode(document["data_base64"]), "<f4").reshape(shape)
    colours = np.asarray(Image.open(io.BytesIO(content)))
    assert colours.dtype == np.uint8 and colours.shape[2] == 3
    return colours


@pytest.mark.parametrize("fmt", ["png", "npy", "json", "colormap"])
@pytest.mark.parametrize("quantity", ["disparity", "depth"])
def test_every_format_and_quantity_on_kitti(
    client: TestClient,
    variants: dict[str, Variant],
    reference: ReferenceDisparities,
    quantity: str,
    fmt: str,
) -> None:
    variant = variants["kitti.png"]
    response = _post(client, variant, f"?quantity={quantity}&format={fmt}")
    assert response.status_code == 200, response.text
    expected_type = {"png": "image/png", "npy": "application/x-npy", "json": "application/json"}
    assert response.headers["content-type"] == expected_type.get(fmt, "image/png")
    decoded = _decode_body(response.content, fmt)
    assert decoded.shape[:2] == (375, 1242)

    disp_ref = reference["kitti.png"].astype(np.float64)
    info = client.get("/v1/model").json()
    focal_px = info["train_focal_ratio"] * 1242
    valid = disp_ref > 0
    ref = np.where(valid, focal_px * info["train_baseline_m"] / np.where(valid, disp_ref, 1), 0)
    ref = ref if quantity == "depth" else disp_ref
    assert response.headers["x-mrm-quantity"] == quantity
    assert response.headers["x-mrm-unit"] == ("m" if quantity == "depth" else "px")
    assert float(response.headers["x-mrm-focal-px"]) == pytest.approx(focal_px, rel=1e-5)
    assert float(response.headers["x-mrm-baseline-m"]) == pytest.approx(info["train_baseline_m"])
    assert response.headers["x-mrm-png-scale"] == "256"
    assert response.headers["x-mrm-model-id"] == info["model_id"]
    assert float(response.headers["x-mrm-inference-ms"]) > 0
    if fmt == "png":
        ref_png = np.rint(np.clip(np.where(ref > 0, ref, 0) * 256, 0, 65535)) / 256
        np.testing.assert_allclose(decoded, ref_png, atol=1 / 256 + 1e-9)
    elif fmt in ("npy", "json"):
        np.testing.assert_allclose(decoded, ref, rtol=1e-5, atol=1e-6)


def test_focal_px_query_sets_the_depth_scale(client: TestClient, variants: dict[str, Variant]) -> None:
    variant = variants["kitti.png"]
    default = np.load(io.BytesIO(_post(client, variant, "?quantity=depth&format=npy").content))
    response = _post(client, variant, "?quantity=depth&format=npy&focal_px=1000")
    assert float(response.headers["x-mrm-focal-px"]) == 1000
    custom = np.load(io.BytesIO(response.content))
    info = client.get("/v1/model").json()
    valid = default > 0
    np.testing.assert_allclose(
        custom[valid] / default[valid], 1000 / (info["train_focal_ratio"] * 1242), rtol=1e-5
    )


@pytest.mark.parametrize(
    "name",
    [*ODD_VALID_IMAGES, "kitti_object_000000.png"],
)
def test_odd_but_valid_images_give_their_oriented_size(
    client: TestClient, variants: dict[str, Variant], name: str
) -> None:
    variant = variants[name]
    response = _post(client, variant, "?format=npy", multipart=name.endswith(".jpg"))
    assert response.status_code == 200, response.text
    height, width = variant.size_hw
    assert np.load(io.BytesIO(response.content)).shape == (height, width)
    assert response.headers["x-mrm-image-size"] == f"{width}x{height}"


def test_the_served_disparity_is_that_of_the_decoded_rgb(
    client: TestClient, variants: dict[str, Variant], reference: ReferenceDisparities
) -> None:
    served = np.load(io.BytesIO(_post(client, variants["kitti_exif6.png"], "?format=npy").content))
    np.testing.assert_allclose(served, reference["kitti_exif6.png"], rtol=1e-5, atol=1e-6)


def _bad_bodies(variants: dict[str, Variant]) -> list[tuple[str, dict[str, object], int, str]]:
    png = variants["kitti.png"].path.read_bytes()
    jpeg = variants["kitti.jpg"].path.read_bytes()
    tiny = io.BytesIO()
    Image.fromarray(np.zeros((15, 64, 3), np.uint8)).save(tiny, format="PNG")
    html = b"<!doctype html><html><body><h1>not an image</h1></body></html>"
    return [
        ("empty", {"content": b"", "headers": {"content-type": "image/png"}}, 400, "empty"),
        ("text", {"content": b"hello", "headers": {"content-type": "text/plain"}}, 415, "Content-Type"),
        ("text as png", {"content": b"hello", "headers": {"content-type": "image/png"}}, 415, "not an image"),
        ("html", {"content": html, "headers": {"content-type": "text/html"}}, 415, "Content-Type"),
        ("html file", {"files": {"image": ("a.png", html, "image/png")}}, 415, "not an image"),
        ("json", {"content": b"{}", "headers": {"content-type": "application/json"}}, 415, "Content-Type"),
        ("truncated jpeg", {"content": jpeg[: len(jpeg) // 2]}, 400, "truncated"),
        ("truncated png", {"content": png[: len(png) // 2]}, 400, "truncated"),
        ("png 40000x40000", {"content": png_bomb_header(40000, 40000)}, 413, "too large"),
        ("png 8000x6000", {"content": png_bomb_header(8000, 6000)}, 413, "max_pixels"),
        ("oversized", {"content": b"\xff" * (UPLOAD_LIMIT + 1)}, 413, "max_upload_bytes"),
        ("15 px high", {"content": tiny.getvalue()}, 422, "at least 16 px"),
        ("no image field", {"files": {"picture": ("a.png", png, "image/png")}}, 400, "no file field"),
    ]


def test_bad_bodies_get_their_4xx_with_json_detail(client: TestClient, variants: dict[str, Variant]) -> None:
    for label, kwargs, status, detail in _bad_bodies(variants):
        response = client.post("/v1/depth", **kwargs)
        assert response.status_code == status, (label, response.text)
        assert response.headers["content-type"] == "application/json", label
        assert detail in response.json()["detail"], (label, response.json())
    assert client.get("/readyz").status_code == 200
    assert _post(client, variants["kitti.jpg"]).status_code == 200


@pytest.mark.parametrize("query", ["?format=gif", "?quantity=height", "?focal_px=0", "?focal_px=abc"])
def test_bad_parameters_are_422(client: TestClient, variants: dict[str, Variant], query: str) -> None:
    response = _post(client, variants["kitti.jpg"], query)
    assert response.status_code == 422
    assert response.json()["detail"]


def test_model_route_reports_metadata_providers_and_threads(client: TestClient, model_path: Path) -> None:
    info = client.get("/v1/model").json()
    metadata = {p.key: p.value for p in onnx.load(str(model_path), load_external_data=False).metadata_props}
    assert info["metadata"] == metadata
    assert info["net_height"] == int(metadata["mrm.net_height"])
    assert info["net_width"] == int(metadata["mrm.net_width"])
    assert info["provider"] == "CPUExecutionProvider" and info["providers"] == ["CPUExecutionProvider"]
    assert info["precision"] == "f32"
    assert info["threads"] >= 1 and info["load_s"] > 0


def test_untrained_model_is_flagged_in_model_route_and_headers(
    client: TestClient, variants: dict[str, Variant]
) -> None:
    info = client.get("/v1/model").json()
    assert info["trained"] is False and "untrained" in info["warning"]
    response = _post(client, variants["kitti.jpg"])
    assert response.headers["x-mrm-model-trained"] == "false"
    assert "untrained" in response.headers["x-mrm-warning"]


def test_trained_model_has_no_warning(model_path: Path, tmp_path: Path, variants: dict[str, Variant]) -> None:
    model = onnx.load(str(model_path))
    for prop in model.metadata_props:
        if prop.key == "mrm.trained":
            prop.value = "true"
    trained_path = tmp_path / "trained.onnx"
    onnx.save(model, str(trained_path))
    with TestClient(create_app(Settings(model_path=trained_path, provider="cpu"))) as trained:
        wait_ready(trained)
        assert trained.get("/v1/model").json()["warning"] is None
        response = _post(trained, variants["kitti.jpg"])
        assert response.headers["x-mrm-model-trained"] == "true"
        assert "x-mrm-warning" not in response.headers


def test_metrics_count_requests_by_route_and_status(client: TestClient, variants: dict[str, Variant]) -> None:
    def count(route: str, status: int) -> float:
        needle = f'mrm_http_requests_total{{method="POST",route="{route}",status="{status}"}} '
        for line in client.get("/metrics").text.splitlines():
            if line.startswith(needle):
                return float(line.rsplit(" ", 1)[1])
        return 0.0

    before = (count("/v1/depth", 200), count("/v1/depth", 415), count("/v1/depth", 413))
    _post(client, variants["kitti.jpg"])
    _post(client, variants["kitti.jpg"])
    client.post("/v1/depth", content=b"hello", headers={"content-type": "text/plain"})
    client.post("/v1/depth", content=b"\x00" * (UPLOAD_LIMIT + 1))
    after = (count("/v1/depth", 200), count("/v1/depth", 415), count("/v1/depth", 413))
    assert np.subtract(after, before).tolist() == [2, 1, 1]
    text = client.get("/metrics").text
    assert "mrm_inference_duration_seconds_count" in text
    assert "mrm_queue_depth 0.0" in text and "mrm_inferences_in_flight 0.0" in text
    assert "mrm_model_ready 1.0" in text


def test_openapi_documents_the_routes(client: TestClient) -> None:
    schema = client.get("/openapi.json").json()
    assert {"/v1/depth", "/v1/model", "/healthz", "/readyz", "/metrics"} <= set(schema["paths"])
    body = schema["paths"]["/v1/depth"]["post"]["requestBody"]["content"]
    assert {"multipart/form-data", "image/*"} <= set(body)
    assert client.get("/docs").status_code == 200


def test_readyz_is_503_until_loading_and_warm_up_finish(
    model_path: Path, variants: dict[str, Variant]
) -> None:
    release = threading.Event()

    def gated_loader(settings: Settings) -> DepthSession:
        assert release.wait(timeout=60)
        return load_configured_session(settings)

    app = create_app(Settings(model_path=model_path, provider="cpu"), session_loader=gated_loader)
    with TestClient(app) as gated:
        assert gated.get("/healthz").json() == {"status": "alive"}
        for path in ("/readyz", "/v1/model"):
            response = gated.get(path)
            assert response.status_code == 503 and "loading" in response.json()["detail"]
        response = _post(gated, variants["kitti.jpg"])
        assert response.status_code == 503 and "loading" in response.json()["detail"]
        assert "mrm_model_ready 0.0" in gated.get("/metrics").text
        release.set()
        wait_ready(gated)
        assert _post(gated, variants["kitti.jpg"]).status_code == 200


def test_a_missing_model_is_reported_by_readyz(tmp_path: Path) -> None:
    app = create_app(Settings(model_path=tmp_path / "absent.onnx"))
    with TestClient(app) as broken:
        deadline = time.monotonic() + 10
        while "not loaded" not in broken.get("/readyz").json()["detail"] and time.monotonic() < deadline:
            time.sleep(0.02)
        response = broken.get("/readyz")
        assert response.status_code == 503
        assert response.json()["detail"] == "model not loaded: model file not found: absent.onnx"
        assert broken.get("/healthz").status_code == 200


def test_inference_over_timeout_is_504(model_path: Path, variants: dict[str, Variant]) -> None:
    settings = Settings(model_path=model_path, provider="cpu", timeout_s=0.001)
    with TestClient(create_app(settings)) as slow:
        wait_ready(slow)
        response = _post(slow, variants["kitti.png"])
        assert response.status_code == 504
        assert "timeout_s=0.001" in response.json()["detail"]
        assert slow.get("/readyz").status_code == 200
