"""The service on a real export: `mrm-export` writes the network (He-init weights marked trained, 64x128, flip
on), and the service's DepthSession and its /v1/depth route give what a plain onnxruntime session gives on it.

tests/service runs on a tiny stand-in graph with the same contract (tests/tiny_onnx.py), without torch; this is
the one check that the contract it assumes is the one the exporter writes.
"""

from __future__ import annotations

import io
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import numpy as np
import onnxruntime as ort
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from service.engine.session import CPU_EP, SessionConfig, load_session
from service.http.app import create_app
from service.settings import Settings
from tests.conftest import KITTI_LEFT, ModuleDir
from tests.export.test_onnx_export import write_he_checkpoint
from tests.openvino_ep import SERVED_PROVIDER
from tests.service.conftest import start_server, wait_ready
from tests.service.live import png_bytes

NET_SIZE = (64, 128)
EXPORT = Path(sys.executable).with_name("mrm-export")


@pytest.fixture(scope="module")
def exported(module_dir: ModuleDir) -> Path:
    """`mrm-export --checkpoint he.pt --net-size 64x128`, verified by the exporter on one KITTI frame."""
    folder = module_dir("served")
    (folder / "verify").mkdir()
    shutil.copy(KITTI_LEFT, folder / "verify" / KITTI_LEFT.name)
    checkpoint = write_he_checkpoint(folder / "he.pt", trained=True)
    path = folder / "monoresmatch.onnx"
    command = [str(EXPORT), "--checkpoint", str(checkpoint), "--net-size", "64x128", "--output", str(path)]
    done = subprocess.run(
        [*command, "--verify-images", str(folder / "verify")], capture_output=True, text=True, timeout=900
    )
    assert done.returncode == 0 and path.is_file(), f"mrm-export failed:\n{done.stderr[-3000:]}"
    return path


@pytest.fixture(scope="module")
def kitti_rgb() -> np.ndarray:
    return np.asarray(Image.open(KITTI_LEFT).convert("RGB"))


@pytest.fixture(scope="module")
def reference(exported: Path, kitti_rgb: np.ndarray) -> np.ndarray:
    """(375, 1242) float32 disparity of the KITTI frame from a plain onnxruntime CPU session."""
    session = ort.InferenceSession(str(exported), providers=[CPU_EP])
    (disp,) = session.run(["disparity"], {"image": np.ascontiguousarray(kitti_rgb)[None]})
    return np.asarray(disp[0], dtype=np.float32)


def test_depth_session_reads_the_export_and_matches_plain_onnxruntime(
    exported: Path, kitti_rgb: np.ndarray, reference: np.ndarray
) -> None:
    session = load_session(exported, SessionConfig(provider="cpu"), warmup_runs=1)
    info = session.info
    assert (info.net_height, info.net_width) == NET_SIZE and info.flip and info.trained
    assert info.warning is None and len(info.checkpoint_sha256) == 64
    disp_px = session.predict(kitti_rgb)
    assert disp_px.shape == (375, 1242) and disp_px.dtype == np.float32
    np.testing.assert_allclose(disp_px, reference)
    assert float(np.median(reference)) > 1.0  # He-init weights: disparities of several px, not ~0
    served = load_session(exported, SessionConfig(precision="f32"))  # auto: OpenVINO on Intel CPUs
    assert served.provider == SERVED_PROVIDER
    np.testing.assert_allclose(
        served.predict(kitti_rgb), reference, rtol=0, atol=1e-4 * float(np.abs(reference).max())
    )


def test_the_export_serves_its_uncertainty(exported: Path, kitti_rgb: np.ndarray) -> None:
    session = load_session(exported, SessionConfig(provider="cpu"))
    assert session.has_uncertainty
    plain = ort.InferenceSession(str(exported), providers=[CPU_EP])
    disp, uncertainty = plain.run(
        ["disparity", "uncertainty"], {"image": np.ascontiguousarray(kitti_rgb)[None]}
    )
    got_disp, got_uncertainty = session.predict_with_uncertainty(kitti_rgb)
    np.testing.assert_allclose(got_disp, disp[0])
    np.testing.assert_allclose(got_uncertainty, uncertainty[0])
    assert got_uncertainty.shape == (375, 1242) and float(got_uncertainty.mean()) > 0


