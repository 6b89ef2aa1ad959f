"""A real `mrm-serve` process on 127.0.0.1 and a real httpx client: formats, errors, load, shutdown."""

from __future__ import annotations

import asyncio
import base64
import io
import os
import signal
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from PIL import Image

from tests.service.conftest import (
    ODD_VALID_IMAGES,
    SERVE,
    ReferenceDisparities,
    ServerProcess,
    Variant,
    free_port,
    png_bomb_header,
    start_server,
)

UPLOAD_LIMIT = 4 * 1024 * 1024  # what the `server` fixture is started with


def _post(server: ServerProcess, variant: Variant, query: str = "", **kwargs: object) -> httpx.Response:
    return httpx.post(
        f"{server.base_url}/v1/depth{query}",
        content=variant.path.read_bytes(),
        headers={"content-type": variant.content_type},
        timeout=60,
        **kwargs,  # type: ignore[arg-type]
    )


REAL_IMAGE_CASES = [
    *(
        ("kitti.png", quantity, fmt)
        for quantity in ("disparity", "depth")
        for fmt in ("png", "npy", "json", "colormap")
    ),
    ("kitti_object_000000.png", "depth", "png"),
    ("kitti_object_000001.png", "disparity", "json"),
    ("kitti_object_000002.png", "depth", "npy"),
]


@pytest.fixture(scope="module")
def model_info(server: ServerProcess) -> dict[str, Any]:
    info: dict[str, Any] = httpx.get(f"{server.base_url}/v1/model").json()
    return info


@pytest.mark.parametrize(("name", "quantity", "fmt"), REAL_IMAGE_CASES)
def test_formats_and_quantities_on_real_images(
    server: ServerProcess,
    model_info: dict[str, Any],
    variants: dict[str, Variant],
    reference: ReferenceDisparities,
    name: str,
    quantity: str,
    fmt: str,
) -> None:
    height, width = variants[name].size_hw
    disp_ref = reference[name].astype(np.float64)
    if quantity == "depth":
        focal_baseline = model_info["train_focal_ratio"] * width * model_info["train_baseline_m"]
        expected = np.where(disp_ref > 0, focal_baseline / np.where(disp_ref > 0, disp_ref, 1), 0.0)
    else:
        expected = disp_ref
    response = _post(server, variants[name], f"?quantity={quantity}&format={fmt}")
    assert response.status_code == 200, response.text
    assert response.headers["x-mrm-image-size"] == f"{width}x{height}"
    assert response.headers["x-mrm-quantity"] == quantity
    if fmt == "png":
        png = Image.open(io.BytesIO(response.content))
        assert png.mode == "I;16" and png.size == (width, height)
        ref = np.rint(np.clip(np.where(expected > 0, expected, 0) * 256, 0, 65535))
        assert np.abs(np.asarray(png).astype(np.float64) - ref).max() <= 1
    elif fmt in ("npy", "json"):
        if fmt == "npy":
            values = np.load(io.BytesIO(response.content))
        else:
            document = response.json()
            assert (document["height"], document["width"], document["quantity"]) == (height, width, quantity)
            values = np.frombuffer(base64.b64decode(document["data_base64"]), "<f4").reshape(height, width)
        np.testing.assert_allclose(values, expected, rtol=1e-4, atol=1e-6)
    else:
        colours = Image.open(io.BytesIO(response.content))
        assert colours.mode == "RGB" and colours.size == (width, height)


@pytest.mark.parametrize(
    "name",
    ODD_VALID_IMAGES,
)
def test_odd_but_valid_images(server: ServerProcess, variants: dict[str, Variant], name: str) -> None:
    variant = variants[name]
    response = httpx.post(
        f"{server.base_url}/v1/depth",
        files={"image": (variant.path.name, variant.path.read_bytes(), variant.content_type)},
        timeout=60,
    )
    assert response.status_code == 200, response.text
    assert Image.open(io.BytesIO(response.content)).size == variant.size_hw[::-1]


