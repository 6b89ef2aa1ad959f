"""Regression tests of the service's hardening: memory bounds, connection limits and timeouts, clients that
leave, error bodies, metric labels, shutdown, readiness details, docs, the CLI's exit status.

Each runs in seconds: small images with large declared sizes, a handful of sockets, short timeouts.
"""

from __future__ import annotations

import errno
import json
import logging
import resource
import signal
import socket
import struct
import subprocess
import threading
import time
import zlib
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

import service.http.routes.depth as routes_depth
from service.engine.limiter import InferenceLimiter
from service.engine.session import DepthSession
from service.errors import CorruptImageError
from service.http.app import create_app
from service.http.server import ResourceErrorFilter, connection_cap
from service.maps.codec import decode_image
from service.settings import Settings
from tests.conftest import ModuleDir
from tests.service.conftest import (
    SERVE,
    ServerProcess,
    png_bomb_header,
    ready_server,
    start_server,
    wait_ready,
)
from tests.service.live import (
    Gate,
    live_app,
    metric_value,
    model_settings,
    png_bytes,
    raw_request,
    read_all,
    wait_for,
)

SMALL_PNG = png_bytes(64, 48, value=90)


@pytest.fixture(scope="module")
def client(model_path: Path) -> Iterator[TestClient]:
    settings = model_settings(model_path, max_output_bytes=1024 * 1024)
    with TestClient(create_app(settings)) as test_client:
        wait_ready(test_client)
        yield test_client


@pytest.fixture(scope="module")
def guarded(module_dir: ModuleDir, model_path: Path) -> Iterator[ServerProcess]:
    """`mrm-serve` with short header/body/keep-alive timeouts and a cap of 8 connections."""
    env = {
        "MRM_HEADER_TIMEOUT_S": "1.5",
        "MRM_BODY_TIMEOUT_S": "1.5",
        "MRM_KEEP_ALIVE_TIMEOUT_S": "1",
        "MRM_MAX_CONNECTIONS": "8",
    }
    with ready_server(
        module_dir("guarded"), "--model", str(model_path), "--provider", "cpu", env=env
    ) as proc:
        yield proc


# 1. memory: decode, infer and encode under the admission bound; capped npy/json answers


