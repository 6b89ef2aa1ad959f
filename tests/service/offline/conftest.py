"""Helpers for the `mrm-predict` tests that run the console script as a real process (a batch must finish,
exit with the right status and print the right lines, which only a real process shows)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from PIL import Image

from tests.conftest import KITTI_LEFT, REPO

PREDICT = Path(sys.executable).with_name("mrm-predict")
#: Small crops keep the tiny model's runs quick; each crop is a different part of the KITTI frame.
CROP_HW = (40, 96)


def run_predict(
    *args: str | Path, timeout: float = 120, umask: int | None = None
) -> subprocess.CompletedProcess[str]:
    """`mrm-predict ARGS --provider cpu` in a new process, importing this checkout; stdout and stderr as text
    (undecodable bytes backslash-escaped, so a raw one would show)."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run(
        [str(PREDICT), *map(str, args), "--provider", "cpu"],
        capture_output=True,
        encoding="utf-8",
        errors="backslashreplace",
        timeout=timeout,
        env=env,
        umask=-1 if umask is None else umask,
        check=False,
    )


def kitti_crop(index: int) -> np.ndarray:
    """(40, 96, 3) uint8: crop `index` of the KITTI frame (each index a different place)."""
    rgb = np.asarray(Image.open(KITTI_LEFT).convert("RGB"))
    top, left = 150 + 7 * (index % 20), 13 * index % (rgb.shape[1] - CROP_HW[1])
    return np.ascontiguousarray(rgb[top : top + CROP_HW[0], left : left + CROP_HW[1]])


def write_crops(folder: Path, count: int, prefix: str = "frame") -> list[Path]:
    """`count` distinct PNG crops `folder/<prefix>NN.png`."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for index in range(count):
        path = folder / f"{prefix}{index:02d}.png"
        Image.fromarray(kitti_crop(index)).save(path)
        paths.append(path)
    return paths


def tree_bytes(folder: Path) -> dict[str, bytes]:
    """Every file under `folder` by relative path, with its bytes."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}
