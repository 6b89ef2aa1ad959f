"""Flip post-processing of test-time disparities, numpy reference (torch-free).

A faithful copy of `post_process_disparity` in MRM `ops.py` / MD `monodepth_main.py`
(docs/network.md#flip-post-processing). The exported ONNX graph does the same in-graph; it is tested against
this function.
"""

from __future__ import annotations

import numpy as np


def post_process_disparity(disp_px: np.ndarray) -> np.ndarray:
    """Blend the disparity of an image with that of its mirror image.

    `disp_px` is (2, h, w): slot 0 is the disparity predicted for image I, slot 1 the one predicted for
    fliplr(I), both in pixels. Returns (h, w) in the input dtype: the left 5 % of columns come from the
    un-flipped slot 1, the right 5 % from slot 0, the middle is their mean, and each border ramps linearly
    over another 5 %::

        l_disp = D[0];  r_disp = fliplr(D[1]);  m = (l_disp + r_disp) / 2
        l = meshgrid(linspace(0, 1, w), linspace(0, 1, h))[0]
        l_mask = 1 - clip(20 * (l - 0.05), 0, 1);  r_mask = fliplr(l_mask)
        out = r_mask * l_disp + l_mask * r_disp + (1 - l_mask - r_mask) * m
    """
    if disp_px.ndim != 3 or disp_px.shape[0] != 2:
        raise ValueError(f"expected a (2, h, w) disparity stack, got shape {disp_px.shape}")
    _, h, w = disp_px.shape
    l_disp = disp_px[0, :, :]
    r_disp = np.fliplr(disp_px[1, :, :])
    m_disp = 0.5 * (l_disp + r_disp)
    col, _ = np.meshgrid(np.linspace(0, 1, w), np.linspace(0, 1, h))  # l of the reference: column in [0, 1]
    l_mask = 1.0 - np.clip(20 * (col - 0.05), 0, 1)
    r_mask = np.fliplr(l_mask)
    out = r_mask * l_disp + l_mask * r_disp + (1.0 - l_mask - r_mask) * m_disp
    return out.astype(disp_px.dtype)
