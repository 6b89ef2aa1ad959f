"""Nearest-neighbour resize as TF1's legacy resize and torch's 'nearest' compute it (torch-free).

Why one implementation: the training loader (docs/network.md#training-recipe) and the evaluation's input
resize (docs/network.md#output-resize) must pick the same source pixels as the reference, and as the exported
graph, to the last index.
"""

from __future__ import annotations

import numpy as np


def nearest_indices(in_size: int, out_size: int) -> np.ndarray:
    """Source index of each output index: min(floor(dst * float32(in / out)), in - 1), in float32
    arithmetic as TF1 and torch. (out_size,) int64."""
    scale = np.float32(in_size) / np.float32(out_size)
    src = np.floor(np.arange(out_size, dtype=np.float32) * scale).astype(np.int64)
    return np.minimum(src, in_size - 1)


def resize_nearest(array: np.ndarray, size_hw: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize of an (H, W) or (H, W, C) array to (height, width[, C]); same dtype."""
    rows = nearest_indices(array.shape[0], size_hw[0])
    cols = nearest_indices(array.shape[1], size_hw[1])
    return array[rows[:, None], cols[None, :]]
