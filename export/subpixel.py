"""The network's transposed convolutions as sub-pixel convolutions, for export: `subpixel_network(network)`.

A `model.layers.DeconvReLU` (k, s) in {(4, 2), (8, 4)} with padding p = (k - s) / 2, which is TF's
`conv2d_transpose(padding='SAME')` with output = input * s, equals a 3x3 convolution (padding 1) from C_in to
s * s * C_out channels followed by `pixel_shuffle(s)` (ONNX `DepthToSpace`, mode CRD), with the same bias per
output channel, then ReLU. Why 3x3: output row o = s*q + r (phase r in [0, s)) takes kernel row t = s*m + r + p
from input row q - m, and 0 <= t < k leaves m in {-1, 0, 1} for both kernels; so conv tap a in {0, 1, 2}
(input row q + a - 1, m = 1 - a) of phase r carries kernel row s * (1 - a) + r + p where that is inside the
kernel, else 0 (each phase uses two of the three taps). Columns likewise. The same sums in another order: equal
to float rounding.

Cost: 9 * s^2 multiply-adds per input pixel and channel pair instead of k^2 (2.25x for both kernels, the zero
taps included), traded for a plain convolution and a DepthToSpace in place of the runtime's deconvolution
kernel. Whether that is faster depends on the runtime: `python -m benchmarks.interleaved` compares the two
exports (`mrm-export --deconv subpixel`); docs/benchmarks.md has the figures.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.layers import DeconvReLU

#: Taps of the equivalent convolution along each axis.
TAPS = 3


def subpixel_kernel_index(tap: int, phase: int, stride: int, padding: int, kernel_size: int) -> int | None:
    """The transposed kernel's index that conv tap `tap` of output phase `phase` carries (None: a zero tap)."""
    index = stride * (1 - tap) + phase + padding
    return index if 0 <= index < kernel_size else None


def subpixel_weight(weight: Tensor, stride: int, padding: int) -> Tensor:
    """(C_in, C_out, k, k) transposed-conv weight -> (C_out * s * s, C_in, 3, 3) conv weight, output channel
    c * s * s + ry * s + rx for phase (ry, rx) of channel c (the order `pixel_shuffle` reads)."""
    c_in, c_out, k, _ = weight.shape
    out = weight.new_zeros(c_out, stride, stride, c_in, TAPS, TAPS)
    for ry in range(stride):
        for a in range(TAPS):
            ty = subpixel_kernel_index(a, ry, stride, padding, k)
            if ty is None:
                continue
            for rx in range(stride):
                for b in range(TAPS):
                    tx = subpixel_kernel_index(b, rx, stride, padding, k)
                    if tx is not None:
                        out[:, ry, rx, :, a, b] = weight[:, :, ty, tx].transpose(0, 1)
    return out.reshape(c_out * stride * stride, c_in, TAPS, TAPS)


class SubPixelDeconvReLU(nn.Module):
    """`DeconvReLU` as 3x3 conv -> pixel_shuffle -> ReLU (module docstring). (B, C_in, H, W) ->
    (B, C_out, H*s, W*s), equal to the `DeconvReLU` it is built from to float rounding."""

    def __init__(self, deconv: DeconvReLU) -> None:
        super().__init__()
        stride = int(deconv.stride[0])
        padding = int(deconv.padding[0])
        assert deconv.bias is not None
        self.stride = stride
        with torch.no_grad():
            self.weight = nn.Parameter(subpixel_weight(deconv.weight.detach(), stride, padding))
            self.bias = nn.Parameter(deconv.bias.detach().repeat_interleave(stride * stride))

    def forward(self, x: Tensor) -> Tensor:
        y = F.conv2d(x, self.weight, self.bias, padding=1)  # (B, C_out * s * s, H, W)
        return F.relu(F.pixel_shuffle(y, self.stride))  # (B, C_out, H * s, W * s)


def subpixel_network(network: nn.Module) -> nn.Module:
    """A copy of `network` with every `DeconvReLU` replaced by its `SubPixelDeconvReLU` under the same
    module name (so exported node names keep their scopes); `network` itself is unchanged."""
    converted = copy.deepcopy(network)
    for parent in list(converted.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, DeconvReLU):
                setattr(parent, name, SubPixelDeconvReLU(child))
    return converted
