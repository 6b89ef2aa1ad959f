"""Regression tests of what an attacker's or a heavy user's probes broke, each against a real `mrm-serve`:
numeric parameters (one range each, never NaN or Infinity in an answer, no NumPy warning in the log), output
caps on the real encoding, v2's 503s, v2's parser edges, compression, redirects, and the docs page's policy."""

from __future__ import annotations

import base64
import hashlib
import json
import socket
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from service.http.docs import SRI
from service.maps.codec import encode_png16
from service.maps.pointcloud import Intrinsics, point_cloud
from service.maps.quantity import disparity_to_depth
from service.params import FOCAL_PX, MAX_DEPTH_M, PRINCIPAL_POINT_PX
from tests.conftest import ModuleDir
from tests.service.conftest import ServerProcess, ready_server, start_server
from tests.service.live import png_bytes, read_all

MODEL_URL = "/v2/models/monoresmatch/infer"
SMALL_PNG = png_bytes(40, 24, value=90)


def strict_json(text: str | bytes) -> Any:
    """`json.loads` that refuses NaN, Infinity and -Infinity (not JSON, though Python writes them)."""

    def refuse(name: str) -> None:
        raise AssertionError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def server(module_dir: ModuleDir, model_path: Path) -> Iterator[ServerProcess]:
    """`mrm-serve` with JSON logs (a stray stderr line breaks them) and a 64 KiB output cap."""
    with ready_server(
        module_dir("probes"),
        *("--model", str(model_path), "--provider", "cpu", "--threads", "1"),
        env={"MRM_LOG_FORMAT": "json", "MRM_MAX_OUTPUT_BYTES": str(64 * 1024)},
    ) as proc:
        yield proc


def _log_is_json(server: ServerProcess) -> None:
    for line in server.log().splitlines():
        if line.strip():
            strict_json(line)  # a NumPy RuntimeWarning on stderr would be a bare text line


def _raw_tensor(height: int, width: int, **extra: Any) -> dict[str, Any]:
    data = np.full((height, width, 3), 100, np.uint8).ravel().tolist()
    tensor = {"name": "image", "datatype": "UINT8", "shape": [1, height, width, 3], "data": data}
    return {"inputs": [tensor], **extra}


def _infer(server: ServerProcess, document: dict[str, Any], **kwargs: Any) -> httpx.Response:
    return httpx.post(server.base_url + MODEL_URL, json=document, timeout=60, **kwargs)


# numeric parameters: one range each, finite answers


@pytest.mark.parametrize("focal", [1e38, 1e300, 1e10, 1e-46, 0.001, -1.0, 0])
def test_v2_focal_px_outside_its_range_is_400_naming_the_range(server: ServerProcess, focal: float) -> None:
    document = _raw_tensor(16, 16, parameters={"quantity": "depth", "focal_px": focal})
    response = _infer(server, document)
    assert response.status_code == 400, response.text
    error = strict_json(response.text)["error"]
    assert "focal_px" in error and FOCAL_PX.describe() in error
    _log_is_json(server)


@pytest.mark.parametrize("focal", [FOCAL_PX.low, FOCAL_PX.high])
def test_v2_depth_at_the_ends_of_the_focal_range_is_strict_json(server: ServerProcess, focal: float) -> None:
    document = _raw_tensor(16, 16, parameters={"quantity": "depth", "focal_px": focal})
    response = _infer(server, document)
    assert response.status_code == 200, response.text
    values = np.asarray(strict_json(response.text)["outputs"][0]["data"])
    assert np.all(np.isfinite(values))
    _log_is_json(server)


@pytest.mark.parametrize(
    ("query", "name"),
    [
        ("fx=1e-46", "fx"),
        ("fy=1e-46", "fy"),
        ("fx=2e9", "fx"),
        ("cx=1e300", "cx"),
        ("cy=-1e10", "cy"),
        ("max_depth=1e308", "max_depth"),
        ("max_depth=1e-300", "max_depth"),
        ("focal_px=1e-46", "focal_px"),
    ],
)
def test_v1_ply_parameters_outside_their_range_are_422(server: ServerProcess, query: str, name: str) -> None:
    response = httpx.post(f"{server.base_url}/v1/depth?format=ply&{query}", content=SMALL_PNG, timeout=60)
    assert response.status_code == 422, response.text
    assert name in response.json()["detail"]


