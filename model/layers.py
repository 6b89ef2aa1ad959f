"""Shared layers that reproduce the reference TensorFlow ops exactly (docs/network.md#shared-layers).

- `ConvReLU`: `tf.nn.conv2d(padding='SAME')` + bias + ReLU, also of the parts of a channel concat. TF 'SAME'
  pads asymmetrically for stride 2 (k=7 -> (2, 3), k=5 -> (1, 2), k=3 -> (0, 1)), so there the padding is an
  explicit `F.pad` before a conv with padding=0 (stride 1 is symmetric: the conv's own padding); that is what
  makes the authors' released weights give identical outputs once imported.
- `DeconvReLU`: `tf.nn.conv2d_transpose(padding='SAME')` with output forced to input*stride + bias + ReLU;
  for (k=4, s=2) and (k=8, s=4) this is `ConvTranspose2d(padding=(k - s) // 2)` exactly.
- `warp_left` / `warp_right`: the reference `bilinear_sampler.py` (x - d and x + d, d in pixels), including
  its border behaviour: output 0 where the sample position x is outside [0, W-1), and a zero last row.
- `correlation_1d`: the ±max_disp horizontal correlation as a channel mean (`ops.py::correlation_map`),
  computed with batched matrix products.
- `resize_bilinear_tf`: TF1 `tf.image.resize_images` bilinear (align_corners=False, legacy src = dst*in/out
  mapping without half-pixel centres), used to bring the multi-scale disparities to full resolution.

All tensors are NCHW.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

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

    def _conv_same(self, x: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        """The conv with TF 'SAME' padding: the conv's own padding where it is symmetric (stride 1), else an
        explicit asymmetric `F.pad` first (stride 2)."""
        before, after = self.tf_pad[0], self.tf_pad[1]
        if before == after:
            return F.conv2d(x, weight, bias, self.stride, padding=before)
        return F.conv2d(F.pad(x, self.tf_pad), weight, bias, self.stride)

    def forward(self, x: Tensor | Sequence[Tensor]) -> Tensor:
        """x: (B, cin, H, W), or the parts of a channel concat, `[a, b, ...]` = `torch.cat([a, b, ...], 1)`.

        Parts are never concatenated: the result is the sum of each part's convolution with its slice of the
        input channels (bias once), then ReLU, equal to the conv of the concat to float rounding (~1e-7
        relative). Why: the reference concatenates few-channel disparities with features (66 = 32 + 2 + 32
        channels at full resolution); a runtime may run such a concat, and the conv over the misaligned
        channel count, in slow generic kernels (OpenVINO bf16 does), while per-part convs are aligned and
        their sums fuse into the convolutions.
        Called through the module (not a helper method) so exported nodes keep this layer's scope name.
        """
        if isinstance(x, Tensor):
            return F.relu(self._conv_same(x, self.weight, self.bias))
        start = 0
        out: Tensor | None = None
        for part in x:
            # a Python int: channel counts are static, so an exported graph slices the weight at export time
            # (constant-folded) instead of at run time from the part's shape
            stop = start + int(part.shape[1])
            bias = self.bias if out is None else None
            y = self._conv_same(part, self.weight[:, start:stop], bias)
            out = y if out is None else out + y
            start = stop
        if out is None or start != self.in_channels:
            raise ValueError(f"parts have {start} channels in all, the conv takes {self.in_channels}")
        return F.relu(out)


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


def _sample_horizontal(img: Tensor, offset_px: Tensor) -> Tensor:
    """Sample `img` (B, C, H, W) at (j + offset_px, i): horizontal linear interpolation, rows unchanged.

    The reference sampler's result, border behaviour included: output 0 where the sample position
    x = j + offset is outside [0, W-1) (x = W-1 included) and in the last row (there both y corners clamp to
    H-1 and the y weight is 0). Inside, (1 - f) * img[x0] + f * img[x0 + 1] with x0 = floor(x), f = x - x0.

    Deliberate deviation (docs/deviations.md#warp-column-arithmetic): the reference forms x = j + offset as
    one float and takes floor/fraction of it; here the column is integer arithmetic, x0 = j + floor(offset)
    and f = offset - floor(offset). That is the exact result the float32 sum rounds (by up to half a float32
    ulp, ~6e-5 px at x ~ 1279) and, above all, keeps the indices exact when a runtime computes floats in bf16
    (OpenVINO's bf16 inference precision, CUDA autocast): bf16 cannot hold column indices > 256. Each output
    pixel reads its two corners as whole channel vectors from a channels-last view (a row gather each). A NaN
    offset gives a NaN output (so training sees a non-finite loss), never an out-of-range index.
    """
    batch, channels, height, width = img.shape
    offset = offset_px.float()
    # |offset| >= W already puts x outside [0, W-1); the clamp keeps the int64 cast finite.
    step = torch.floor(offset.clamp(-2.0 * width, 2.0 * width))
    frac = offset - step
    step_int = torch.where(step == step, step, torch.zeros_like(step)).to(torch.int64)
    cols = torch.arange(width, device=img.device, dtype=torch.int64).view(1, 1, 1, width)
    x0 = cols + step_int  # (B, 1, H, W)
    # x in [0, W-1) <=> x0 in [0, W-2]; tested as "clamping leaves x0 alone" (a two-sided Clip and an Equal:
    # OpenVINO takes neither int64 LessOrEqual nor a one-sided int64 Clip, and would split the graph).
    x0_safe = x0.clamp(0, width - 2)
    # The last row is 0: the same clamp test on the row index, so no slice and pad of the output is needed.
    rows = torch.arange(height, device=img.device, dtype=torch.int64).view(1, 1, height, 1)
    not_last = (rows.clamp(0, height - 2) == rows).to(frac.dtype)
    inside = (x0_safe == x0).to(frac.dtype) * not_last
    row_start = torch.arange(batch * height, device=img.device, dtype=torch.int64).view(batch, 1, height, 1)
    flat0 = (row_start * width + x0_safe).reshape(-1)  # (B*H*W,) into the channels-last pixel rows
    pixels = img.permute(0, 2, 3, 1).reshape(batch * height * width, channels)
    # The 0/1 mask goes into the two per-pixel weights, not onto the (B*H*W, C) result: the same values (a
    # product with 1 or 0 is exact) with one full-size product fewer. The weights are formed as (B, 1, H, W) and
    # only then made (B*H*W, 1): onnxruntime's CPU EP takes ~80x as long for `1 - frac` on an (N, 1) tensor.
    weight0 = ((1.0 - frac) * inside).reshape(-1, 1)
    weight1 = (frac * inside).reshape(-1, 1)
    out = weight0 * pixels[flat0] + weight1 * pixels[flat0 + 1]  # (B*H*W, C)
    return out.view(batch, height, width, channels).permute(0, 3, 1, 2).to(img.dtype)


def warp_left(img: Tensor, disp_px: Tensor) -> Tensor:
    """`generate_image_left`: img sampled at (x - d, y). img (B, C, H, W), disp_px (B, 1, H, W) in pixels
    of img's resolution. Reconstructs the left view from the right image when d >= 0."""
    return _sample_horizontal(img, -disp_px)


def warp_right(img: Tensor, disp_px: Tensor) -> Tensor:
    """`generate_image_right`: img sampled at (x + d, y). img (B, C, H, W), disp_px (B, 1, H, W) in pixels
    of img's resolution. Reconstructs the right view from the left image when d >= 0."""
    return _sample_horizontal(img, disp_px)


#: Columns per block of `correlation_1d`'s matrix products (>= 2 * max_disp; tuned on OpenVINO's CPU device).
CORRELATION_BLOCK = 64


def correlation_1d(x: Tensor, y: Tensor, max_disp: int = 20) -> Tensor:
    """Horizontal correlation: channel k (k = 0..2*max_disp) is mean_c(x(r, c) * y(r, c + k - max_disp)),
    with y zero outside the image. x, y (B, C, H, W) -> (B, 2*max_disp + 1, H, W).

    Computed as batched matrix products, not as 2*max_disp + 1 shifted products (same result to float
    rounding, ~2e-7): per image row, blocks of `block` x columns (block, C) times the y window they can reach,
    (C, block + 2*max_disp), give every (column, shift) pair of the block; entry (i, i + k) of each product is
    shift k, read off as a band by the flat reshape trick (a row of length L + 1 walks a diagonal of L).
    Why: one MatMul instead of 41 slices, products and reductions is GEMM work that every runtime does well.
    Where `block` divides W (the network's 640 columns at 1/2 of 1280) x is not padded nor the result cut: a
    traced graph would copy the whole tensor for each.
    """
    batch, _, height, width = x.shape
    # A constant in a traced graph rather than a size read at run time (channel counts are static), so that a
    # graph rewrite can fold the division into what follows it.
    channels = int(x.shape[1])
    span = 2 * max_disp + 1
    block = max(CORRELATION_BLOCK, 2 * max_disp)
    n_blocks = -(-width // block)
    padded = n_blocks * block
    x_cols = x if padded == width else F.pad(x, (0, padded - width))  # no copy where the blocks fill W
    x_blocks = x_cols.permute(0, 2, 3, 1)  # (B, H, padded, C)
    x_blocks = x_blocks.reshape(batch, height, n_blocks, block, channels)
    # y shifted right by max_disp (padded column p holds y column p - max_disp), one extra block at the end
    y_pad = F.pad(y, (max_disp, (n_blocks + 1) * block - width - max_disp))
    y_blocks = y_pad.reshape(batch, channels, height, n_blocks + 1, block).permute(0, 2, 3, 1, 4)
    window = torch.cat([y_blocks[:, :, :-1], y_blocks[:, :, 1:, :, : 2 * max_disp]], dim=-1)
    scores = torch.matmul(x_blocks, window)  # (B, H, blocks, block, block + 2*max_disp)
    flat = F.pad(scores.reshape(batch, height, n_blocks, block * (block + 2 * max_disp)), (0, block))
    band = flat.reshape(batch, height, n_blocks, block, block + 2 * max_disp + 1)[..., :span]
    corr = band.reshape(batch, height, padded, span)
    if padded != width:
        corr = corr[:, :, :width]
    return corr.permute(0, 3, 1, 2) / channels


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
