"""What a map holds: disparity in pixels of the input image, metric depth derived from it, or the model's
uncertainty about the disparity (pixels of the input image)."""

from __future__ import annotations

from enum import Enum

import numpy as np


class Quantity(str, Enum):
    """The quantity a response carries."""

    DISPARITY = "disparity"
    DEPTH = "depth"
    UNCERTAINTY = "uncertainty"

    @property
    def unit(self) -> str:
        """`px` for disparity and uncertainty (pixels of the input image), `m` for depth."""
        return "m" if self is Quantity.DEPTH else "px"


#: The quantities computed from the disparity alone (what the v2 protocol offers as outputs).
DISPARITY_QUANTITIES = (Quantity.DISPARITY, Quantity.DEPTH)


def default_focal_px(focal_ratio: float, width_px: int) -> float:
    """The focal length assumed when the client gives none: the training focal ratio times the image width."""
    return focal_ratio * width_px


def disparity_to_depth(disp_px: np.ndarray, focal_px: float, baseline_m: float) -> np.ndarray:
    """depth_m = focal_px * baseline_m / disp_px (float32); 0 = invalid where disp_px is not finite, > 0, or so
    small that the depth overflows float32 (never inf: JSON cannot carry it)."""
    disp = np.asarray(disp_px, dtype=np.float32)
    valid = np.isfinite(disp) & (disp > 0)
    depth_m = np.zeros_like(disp)
    with np.errstate(over="ignore"):
        np.divide(np.float32(focal_px * baseline_m), disp, out=depth_m, where=valid)
    depth_m[~np.isfinite(depth_m)] = 0.0
    return depth_m


def to_quantity(disp_px: np.ndarray, quantity: Quantity, focal_px: float, baseline_m: float) -> np.ndarray:
    """The (H, W) float32 map of `quantity` (disparity or depth) from a disparity map in pixels of the same image.

    ValueError for `Quantity.UNCERTAINTY`: it is a model output of its own, not a function of the disparity.
    """
    if quantity is Quantity.UNCERTAINTY:
        raise ValueError("uncertainty is a model output of its own, not derived from the disparity")
    if quantity is Quantity.DEPTH:
        return disparity_to_depth(disp_px, focal_px, baseline_m)
    return np.asarray(disp_px, dtype=np.float32)
