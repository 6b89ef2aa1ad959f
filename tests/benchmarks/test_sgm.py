"""SGM benchmark helpers (benchmarks/sgm.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from benchmarks.sgm import BenchRow, format_table, load_pairs, main, run_benchmark, score
from tests.conftest import DATA


def test_score_against_hand_count() -> None:
    gt = np.array([[10.0, 10.0, 10.0, 0.0], [20.0, 20.0, np.nan, 5.0]])
    est = np.array([[10.5, 13.5, 0.0, 7.0], [17.5, 20.0, 3.0, 4.0]])
    acc3, density, epe = score(est, gt)
    # 6 GT pixels (0 and NaN are none); 5 of them have an estimate, with errors 0.5, 3.5, 2.5, 0.0, 1.0
    assert density == pytest.approx(100 * 5 / 6)
    assert acc3 == pytest.approx(100 * 4 / 5)
    assert epe == pytest.approx((0.5 + 3.5 + 2.5 + 0.0 + 1.0) / 5)
    assert math.isnan(score(np.zeros((2, 2)), np.ones((2, 2)))[0])


def test_sample_pairs_load() -> None:
    pairs = load_pairs(DATA)
    assert [p.max_disp for p in pairs] == [192, 64, 192]
    assert [p.left.shape[:2] for p in pairs] == [(375, 1242), (375, 450), (540, 960)]
    cones_gt = pairs[1].gt_disp_px
    assert cones_gt.max() == pytest.approx(55.0) and (cones_gt > 0).mean() == pytest.approx(0.968, abs=0.001)


def test_run_benchmark_rows_and_table() -> None:
    rows = run_benchmark(DATA, repeats=1, matchers=["sgm", "opencv-sgbm-left"])
    assert [(r.pair.split()[0], r.matcher) for r in rows] == [
        ("KITTI", "sgm"),
        ("KITTI", "opencv-sgbm-left"),
        ("Middlebury03", "sgm"),
        ("Middlebury03", "opencv-sgbm-left"),
        ("SceneFlow", "sgm"),
        ("SceneFlow", "opencv-sgbm-left"),
    ]
    kitti = rows[0]
    assert kitti.acc3_pct >= 96.1 and kitti.density_pct >= 80.0 and kitti.median_wall_s > 0
    # the plain OpenCV baseline reproduces the reference numbers of tests/data/README.md
    assert rows[1].acc3_pct == pytest.approx(98.1, abs=0.2) and rows[1].density_pct == pytest.approx(
        83.3, abs=0.2
    )
    table = format_table(rows)
    assert sum(line.startswith("| ") for line in table.splitlines()) == len(rows) + 1  # + header
    assert "JIT compilation excluded" in table
    assert "| 1.00 |" in table  # the baseline's own ratio


def test_format_table_ratio() -> None:
    rows = [
        BenchRow("P", "4x3", 16, "sgm", 99.0, 90.0, 0.5, 0.2, 0.3, 3),
        BenchRow("P", "4x3", 16, "opencv-sgbm-left", 98.0, 80.0, 0.6, 0.4, 0.4, 3),
    ]
    assert "| P | 4x3 | 16 | sgm | 99.00 | 90.0 | 0.50 | 0.200 | 0.300 | 0.50 |" in format_table(rows)


def test_main_rejects_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--repeats", "0"])
    assert exc.value.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1