def test_decode_infer_encode_run_at_most_max_concurrency_at_once(
    model_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    active, peak, lock = 0, 0, threading.Lock()
    process = routes_depth._process

    def counting(*args: object) -> object:
        nonlocal active, peak
        with lock:
            active += 1
            peak = max(peak, active)
        try:
            time.sleep(0.05)  # widen the window in which two decodes would overlap
            return process(*args)  # type: ignore[arg-type]
        finally:
            with lock:
                active -= 1

    monkeypatch.setattr(routes_depth, "_process", counting)
    with live_app(model_settings(model_path, max_concurrency=1, queue_size=6)) as live:
        assert wait_for(lambda: httpx.get(f"{live.base_url}/readyz").status_code == 200, 60)
        results: list[int] = []

        def post() -> None:
            response = httpx.post(f"{live.base_url}/v1/depth", content=png_bytes(600, 400), timeout=60)
            results.append(response.status_code)

        threads = [threading.Thread(target=post) for _ in range(6)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=60)
    assert results.count(200) == 6, results
    assert peak == 1


@pytest.mark.parametrize(
    ("fmt", "size"), [("json", (3000, 3000)), ("npy", (3000, 3000)), ("npy", (1242, 375))]
)
def test_npy_and_json_answers_over_max_output_bytes_are_413_before_decoding(
    client: TestClient, fmt: str, size: tuple[int, int]
) -> None:
    # A 3000x3000 header with no real pixel data: a 413 (not a 400 for the broken body) shows the check
    # comes from the header, before anything is decoded.
    body = png_bomb_header(*size) if size[0] > 2000 else png_bytes(*size)
    response = client.post(f"/v1/depth?format={fmt}", content=body)
    assert response.status_code == 413, response.text
    assert "max_output_bytes=1048576" in response.json()["detail"]
    assert f"{size[0]}x{size[1]}" in response.json()["detail"]


def test_png_answers_are_not_capped_by_max_output_bytes(client: TestClient) -> None:
    response = client.post("/v1/depth?format=png", content=png_bytes(1242, 375))
    assert response.status_code == 200


def test_a_slowloris_client_is_answered_408_and_closed(guarded: ServerProcess) -> None:
    port = guarded.port
    sockets = [raw_request(port, "POST /v1/depth HTTP/1.1\nHost: x\n") for _ in range(5)]
    start = time.monotonic()
    for _ in range(4):  # keep dripping header bytes: each one resets no deadline
        time.sleep(0.3)
        for sock in sockets:
            sock.sendall(b"X")
    answers = [read_all(sock, timeout_s=5) for sock in sockets]
    elapsed = time.monotonic() - start
    for answer in answers:
        assert answer.startswith(b"HTTP/1.1 408"), answer
        assert b"header_timeout_s" in answer
    assert elapsed < 4, elapsed


def test_an_idle_keep_alive_connection_is_closed(guarded: ServerProcess) -> None:
    port = guarded.port
    sock = raw_request(port, "GET /healthz HTTP/1.1\nHost: x\n\n")
    start = time.monotonic()
    answer = read_all(sock, timeout_s=5)
    assert answer.startswith(b"HTTP/1.1 200") and time.monotonic() - start < 4


def test_a_content_length_larger_than_the_body_is_408_after_body_timeout(guarded: ServerProcess) -> None:
    port = guarded.port
    head = "POST /v1/depth HTTP/1.1\nHost: x\nContent-Type: image/png\nContent-Length: 100000\n\n"
    sock = raw_request(port, head, SMALL_PNG)
    start = time.monotonic()
    answer = read_all(sock, timeout_s=10)
    assert answer.startswith(b"HTTP/1.1 408"), answer
    assert b"body_timeout_s=1.5" in answer and b"connection: close" in answer.lower()
    assert 1.0 < time.monotonic() - start < 5


def test_connections_past_the_cap_are_refused_with_503(guarded: ServerProcess) -> None:
    port = guarded.port
    idle = [socket.create_connection(("127.0.0.1", port), timeout=5) for _ in range(8)]
    try:
        time.sleep(0.2)
        response = httpx.get(f"{guarded.base_url}/healthz", timeout=5)
        assert response.status_code == 503 and response.headers["retry-after"] == "1"
        assert "max_connections" in response.json()["detail"]
    finally:
        for sock in idle:
            sock.close()
    assert wait_for(lambda: httpx.get(f"{guarded.base_url}/healthz", timeout=5).status_code == 200, 5)


def _serve_under_a_low_file_limit(
    tmp_path: Path, model_path: Path, env: dict[str, str] | None = None
) -> ServerProcess:
    """mrm-serve (CPU provider, 2 s header deadline, `env` added) under `ulimit -n 160`, ready."""

    def low_file_limit() -> None:
        resource.setrlimit(resource.RLIMIT_NOFILE, (160, 160))

    settings = {"MRM_PROVIDER": "cpu", "MRM_HEADER_TIMEOUT_S": "2", **(env or {})}
    proc = start_server(tmp_path, "--model", str(model_path), env=settings, preexec_fn=low_file_limit)
    proc.wait_until("/readyz", 200)
    return proc


def _open_sockets(proc: ServerProcess, count: int) -> list[socket.socket]:
    return [socket.create_connection(("127.0.0.1", proc.port), timeout=5) for _ in range(count)]


def test_idle_sockets_under_a_low_file_limit_neither_hang_healthz_nor_flood_the_log(
    tmp_path: Path, model_path: Path
) -> None:
    proc = _serve_under_a_low_file_limit(tmp_path, model_path)
    sockets: list[socket.socket] = []
    try:
        sockets = _open_sockets(proc, 200)
        start = time.monotonic()
        response = httpx.get(f"{proc.base_url}/healthz", timeout=5)
        assert response.status_code in (200, 503) and time.monotonic() - start < 3
        for sock in sockets:
            sock.close()
        assert wait_for(lambda: httpx.get(f"{proc.base_url}/healthz", timeout=5).status_code == 200, 10)
    finally:
        for sock in sockets:
            sock.close()
        proc.stop()
    text = proc.log()
    assert "lowered to" in text  # max_connections fitted to the file limit
    assert text.count("Too many open files") <= 1 and "Traceback" not in text


def test_a_shutdown_right_after_running_out_of_descriptors_logs_no_traceback(
    tmp_path: Path, model_path: Path
) -> None:
    """asyncio retries accept() a second after each failed one, once per failed accept; retries that fire after
    the listening socket closed find fd -1. An upload still arriving keeps the stopping server's loop running
    (here until its 2 s body deadline), so those retries fire; the log still has no traceback."""
    proc = _serve_under_a_low_file_limit(tmp_path, model_path, {"MRM_BODY_TIMEOUT_S": "2"})
    head = "POST /v1/depth HTTP/1.1\nHost: x\nContent-Type: image/png\nContent-Length: 100000\n\n"
    sockets = [raw_request(proc.port, head, SMALL_PNG[:64])]
    try:
        sockets += _open_sockets(proc, 200)
        assert wait_for(lambda: "Too many open files" in proc.log(), 20), "the server never ran out"
        assert proc.stop() == -signal.SIGTERM  # graceful: uvicorn re-raises the signal it caught
    finally:
        for sock in sockets:
            sock.close()
    text = proc.log()
    assert "Traceback" not in text and "Invalid file descriptor" not in text


def test_out_of_descriptor_records_pass_once_per_interval_as_one_line() -> None:
    records: list[logging.LogRecord] = []

    class Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record)

    handler = Collect()
    handler.addFilter(ResourceErrorFilter(interval_s=60))
    logger = logging.getLogger("test.accept")
    logger.addHandler(handler)
    logger.propagate = False
    try:
        error = OSError(errno.EMFILE, "Too many open files")
        for _ in range(1000):
            logger.error("socket.accept() out of system resource\nsocket: <...>", exc_info=error)
        stale = ValueError("Invalid file descriptor: -1")  # as asyncio logs a retry after the socket closed
        logger.error("Exception in callback BaseSelectorEventLoop._start_serving(<function>)", exc_info=stale)
        logger.error("an unrelated error")
        logger.error("Exception in callback Other.callback()", exc_info=stale)
    finally:
        logger.removeHandler(handler)
    assert len(records) == 3 and records[2].exc_info is not None  # other ValueErrors keep their traceback
    first = records[0]
    assert first.exc_info is None and "\n" not in first.getMessage()
    assert "Too many open files" in first.getMessage()


