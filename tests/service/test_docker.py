"""The Docker image, built for real: with `docker` where one answers, else `podman`, else the buildah stand-in of
../shared/container (a stand-in python:3.11-slim base) where that folder exists. With none of them the module is
skipped, the only skip of the suite.

Builds the repository's files (those git tracks or would track) plus tests/tiny_onnx.py's model in models/,
runs the image with its own CMD, checks its HEALTHCHECK command, and POSTs a real KITTI image.
"""

from __future__ import annotations

import io
import json
import re
import shutil
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest
from PIL import Image

from tests.conftest import KITTI_LEFT, REPO, ModuleDir
from tests.openvino_ep import SERVED_PRECISION, SERVED_PROVIDER
from tests.service.conftest import free_port

#: The team's buildah stand-in for a Docker engine (the only thing a test may take from beside the clone).
CONTAINER = REPO.parent / "shared" / "container"
TAG = "localhost/monoresmatch-serve:test"
NO_TORCH_NO_EXPORT = (
    "import importlib.util as u, sys; sys.exit(any(u.find_spec(m) is not None for m in ('torch', 'export')))"
)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(2400)]  # the first test builds the image


def _run(*args: str, timeout_s: float) -> subprocess.CompletedProcess[str]:
    return subprocess.run(list(args), capture_output=True, text=True, timeout=timeout_s)


@dataclass(frozen=True)
class ImageConfig:
    user: str
    exposed_ports: str
    healthcheck: str


@dataclass(frozen=True)
class Running:
    """A container started in the background: its name or id, and (stand-in only) its process and log file."""

    container: str
    pid: str = ""
    log_path: str = ""