def _chunks(total: int, chunk: int = 256 * 1024) -> Iterator[bytes]:
    for start in range(0, total, chunk):
        yield b"\x00" * min(chunk, total - start)


def test_bad_bodies_each_get_their_4xx_and_the_server_stays_healthy(
    server: ServerProcess, variants: dict[str, Variant]
) -> None:
    png = variants["kitti.png"].path.read_bytes()
    jpeg = variants["kitti.jpg"].path.read_bytes()
    cases: list[tuple[str, dict[str, object], int]] = [
        ("empty", {"content": b"", "headers": {"content-type": "image/jpeg"}}, 400),
        ("text", {"content": b"just text", "headers": {"content-type": "text/plain"}}, 415),
        ("text as jpeg", {"content": b"just text", "headers": {"content-type": "image/jpeg"}}, 415),
        ("html", {"content": b"<html><body>x</body></html>", "headers": {"content-type": "text/html"}}, 415),
        ("truncated jpeg", {"content": jpeg[:20000], "headers": {"content-type": "image/jpeg"}}, 400),
        ("truncated png", {"content": png[:20000], "headers": {"content-type": "image/png"}}, 400),
        ("png 40000x40000", {"content": png_bomb_header(40000, 40000)}, 413),
        ("oversized", {"content": b"\x00" * (UPLOAD_LIMIT + 1)}, 413),
        ("oversized chunked", {"content": _chunks(3 * UPLOAD_LIMIT)}, 413),
        (
            "oversized multipart",
            {"files": {"image": ("big.png", b"\x00" * (UPLOAD_LIMIT + 1), "image/png")}},
            413,
        ),
        ("bad format", {"content": png, "params": {"format": "gif"}}, 422),
    ]
    with httpx.Client(base_url=server.base_url, timeout=60) as client:
        for label, kwargs, status in cases:
            response = client.post("/v1/depth", **kwargs)  # type: ignore[arg-type]
            assert response.status_code == status, (label, response.text)
            assert isinstance(response.json()["detail"], str | list) and response.json()["detail"], label
            assert client.get("/readyz").status_code == 200, label
        assert client.post("/v1/depth", content=jpeg).status_code == 200
    assert server.process.poll() is None


def _metric(server: ServerProcess, status: int) -> float:
    needle = f'mrm_http_requests_total{{method="POST",route="/v1/depth",status="{status}"}} '
    for line in httpx.get(f"{server.base_url}/metrics").text.splitlines():
        if line.startswith(needle):
            return float(line.rsplit(" ", 1)[1])
    return 0.0


def test_a_burst_gets_only_200_or_503_with_retry_after_and_metrics_count_it(
    server: ServerProcess, variants: dict[str, Variant]
) -> None:
    data = variants["kitti.png"].path.read_bytes()
    before = {status: _metric(server, status) for status in (200, 503)}

    async def burst() -> list[httpx.Response]:
        limits = httpx.Limits(max_connections=32)
        async with httpx.AsyncClient(base_url=server.base_url, timeout=120, limits=limits) as client:
            requests = [client.post("/v1/depth", content=data, headers={"content-type": "image/png"})]
            requests += [client.post("/v1/depth", content=data) for _ in range(15)]
            return list(await asyncio.gather(*requests))

    responses = asyncio.run(burst())
    statuses = [r.status_code for r in responses]
    assert set(statuses) <= {200, 503}, statuses
    assert statuses.count(200) >= 3 and statuses.count(503) >= 1, statuses  # queue 2 + 1 running admitted
    for response in responses:
        if response.status_code == 503:
            assert int(response.headers["retry-after"]) >= 1
            assert "busy" in response.json()["detail"]
        else:
            assert Image.open(io.BytesIO(response.content)).size == (1242, 375)
    assert _metric(server, 200) - before[200] == statuses.count(200)
    assert _metric(server, 503) - before[503] == statuses.count(503)