def test_the_connection_cap_fits_the_file_limit() -> None:
    settings = Settings(max_connections=1000, max_concurrency=1, queue_size=8)
    assert connection_cap(settings, fd_soft_limit=256) == 256 - 64 - 9
    assert connection_cap(settings, fd_soft_limit=100_000) == 1000
    assert connection_cap(settings, fd_soft_limit=10) == 1


# 3. and 4. clients that leave: logged once at INFO, counted as 499, never run


def test_a_disconnect_mid_upload_is_one_info_line_and_a_499(guarded: ServerProcess) -> None:
    port = guarded.port
    before = metric_value(
        httpx.get(f"{guarded.base_url}/metrics").text, 'mrm_http_requests_total{method="POST"'
    )
    log_start = len(guarded.log())
    head = "POST /v1/depth HTTP/1.1\nHost: x\nContent-Type: image/png\nContent-Length: 100000\n\n"
    raw_request(port, head, SMALL_PNG).close()

    def counted() -> bool:
        text = httpx.get(f"{guarded.base_url}/metrics").text
        return (
            metric_value(text, 'mrm_http_requests_total{method="POST",route="/v1/depth",status="499"}') >= 1
        )

    assert wait_for(counted, 5)
    after = metric_value(
        httpx.get(f"{guarded.base_url}/metrics").text, 'mrm_http_requests_total{method="POST"'
    )
    assert after - before == 1
    new_log = guarded.log()[log_start:]
    lines = [line for line in new_log.splitlines() if "disconnected" in line]
    assert len(lines) == 1 and " INFO " in lines[0], new_log
    # no 500 in an access line (a bare "500" could be part of a random request id)
    assert "Traceback" not in new_log and '" 500' not in new_log