@pytest.fixture(scope="module")
def client(exported: Path) -> Iterator[TestClient]:
    with TestClient(create_app(Settings(model_path=exported, provider="cpu"))) as test_client:
        wait_ready(test_client, timeout_s=120)
        yield test_client


def test_depth_route_serves_the_export(client: TestClient, reference: np.ndarray) -> None:
    info = client.get("/v1/model").json()
    assert info["trained"] is True and info["warning"] is None and info["provider"] == CPU_EP
    headers = {"content-type": "image/png"}
    response = client.post("/v1/depth?format=npy", content=KITTI_LEFT.read_bytes(), headers=headers)
    assert response.status_code == 200, response.text
    assert response.headers["x-mrm-model-id"] == info["model_id"]
    np.testing.assert_allclose(np.load(io.BytesIO(response.content)), reference, rtol=1e-5, atol=1e-6)
    png = client.post("/v1/depth", content=KITTI_LEFT.read_bytes(), headers=headers)
    assert png.status_code == 200 and png.headers["x-mrm-png-scale"] == "256"
    decoded = np.asarray(Image.open(io.BytesIO(png.content))).astype(np.float64) / 256
    np.testing.assert_allclose(
        decoded, np.rint(np.clip(reference, 0, 255.99) * 256) / 256, atol=1 / 256 + 1e-9
    )


def test_depth_route_serves_the_uncertainty_and_points_of_the_export(client: TestClient) -> None:
    headers = {"content-type": "image/png"}
    data = KITTI_LEFT.read_bytes()
    uncertainty = client.post("/v1/depth?quantity=uncertainty&format=json", content=data, headers=headers)
    assert uncertainty.status_code == 200, uncertainty.text
    document = uncertainty.json()
    assert document["unit"] == "px" and document["uncertainty_px_mean"] > 0
    ply = client.post("/v1/depth?format=ply&max_depth=1000", content=data, headers=headers)
    assert ply.status_code == 200 and ply.content.startswith(b"ply\nformat binary_little_endian 1.0\n")
    assert int(ply.headers["x-mrm-points"]) > 0


def _post_v1(base_url: str, data: bytes) -> None:
    response = httpx.post(f"{base_url}/v1/depth", content=data, timeout=120)
    assert response.status_code == 200, response.text


def _infer_v2(base_url: str, data: bytes) -> None:
    """The Open Inference Protocol through `tritonclient`: the PNG as `image_bytes`, the disparity as binary."""
    import tritonclient.http as triton

    with triton.InferenceServerClient(base_url.removeprefix("http://"), network_timeout=120) as client:
        tensor = triton.InferInput("image_bytes", [1], "BYTES")
        tensor.set_data_from_numpy(np.array([data], dtype=object), binary_data=True)
        output = triton.InferRequestedOutput("disparity", binary_data=True)
        result = client.infer("monoresmatch", [tensor], outputs=[output])
        assert result.as_numpy("disparity") is not None


@pytest.mark.parametrize("send", [_post_v1, _infer_v2], ids=["v1", "v2"])
def test_memory_is_handed_back_after_a_large_image(
    tmp_path: Path, exported: Path, send: Callable[[str, bytes], None]
) -> None:
    """A real network (the tiny stand-in graph of tests/service allocates differently): after a 12 Mpx image the
    server's RSS falls back near where it was (arena shrinkage + malloc_trim on the CPU provider), whichever
    protocol brought it."""
    proc = start_server(tmp_path, "--model", str(exported), "--provider", "cpu", "--threads", "1")
    try:
        proc.wait_until("/readyz", 200)
        send(proc.base_url, png_bytes(640, 480))
        before = _rss_mib(proc.process.pid)
        send(proc.base_url, png_bytes(4000, 3000))
        peak, after = _hwm_mib(proc.process.pid), _rss_mib(proc.process.pid)
    finally:
        proc.stop()
    # 12 Mpx took ~20 bytes/px at its peak; what stays afterwards is a small fraction of that.
    assert peak - before > 100, (before, peak, after)
    assert after - before < 0.25 * (peak - before), (before, peak, after)


def _status_field(pid: int, field: str) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024
    raise AssertionError(field)


def _rss_mib(pid: int) -> float:
    return _status_field(pid, "VmRSS")


def _hwm_mib(pid: int) -> float:
    return _status_field(pid, "VmHWM")


# 2. connections: header, body and keep-alive timeouts; a cap with a clean refusal; no log flood
