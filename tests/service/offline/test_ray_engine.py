"""`mrm-predict --engine ray` on a local Ray instance, as a real process: the files of the local engine, byte for
byte, over the sample frames; failures reported the same way; a clear line without Ray."""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import DATA, REPO
from tests.service.offline.conftest import run_predict, tree_bytes

pytest.importorskip("ray.data", reason="the ray extra is not installed")

#: RGB frames of the sample data sets (tests/data/README.md), as (name given here, path under tests/data).
FRAMES = {
    "kitti_left.png": "kitti2015_stereo_sample/training/image_2/000046_10.png",
    "kitti_right.png": "kitti2015_stereo_sample/training/image_3/000046_10.png",
    "object_0.png": "kitti_object_lidar_sample/training/image_2/000000.png",
    "object_1.png": "kitti_object_lidar_sample/training/image_2/000001.png",
    "cones_left.png": "middlebury2003_cones_Q/left.png",
    "flying_left.png": "sceneflow_flyingthings3d_sample/RGB_cleanpass/left/A-0032-0006.png",
}


@pytest.fixture()
def frames(tmp_path: Path) -> Path:
    folder = tmp_path / "in"
    folder.mkdir()
    for name, relative in FRAMES.items():
        shutil.copy(DATA / relative, folder / name)
    (folder / "notes.png").write_text("not an image")
    return folder


def test_ray_writes_the_local_engines_files(frames: Path, tmp_path: Path, model_path: Path) -> None:
    common = [frames, "--model", model_path, "--format", "npy", "--quantity", "depth"]
    local = run_predict(*common, "--output-dir", tmp_path / "local")
    ray = run_predict(
        *common, "--output-dir", tmp_path / "ray", "--engine", "ray", "--ray-address", "local", "--actors", "2",
        timeout=300,
    )  # fmt: skip
    assert local.returncode == ray.returncode == 1, ray.stderr
    assert ray.stdout == local.stdout == f"{frames / 'notes.png'}\n"
    assert "skipped" in ray.stderr and "notes.png: not an image" in ray.stderr
    assert "Traceback" not in ray.stderr
    written = tree_bytes(tmp_path / "ray")
    assert sorted(written) == sorted(f"{Path(name).stem}_depth.npy" for name in FRAMES)
    assert written == tree_bytes(tmp_path / "local")


def test_without_ray_the_error_names_the_extra(frames: Path, tmp_path: Path, model_path: Path) -> None:
    blocked = (
        "import sys; sys.modules['ray'] = None; from service.offline.predict import main; sys.exit(main())"
    )
    argv = [frames, "--model", model_path, "--output-dir", tmp_path / "out", "--engine", "ray"]
    done = subprocess.run(
        [sys.executable, "-c", blocked, *map(str, argv)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        check=False,
    )
    assert done.returncode == 1
    assert done.stderr.strip().splitlines()[-1] == (
        "mrm-predict: error: --engine ray needs Ray Data: pip install 'ray[data]>=2.9' (or monoresmatch[ray])"
    )
    assert not list((tmp_path / "out").iterdir())


def _closed_port() -> int:
    """A port on 127.0.0.1 that nothing listens on: bound, then closed."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
    return port


@pytest.mark.parametrize("scheme", ["", "ray://"])
def test_an_unreachable_cluster_fails_at_once_with_one_line(
    scheme: str, frames: Path, tmp_path: Path, model_path: Path
) -> None:
    address = f"{scheme}127.0.0.1:{_closed_port()}"
    argv = [frames, "--model", model_path, "--output-dir", tmp_path / "out", "--engine", "ray"]
    done = run_predict(*argv, "--ray-address", address, timeout=60)
    assert done.returncode == 1
    (line,) = done.stderr.strip().splitlines()
    assert line.startswith(f"mrm-predict: error: cannot reach the Ray cluster at {address}: "), line
    assert not (tmp_path / "out").exists() or not list((tmp_path / "out").iterdir())


def test_ray_address_from_the_environment_is_probed_too(
    frames: Path, tmp_path: Path, model_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    address = f"127.0.0.1:{_closed_port()}"
    monkeypatch.setenv("RAY_ADDRESS", address)
    done = run_predict(frames, "--model", model_path, "--output-dir", tmp_path / "out", "--engine", "ray")
    assert done.returncode == 1
    (line,) = done.stderr.strip().splitlines()
    assert line.startswith(f"mrm-predict: error: cannot reach the Ray cluster at {address}: "), line