def test_requests_whose_client_left_while_queued_are_not_run(model_path: Path) -> None:
    gate = Gate()
    settings = model_settings(model_path, max_concurrency=1, queue_size=8, warmup_runs=0)
    with live_app(settings, gate.loader) as live:
        assert wait_for(lambda: httpx.get(f"{live.base_url}/readyz").status_code == 200, 60)
        head = (
            f"POST /v1/depth HTTP/1.1\nHost: x\nContent-Type: image/png\nContent-Length: {len(SMALL_PNG)}\n\n"
        )
        first = raw_request(live.port, head, SMALL_PNG)
        assert gate.entered.wait(timeout=30)
        for _ in range(4):  # queued behind the first, then abandoned
            raw_request(live.port, head, SMALL_PNG).close()
        time.sleep(0.5)
        gate.release()
        assert read_all(first, timeout_s=30).startswith(b"HTTP/1.1 200")

        def abandoned() -> float:
            text = httpx.get(f"{live.base_url}/metrics").text
            return metric_value(text, 'mrm_http_requests_total{method="POST",route="/v1/depth",status="499"}')

        assert wait_for(lambda: abandoned() == 4, 10), abandoned()
    assert gate.calls == 1


# 5. every error is JSON with a string detail


@pytest.mark.parametrize(
    ("method", "path", "status"),
    [
        ("POST", "/v1/depth?quantity=x", 422),
        ("POST", "/v1/depth?format=gif&quantity=x", 422),
        ("GET", "/nowhere", 404),
        ("PUT", "/v1/depth", 405),
    ],
)
def test_every_error_has_a_string_detail(client: TestClient, method: str, path: str, status: int) -> None:
    response = client.request(method, path, content=SMALL_PNG)
    assert response.status_code == status
    assert response.headers["content-type"] == "application/json"
    detail = response.json()["detail"]
    assert isinstance(detail, str) and detail


def test_the_422_detail_names_the_parameter(client: TestClient) -> None:
    detail = client.post("/v1/depth?quantity=x", content=SMALL_PNG).json()["detail"]
    assert detail.startswith("query.quantity:") and "disparity" in detail


# 6. bounded metric labels


def test_unknown_methods_are_one_label(client: TestClient) -> None:
    for method in ("BREW", "FOO", "X-" + "A" * 40):
        client.request(method, "/v1/depth")
        client.request(method, "/random/path")
    text = client.get("/metrics").text
    assert 'method="other"' in text
    assert "BREW" not in text and "FOO" not in text and "/random/path" not in text


# 7. smaller contract fixes


@pytest.mark.parametrize("value", ["inf", "-inf", "1e400", "nan", "Infinity", "1e10"])
def test_non_finite_or_absurd_focal_lengths_are_422(client: TestClient, value: str) -> None:
    response = client.post(f"/v1/depth?quantity=depth&focal_px={value}", content=SMALL_PNG)
    assert response.status_code == 422
    assert "focal_px" in response.json()["detail"]


def test_a_request_outliving_the_shutdown_grace_gets_a_json_503(model_path: Path) -> None:
    gate = Gate()
    settings = model_settings(model_path, shutdown_timeout_s=1, warmup_runs=0)
    result: dict[str, httpx.Response] = {}
    with live_app(settings, gate.loader) as live:
        assert wait_for(lambda: httpx.get(f"{live.base_url}/readyz").status_code == 200, 60)

        def post() -> None:
            result["response"] = httpx.post(f"{live.base_url}/v1/depth", content=SMALL_PNG, timeout=30)

        thread = threading.Thread(target=post)
        thread.start()
        assert gate.entered.wait(timeout=30)
        live.server.should_exit = True
        thread.join(timeout=30)
        gate.release()
    response = result["response"]
    assert response.status_code == 503
    assert response.headers["content-type"] == "application/json"
    assert response.headers["retry-after"] == "1"
    assert "shutdown" in response.json()["detail"]


def test_503_while_loading_or_after_a_failed_load_has_a_retry_after(model_path: Path) -> None:
    release = threading.Event()

    def slow_failing_loader(settings: Settings) -> DepthSession:
        assert release.wait(timeout=60)
        raise RuntimeError("never loads")

    with TestClient(create_app(model_settings(model_path), session_loader=slow_failing_loader)) as loading:
        for response in (loading.post("/v1/depth", content=SMALL_PNG), loading.get("/readyz")):
            assert response.status_code == 503 and 1 <= int(response.headers["retry-after"]) <= 30
            assert "loading" in response.json()["detail"]
        release.set()
        assert wait_for(lambda: "not loaded" in loading.get("/readyz").json()["detail"])
        response = loading.post("/v1/depth", content=SMALL_PNG)
        assert response.status_code == 503 and response.headers["retry-after"] == "60"
        assert response.json()["detail"] == "model not loaded: RuntimeError (details in the server log)"


