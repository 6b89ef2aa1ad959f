"""Depth and disparity metrics of the monodepth / monoResMatch evaluation (torch-free, numpy only).

Follows MRM `utils/evaluate_kitti.py` + `evaluation_utils.py` (docs/network.md#evaluation-protocol): depth =
baseline·focal/disparity, the prediction is clamped to [min_depth, max_depth] over the whole map *before* the
GT mask is applied, the mask is (min_depth < gt < max_depth) ∧ Garg crop, errors are computed per image on the
masked pixels and then averaged over the images. There is no median scaling (the output is metric through the
stereo baseline).

All metrics are fractions (monodepth prints D1-all in percent; here it is a fraction like the others).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

DEPTH_METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")

# Garg crop as fractions of (height, height, width, width): rows [top, bottom), cols [left, right).
_GARG_CROP = (0.40810811, 0.99189189, 0.03594771, 0.96405229)


@dataclass(frozen=True)
class EvalOptions:
    """Depth range (metres) and crop of the evaluation; the defaults are the reference's."""

    min_depth_m: float = 1e-3
    max_depth_m: float = 80.0
    garg_crop: bool = True


def compute_errors(gt_depth: np.ndarray, pred_depth: np.ndarray) -> dict[str, float]:
    """The seven metrics of monodepth's `compute_errors` on matching 1-D arrays of valid pixels (metres).

    abs_rel = mean(|g-p|/g), sq_rel = mean((g-p)²/g), rmse = sqrt(mean((g-p)²)),
    rmse_log = sqrt(mean((ln g - ln p)²)), a_k = mean(max(g/p, p/g) < 1.25^k). Computed in float64.
    Raises `ValueError` on empty or mismatched inputs.
    """
    gt = np.asarray(gt_depth, dtype=np.float64).ravel()
    pred = np.asarray(pred_depth, dtype=np.float64).ravel()
    if gt.shape != pred.shape:
        raise ValueError(f"gt has {gt.size} values but pred has {pred.size}")
    if gt.size == 0:
        raise ValueError("no valid ground-truth pixels to evaluate")
    thresh = np.maximum(gt / pred, pred / gt)
    diff = gt - pred
    return {
        "abs_rel": float(np.mean(np.abs(diff) / gt)),
        "sq_rel": float(np.mean(diff**2 / gt)),
        "rmse": float(np.sqrt(np.mean(diff**2))),
        "rmse_log": float(np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2))),
        "a1": float(np.mean(thresh < 1.25)),
        "a2": float(np.mean(thresh < 1.25**2)),
        "a3": float(np.mean(thresh < 1.25**3)),
    }


def garg_crop_mask(shape: tuple[int, int]) -> np.ndarray:
    """Boolean (H, W) mask of the Garg crop: rows [⌊0.40810811·H⌋, ⌊0.99189189·H⌋), cols [⌊0.03594771·W⌋,
    ⌊0.96405229·W⌋), truncated with astype(int32) as the reference does.

    On 375x1242 that is rows 153..370 and cols 44..1196 (inclusive).
    """
    height, width = shape
    top, bottom, left, right = (
        np.array(
            [_GARG_CROP[0] * height, _GARG_CROP[1] * height, _GARG_CROP[2] * width, _GARG_CROP[3] * width]
        )
        .astype(np.int32)
        .tolist()
    )
    mask = np.zeros((height, width), dtype=bool)
    mask[top:bottom, left:right] = True
    return mask


def depth_eval_mask(gt_depth_m: np.ndarray, options: EvalOptions) -> np.ndarray:
    """Pixels scored on a LiDAR GT depth map: min_depth < gt < max_depth, within the Garg crop if enabled."""
    mask = (gt_depth_m > options.min_depth_m) & (gt_depth_m < options.max_depth_m)
    if options.garg_crop:
        mask &= garg_crop_mask(gt_depth_m.shape)
    return mask


def disp_to_depth(disp_px: np.ndarray, focal_px: float, baseline_m: float, inf_to_zero: bool) -> np.ndarray:
    """depth_m = baseline_m·focal_px / disp_px (float64).

    A zero disparity gives inf; `inf_to_zero` sets it to 0 as the reference's Eigen path does (it is later
    clamped to min_depth), while monodepth's KITTI 2015 path leaves it inf (clamped to max_depth).
    """
    with np.errstate(divide="ignore"):
        depth = (baseline_m * focal_px) / np.asarray(disp_px, dtype=np.float64)
    if inf_to_zero:
        depth[np.isinf(depth)] = 0.0
    return depth


def clamp_depth(pred_depth_m: np.ndarray, options: EvalOptions) -> np.ndarray:
    """The prediction clamped to [min_depth, max_depth]; the reference does this on the full map, before
    masking (so a zero disparity, depth inf -> 0, scores as min_depth)."""
    return np.clip(pred_depth_m, options.min_depth_m, options.max_depth_m)


def d1_all(gt_disp: np.ndarray, pred_disp: np.ndarray, mask: np.ndarray) -> float:
    """KITTI D1-all as a fraction: the share of `mask` pixels with |Δd| > 3 px **and** |Δd| > 5 % of the GT.

    Strict inequalities as in the KITTI devkit (monodepth uses >=; the two differ only on exact ties).
    Raises `ValueError` if the mask is empty.
    """
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        raise ValueError("D1-all: the mask selects no pixels")
    gt = np.asarray(gt_disp, dtype=np.float64)[mask]
    err = np.abs(gt - np.asarray(pred_disp, dtype=np.float64)[mask])
    bad = (err > 3.0) & (err > 0.05 * np.abs(gt))
    return float(np.mean(bad))


def evaluate_depth(
    gt_depth_m: np.ndarray, pred_depth_m: np.ndarray, mask: np.ndarray, options: EvalOptions
) -> dict[str, float]:
    """Metrics of one image: clamp the full prediction to the depth range, then score the `mask` pixels."""
    if gt_depth_m.shape != pred_depth_m.shape or gt_depth_m.shape != mask.shape:
        raise ValueError(
            f"shape mismatch: gt {gt_depth_m.shape}, prediction {pred_depth_m.shape}, mask {mask.shape}"
        )
    pred = clamp_depth(pred_depth_m, options)
    return compute_errors(gt_depth_m[mask], pred[mask])


def mean_over_images(per_image: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """Average each metric over the images (every image weighs the same, whatever its number of GT pixels)."""
    if not per_image:
        raise ValueError("no images to average")
    keys = per_image[0].keys()
    return {key: float(np.mean([m[key] for m in per_image])) for key in keys}
