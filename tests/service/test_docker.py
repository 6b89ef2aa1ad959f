"""The Docker image, built for real with ../shared/container (buildah, a stand-in python:3.11-slim base).

Builds the repository's files (those git tracks or would track) plus a real exported model in models/,
runs the image with its own CMD, checks its HEALTHCHECK command, and POSTs a real KITTI image.
"""

from __future__ import annotations

import io
import re
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from PIL import Image

from service.session import resolve_precision
from tests.conftest import KITTI_LEFT, REPO
from tests.service.conftest import free_port

#: The team's buildah stand-in for a Docker engine (the only thing a test may take from beside the clone).
CONTAINER = REPO.parent / "shared" / "container"
TAG = "localhost/monoresmatch-serve:test"

pytestmark = pytest.mark.slow


def _run(*args: str, timeout_s: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(args), capture_output=True, text=True, timeout=timeout_s)


@pytest.fixture(scope="module")
def base_image() -> None:
    """The stand-in python:3.11-slim (installs buildah and debootstrap with apt-get when missing)."""
    if not CONTAINER.is_dir():
        pytest.fail(f"{CONTAINER} missing (CI provides ../shared beside the clone)")
    done = _run("bash", str(CONTAINER / "make-base-image.sh"), timeout_s=1800)
    if done.returncode != 0 and shutil.which("buildah") is None:
        pytest.skip(f"buildah could not be installed here: {(done.stderr or done.stdout).strip()[-300:]}")
    assert done.returncode == 0, done.stderr[-2000:]


@pytest.fixture(scope="module")
def build_context(tmp_path_factory: pytest.TempPathFactory, model_path: Path) -> Path:
    """The files git tracks or would track (not ignored), and a real export as models/monoresmatch.onnx."""
    context = tmp_path_factory.mktemp("docker-context")
    listed = _run(
        "git", "-C", str(REPO), "ls-files", "-z", "--cached", "--others", "--exclude-standard", timeout_s=60
    )
    assert listed.returncode == 0, listed.stderr
    for name in filter(None, listed.stdout.split("\0")):
        source = REPO / name
        if source.is_file():
            (context / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, context / name)
    (context / "models").mkdir(exist_ok=True)
    shutil.copy2(model_path, context / "models" / "monoresmatch.onnx")
    return context


@pytest.fixture(scope="module")
def image(base_image: None, build_context: Path) -> Iterator[str]:
    start = time.monotonic()
    done = _run("bash", str(CONTAINER / "build-image.sh"), str(build_context), TAG, timeout_s=1800)
    assert done.returncode == 0, (done.stdout + done.stderr)[-4000:]
    print(f"docker build: {time.monotonic() - start:.1f} s")
    yield TAG
    _run("buildah", "rmi", "-f", TAG, timeout_s=300)


def _config(tag: str, field: str) -> str:
    return _run("buildah", "inspect", "--type", "image", "--format", field, tag, timeout_s=60).stdout.strip()


def test_image_runs_non_root_and_serves_a_16_bit_png_of_the_right_size(image: str) -> None:
    assert _config(image, "{{.OCIv1.Config.User}}") == "10001:10001"
    assert "8000/tcp" in _config(image, "{{.OCIv1.Config.ExposedPorts}}")
    assert "service.healthcheck" in _config(image, "{{.Docker.Config.Healthcheck.Test}}")
    port = free_port()
    started = _run("bash", str(CONTAINER / "run-image.sh"), "-e", f"MRM_PORT={port}", image, timeout_s=120)
    assert started.returncode == 0, started.stderr
    found = dict(re.findall(r"^(PID|CONTAINER|LOG) (\S+)$", started.stdout, flags=re.MULTILINE))
    base_url = f"http://127.0.0.1:{port}"
    start = time.monotonic()
    try:
        deadline = start + 120
        ready = None
        while time.monotonic() < deadline:
            try:
                ready = httpx.get(f"{base_url}/readyz", timeout=5)
                if ready.status_code == 200:
                    break
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        log = Path(found["LOG"]).read_text(errors="replace")
        assert ready is not None and ready.status_code == 200, log
        print(f"container cold start to /readyz 200: {time.monotonic() - start:.1f} s")
        assert "UNTRAINED" in log and "torch" not in log

        health = _run(
            "buildah", "run", "--isolation", "chroot", "--network", "host", "--user", "10001:10001",
            "--env", f"MRM_PORT={port}", found["CONTAINER"], "--", "python", "-m", "service.healthcheck",
            timeout_s=120,
        )  # fmt: skip
        assert health.returncode == 0, health.stderr

        response = httpx.post(
            f"{base_url}/v1/depth",
            content=KITTI_LEFT.read_bytes(),
            headers={"content-type": "image/png"},
            timeout=120,
        )
        assert response.status_code == 200, response.text
        assert response.headers["content-type"] == "image/png"
        png = Image.open(io.BytesIO(response.content))
        assert png.mode == "I;16" and png.size == (1242, 375)
        info = httpx.get(f"{base_url}/v1/model", timeout=10).json()
        assert info["provider"] == "OpenVINOExecutionProvider"  # the image ships the fast path
        assert info["precision"] == resolve_precision("auto")  # bf16 on this AMX machine
    finally:
        _run("bash", str(CONTAINER / "stop-image.sh"), found["CONTAINER"], found["PID"], timeout_s=120)


def test_image_has_no_torch(image: str) -> None:
    container = _run("buildah", "from", "--pull=never", image, timeout_s=120).stdout.strip()
    try:
        probe = "import importlib.util as u, sys; sys.exit(u.find_spec('torch') is not None)"
        done = _run(
            "buildah", "run", "--isolation", "chroot", container, "--", "python", "-c", probe, timeout_s=120
        )  # fmt: skip
        assert done.returncode == 0, "torch is installed in the image"
    finally:
        _run("buildah", "rm", container, timeout_s=120)