def test_v1_ply_at_the_ends_of_every_range_has_finite_points(server: ServerProcess) -> None:
    query = (
        f"format=ply&fx={FOCAL_PX.low}&fy={FOCAL_PX.low}&cx={PRINCIPAL_POINT_PX.high}"
        f"&cy={PRINCIPAL_POINT_PX.low}&max_depth={MAX_DEPTH_M.high}"
    )
    response = httpx.post(f"{server.base_url}/v1/depth?{query}", content=SMALL_PNG, timeout=60)
    assert response.status_code == 200, response.text
    body = response.content.partition(b"end_header\n")[2]
    vertices = np.frombuffer(body, dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)])
    assert len(vertices) == int(response.headers["x-mrm-points"])
    assert np.all(np.isfinite(vertices["xyz"]))
    _log_is_json(server)


# output caps on the real encoding


def test_v2_json_output_is_measured_not_estimated(server: ServerProcess) -> None:
    """64 KiB hold 64x64 values at 16 bytes each (what the old estimate allowed), not as Python writes them."""
    cap = 64 * 1024
    small = _infer(server, _raw_tensor(32, 32))
    assert small.status_code == 200 and len(small.content) <= cap
    response = _infer(server, _raw_tensor(64, 64))
    if response.status_code == 200:
        assert len(response.content) <= cap
    else:
        assert response.status_code == 413
        assert "max_output_bytes=65536" in strict_json(response.text)["error"]


def test_a_non_ascii_v2_id_is_echoed_as_utf8_and_bounded(server: ServerProcess) -> None:
    echoed = _infer(server, _raw_tensor(16, 16, id="é" * 200))
    assert echoed.status_code == 200
    assert strict_json(echoed.text)["id"] == "é" * 200
    assert "é".encode() * 200 in echoed.content  # UTF-8, not six bytes of \\u00e9 per character
    too_long = _infer(server, _raw_tensor(16, 16, id="x" * 10_000))
    assert too_long.status_code == 400 and "id" in strict_json(too_long.text)["error"]
    assert len(too_long.content) < 1000


# v2 parser edges


def test_v2_uint8_data_refuses_json_booleans(server: ServerProcess) -> None:
    document = _raw_tensor(16, 16)
    document["inputs"][0]["data"][5] = True
    response = _infer(server, document)
    assert response.status_code == 400 and "UINT8" in strict_json(response.text)["error"]


@pytest.mark.parametrize("length", ["+{n}", "{n}.0", "0x10", "-0", "1_{n}", "{n} 0"])
def test_v2_header_length_is_plain_digits_only(server: ServerProcess, length: str) -> None:
    header = json.dumps(_raw_tensor(16, 16)).encode()
    response = httpx.post(
        server.base_url + MODEL_URL,
        content=header,
        headers={"Inference-Header-Content-Length": length.format(n=len(header))},
        timeout=60,
    )
    assert response.status_code == 400, response.text
    assert "Inference-Header-Content-Length" in strict_json(response.text)["error"]


def test_v2_errors_quoting_the_input_are_cut_to_one_short_line(server: ServerProcess) -> None:
    document = _raw_tensor(16, 16)
    document["inputs"][0]["name"] = "x\n" * 50_000
    response = _infer(server, document)
    assert response.status_code == 400
    error = strict_json(response.text)["error"]
    assert len(error) <= 500 and "\n" not in error and error.endswith("...")


def test_a_compressed_body_is_415_on_v1_and_v2(server: ServerProcess) -> None:
    gzip = {"Content-Encoding": "gzip"}
    v1 = httpx.post(f"{server.base_url}/v1/depth", content=SMALL_PNG, headers=gzip, timeout=60)
    assert v1.status_code == 415 and "Content-Encoding" in v1.json()["detail"]
    v2 = httpx.post(server.base_url + MODEL_URL, content=b"{}", headers=gzip, timeout=60)
    assert v2.status_code == 415 and "Content-Encoding" in strict_json(v2.text)["error"]
    plain = httpx.post(
        f"{server.base_url}/v1/depth", content=SMALL_PNG, headers={"Content-Encoding": "identity"}
    )
    assert plain.status_code == 200


def test_no_redirect_reflects_the_host_header(server: ServerProcess) -> None:
    for path in ("/static", "/v2/", "/v1/depth/", "/readyz/"):
        response = httpx.get(server.base_url + path, headers={"Host": "evil.example"}, timeout=10)
        assert "evil.example" not in response.headers.get("location", ""), path
        assert response.status_code == 404, path


# 503 without a model (loading or failed: the same answer path)


def test_v2_without_a_model_is_503_with_retry_after(tmp_path: Path) -> None:
    proc = start_server(tmp_path, "--model", str(tmp_path / "absent.onnx"))
    try:
        response = proc.wait_until("/v2/health/ready", 503)
        assert int(response.headers["retry-after"]) >= 1
        infer = proc.wait_until(MODEL_URL.removesuffix("/infer"), 503)
        assert int(infer.headers["retry-after"]) >= 1 and "error" in strict_json(infer.text)
    finally:
        proc.stop()


# the docs page


