"""Fixtures for the service tests: a tiny ONNX model with the export's contract, real images and their variants,
real servers. Nothing here needs torch, `model` or `export`: these tests run with only the `serve` and `dev`
extras installed (the Docker image's environment; scripts/test.sh checks it). The real export is served in
tests/export/test_served_export.py."""

from __future__ import annotations

import io
import os
import signal
import socket
import struct
import subprocess
import sys
import time
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import onnxruntime as ort
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from tests.conftest import DATA, KITTI_LEFT, REPO, ModuleDir
from tests.tiny_onnx import write_tiny_model

NET_SIZE = (128, 256)  # the network input the model's metadata declares (the warm-up runs at it)
KITTI_OBJECT_IMAGES = DATA / "kitti_object_lidar_sample" / "training" / "image_2"
#: The odd-but-valid image variants written by `variants` (beyond the plain KITTI PNG and the object frames).
ODD_VALID_IMAGES = (
    "kitti.jpg",
    "kitti.webp",
    "kitti.bmp",
    "kitti.tiff",
    "kitti_rgb16.png",
    "kitti_grey16.png",
    "kitti_grey.png",
    "kitti_palette.png",
    "kitti_rgba.png",
    "kitti_cmyk.jpg",
    "kitti_exif6.png",
    "kitti_exif8.jpg",
    "small_64x20.png",
)
SERVE = Path(sys.executable).with_name("mrm-serve")


@pytest.fixture(scope="session")
def model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """tests/tiny_onnx.py's graph (untrained metadata, 128x256 network input, flip on) as an ONNX file."""
    return write_tiny_model(tmp_path_factory.mktemp("model") / "monoresmatch.onnx", NET_SIZE, flip=True)


@pytest.fixture(scope="session")
def reference_session(model_path: Path) -> ort.InferenceSession:
    """The same model through a plain onnxruntime CPU session: the independent reference for numbers."""
    return ort.InferenceSession(str(model_path), providers=["CPUExecutionProvider"])


