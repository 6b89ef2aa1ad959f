"""benchmarks/scaling.py: the round-robin balancer spreads connections over its backends, and a whole run (real
`mrm-serve` replicas on a stand-in graph with the export's contract) gives a table whose figures add up."""

from __future__ import annotations

import contextlib
import io
import json
import threading
from collections.abc import Iterator
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx
import pytest

from benchmarks import scaling
from tests.tiny_onnx import write_tiny_model


class _Name(BaseHTTPRequestHandler):
    def do_GET(self) -> None:
        body = str(self.server.server_address[1]).encode()
        self.send_response(200)
        self.send_header("content-length", str(len(body)))
        self.send_header("connection", "close")
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *_: object) -> None:
        pass


@pytest.fixture()
def backends() -> Iterator[list[int]]:
    servers = [ThreadingHTTPServer(("127.0.0.1", 0), _Name) for _ in range(3)]
    threads = [threading.Thread(target=s.serve_forever, daemon=True) for s in servers]
    for thread in threads:
        thread.start()
    try:
        yield [int(s.server_address[1]) for s in servers]
    finally:
        for server in servers:
            server.shutdown()
            server.server_close()


def test_the_proxy_hands_connections_to_the_backends_in_turn(backends: list[int]) -> None:
    with scaling.RoundRobinProxy(backends) as proxy:
        answers = [
            int(
                httpx.get(f"http://127.0.0.1:{proxy.port}/", headers={"connection": "close"}, timeout=10).text
            )
            for _ in range(7)
        ]
    assert answers == [*backends, *backends, backends[0]]


@pytest.mark.slow
def test_a_small_run_reports_every_point(tmp_path: Path) -> None:
    model = write_tiny_model(tmp_path / "standin.onnx", (64, 128), flip=False)
    out = io.StringIO()
    argv = [
        "--model",
        str(model),
        "--replicas",
        "1,2",
        "--clients",
        "1,3",
        "--cores",
        "2",
        "--duration-s",
        "1",
    ]
    with contextlib.redirect_stdout(out):
        status = scaling.main([*argv, "--provider", "cpu", "--json", str(tmp_path / "points.json")])
    assert status == 0
    points = json.loads((tmp_path / "points.json").read_text())["points"]
    assert [(p["replicas"], p["threads"], p["clients"]) for p in points] == [
        (1, 2, 1),
        (1, 2, 3),
        (2, 1, 1),
        (2, 1, 3),
    ]
    for point in points:
        assert point["frames"] > 0 and point["errors"] == 0 and 0 < point["p50_s"] <= point["p99_s"]
        assert point["frames_per_s"] == pytest.approx(point["frames"] / point["wall_s"])
        assert 20 < point["peak_rss_mib"] < 4096
    table = out.getvalue().splitlines()
    assert len(table) == 2 + len(points) and table[2].startswith("| 1 x 2 | 1 |") and "1.00x" in table[2]
