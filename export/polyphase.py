"""The network's transposed convolutions as polyphase convolutions, for export: `polyphase_network(network)`.

A `model.layers.DeconvReLU` (k, s) in {(4, 2), (8, 4)} with padding p = (k - s) / 2 (TF's
`conv2d_transpose(padding='SAME')`, output = input * s) is, for each of its s * s output phases (ry, rx), a
2x2 convolution of its input: output row o = s*q + r takes kernel row t = s*m + r + p from input row q - m, and
0 <= t < k leaves two adjacent m for every phase of both kernels (`export.subpixel` derives the same taps).
So the layer is s * s convolutions C_in -> C_out with 2x2 kernels, each zero-padded by one row and one column
on the sides its taps reach (ONNX `Conv` pads, asymmetric), then ReLU, then the phases interleaved in NHWC:
each phase reordered to (B, H, W, C), the s column phases of a row phase stacked before the channels (output
column s*p + rx), the s row phases stacked between rows and columns (output row s*q + ry), and the result
reordered back to NCHW. The same sums in another order: equal to float rounding.

Why: the same multiply-adds as the deconvolution (s * s phases x 4 taps = k * k), unlike the sub-pixel
formulation's 3x3 convolution (2.25x), all of them in plain convolutions, which onnxruntime's CPU EP runs in
its NCHWc kernels and its QDQ int8 route fuses into `QLinearConv`; the CPU EP runs `ConvTranspose` in fp32
only. The interleave is two stacks (`Unsqueeze` + `Concat`), not `Concat` + `DepthToSpace` (a 6-D transpose),
which took the CPU EP about three times as long. In NHWC, because the CPU EP runs its int8 convolutions in
NHWC: the reorders written here cancel against the ones it inserts around them, and every stack copies whole
pixels (C values) instead of single values. ReLU before the interleave is the same function (a permutation
commutes with it). On OpenVINO the transposed form is faster: `export.options.resolve_deconv` picks per
runtime, docs/export.md#polyphase-deconvolutions has the figures.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from model.layers import DeconvReLU

#: Taps of every phase's convolution along each axis.
PHASE_TAPS = 2


def phase_taps(phase: int, stride: int, padding: int, kernel_size: int) -> tuple[int, list[int]]:
    """(m0, kernel indices t_i) of output phase `phase`: its tap i reads input row q - (m0 - i) with the
    transposed kernel's index t_i = s * (m0 - i) + phase + padding (so the taps run forward through the input).
    Raises ValueError unless exactly PHASE_TAPS adjacent offsets fall inside the kernel."""
    offsets = [m for m in (1, 0, -1) if 0 <= stride * m + phase + padding < kernel_size]
    if len(offsets) != PHASE_TAPS or offsets[0] - offsets[-1] != PHASE_TAPS - 1:
        raise ValueError(
            f"k={kernel_size}, s={stride}: phase {phase} has offsets {offsets}, not two adjacent"
        )
    return offsets[0], [stride * m + phase + padding for m in offsets]


def phase_weights(
    weight: Tensor, stride: int, padding: int
) -> tuple[Tensor, list[tuple[int, int, int, int]]]:
    """(C_in, C_out, k, k) transposed-conv weight -> ((s*s, C_out, C_in, 2, 2) phase weights in phase order
    ry * s + rx, the ONNX pads [top, left, bottom, right] of each phase's convolution)."""
    c_in, c_out, k, _ = weight.shape
    out = weight.new_zeros(stride * stride, c_out, c_in, PHASE_TAPS, PHASE_TAPS)
    pads = []
    for ry in range(stride):
        my, rows = phase_taps(ry, stride, padding, k)
        for rx in range(stride):
            mx, cols = phase_taps(rx, stride, padding, k)
            for i, ty in enumerate(rows):
                for j, tx in enumerate(cols):
                    out[ry * stride + rx, :, :, i, j] = weight[:, :, ty, tx].transpose(0, 1)
            # tap 0 reads input row q - my: my rows of zeros above, PHASE_TAPS - 1 - my below
            pads.append((my, mx, PHASE_TAPS - 1 - my, PHASE_TAPS - 1 - mx))
    return out, pads


class _PaddedConv(torch.autograd.Function):
    """`F.conv2d` of `x` zero-padded by ONNX `pads` [top, left, bottom, right]; exported as one `Conv` with
    those (asymmetric) pads, which `F.conv2d` cannot express."""

    @staticmethod
    def forward(ctx: Any, x: Tensor, weight: Tensor, bias: Tensor, pads: tuple[int, int, int, int]) -> Tensor:
        top, left, bottom, right = pads
        return F.conv2d(F.pad(x, (left, right, top, bottom)), weight, bias)

    @staticmethod
    def symbolic(g: Any, x: Any, weight: Any, bias: Any, pads: tuple[int, int, int, int]) -> Any:
        top, left, bottom, right = pads
        return g.op(
            "Conv",
            x,
            weight,
            bias,
            kernel_shape_i=[PHASE_TAPS, PHASE_TAPS],
            pads_i=[top, left, bottom, right],
        )


class PolyphaseDeconvReLU(nn.Module):
    """`DeconvReLU` as s*s phase convolutions (2x2) -> ReLU -> interleave (module docstring).
    (B, C_in, H, W) -> (B, C_out, H*s, W*s), equal to the `DeconvReLU` it is built from to float rounding."""

    def __init__(self, deconv: DeconvReLU) -> None:
        super().__init__()
        stride = int(deconv.stride[0])
        assert deconv.bias is not None
        weights, self.pads = phase_weights(deconv.weight.detach(), stride, int(deconv.padding[0]))
        self.stride = stride
        self.weight = nn.Parameter(weights)  # (s*s, C_out, C_in, 2, 2)
        self.bias = nn.Parameter(deconv.bias.detach().clone())  # (C_out,)

    def forward(self, x: Tensor) -> Tensor:
        s = self.stride
        h, w = x.shape[-2:]
        phases = [
            F.relu(_PaddedConv.apply(x, self.weight[n], self.bias, pads)) for n, pads in enumerate(self.pads)
        ]  # s*s x (B, C_out, H, W), phase ry * s + rx
        c = phases[0].shape[1]  # read at run time, so the interleave takes a phase widened by a graph rewrite
        nhwc = [phase.permute(0, 2, 3, 1) for phase in phases]  # s*s x (B, H, W, C_out)
        rows = [torch.stack(nhwc[ry * s : (ry + 1) * s], dim=3).reshape(-1, h, w * s, c) for ry in range(s)]
        y = torch.stack(rows, dim=2)  # (B, H, s, W*s, C_out): output row s*q + ry, column s*p + rx
        return y.reshape(-1, h * s, w * s, c).permute(0, 3, 1, 2)  # (B, C_out, H*s, W*s)


def polyphase_network(network: nn.Module) -> nn.Module:
    """A copy of `network` with every `DeconvReLU` replaced by its `PolyphaseDeconvReLU` under the same
    module name (so exported node names keep their scopes); `network` itself is unchanged."""
    converted = copy.deepcopy(network)
    for parent in list(converted.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, DeconvReLU):
                setattr(parent, name, PolyphaseDeconvReLU(child))
    return converted
