"""Shared test fixtures: paths to ../shared (read-only reference material and real data)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
DATA = SHARED / "data"
REFERENCE = SHARED / "reference"
KITTI_LEFT = DATA / "kitti2015_stereo_sample" / "training" / "image_2" / "000046_10.png"
KITTI_RIGHT = DATA / "kitti2015_stereo_sample" / "training" / "image_3" / "000046_10.png"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not DATA.is_dir():
        pytest.fail(f"real test data missing: {DATA} (CI provides ../shared beside the clone)")
    return DATA
