"""Shared layers that reproduce the reference TensorFlow ops exactly (spec §0).

- `ConvReLU`: `tf.nn.conv2d(padding='SAME')` + bias + ReLU. TF 'SAME' pads asymmetrically for stride 2
  (k=7 -> (2, 3), k=5 -> (1, 2), k=3 -> (0, 1)), so the padding is an explicit `F.pad` before a conv with
  padding=0; that is what makes the authors' released weights give identical outputs once imported.
- `DeconvReLU`: `tf.nn.conv2d_transpose(padding='SAME')` with output forced to input*stride + bias + ReLU;
  for (k=4, s=2) and (k=8, s=4) this is `ConvTranspose2d(padding=(k - s) // 2)` exactly.
- `warp_left` / `warp_right`: the reference `bilinear_sampler.py` (x - d and x + d, d in pixels), including
  its border behaviour: output 0 where the sample position x is outside [0, W-1), and a zero last row.
- `correlation_1d`: the ±max_disp horizontal correlation as a channel mean (`ops.py::correlation_map`).
- `resize_bilinear_tf`: TF1 `tf.image.resize_images` bilinear (align_corners=False, legacy src = dst*in/out
  mapping without half-pixel centres), used to bring the multi-scale disparities to full resolution.

All tensors are NCHW.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def tf_same_padding(kernel_size: int, stride: int) -> tuple[int, int]:
    """(before, after) padding of TF 'SAME' along one axis, for an input size divisible by `stride`.

    pad_total = max(k - s, 0), with the smaller half before (top/left) and the rest after (bottom/right).
    """
    total = max(kernel_size - stride, 0)
    return total // 2, total - total // 2


def xavier_normal_tf_(weight: Tensor, fan_in: int, fan_out: int) -> None:
    """`tf.contrib.layers.xavier_initializer_conv2d(uniform=False)`: a normal truncated at 2 sigma with
    std = sqrt(1.3 * 2 / (fan_in + fan_out)) (1.3 compensates for the truncation)."""
    std = math.sqrt(1.3 * 2.0 / (fan_in + fan_out))
    # Inverse-CDF sampling of the truncated normal: one pass, unlike torch's rejection-based trunc_normal_
    # (which redraws whole tensors and takes seconds for the 9.4 M-weight conv6_1).
    cdf_lo = 0.5 * (1.0 + math.erf(-2.0 / math.sqrt(2.0)))
    with torch.no_grad():
        weight.uniform_(2.0 * cdf_lo - 1.0, 1.0 - 2.0 * cdf_lo).erfinv_().mul_(std * math.sqrt(2.0))
        weight.clamp_(-2.0 * std, 2.0 * std)


class ConvReLU(nn.Conv2d):
    """k x k conv with TF 'SAME' padding, bias and ReLU. Input sizes must be divisible by `stride`.

    (B, cin, H, W) -> (B, cout, H/stride, W/stride).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1) -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, padding=0, bias=True)
        before, after = tf_same_padding(kernel_size, stride)
        self.tf_pad = (before, after, before, after)  # F.pad order: (left, right, top, bottom)
        k2 = kernel_size * kernel_size
        xavier_normal_tf_(self.weight, k2 * in_channels, k2 * out_channels)
        assert self.bias is not None
        nn.init.zeros_(self.bias)

    def forward(self, x: Tensor) -> Tensor:
        return F.relu(super().forward(F.pad(x, self.tf_pad)))


