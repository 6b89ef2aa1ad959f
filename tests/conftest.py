"""Shared test fixtures: the sample data the repository carries in `tests/data` (see its README)."""

from __future__ import annotations

from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data"
GOLDEN = DATA / "golden"
KITTI_LEFT = DATA / "kitti2015_stereo_sample" / "training" / "image_2" / "000046_10.png"
KITTI_RIGHT = DATA / "kitti2015_stereo_sample" / "training" / "image_3" / "000046_10.png"
