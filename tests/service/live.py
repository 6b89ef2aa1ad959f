"""Helpers for the hardening tests: the app under real uvicorn in a thread, raw sockets, metrics."""

from __future__ import annotations

import io
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import uvicorn
from PIL import Image

from service.engine.session import DepthSession
from service.http.app import create_app, load_configured_session
from service.http.server import uvicorn_config
from service.settings import Settings
from tests.service.conftest import free_port


@dataclass
class LiveApp:
    """`create_app(settings)` served by uvicorn (with `mrm-serve`'s configuration) on 127.0.0.1."""

    server: uvicorn.Server
    thread: threading.Thread
    port: int

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def stop(self, timeout_s: float = 30.0) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=timeout_s)


@contextmanager
def live_app(
    settings: Settings, session_loader: Callable[[Settings], DepthSession] = load_configured_session
) -> Iterator[LiveApp]:
    port = free_port()
    settings = settings.model_copy(update={"host": "127.0.0.1", "port": port})
    server = uvicorn.Server(uvicorn_config(create_app(settings, session_loader=session_loader), settings))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started and time.monotonic() < deadline:
        time.sleep(0.02)
    assert server.started, "uvicorn did not start"
    live = LiveApp(server, thread, port)
    try:
        yield live
    finally:
        live.stop()


class Gate:
    """Wraps a session's `predict` so that each call blocks until `release()`; counts the calls."""

    def __init__(self) -> None:
        self.calls = 0
        self.entered = threading.Event()
        self._open = threading.Event()

    def loader(self, settings: Settings) -> DepthSession:
        session = load_configured_session(settings)
        predict = session.predict

        def gated(image: np.ndarray) -> np.ndarray:
            self.calls += 1
            self.entered.set()
            assert self._open.wait(timeout=60)
            return predict(image)

        session.predict = gated  # type: ignore[method-assign]
        return session

    def release(self) -> None:
        self._open.set()


def png_bytes(width: int, height: int, value: int = 0) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(np.full((height, width, 3), value, np.uint8)).save(buffer, format="PNG")
    return buffer.getvalue()


def raw_request(port: int, head: str, body: bytes = b"") -> socket.socket:
    """A socket that has sent `head` (CRLF line ends added) and `body`, left open."""
    sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    sock.sendall(head.replace("\n", "\r\n").encode("latin-1") + body)
    return sock


def read_all(sock: socket.socket, timeout_s: float = 10.0) -> bytes:
    """Everything the server sends until it closes the connection (or `timeout_s`)."""
    sock.settimeout(timeout_s)
    chunks = []
    try:
        while chunk := sock.recv(65536):
            chunks.append(chunk)
    except (TimeoutError, ConnectionResetError):
        pass
    return b"".join(chunks)


def metric_value(text: str, prefix: str) -> float:
    """The sum of every sample in Prometheus `text` whose line starts with `prefix`."""
    return sum(float(line.rsplit(" ", 1)[1]) for line in text.splitlines() if line.startswith(prefix))


def wait_for(predicate: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def model_settings(model_path: Path, **overrides: object) -> Settings:
    return Settings(model_path=model_path, provider="cpu", threads=1, **overrides)  # type: ignore[arg-type]