class DeconvReLU(nn.ConvTranspose2d):
    """k x k transposed conv, output exactly `stride` times the input, bias and ReLU.

    (B, cin, H, W) -> (B, cout, H*stride, W*stride). Matches TF 'SAME' for (k, s) in {(4, 2), (8, 4)}.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int) -> None:
        if (kernel_size - stride) % 2:
            raise ValueError(f"kernel_size - stride must be even, got k={kernel_size}, s={stride}")
        super().__init__(
            in_channels, out_channels, kernel_size, stride=stride, padding=(kernel_size - stride) // 2
        )
        k2 = kernel_size * kernel_size
        xavier_normal_tf_(self.weight, k2 * out_channels, k2 * in_channels)
        assert self.bias is not None
        nn.init.zeros_(self.bias)

    def forward(self, x: Tensor) -> Tensor:  # type: ignore[override]
        return F.relu(super().forward(x))


def _sample_horizontal(img: Tensor, x_px: Tensor) -> Tensor:
    """Sample `img` (B, C, H, W) at horizontal positions `x_px` (B, 1, H, W), rows unchanged.

    Follows the reference sampler step by step: corners floor(x) and floor(x)+1 clamped to [0, W-1], weights
    from the *clamped* corners (so they cancel to 0 outside [0, W-1)), and the y weights of an integer row,
    which are 1 except in the last row where both clamp to H-1 and give 0.
    Positions and weights are float32 even under bf16/fp16 autocast: bf16 cannot hold column indices > 256.
    """
    _, channels, height, width = img.shape
    x_px = x_px.float()
    x0 = torch.floor(x_px)
    x0_safe = x0.clamp(0, width - 1)
    x1_safe = (x0 + 1).clamp(0, width - 1)
    wt_x0 = x1_safe - x_px
    wt_x1 = x_px - x0_safe
    # A NaN disparity must give a NaN output (so the training loop sees a non-finite loss), not an
    # out-of-range gather: NaN corners index column 0 while their NaN weights keep the output NaN.
    idx0 = torch.where(x0_safe == x0_safe, x0_safe, 0.0).long().expand(-1, channels, -1, -1)
    idx1 = torch.where(x1_safe == x1_safe, x1_safe, 0.0).long().expand(-1, channels, -1, -1)
    out = (wt_x0 * torch.gather(img, 3, idx0) + wt_x1 * torch.gather(img, 3, idx1)).to(img.dtype)
    # wt_y0 = y1_safe - y is 1 for y < H-1 and 0 in the last row (y1 clamps to H-1 = y).
    rows = torch.arange(height, device=img.device).view(1, 1, height, 1)
    return out * (rows < height - 1).to(out.dtype)


def _columns(disp_px: Tensor) -> Tensor:
    """Column index j as float, broadcastable against (B, 1, H, W)."""
    width = disp_px.shape[-1]
    return torch.arange(width, device=disp_px.device, dtype=torch.float32).view(1, 1, 1, width)


def warp_left(img: Tensor, disp_px: Tensor) -> Tensor:
    """`generate_image_left`: img sampled at (x - d, y). img (B, C, H, W), disp_px (B, 1, H, W) in pixels
    of img's resolution. Reconstructs the left view from the right image when d >= 0."""
    return _sample_horizontal(img, _columns(disp_px) - disp_px.float())


def warp_right(img: Tensor, disp_px: Tensor) -> Tensor:
    """`generate_image_right`: img sampled at (x + d, y). img (B, C, H, W), disp_px (B, 1, H, W) in pixels
    of img's resolution. Reconstructs the right view from the left image when d >= 0."""
    return _sample_horizontal(img, _columns(disp_px) - (-disp_px.float()))


def correlation_1d(x: Tensor, y: Tensor, max_disp: int = 20) -> Tensor:
    """Horizontal correlation: channel k (k = 0..2*max_disp) is mean_c(x(r, c) * y(r, c + k - max_disp)),
    with y zero outside the image. x, y (B, C, H, W) -> (B, 2*max_disp + 1, H, W)."""
    width = x.shape[-1]
    y_pad = F.pad(y, (max_disp, max_disp))  # (B, C, H, W + 2*max_disp)
    return torch.cat(
        [(y_pad[..., k : k + width] * x).mean(dim=1, keepdim=True) for k in range(2 * max_disp + 1)],
        dim=1,
    )


def _legacy_axis(in_size: int, out_size: int, device: torch.device) -> tuple[Tensor, Tensor, Tensor]:
    """Source indices (i0, i1) and fraction for TF1 legacy bilinear resize along one axis."""
    src = torch.arange(out_size, device=device, dtype=torch.float32) * (in_size / out_size)
    i0 = torch.floor(src).long()
    i1 = (i0 + 1).clamp(max=in_size - 1)
    return i0, i1, src - i0.to(torch.float32)


def resize_bilinear_tf(x: Tensor, size: tuple[int, int]) -> Tensor:
    """TF1 `tf.image.resize_images(x, size)` bilinear: align_corners=False, src = dst * in / out (no
    half-pixel centres), upper neighbour clamped to in - 1. x (B, C, h, w) -> (B, C, size[0], size[1])."""
    in_h, in_w = x.shape[-2:]
    out_h, out_w = size
    if (in_h, in_w) == (out_h, out_w):
        return x
    y0, y1, fy = _legacy_axis(in_h, out_h, x.device)
    x0, x1, fx = _legacy_axis(in_w, out_w, x.device)
    fy = fy.to(x.dtype).view(1, 1, out_h, 1)
    fx = fx.to(x.dtype).view(1, 1, 1, out_w)
    top = x[:, :, y0, :]
    bottom = x[:, :, y1, :]
    rows = top + (bottom - top) * fy  # (B, C, out_h, in_w)
    left = rows[..., x0]
    right = rows[..., x1]
    return left + (right - left) * fx
