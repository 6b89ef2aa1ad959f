"""Depth metrics and D1-all: known answers, and the real LiDAR GT of tests/data."""

from __future__ import annotations

import math

import numpy as np
import pytest
from PIL import Image

from model.eval import kitti
from model.eval.metrics import (
    EvalOptions,
    compute_errors,
    d1_all,
    depth_eval_mask,
    disp_to_depth,
    evaluate_depth,
    garg_crop_mask,
    mean_over_images,
)
from tests.conftest import DATA

OBJECT = DATA / "kitti_object_lidar_sample" / "training"
OPTIONS = EvalOptions()


@pytest.fixture(scope="module")
def object_gt() -> tuple[np.ndarray, float, float]:
    """GT depth of KITTI object frame 000001 (375x1242) and its focal / baseline."""
    calib = kitti.read_object_calib(OBJECT / "calib" / "000001.txt")
    with Image.open(OBJECT / "image_2" / "000001.png") as im:
        shape = (im.size[1], im.size[0])
    depth = kitti.object_depth_map(
        calib, kitti.load_velodyne_points(OBJECT / "velodyne" / "000001.bin"), shape
    )
    return depth, *calib.focal_baseline


def test_compute_errors_hand_case() -> None:
    gt, pred = np.array([1.0, 2.0, 4.0]), np.array([2.0, 2.0, 2.0])
    m = compute_errors(gt, pred)
    assert m["abs_rel"] == pytest.approx(0.5)
    assert m["sq_rel"] == pytest.approx(2 / 3)
    assert m["rmse"] == pytest.approx(math.sqrt(5 / 3))
    assert m["rmse_log"] == pytest.approx(math.log(2) * math.sqrt(2 / 3))
    assert (m["a1"], m["a2"], m["a3"]) == pytest.approx((1 / 3, 1 / 3, 1 / 3))


def test_compute_errors_rejects_empty() -> None:
    with pytest.raises(ValueError, match="no valid"):
        compute_errors(np.array([]), np.array([]))


def test_gt_as_prediction_gives_zero_error(object_gt: tuple[np.ndarray, float, float]) -> None:
    depth, focal_px, baseline_m = object_gt
    mask = depth_eval_mask(depth, OPTIONS)
    assert mask.sum() > 10_000
    with np.errstate(divide="ignore"):
        disp_px = np.where(depth > 0, focal_px * baseline_m / depth, 0.0)
    m = evaluate_depth(depth, disp_to_depth(disp_px, focal_px, baseline_m, inf_to_zero=True), mask, OPTIONS)
    for key in ("abs_rel", "sq_rel", "rmse", "rmse_log"):
        assert m[key] == pytest.approx(0.0, abs=1e-6)
    assert (m["a1"], m["a2"], m["a3"]) == (1.0, 1.0, 1.0)


@pytest.mark.parametrize("k", [1.1, 1.5, 2.0])
def test_scaled_disparity_gives_the_implied_error(
    object_gt: tuple[np.ndarray, float, float], k: float
) -> None:
    # disparity x k  ->  depth / k on every pixel (no clamping: gt/k stays inside [1e-3, 80]).
    depth, focal_px, baseline_m = object_gt
    mask = depth_eval_mask(depth, OPTIONS)
    with np.errstate(divide="ignore"):
        disp_px = np.where(depth > 0, focal_px * baseline_m / depth.astype(np.float64), 0.0)
    m = evaluate_depth(
        depth, disp_to_depth(k * disp_px, focal_px, baseline_m, inf_to_zero=True), mask, OPTIONS
    )
    g = depth[mask].astype(np.float64)
    r = 1 - 1 / k
    assert m["abs_rel"] == pytest.approx(r, rel=1e-6)
    assert m["sq_rel"] == pytest.approx(r**2 * g.mean(), rel=1e-6)
    assert m["rmse"] == pytest.approx(r * math.sqrt((g**2).mean()), rel=1e-6)
    assert m["rmse_log"] == pytest.approx(math.log(k), rel=1e-6)
    assert (m["a1"], m["a2"], m["a3"]) == tuple(float(k < 1.25**p) for p in (1, 2, 3))


def test_clamp_happens_before_masking() -> None:
    # A zero disparity: the Eigen path turns inf into 0, clamped to min_depth; monodepth's KITTI 2015 path
    # keeps inf, clamped to max_depth.
    gt = np.array([[10.0, 10.0]])
    disp = np.array([[5.0, 0.0]])  # focal * baseline = 50 -> depth 10 and inf
    mask = np.ones_like(gt, dtype=bool)
    eigen = evaluate_depth(gt, disp_to_depth(disp, 50.0, 1.0, inf_to_zero=True), mask, OPTIONS)
    assert eigen["abs_rel"] == pytest.approx((10 - 1e-3) / 10 / 2)
    k2015 = evaluate_depth(gt, disp_to_depth(disp, 50.0, 1.0, inf_to_zero=False), mask, OPTIONS)
    assert k2015["abs_rel"] == pytest.approx(7.0 / 2)
    far = evaluate_depth(gt, np.array([[200.0, 10.0]]), mask, OPTIONS)  # 200 m is clamped to 80 m
    assert far["abs_rel"] == pytest.approx(7.0 / 2)


def test_garg_crop_on_kitti_size() -> None:
    mask = garg_crop_mask((375, 1242))
    rows, cols = np.nonzero(mask)
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (153, 370, 44, 1196)
    assert mask.sum() == (371 - 153) * (1197 - 44)


def test_depth_eval_mask_range_and_crop() -> None:
    gt = np.full((375, 1242), 20.0)
    gt[200, 100], gt[200, 101], gt[200, 102] = 0.0, 80.0, 79.9
    mask = depth_eval_mask(gt, OPTIONS)
    assert not mask[200, 100] and not mask[200, 101] and mask[200, 102]
    assert not mask[10, 600]  # above the crop
    assert depth_eval_mask(gt, EvalOptions(garg_crop=False))[10, 600]


def test_d1_all_hand_case() -> None:
    gt = np.array([10.0, 100.0, 50.0, 2.0, 60.0, 40.0])
    pred = np.array([13.5, 104.0, 52.0, 6.0, 63.0, 0.0])
    mask = np.array([True, True, True, True, True, False])
    # errors 3.5 (35 %: bad), 4 (4 %: ok), 2 (ok), 4 (200 %: bad), 3 = 5 % exactly (ok: strict), masked out.
    assert d1_all(gt, pred, mask) == pytest.approx(2 / 5)
    assert d1_all(gt, gt, mask) == 0.0
    with pytest.raises(ValueError, match="no pixels"):
        d1_all(gt, pred, np.zeros(6, dtype=bool))


def test_mean_over_images_weighs_images_equally() -> None:
    big = compute_errors(np.full(1000, 10.0), np.full(1000, 10.0))  # abs_rel 0 on 1000 px
    small = compute_errors(np.array([10.0]), np.array([5.0]))  # abs_rel 0.5 on 1 px
    mean = mean_over_images([big, small])
    assert mean["abs_rel"] == pytest.approx(0.25)
    assert mean["a1"] == pytest.approx(0.5)
    assert set(mean) == {"abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"}
