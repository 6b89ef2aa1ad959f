"""Shared pieces of the `mrm-train` tests: the real KITTI 2015 pair with OpenCV SGBM proxies
(docs/network.md#training-recipe)."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from model.train.run_dir import LOG_COLUMNS
from tests.conftest import DATA, ModuleDir

KITTI = DATA / "kitti2015_stereo_sample" / "training"
PAIR = ("image_2/000046_10.png", "image_3/000046_10.png")
# A 64x320 frame and 64x256 crops: every crop spans the full height, so the per-step loss varies little with
# the crop position and its fall is visible within a few dozen steps of the paper's lr.
SMALL = ["--frame-height", "64", "--frame-width", "320", "--crop-height", "64", "--crop-width", "256"]
#: 64x64 crops of a 128x384 frame: the cheapest steps, for the runs that stop early.
TINY = ["--frame-height", "128", "--frame-width", "384", "--crop-height", "64", "--crop-width", "64"]


def sgbm_disparity_px(left_bgr: np.ndarray, right_bgr: np.ndarray) -> np.ndarray:
    """The reference repository's cheap proxy (its issue #9): SGBM(0, 192, 1), /16,
    filterSpeckles(0, 1000, 16); invalid -> 0."""
    matcher = cv2.StereoSGBM.create(0, 192, 1)
    grey = [cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) for img in (left_bgr, right_bgr)]
    disp16 = matcher.compute(*grey)
    cv2.filterSpeckles(disp16, 0, 1000, 16)
    disp_px = disp16.astype(np.float32) / 16.0
    disp_px[disp_px <= 0] = 0
    return disp_px


def imread(path: Path, flags: int) -> np.ndarray:
    image = cv2.imread(str(path), flags)
    assert image is not None, path
    return np.asarray(image)


@pytest.fixture(scope="module")
def proxies(module_dir: ModuleDir) -> Path:
    """Left and right SGBM proxies of the pair (the right one on the flipped, swapped pair) and a list."""
    root = module_dir("proxies")
    left, right = (imread(KITTI / p, cv2.IMREAD_COLOR) for p in PAIR)
    disp_left = sgbm_disparity_px(left, right)
    disp_right = sgbm_disparity_px(right[:, ::-1].copy(), left[:, ::-1].copy())[:, ::-1]
    for name, disp_px in (("left.png", disp_left), ("right.png", disp_right)):
        cv2.imwrite(str(root / name), np.round(disp_px * 256).astype(np.uint16))
    gt = imread(KITTI / "disp_occ_0/000046_10.png", cv2.IMREAD_UNCHANGED) / 256.0
    both = (gt > 0) & (disp_left > 0)
    assert np.mean(np.abs(gt[both] - disp_left[both]) < 3) > 0.95  # real, usable proxies
    (root / "list.txt").write_text(f"{PAIR[0]} {PAIR[1]} left.png right.png\n")
    return root


def args_for(proxies: Path, out: Path, *extra: str) -> list[str]:
    return [
        "--filenames",
        str(proxies / "list.txt"),
        "--data-root",
        str(KITTI),
        "--proxy-root",
        str(proxies),
        "--output-dir",
        str(out),
        "--workers",
        "0",
        *extra,
    ]


def read_log(run: Path) -> list[dict[str, float]]:
    with (run / "log.csv").open(newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames or ()) == LOG_COLUMNS
        return [{k: float(v) for k, v in row.items()} for row in reader]


def checkpoint_steps(run: Path) -> list[int]:
    return sorted(int(p.stem.split("_")[1]) for p in (run / "checkpoints").glob("step_*.pt"))


def one_line(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if "mrm-train: error:" in line]
    assert len(lines) == 1, err
    return lines[0]