class CliEngine:
    """A real engine with the Docker command line (`docker`, or `podman`, which keeps HEALTHCHECK only in the
    docker image format)."""

    def __init__(self, binary: str) -> None:
        self.name = binary

    def prepare(self) -> None:
        """Nothing to do: the engine pulls python:3.11-slim itself."""

    def build(self, context: Path, tag: str) -> subprocess.CompletedProcess[str]:
        image_format = ["--format", "docker"] if self.name == "podman" else []
        return _run(self.name, "build", *image_format, "-t", tag, str(context), timeout_s=1800)

    def config(self, tag: str) -> ImageConfig:
        done = _run(self.name, "image", "inspect", tag, timeout_s=60)
        assert done.returncode == 0, done.stderr
        data = json.loads(done.stdout)[0]
        config = data["Config"]
        healthcheck = config.get("Healthcheck") or data.get("Healthcheck") or {}
        return ImageConfig(
            config.get("User", ""), str(config.get("ExposedPorts")), str(healthcheck.get("Test"))
        )

    def start(self, tag: str, port: int) -> Running:
        done = _run(
            self.name, "run", "-d", "-e", f"MRM_PORT={port}", "-e", "MRM_GRPC_PORT=0", "-p", f"127.0.0.1:{port}:{port}", tag,
            timeout_s=120,
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        return Running(done.stdout.strip().splitlines()[-1])

    def log(self, running: Running) -> str:
        done = _run(self.name, "logs", running.container, timeout_s=60)
        return done.stdout + done.stderr

    def healthcheck(self, running: Running, port: int) -> subprocess.CompletedProcess[str]:
        return _run(
            self.name, "exec", running.container, "python", "-m", "service.healthcheck", timeout_s=120
        )

    def probe(self, tag: str, code: str) -> subprocess.CompletedProcess[str]:
        return _run(self.name, "run", "--rm", tag, "python", "-c", code, timeout_s=120)

    def stop(self, running: Running) -> None:
        _run(self.name, "stop", "-t", "35", running.container, timeout_s=120)
        _run(self.name, "rm", "-f", running.container, timeout_s=120)

    def remove_image(self, tag: str) -> None:
        _run(self.name, "rmi", "-f", tag, timeout_s=300)


class StandInEngine:
    """../shared/container: buildah with chroot isolation on the host network (its README)."""

    name = "buildah stand-in"

    def prepare(self) -> None:
        """The stand-in python:3.11-slim (installs buildah and debootstrap with apt-get when missing)."""
        done = _run("bash", str(CONTAINER / "make-base-image.sh"), timeout_s=1800)
        assert done.returncode == 0, f"the stand-in base image could not be built:\n{done.stderr[-2000:]}"

    def build(self, context: Path, tag: str) -> subprocess.CompletedProcess[str]:
        return _run("bash", str(CONTAINER / "build-image.sh"), str(context), tag, timeout_s=1800)

    def _field(self, tag: str, field: str) -> str:
        done = _run("buildah", "inspect", "--type", "image", "--format", field, tag, timeout_s=60)
        return done.stdout.strip()

    def config(self, tag: str) -> ImageConfig:
        return ImageConfig(
            self._field(tag, "{{.OCIv1.Config.User}}"),
            self._field(tag, "{{.OCIv1.Config.ExposedPorts}}"),
            self._field(tag, "{{.Docker.Config.Healthcheck.Test}}"),
        )

    def start(self, tag: str, port: int) -> Running:
        # MRM_GRPC_PORT=0: on the host network the image's fixed gRPC port could be taken by another process
        done = _run(
            "bash",
            str(CONTAINER / "run-image.sh"),
            "-e",
            f"MRM_PORT={port}",
            "-e",
            "MRM_GRPC_PORT=0",
            tag,
            timeout_s=120,
        )
        assert done.returncode == 0, done.stderr
        found = dict(re.findall(r"^(PID|CONTAINER|LOG) (\S+)$", done.stdout, flags=re.MULTILINE))
        return Running(found["CONTAINER"], found["PID"], found["LOG"])

    def log(self, running: Running) -> str:
        return Path(running.log_path).read_text(errors="replace")

    def healthcheck(self, running: Running, port: int) -> subprocess.CompletedProcess[str]:
        return _run(
            "buildah", "run", "--isolation", "chroot", "--network", "host", "--user", "10001:10001",
            "--env", f"MRM_PORT={port}", running.container, "--", "python", "-m", "service.healthcheck",
            timeout_s=120,
        )  # fmt: skip

    def probe(self, tag: str, code: str) -> subprocess.CompletedProcess[str]:
        container = _run("buildah", "from", "--pull=never", tag, timeout_s=120).stdout.strip()
        try:
            return _run(
                "buildah", "run", "--isolation", "chroot", container, "--", "python", "-c", code, timeout_s=120
            )  # fmt: skip
        finally:
            _run("buildah", "rm", container, timeout_s=120)

    def stop(self, running: Running) -> None:
        _run("bash", str(CONTAINER / "stop-image.sh"), running.container, running.pid, timeout_s=120)

    def remove_image(self, tag: str) -> None:
        _run("buildah", "rmi", "-f", tag, timeout_s=300)


Engine = CliEngine | StandInEngine


def _answers(binary: str) -> bool:
    """Whether `binary` is installed and its engine answers (a docker CLI without a daemon does not)."""
    if shutil.which(binary) is None:
        return False
    try:
        return _run(binary, "info", timeout_s=30).returncode == 0
    except subprocess.TimeoutExpired:
        return False


def pick_engine() -> Engine | None:
    """docker, then podman, then the stand-in where ../shared/container exists; None without any."""
    for binary in ("docker", "podman"):
        if _answers(binary):
            return CliEngine(binary)
    return StandInEngine() if CONTAINER.is_dir() else None


@pytest.fixture(scope="module")
def engine() -> Engine:
    picked = pick_engine()
    if picked is None:
        pytest.skip(
            f"no container engine: neither docker nor podman answers `info`, and no stand-in at {CONTAINER}"
        )
    picked.prepare()
    return picked


@pytest.fixture(scope="module")
def build_context(module_dir: ModuleDir, model_path: Path) -> Path:
    """The files git tracks or would track (not ignored), and the test model as models/monoresmatch.onnx."""
    context = module_dir("docker-context")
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
def image(engine: Engine, build_context: Path) -> Iterator[str]:
    start = time.monotonic()
    done = engine.build(build_context, TAG)
    assert done.returncode == 0, (done.stdout + done.stderr)[-4000:]
    print(f"docker build ({engine.name}): {time.monotonic() - start:.1f} s")
    yield TAG
    engine.remove_image(TAG)


def _wait_ready(base_url: str, timeout_s: float) -> httpx.Response | None:
    deadline = time.monotonic() + timeout_s
    ready = None
    while time.monotonic() < deadline:
        try:
            ready = httpx.get(f"{base_url}/readyz", timeout=5)
            if ready.status_code == 200:
                break
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    return ready


def test_image_runs_non_root_and_serves_a_16_bit_png_of_the_right_size(engine: Engine, image: str) -> None:
    config = engine.config(image)
    assert config.user == "10001:10001"
    assert "8000/tcp" in config.exposed_ports and "8081/tcp" in config.exposed_ports
    assert "service.healthcheck" in config.healthcheck
    port = free_port()
    running = engine.start(image, port)
    base_url = f"http://127.0.0.1:{port}"
    start = time.monotonic()
    try:
        ready = _wait_ready(base_url, 120)
        log = engine.log(running)
        assert ready is not None and ready.status_code == 200, log
        print(f"container cold start to /readyz 200: {time.monotonic() - start:.1f} s")
        assert "UNTRAINED" in log and "torch" not in log

        health = engine.healthcheck(running, port)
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
        assert info["provider"] == SERVED_PROVIDER  # the image ships the fast path (OpenVINO on Intel CPUs)
        assert info["precision"] == SERVED_PRECISION  # bf16 on AMX, f32 without bf16 or OpenVINO
    finally:
        engine.stop(running)


def test_image_has_no_torch_and_no_export(engine: Engine, image: str) -> None:
    done = engine.probe(image, NO_TORCH_NO_EXPORT)
    assert done.returncode == 0, f"torch or export/ is installed in the image: {done.stderr[-500:]}"