def test_untrained_model_is_flagged_in_log_model_route_and_headers(
    server: ServerProcess, variants: dict[str, Variant]
) -> None:
    assert "UNTRAINED" in server.log()
    info = httpx.get(f"{server.base_url}/v1/model").json()
    assert info["trained"] is False and info["warning"]
    response = _post(server, variants["kitti.jpg"])
    assert response.headers["x-mrm-model-trained"] == "false" and response.headers["x-mrm-warning"]


def test_cold_start_to_ready_is_under_30_s(tmp_path: Path, model_path: Path) -> None:
    start = time.monotonic()
    proc = start_server(tmp_path, "--model", str(model_path))
    try:
        proc.wait_until("/readyz", 200, timeout_s=30)
        cold_start_s = time.monotonic() - start
        info = httpx.get(f"{proc.base_url}/v1/model").json()
    finally:
        assert proc.stop() == -signal.SIGTERM  # graceful, then uvicorn re-raises the signal it caught
    print(f"cold start to /readyz 200: {cold_start_s:.2f} s on {info['provider']}")
    assert cold_start_s < 30


def test_environment_settings_and_a_missing_model(tmp_path: Path) -> None:
    port = free_port()
    env = {"MRM_HOST": "127.0.0.1", "MRM_PORT": str(port), "MRM_MODEL_PATH": str(tmp_path / "none.onnx")}
    log_path = tmp_path / "serve.log"
    with log_path.open("wb") as log:
        process = subprocess.Popen(
            [str(SERVE)], stdout=log, stderr=subprocess.STDOUT, env={**os.environ, **env}
        )
    proc = ServerProcess(process, f"http://127.0.0.1:{port}", log_path)
    try:
        proc.wait_until("/healthz", 200)
        response = proc.wait_until("/readyz", 503)
        deadline = time.monotonic() + 10
        while "not found" not in response.json()["detail"] and time.monotonic() < deadline:
            response = httpx.get(f"{proc.base_url}/readyz")
        assert response.json()["detail"] == "model not loaded: model file not found: none.onnx"
        depth = httpx.post(f"{proc.base_url}/v1/depth", content=b"x")
        assert depth.status_code == 503 and "not found" in depth.json()["detail"]
    finally:
        assert proc.stop() == -signal.SIGTERM
    assert "model file not found" in proc.log()


def test_sigterm_lets_the_in_flight_request_finish(
    tmp_path: Path, model_path: Path, variants: dict[str, Variant]
) -> None:
    proc = start_server(tmp_path, "--model", str(model_path), "--provider", "cpu")
    proc.wait_until("/readyz", 200)
    data = variants["kitti.png"].path.read_bytes()
    first_half_sent, release = threading.Event(), threading.Event()

    def slow_body() -> Iterator[bytes]:
        yield data[: len(data) // 2]
        first_half_sent.set()
        assert release.wait(timeout=30)
        yield data[len(data) // 2 :]

    result: dict[str, httpx.Response] = {}

    def client() -> None:
        result["response"] = httpx.post(
            f"{proc.base_url}/v1/depth",
            content=slow_body(),
            headers={"content-type": "image/png"},
            timeout=60,
        )

    thread = threading.Thread(target=client)
    thread.start()
    try:
        assert first_half_sent.wait(timeout=30)
        time.sleep(0.3)  # the server has the request's headers and half its body
        proc.process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 10
        while "Shutting down" not in proc.log() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "Shutting down" in proc.log()
        with pytest.raises(httpx.TransportError):  # no new connections once shutdown started
            httpx.get(f"{proc.base_url}/healthz", timeout=2)
        assert proc.process.poll() is None  # still serving the in-flight request
        release.set()
        thread.join(timeout=60)
        response = result["response"]
        assert response.status_code == 200
        assert Image.open(io.BytesIO(response.content)).size == (1242, 375)
        assert proc.process.wait(timeout=30) == -signal.SIGTERM
    finally:
        release.set()
        proc.stop()
    assert "Finished server process" in proc.log()