def reference_disparity(session: ort.InferenceSession, rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> (H, W) float32 disparity in px, straight from onnxruntime."""
    (disp,) = session.run(["disparity"], {"image": np.ascontiguousarray(rgb)[None]})
    return np.asarray(disp[0], dtype=np.float32)


class ReferenceDisparities:
    """Reference disparity of each variant (by name), computed once."""

    def __init__(self, session: ort.InferenceSession, variants: dict[str, Variant]) -> None:
        self._session, self._variants = session, variants
        self._cache: dict[str, np.ndarray] = {}

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._cache:
            self._cache[name] = reference_disparity(self._session, self._variants[name].expected_rgb)
        return self._cache[name]


@pytest.fixture(scope="session")
def reference(reference_session: ort.InferenceSession, variants: dict[str, Variant]) -> ReferenceDisparities:
    return ReferenceDisparities(reference_session, variants)


@dataclass(frozen=True)
class Variant:
    """An image file written in one format, and the RGB array a correct decoder must return for it."""

    path: Path
    expected_rgb: np.ndarray
    content_type: str

    @property
    def size_hw(self) -> tuple[int, int]:
        return self.expected_rgb.shape[0], self.expected_rgb.shape[1]


def _png_with_exif_orientation(rgb: np.ndarray, orientation: int) -> bytes:
    exif = Image.Exif()
    exif[0x0112] = orientation
    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="PNG", exif=exif.tobytes())
    return buffer.getvalue()


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_chunk(kind: bytes, payload: bytes) -> bytes:
    """One PNG chunk: length, type, payload and its CRC."""
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def png_rgb16(rgb16: np.ndarray) -> bytes:
    """(H, W, 3) uint16 -> a 16-bit colour PNG (Pillow writes none): big-endian samples, filter 0 rows."""
    height, width, _ = rgb16.shape
    rows = rgb16.astype(">u2").reshape(height, width * 3).view(np.uint8)
    raw = np.concatenate([np.zeros((height, 1), np.uint8), rows], axis=1).tobytes()
    ihdr = struct.pack(">IIBBBBB", width, height, 16, 2, 0, 0, 0)  # 16-bit RGB
    return (
        PNG_SIGNATURE
        + png_chunk(b"IHDR", ihdr)
        + png_chunk(b"IDAT", zlib.compress(raw))
        + png_chunk(b"IEND", b"")
    )


def _write_variants(folder: Path) -> dict[str, Variant]:
    rgb = np.asarray(Image.open(KITTI_LEFT).convert("RGB"))
    image = Image.fromarray(rgb)
    variants: dict[str, Variant] = {}

    def add(name: str, data: bytes, expected: np.ndarray, content_type: str) -> None:
        path = folder / name
        path.write_bytes(data)
        variants[name] = Variant(path, expected, content_type)

    def encoded(img: Image.Image, fmt: str, **params: object) -> bytes:
        buffer = io.BytesIO()
        img.save(buffer, format=fmt, **params)
        return buffer.getvalue()

    add("kitti.png", KITTI_LEFT.read_bytes(), rgb, "image/png")
    jpeg = encoded(image, "JPEG", quality=95)
    add("kitti.jpg", jpeg, np.asarray(Image.open(io.BytesIO(jpeg)).convert("RGB")), "image/jpeg")
    add("kitti.webp", encoded(image, "WEBP", lossless=True), rgb, "image/webp")
    add("kitti.bmp", encoded(image, "BMP"), rgb, "image/bmp")
    add("kitti.tiff", encoded(image, "TIFF"), rgb, "image/tiff")
    # 16-bit colour PNG; a decoder keeps the high byte.
    rgb16 = rgb.astype(np.uint16) * 257 + np.arange(rgb.shape[1], dtype=np.uint16)[None, :, None] % 200
    add("kitti_rgb16.png", png_rgb16(rgb16), (rgb16 >> 8).astype(np.uint8), "image/png")
    grey16 = (rgb16[..., 1]).astype(np.uint16)
    add(
        "kitti_grey16.png",
        encoded(Image.fromarray(grey16), "PNG"),
        np.repeat((grey16 >> 8).astype(np.uint8)[..., None], 3, axis=2),
        "image/png",
    )
    grey = np.asarray(image.convert("L"))
    add(
        "kitti_grey.png",
        encoded(Image.fromarray(grey), "PNG"),
        np.repeat(grey[..., None], 3, axis=2),
        "image/png",
    )
    palette_image = image.quantize(colors=64)
    palette = np.asarray(palette_image.getpalette(), dtype=np.uint8).reshape(-1, 3)
    add("kitti_palette.png", encoded(palette_image, "PNG"), palette[np.asarray(palette_image)], "image/png")
    rgba = np.concatenate([rgb, np.full((*rgb.shape[:2], 1), 128, np.uint8)], axis=2)
    add("kitti_rgba.png", encoded(Image.fromarray(rgba), "PNG"), rgb, "image/png")
    cmyk = encoded(image.convert("CMYK"), "JPEG", quality=95)
    add("kitti_cmyk.jpg", cmyk, np.asarray(Image.open(io.BytesIO(cmyk)).convert("RGB")), "image/jpeg")
    # EXIF orientation 6: the stored pixels are shown rotated 90 degrees clockwise.
    add("kitti_exif6.png", _png_with_exif_orientation(rgb, 6), np.rot90(rgb, k=-1), "image/png")
    exif = Image.Exif()
    exif[0x0112] = 8  # shown rotated 90 degrees counter-clockwise
    exif_jpeg = encoded(image, "JPEG", quality=95, exif=exif.tobytes())
    stored = np.asarray(Image.open(io.BytesIO(exif_jpeg)).convert("RGB"))
    add("kitti_exif8.jpg", exif_jpeg, np.rot90(stored, k=1), "image/jpeg")
    small = np.ascontiguousarray(rgb[100:120, 300:364])  # 64 wide, 20 high
    add("small_64x20.png", encoded(Image.fromarray(small), "PNG"), small, "image/png")
    for frame in ("000000", "000001", "000002"):
        source = KITTI_OBJECT_IMAGES / f"{frame}.png"
        add(
            f"kitti_object_{frame}.png",
            source.read_bytes(),
            np.asarray(Image.open(source).convert("RGB")),
            "image/png",
        )
    return variants


@pytest.fixture(scope="session")
def variants(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Variant]:
    """Real KITTI images in every supported format and pixel layout, with their expected RGB."""
    return _write_variants(tmp_path_factory.mktemp("images"))


def png_bomb_header(width: int, height: int) -> bytes:
    """A PNG claiming width x height: signature, IHDR, the start of an IDAT (1 KiB of zeros), no end.

    Pillow identifies it from the header alone; decoding it would need width x height x 3 bytes.
    """
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)  # 8-bit RGB
    return PNG_SIGNATURE + png_chunk(b"IHDR", ihdr) + png_chunk(b"IDAT", zlib.compress(bytes(1024)))


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@dataclass
class ServerProcess:
    """A real `mrm-serve` process on 127.0.0.1, its log on disk."""

    process: subprocess.Popen[bytes]
    base_url: str
    log_path: Path
    _log_handle: object = field(repr=False, default=None)

    @property
    def port(self) -> int:
        return int(self.base_url.rsplit(":", 1)[1])

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def wait_until(self, path: str, status: int, timeout_s: float = 60.0) -> httpx.Response:
        deadline = time.monotonic() + timeout_s
        last: object = None
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise AssertionError(f"mrm-serve exited with {self.process.returncode}:\n{self.log()}")
            try:
                response = httpx.get(self.base_url + path, timeout=5)
                if response.status_code == status:
                    return response
                last = response
            except httpx.TransportError as exc:
                last = exc
            time.sleep(0.05)
        raise AssertionError(f"{path} never gave {status} (last: {last!r}):\n{self.log()}")

    def stop(self, timeout_s: float = 30.0) -> int:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
        return self.process.returncode


def start_server(
    log_dir: Path,
    *args: str,
    env: dict[str, str] | None = None,
    preexec_fn: Callable[[], None] | None = None,
) -> ServerProcess:
    """Start `mrm-serve --host 127.0.0.1 --port <free> ARGS` (`env` added, `preexec_fn` run in the child first,
    e.g. to set a resource limit); does not wait until ready."""
    port = free_port()
    log_path = log_dir / f"mrm-serve-{port}.log"
    handle = log_path.open("wb")
    process = subprocess.Popen(
        [str(SERVE), "--host", "127.0.0.1", "--port", str(port), *args],
        stdout=handle,
        stderr=subprocess.STDOUT,
        env={**os.environ, **(env or {})},
        cwd=REPO,
        preexec_fn=preexec_fn,
    )
    return ServerProcess(process, f"http://127.0.0.1:{port}", log_path, handle)


def wait_ready(client: TestClient, timeout_s: float = 60) -> None:
    """Wait until the app's /readyz is 200 (the model loads in the background at startup); fail after timeout_s."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if client.get("/readyz").status_code == 200:
            return
        time.sleep(0.02)
    raise AssertionError(f"not ready: {client.get('/readyz').json()}")


@contextmanager
def ready_server(log_dir: Path, *args: str, env: dict[str, str] | None = None) -> Iterator[ServerProcess]:
    """`start_server(...)` waited on until /readyz is 200, stopped on exit."""
    proc = start_server(log_dir, *args, env=env)
    try:
        proc.wait_until("/readyz", 200)
        yield proc
    finally:
        proc.stop()


@pytest.fixture(scope="module")
def server(module_dir: ModuleDir, model_path: Path) -> Iterator[ServerProcess]:
    """One ready `mrm-serve` on the real model (CPU provider, small upload limit, a bounded queue)."""
    with ready_server(
        module_dir("server"),
        "--model",
        str(model_path),
        "--provider",
        "cpu",
        "--max-upload-bytes",
        str(4 * 1024 * 1024),
        "--max-concurrency",
        "1",
        "--queue-size",
        "2",
    ) as proc:
        yield proc
