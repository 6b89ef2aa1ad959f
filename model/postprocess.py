"""The exported graph's post-processing, in torch (docs/network.md#flip-post-processing and #output-resize).

- `FlipBlend`: monodepth's `post_process_disparity` (MRM `ops.py`), batched: the disparity of an image and the
  un-mirrored disparity of its mirror image are blended with the 5 % ramp masks (left border from the mirrored
  pass, right border from the direct pass, the mean elsewhere). Not a plain mean.
- `resize_disparity_to_input`: bilinear resize of the network-resolution disparity back to the input size with
  half-pixel centres (what `cv2.resize(..., INTER_LINEAR)` does, no antialiasing), then x W / net_width, so the
  result is disparity in pixels of the input image.

`tests.oracles.postprocess_np.post_process_disparity` is the numpy reference these are tested against.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn


def arange(size: Tensor) -> Tensor:
    """`torch.arange` of a 0-d int64 size tensor (traced as a Range over the dynamic size)."""
    return torch.arange(size, device=size.device)  # type: ignore[call-overload]  # a 0-d tensor is accepted


def ramp_masks(width: int) -> tuple[np.ndarray, np.ndarray]:
    """(l_mask, r_mask), each (width,) float64, exactly as the reference builds them.

    l = linspace(0, 1, width); l_mask = 1 - clip(20 (l - 0.05), 0, 1) (1 on the left 5 %, 0 after 10 %);
    r_mask = l_mask mirrored.
    """
    l_coord = np.linspace(0.0, 1.0, width)
    l_mask = 1.0 - np.clip(20.0 * (l_coord - 0.05), 0.0, 1.0)
    return l_mask, l_mask[::-1].copy()


class FlipBlend(nn.Module):
    """Batched `post_process_disparity` for a fixed map width.

    forward(disp_px (N, 1, h, w), mirrored_disp_px (N, 1, h, w)) -> (N, 1, h, w), where `disp_px` is the
    prediction for image I and `mirrored_disp_px` the prediction for fliplr(I), *as predicted* (still mirrored),
    both in pixels of the network map. The masks are float32 constants of the graph.
    """

    l_mask: Tensor
    r_mask: Tensor
    m_mask: Tensor

    def __init__(self, width: int) -> None:
        super().__init__()
        l_mask, r_mask = ramp_masks(width)
        self.register_buffer(
            "l_mask", torch.from_numpy(l_mask).float().view(1, 1, 1, width), persistent=False
        )
        self.register_buffer(
            "r_mask", torch.from_numpy(r_mask).float().view(1, 1, 1, width), persistent=False
        )
        m_mask = 1.0 - l_mask - r_mask
        self.register_buffer(
            "m_mask", torch.from_numpy(m_mask).float().view(1, 1, 1, width), persistent=False
        )

    def forward(self, disp_px: Tensor, mirrored_disp_px: Tensor) -> Tensor:
        l_disp = disp_px
        r_disp = torch.flip(mirrored_disp_px, dims=[3])
        m_disp = 0.5 * (l_disp + r_disp)
        return self.r_mask * l_disp + self.l_mask * r_disp + self.m_mask * m_disp


def _linear_taps(in_size: int, out_size: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Half-pixel bilinear taps for one axis, as `cv2.resize(INTER_LINEAR)`: source position
    src = max((i + 0.5) * in / out - 0.5, 0), lower tap floor(src), upper tap +1, both clamped to in - 1.

    src is computed as the exact fraction ((2i + 1) in - out) / (2 out) in integers, so the weight of the upper
    tap is exact to float32 rounding (a float32 coordinate near x = 1280 would be off by up to 6e-5 px).
    Returns (lower, upper) int64 indices and the weight of the upper tap, each (out_size,). Integer clamps are
    `where`s: OpenVINO mis-evaluates an int64 `Clip` without a max (it returns 0).
    """
    dst = arange(out_size)
    numerator = (2 * dst + 1) * in_size - out_size
    numerator = torch.where(numerator > 0, numerator, 0)
    denominator = 2 * out_size
    lower = torch.div(numerator, denominator, rounding_mode="trunc")  # >= 0: = floor, and OpenVINO takes it
    weight = (numerator - lower * denominator).to(torch.float32) / denominator.to(torch.float32)
    lower = torch.where(lower < in_size - 1, lower, in_size - 1)
    upper = torch.where(lower + 1 < in_size - 1, lower + 1, in_size - 1)
    return lower, upper, weight


def resize_disparity_to_input(
    disp_px: Tensor, height: Tensor, width: Tensor, net_size: tuple[int, int]
) -> Tensor:
    """(N, 1, net_h, net_w) disparity in network pixels -> (N, 1, height, width) in pixels of the input image.

    Separable bilinear with half-pixel centres and edge clamping, no antialiasing (= `cv2.resize(INTER_LINEAR)`,
    also when shrinking), then x width / net_w. `height` and `width` are 0-d int64 tensors (the input's
    dynamic size). Written with gathers so that PyTorch and the exported graph do the same float operations.
    """
    net_h, net_w = net_size
    top, bottom, fy = _linear_taps(net_h, height)
    left, right, fx = _linear_taps(net_w, width)
    fy = fy.view(1, 1, -1, 1)
    rows = (1.0 - fy) * torch.index_select(disp_px, 2, top) + fy * torch.index_select(disp_px, 2, bottom)
    out = (1.0 - fx) * torch.index_select(rows, 3, left) + fx * torch.index_select(rows, 3, right)
    return out * (width.to(torch.float32) / float(net_w))