def test_docs_are_off_by_default(server: ServerProcess) -> None:
    assert httpx.get(server.base_url + "/docs").status_code == 404
    assert httpx.get(server.base_url + "/openapi.json").status_code == 200


def test_docs_pages_pin_their_scripts_by_integrity_under_a_policy(tmp_path: Path, model_path: Path) -> None:
    with ready_server(
        tmp_path, "--model", str(model_path), "--provider", "cpu", env={"MRM_DOCS": "true"}
    ) as proc:
        for path in ("/docs", "/redoc"):
            response = httpx.get(proc.base_url + path, timeout=10)
            assert response.status_code == 200
            policy = response.headers["content-security-policy"]
            assert "default-src 'none'" in policy and "frame-ancestors 'none'" in policy
            page = response.text
            for url, digest in SRI.items():
                if url in page:
                    assert (
                        f'src="{url}" integrity="{digest}"' in page
                        or f'href="{url}" integrity="{digest}"' in page
                    )
            assert page.count("integrity=") == page.count("https://")
        swagger = httpx.get(proc.base_url + "/docs", timeout=10)
        inline = swagger.text.rsplit("<script>", 1)[1].split("</script>", 1)[0]
        digest = base64.b64encode(hashlib.sha256(inline.encode()).digest()).decode()
        assert f"'sha256-{digest}'" in swagger.headers["content-security-policy"]


def test_v2_bytes_input_with_huge_base64_error_stays_short(server: ServerProcess) -> None:
    document = {
        "inputs": [{"name": "image_bytes", "datatype": "BYTES", "shape": [1], "data": ["!" * 100_000]}]
    }
    response = _infer(server, document)
    assert response.status_code == 400 and len(strict_json(response.text)["error"]) <= 500


# the header cap, however the head arrives


def _head(header_bytes: int, path: str = "/healthz") -> bytes:
    return (f"GET {path} HTTP/1.1\r\nHost: x\r\nX-Big: {'a' * header_bytes}\r\n\r\n").encode("ascii")


def _status_line(sock: socket.socket) -> bytes:
    return read_all(sock, timeout_s=10).split(b"\r\n", 1)[0]


@pytest.mark.parametrize("size", [20 * 1024, 100 * 1024, 400 * 1024])
def test_a_head_over_the_cap_in_one_write_is_431(server: ServerProcess, size: int) -> None:
    port = server.port
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(_head(size))
        assert _status_line(sock) == b"HTTP/1.1 431 Request Header Fields Too Large"


def test_a_head_over_the_cap_in_many_small_writes_is_431(server: ServerProcess) -> None:
    port = server.port
    head = _head(40 * 1024)
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        try:
            for start in range(0, len(head), 1000):
                sock.sendall(head[start : start + 1000])
        except (BrokenPipeError, ConnectionResetError):
            pass  # the server answered and closed before the last pieces: the answer is still there to read
        assert _status_line(sock) == b"HTTP/1.1 431 Request Header Fields Too Large"


def test_a_head_under_the_cap_is_served_and_keep_alive_counts_each_head(server: ServerProcess) -> None:
    port = server.port
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        for _ in range(3):  # three heads of 10 KiB on one connection: each under the cap, together over it
            sock.sendall(_head(10 * 1024))
            answer = b""
            while not answer.endswith(b"}"):
                answer += sock.recv(65536)
            assert answer.startswith(b"HTTP/1.1 200 OK"), answer


def test_extreme_maps_encode_without_numpy_warnings() -> None:
    """Warnings would reach stderr (and break MRM_LOG_FORMAT=json): the arithmetic is silent and finite."""
    tiny = np.full((4, 4), 1e-44, np.float32)  # a subnormal disparity: depth overflows float32
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        png = encode_png16(np.full((4, 4), 3e38, np.float32))
        depth = disparity_to_depth(tiny, FOCAL_PX.high, 0.54)
        camera = Intrinsics(FOCAL_PX.high, FOCAL_PX.high, 0.0, 0.0)
        points = point_cloud(tiny, np.zeros((4, 4, 3), np.uint8), camera, 0.54, MAX_DEPTH_M.high)
    assert png.startswith(b"\x89PNG")
    assert np.all(depth == 0)  # invalid, not inf
    assert len(points) == 0  # past any max_depth


@pytest.mark.parametrize(("path", "key"), [("/v1/model", "detail"), ("/v2/health/ready", "error")])
def test_the_431_body_has_the_protocols_error_field(server: ServerProcess, path: str, key: str) -> None:
    port = server.port
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(_head(30 * 1024, path))
        answer = read_all(sock, timeout_s=10)
    assert answer.startswith(b"HTTP/1.1 431 ")
    assert "max_header_bytes" in strict_json(answer.partition(b"\r\n\r\n")[2])[key]