def test_retry_after_before_any_request_comes_from_the_warm_up() -> None:
    limiter = InferenceLimiter(max_concurrency=1, queue_size=2, timeout_s=30)
    assert limiter.retry_after_s() == 1  # no estimate: 1 s assumed
    limiter.estimate_run_s(2.5)
    assert limiter.retry_after_s() == 3  # nothing admitted: one run, rounded up
    limiter.close()


def test_the_warm_up_seeds_retry_after(client: TestClient) -> None:
    state = client.app.state.service  # type: ignore[attr-defined]
    assert state.session.warmup_run_s is not None and state.session.warmup_run_s > 0


def test_readyz_names_the_broken_file_and_not_its_path(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(b"\x08\x07not a protobuf at all" * 100)
    with TestClient(create_app(Settings(model_path=broken, provider="cpu"))) as app:
        assert wait_for(lambda: "not loaded" in app.get("/readyz").json()["detail"])
        response = app.get("/readyz")
    detail = response.json()["detail"]
    assert response.status_code == 503 and int(response.headers["retry-after"]) >= 1
    assert "broken.onnx" in detail and str(tmp_path) not in detail and "ONNXRuntimeError" not in detail
    assert len(detail) < 200
    assert str(broken) in caplog.text  # the whole story is in the log


def _png_with_huge_text_chunk() -> bytes:
    def chunk(kind: bytes, payload: bytes) -> bytes:
        return (
            struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))
        )

    png = png_bytes(32, 32)
    ztxt = chunk(b"zTXt", b"comment\x00\x00" + zlib.compress(b"a" * (8 * 1024 * 1024)))
    return png[:33] + ztxt + png[33:]  # after the signature and IHDR


def test_corrupt_images_do_not_expose_decoder_internals(client: TestClient) -> None:
    data = _png_with_huge_text_chunk()
    with pytest.raises(CorruptImageError) as raised:
        decode_image(data, max_pixels=10**6)
    assert "MAX_TEXT_CHUNK" not in raised.value.detail and "Plugin" not in raised.value.detail
    response = client.post("/v1/depth", content=data)
    assert response.status_code == 400
    assert "MAX_TEXT_CHUNK" not in response.text and "Plugin" not in response.text


def test_docs_are_pinned_and_can_be_turned_off(model_path: Path) -> None:
    with TestClient(create_app(Settings(model_path=model_path, docs=True))) as docs:
        page = docs.get("/docs").text
        assert "swagger-ui-dist@5.17.14/" in page and "swagger-ui-dist@5/" not in page
        assert "redoc@2.1.5/" in docs.get("/redoc").text
    with TestClient(create_app(Settings(model_path=model_path, docs=False))) as no_docs:
        assert no_docs.get("/docs").status_code == 404 and no_docs.get("/redoc").status_code == 404
        assert no_docs.get("/openapi.json").status_code == 200


def test_a_port_in_use_exits_1_with_one_line(tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        done = subprocess.run(
            [str(SERVE), "--host", "127.0.0.1", "--port", str(port), "--model", str(tmp_path / "m.onnx")],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert done.returncode == 1, done.stderr
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("mrm-serve: error: could not start on 127.0.0.1:")


def test_the_detail_of_every_documented_error_is_a_string(client: TestClient) -> None:
    schema = client.get("/openapi.json").json()
    for path, operations in schema["paths"].items():
        for operation in operations.values():
            for status, response in operation.get("responses", {}).items():
                if status.startswith(("4", "5")):
                    ref = response["content"]["application/json"]["schema"]["$ref"]
                    model = schema["components"]["schemas"][ref.rsplit("/", 1)[1]]
                    # the Open Inference Protocol's own error object is {"error": "..."}
                    key = "error" if path.startswith("/v2") else "detail"
                    assert model["properties"][key]["type"] == "string", (path, status)
    assert isinstance(json.loads(client.post("/v1/depth?quantity=x", content=b"").text)["detail"], str)
