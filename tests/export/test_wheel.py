"""`mrm-export` (fp32 and int8) from a built wheel, run in an empty directory: everything it needs (the
verification image and the int8 calibration frames included) ships inside the package. Slow: builds the wheel in an isolated environment (setuptools from PyPI)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import onnx
import pytest

from service.contract import parse_metadata
from tests.conftest import REPO
from tests.openvino_ep import OPENVINO_EXPECTED

pytestmark = pytest.mark.slow


def _build_and_install(tmp_path: Path) -> Path:
    """Wheel of a clean copy of the sources (no stale build/ of the worktree), installed into a folder."""
    source = tmp_path / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for package in ("model", "export", "service", "benchmarks"):
        shutil.copytree(REPO / package, source / package, ignore=ignore)
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, source / name)
    pip = [sys.executable, "-m", "pip", "-q"]
    subprocess.run(
        [*pip, "wheel", "--no-deps", "-w", str(tmp_path / "dist"), str(source)], check=True, timeout=600
    )
    (wheel,) = (tmp_path / "dist").glob("monoresmatch-*.whl")
    target = tmp_path / "site"
    subprocess.run(
        [*pip, "install", "--no-deps", "--target", str(target), str(wheel)], check=True, timeout=300
    )
    return target


def test_installed_wheel_exports_and_verifies_in_an_empty_directory(tmp_path: Path) -> None:
    site = _build_and_install(tmp_path)
    cwd = tmp_path / "empty"
    cwd.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site)}
    where = subprocess.run(
        [sys.executable, "-c", "import export; print(export.__file__)"],
        env=env,
        cwd=cwd,
        capture_output=True,
        text=True,
    )
    assert Path(where.stdout.strip()).is_relative_to(site)  # the wheel's package, not the worktree's
    # the installed benchmarks (mrm-bench) take their frames from the wheel's package data, not from tests/
    frames = subprocess.run(
        [
            sys.executable,
            "-c",
            "from benchmarks import harness; print(*harness.packaged_frames(), sep='\\n')",
        ],
        env=env,
        cwd=cwd,
        capture_output=True,
        text=True,
    )
    shipped = [Path(line) for line in frames.stdout.splitlines()]
    assert len(shipped) == 4 and all(p.is_file() and p.is_relative_to(site) for p in shipped), frames.stderr
    argv = ["-m", "export.cli", "--random-init", "--net-size", "128x256", "--output", "m.onnx"]
    done = subprocess.run(
        [sys.executable, *argv], env=env, cwd=cwd, capture_output=True, text=True, timeout=900
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "1920x1080" in done.stdout and "wrote m.onnx" in done.stdout
    model = onnx.load(str(cwd / "m.onnx"), load_external_data=False)
    info = parse_metadata({p.key: p.value for p in model.metadata_props})
    assert (info.net_height, info.net_width, info.trained) == (128, 256, False)

    # int8 from the wheel too: the packaged calibration frames, the limit lifted (an untrained network's
    # ~0.01 px disparities miss the 1 % bar; the bar itself is tests/export/test_quantize.py's)
    int8 = [*argv[:-1], "int8.onnx", "--quantize", "int8", "--max-int8-error", "1"]
    done = subprocess.run(
        [sys.executable, *int8], env=env, cwd=cwd, capture_output=True, text=True, timeout=900
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert "calibration 3 images" in done.stdout and "wrote int8.onnx" in done.stdout
    if OPENVINO_EXPECTED:  # NNCF: the IR beside the wrapper
        assert {p.name for p in cwd.iterdir()} == {"m.onnx", "int8.onnx", "int8.xml", "int8.bin"}
    else:  # no OpenVINO EP here (an AMD CPU): onnxruntime's QDQ, one file
        assert "int8: onnxruntime QDQ" in done.stdout
        assert {p.name for p in cwd.iterdir()} == {"m.onnx", "int8.onnx"}
