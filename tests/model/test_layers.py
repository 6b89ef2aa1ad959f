"""Shared layers against explicit or numpy re-implementations of the reference TF ops
(docs/network.md#shared-layers)."""

from __future__ import annotations

import io
import math
from typing import Any

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from model.layers import (
    CORRELATION_BLOCK,
    ConvReLU,
    DeconvReLU,
    correlation_1d,
    resize_bilinear_tf,
    tf_same_padding,
    warp_left,
    warp_right,
)

# (kernel, stride) -> (before, after) padding of TF 'SAME' on even input sizes
# (docs/network.md#tf-same-padding).
SPEC_SAME_PADDING = {(7, 2): (2, 3), (5, 2): (1, 2), (3, 2): (0, 1), (3, 1): (1, 1), (1, 1): (0, 0)}


# ---------------------------------------------------------------------------------------------------------
# numpy references (written from the spec, independent of model/layers.py)


def np_reference_sampler(img: np.ndarray, coords_x: np.ndarray) -> np.ndarray:
    """MRM `bilinear_sampler` for one image: img (H, W, C), sample positions x (H, W) at integer rows y.

    Bilinear in x *and* y as the reference: floor corners, corners clamped to the image, weights computed
    from the clamped corners (wt_x0 = x1c - x, wt_x1 = x - x0c, same for y).
    """
    height, width, _ = img.shape
    out = np.zeros_like(img, dtype=np.float64)
    for y in range(height):
        for x_out in range(width):
            x = float(coords_x[y, x_out])
            x0, y0 = math.floor(x), y
            x0c, x1c = min(max(x0, 0), width - 1), min(max(x0 + 1, 0), width - 1)
            y0c, y1c = min(max(y0, 0), height - 1), min(max(y0 + 1, 0), height - 1)
            wx0, wx1 = x1c - x, x - x0c
            wy0, wy1 = y1c - y, y - y0c
            out[y, x_out] = (
                wx0 * wy0 * img[y0c, x0c]
                + wx0 * wy1 * img[y1c, x0c]
                + wx1 * wy0 * img[y0c, x1c]
                + wx1 * wy1 * img[y1c, x1c]
            )
    return out


def np_warp(
    img: np.ndarray, disp: np.ndarray, sign: int, position_dtype: type[np.floating] = np.float64
) -> np.ndarray:
    """img (B, C, H, W), disp (B, 1, H, W); samples at x + sign * d (sign -1: left view, +1: right).
    `position_dtype=np.float32` rounds x + sign * d to float32 first, as the TF reference does."""
    out = np.zeros(img.shape, dtype=np.float64)
    cols = np.arange(img.shape[-1], dtype=position_dtype)[None, :]
    for b in range(img.shape[0]):
        coords = (cols + sign * disp[b, 0].astype(position_dtype)).astype(np.float64)
        out[b] = np_reference_sampler(img[b].transpose(1, 2, 0), coords).transpose(2, 0, 1)
    return out


def np_resize_bilinear_tf(x: np.ndarray, out_h: int, out_w: int) -> np.ndarray:
    """TF1 legacy bilinear resize (align_corners=False, src = dst * in / out, upper index clamped), a loop."""
    batch, channels, in_h, in_w = x.shape
    out = np.zeros((batch, channels, out_h, out_w), dtype=np.float64)
    scale_y, scale_x = in_h / out_h, in_w / out_w
    for i in range(out_h):
        sy = i * scale_y
        y0 = math.floor(sy)
        y1 = min(y0 + 1, in_h - 1)
        fy = sy - y0
        for j in range(out_w):
            sx = j * scale_x
            x0 = math.floor(sx)
            x1 = min(x0 + 1, in_w - 1)
            fx = sx - x0
            top = x[:, :, y0, x0] + (x[:, :, y0, x1] - x[:, :, y0, x0]) * fx
            bottom = x[:, :, y1, x0] + (x[:, :, y1, x1] - x[:, :, y1, x0]) * fx
            out[:, :, i, j] = top + (bottom - top) * fy
    return out


def np_correlation(x: np.ndarray, y: np.ndarray, max_disp: int) -> np.ndarray:
    """Naive loop: channel i + max_disp = mean_c x(r, c) * y(r, c + i), y = 0 outside, i = -max..max."""
    batch, channels, height, width = x.shape
    out = np.zeros((batch, 2 * max_disp + 1, height, width), dtype=np.float64)
    for b in range(batch):
        for k, i in enumerate(range(-max_disp, max_disp + 1)):
            for r in range(height):
                for c in range(width):
                    if 0 <= c + i < width:
                        out[b, k, r, c] = (
                            sum(float(x[b, ch, r, c]) * float(y[b, ch, r, c + i]) for ch in range(channels))
                            / channels
                        )
    return out


# ---------------------------------------------------------------------------------------------------------
# TF 'SAME' conv


@pytest.mark.parametrize(("kernel", "stride"), list(SPEC_SAME_PADDING))
def test_tf_same_padding_amounts_match_spec_and_tf_formula(kernel: int, stride: int) -> None:
    assert tf_same_padding(kernel, stride) == SPEC_SAME_PADDING[(kernel, stride)]
    for size in (64, 128, 640):  # TF: pad_total = max((ceil(n / s) - 1) * s + k - n, 0), smaller half first
        total = max((math.ceil(size / stride) - 1) * stride + kernel - size, 0)
        assert tf_same_padding(kernel, stride) == (total // 2, total - total // 2)


@pytest.mark.parametrize(("kernel", "stride"), list(SPEC_SAME_PADDING))
def test_conv_relu_is_explicit_pad_then_valid_conv(kernel: int, stride: int) -> None:
    torch.manual_seed(0)
    layer = ConvReLU(3, 5, kernel, stride)
    assert layer.bias is not None
    with torch.no_grad():
        layer.bias.normal_()  # non-zero biases so the bias path is checked too
    x = torch.randn(2, 3, 16, 24)
    before, after = SPEC_SAME_PADDING[(kernel, stride)]
    padded = F.pad(x, (before, after, before, after))  # (left, right, top, bottom)
    expected = F.relu(F.conv2d(padded, layer.weight, layer.bias, stride=stride))
    with torch.no_grad():
        out = layer(x)
    assert out.shape == (2, 5, 16 // stride, 24 // stride)
    torch.testing.assert_close(out, expected, rtol=0, atol=1e-6)
    assert (out == 0).any() and (out > 0).any()  # the ReLU is there and not everything is clipped


@pytest.mark.parametrize(("kernel", "stride"), [(7, 2), (5, 2), (3, 2)])
def test_conv_relu_differs_from_symmetric_padding_for_stride_2(kernel: int, stride: int) -> None:
    torch.manual_seed(1)
    layer = ConvReLU(3, 4, kernel, stride)
    x = torch.randn(1, 3, 16, 16)
    with torch.no_grad():
        ours = layer(x)
        symmetric = F.relu(F.conv2d(x, layer.weight, layer.bias, stride=stride, padding=kernel // 2))
    assert ours.shape == symmetric.shape  # same sizes, different alignment (a one-pixel shift)
    assert float((ours - symmetric).abs().max()) > 1e-2


def test_conv_relu_stride_1_k3_equals_symmetric_padding() -> None:
    torch.manual_seed(2)
    layer = ConvReLU(3, 4, 3, 1)
    x = torch.randn(1, 3, 10, 12)
    with torch.no_grad():
        torch.testing.assert_close(layer(x), F.relu(F.conv2d(x, layer.weight, layer.bias, padding=1)))


# ---------------------------------------------------------------------------------------------------------
# Deconv


@pytest.mark.parametrize(("kernel", "stride"), [(4, 2), (8, 4)])
def test_deconv_output_size_and_tf_same_semantics(kernel: int, stride: int) -> None:
    torch.manual_seed(3)
    layer = DeconvReLU(6, 3, kernel, stride)
    assert layer.bias is not None
    with torch.no_grad():
        layer.bias.normal_()
    x = torch.randn(2, 6, 5, 7)
    with torch.no_grad():
        out = layer(x)
        assert out.shape == (2, 3, 5 * stride, 7 * stride)
        # (k - s) / 2 padding in ConvTranspose2d
        torch.testing.assert_close(
            out,
            F.relu(
                F.conv_transpose2d(x, layer.weight, layer.bias, stride=stride, padding=(kernel - stride) // 2)
            ),
        )
        # TF conv2d_transpose 'SAME' = full transposed conv cropped by the forward conv's SAME pad_before
        full = F.conv_transpose2d(x, layer.weight, layer.bias, stride=stride)  # (H - 1) * s + k
        before = (kernel - stride) // 2
        crop = full[..., before : before + 5 * stride, before : before + 7 * stride]
        torch.testing.assert_close(out, F.relu(crop))


def test_deconv_rejects_odd_kernel_minus_stride() -> None:
    with pytest.raises(ValueError, match="k=5, s=2"):
        DeconvReLU(2, 2, 5, 2)


# ---------------------------------------------------------------------------------------------------------
# Warp


def _random_image(seed: int, shape: tuple[int, ...] = (2, 3, 5, 9)) -> torch.Tensor:
    return torch.from_numpy(np.random.default_rng(seed).uniform(0.0, 1.0, shape).astype(np.float32))


@pytest.mark.parametrize(("warp", "sign"), [(warp_left, -1), (warp_right, +1)])
def test_warp_matches_numpy_reference_sampler(warp, sign: int) -> None:
    img = _random_image(4)
    rng = np.random.default_rng(5)
    # disparities that send samples everywhere: inside, left of 0, past W-1, on integer positions
    disp = rng.uniform(-12.0, 12.0, (2, 1, 5, 9)).astype(np.float32)
    disp[0, 0, 0, :4] = [0.0, 1.0, 2.0, 0.5]
    out = warp(img, torch.from_numpy(disp))
    expected = np_warp(img.numpy(), disp, sign)
    np.testing.assert_allclose(out.numpy(), expected, rtol=0, atol=2e-6)


def test_warp_integer_columns_are_closer_to_exact_than_float32_positions() -> None:
    """The documented deviation: x0 = j + floor(d) in integers, f from d alone. At 1280 columns the
    reference's float32 x = j + d rounds by up to ~6e-5 px; ours stays at float32 noise of the result."""
    width = 1280
    img = _random_image(13, (1, 4, 3, width))
    disp = np.random.default_rng(14).uniform(0.0, 200.0, (1, 1, 3, width)).astype(np.float32)
    exact = np_warp(img.numpy(), disp, +1)
    ours = np.abs(warp_right(img, torch.from_numpy(disp)).numpy() - exact).max()
    float32_positions = np.abs(np_warp(img.numpy(), disp, +1, np.float32) - exact).max()
    assert ours <= 1e-6
    assert float32_positions >= 10 * ours


def test_warp_borders() -> None:
    img = _random_image(6, (1, 2, 4, 8))
    width = 8
    cols = np.arange(width, dtype=np.float32)
    # warp_right samples at x + d: choose d per pixel to hit given sample positions
    targets = {
        0: np.array([-0.5, -1.0, -3.2, -0.01, 0.0, 0.25, 6.5, 6.99], dtype=np.float32),  # x<0 -> 0
        1: np.array([7.0, 7.0, 7.5, 9.0, 6.0, 3.0, 7.0, 100.0], dtype=np.float32),  # x>=W-1 -> 0
    }
    disp = np.zeros((1, 1, 4, width), dtype=np.float32)
    for row, x in targets.items():
        disp[0, 0, row] = x - cols
    out = warp_right(img, torch.from_numpy(disp)).numpy()
    image = img.numpy()
    for row, xs in targets.items():
        for col, x in enumerate(xs):
            if 0 <= x < width - 1:
                x0 = math.floor(x)
                expected = (x0 + 1 - x) * image[0, :, row, x0] + (x - x0) * image[0, :, row, x0 + 1]
            else:
                expected = np.zeros(2)  # outside [0, W-1), x = W-1 exactly included
            np.testing.assert_allclose(out[0, :, row, col], expected, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(out[0, :, -1], 0.0)  # last row is always zero


@pytest.mark.parametrize("warp", [warp_left, warp_right])
def test_warp_with_zero_disparity_zeroes_last_row_and_column(warp) -> None:
    img = _random_image(7)
    out = warp(img, torch.zeros(2, 1, 5, 9))
    np.testing.assert_array_equal(out[..., -1, :].numpy(), 0.0)
    np.testing.assert_array_equal(out[..., :, -1].numpy(), 0.0)
    torch.testing.assert_close(out[..., :-1, :-1], img[..., :-1, :-1], rtol=0, atol=1e-7)


def test_warp_gradient_wrt_disparity_is_zero_outside() -> None:
    img = _random_image(8, (1, 3, 4, 10))
    width = 10
    cols = np.arange(width, dtype=np.float32)
    x = np.array([-2.3, -0.4, 9.0, 9.6, 14.0, 1.3, 4.7, 7.2, 8.5, 0.6], dtype=np.float32)
    disp = torch.from_numpy(np.broadcast_to(x - cols, (1, 1, 4, width)).copy()).requires_grad_(True)
    warp_right(img, disp).sum().backward()
    assert disp.grad is not None
    grad = disp.grad[0, 0].numpy()
    outside = (x < 0) | (x >= width - 1)
    np.testing.assert_array_equal(grad[:, outside], 0.0)
    np.testing.assert_array_equal(grad[-1], 0.0)  # the zero last row has no gradient either
    # inside: d out / d x = sum_c (I[x0 + 1] - I[x0]), nonzero for a random image
    image = img.numpy()[0]
    for col in np.flatnonzero(~outside):
        x0 = math.floor(x[col])
        expected = (image[:, :-1, x0 + 1] - image[:, :-1, x0]).sum(axis=0)
        np.testing.assert_allclose(grad[:-1, col], expected, rtol=1e-5, atol=1e-6)
        assert np.all(expected != 0)


def test_warp_left_reconstructs_a_shifted_image() -> None:
    # right image = left shifted by d = 2 px (a point at x in the left view is at x - d in the right view)
    left = _random_image(9, (1, 3, 6, 16))
    right = torch.zeros_like(left)
    right[..., :-2] = left[..., 2:]
    rebuilt = warp_left(right, torch.full((1, 1, 6, 16), 2.0))
    torch.testing.assert_close(rebuilt[..., :-1, 2:-2], left[..., :-1, 2:-2], rtol=0, atol=1e-6)


# ---------------------------------------------------------------------------------------------------------
# Correlation


def test_correlation_matches_naive_loop() -> None:
    rng = np.random.default_rng(10)
    x = rng.standard_normal((1, 3, 2, 24)).astype(np.float32)
    y = rng.standard_normal((1, 3, 2, 24)).astype(np.float32)
    out = correlation_1d(torch.from_numpy(x), torch.from_numpy(y), max_disp=20)
    assert out.shape == (1, 41, 2, 24)
    np.testing.assert_allclose(out.numpy(), np_correlation(x, y, 20), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("width", [64, 150, 200])
def test_correlation_across_blocks_matches_naive_loop(width: int) -> None:
    """Widths of one, several and a partial last block of the batched-matmul formulation."""
    rng = np.random.default_rng(15)
    x = rng.standard_normal((2, 5, 3, width)).astype(np.float32)
    y = rng.standard_normal((2, 5, 3, width)).astype(np.float32)
    out = correlation_1d(torch.from_numpy(x), torch.from_numpy(y), max_disp=20)
    np.testing.assert_allclose(out.numpy(), np_correlation(x, y, 20), rtol=1e-5, atol=1e-6)


def _exported_graph(
    module: torch.nn.Module, *inputs: torch.Tensor, dynamic_axes: dict[str, dict[int, str]] | None = None
) -> Any:
    """`module` exported to ONNX (opset 17, TorchScript tracing): its `onnx.GraphProto`. Static shapes, unless
    `dynamic_axes` names the inputs, in order, with their dynamic axes."""
    import onnx

    buffer = io.BytesIO()
    names = list(dynamic_axes) if dynamic_axes else None
    torch.onnx.export(
        module, inputs, buffer, opset_version=17, dynamo=False, input_names=names, dynamic_axes=dynamic_axes
    )
    return onnx.load_from_string(buffer.getvalue()).graph


def test_correlation_of_a_width_its_blocks_fill_neither_pads_x_nor_cuts_the_result() -> None:
    class Correlation(torch.nn.Module):
        def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
            return correlation_1d(x, y, max_disp=20)

    def pads_and_last_cut(width: int) -> tuple[int, str]:
        """The graph's Pads, and the op before its final Transpose (the result's reorder to (B, 2m+1, H, W))."""
        graph = _exported_graph(Correlation(), torch.rand(1, 4, 3, width), torch.rand(1, 4, 3, width))
        producers = {out: node for node in graph.node for out in node.output}
        last = [node for node in graph.node if node.op_type == "Transpose"][-1]
        return sum(node.op_type == "Pad" for node in graph.node), producers[last.input[0]].op_type

    assert pads_and_last_cut(2 * CORRELATION_BLOCK) == (2, "Reshape")  # y's shift and the band's pad
    assert pads_and_last_cut(2 * CORRELATION_BLOCK + 22) == (3, "Slice")  # and x's pad, the result cut to W


def test_the_traced_correlation_divides_by_its_channel_count_as_a_constant() -> None:
    from onnx import numpy_helper

    class Correlation(torch.nn.Module):
        def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
            return correlation_1d(x, y, max_disp=20)

    axes = {name: {0: "N", 2: "H", 3: "W"} for name in ("x", "y")}
    graph = _exported_graph(
        Correlation(), torch.rand(1, 4, 3, 128), torch.rand(1, 4, 3, 128), dynamic_axes=axes
    )
    producers = {out: node for node in graph.node for out in node.output}
    divide = [node for node in graph.node if node.op_type == "Div"][
        -1
    ]  # the mean's (the first: block counts)
    constant = producers[divide.input[1]]
    assert constant.op_type == "Constant"
    assert float(numpy_helper.to_array(constant.attribute[0].t)) == 4.0


def test_correlation_channel_order_is_minus_to_plus() -> None:
    # y = x shifted left by 3 (y(c) = x(c + 3)): x(c) . y(c + i) peaks at i = -3, channel 20 - 3 = 17
    rng = np.random.default_rng(11)
    x = rng.standard_normal((1, 256, 1, 40)).astype(np.float32)
    y = np.zeros_like(x)
    y[..., :-3] = x[..., 3:]
    out = correlation_1d(torch.from_numpy(x), torch.from_numpy(y), max_disp=20).numpy()
    assert np.all(out[0, :, 0, 10:30].argmax(axis=0) == 17)


# ---------------------------------------------------------------------------------------------------------
# Resize


@pytest.mark.parametrize(
    ("size_in", "size_out"), [((3, 5), (12, 20)), ((6, 10), (48, 80)), ((7, 9), (5, 13))]
)
def test_resize_bilinear_tf_matches_numpy_legacy_loop(size_in, size_out) -> None:
    x = np.random.default_rng(12).standard_normal((2, 2, *size_in)).astype(np.float32)
    out = resize_bilinear_tf(torch.from_numpy(x), size_out)
    np.testing.assert_allclose(out.numpy(), np_resize_bilinear_tf(x, *size_out), rtol=0, atol=1e-5)


def test_resize_bilinear_tf_known_answer_and_not_half_pixel() -> None:
    x = torch.tensor([[[[1.0, 3.0]]]])
    out = resize_bilinear_tf(x, (1, 4))  # src = [0, 0.5, 1, 1.5] -> [1, 2, 3, 3] (upper index clamped)
    torch.testing.assert_close(out, torch.tensor([[[[1.0, 2.0, 3.0, 3.0]]]]))
    half_pixel = F.interpolate(x, size=(1, 4), mode="bilinear", align_corners=False)
    assert not torch.allclose(out, half_pixel)
    assert resize_bilinear_tf(x, (1, 2)) is x


def test_warp_under_bf16_autocast_keeps_exact_columns() -> None:
    """bf16 cannot hold column indices > 256; the warp must still sample the right columns (CUDA training)."""
    img = torch.rand(1, 4, 3, 640)
    disp = torch.full((1, 1, 3, 640), 0.5)
    expected = warp_right(img, disp)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        got = warp_right(img.bfloat16(), disp.bfloat16())
    assert got.dtype == torch.bfloat16
    torch.testing.assert_close(got.float(), expected, atol=2e-2, rtol=2e-2)


def test_warp_of_nan_disparity_is_nan_not_an_index_error() -> None:
    img = torch.rand(1, 2, 3, 8)
    disp = torch.zeros(1, 1, 3, 8)
    disp[0, 0, 0, 3] = float("nan")
    out = warp_left(img, disp)
    assert torch.isnan(out[0, :, 0, 3]).all()
    assert torch.isfinite(out[0, :, 1:]).all()


def test_warp_graph_masks_its_borders_without_slice_pad_or_a_third_full_size_product() -> None:
    """The exported warp: the last row and the out-of-image columns are zeroed by the per-pixel weights, so the
    graph has no Slice or Pad, only the two interpolation products run on (pixels, C) tensors, and the weights
    are made (pixels, 1) only once formed."""

    class Warp(torch.nn.Module):
        def forward(self, img: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
            return warp_right(img, disp)

    axes = {2: "h", 3: "w"}
    inputs = (torch.rand(1, 4, 6, 10), torch.rand(1, 1, 6, 10))
    graph = _exported_graph(Warp(), *inputs, dynamic_axes={"img": axes, "disp": axes})
    ops = [node.op_type for node in graph.node]
    assert "Slice" not in ops and "Pad" not in ops
    channels_last = {n.output[0] for n in graph.node if n.op_type == "Transpose"}
    pixel_rows = {n.output[0] for n in graph.node if n.op_type == "Reshape" and n.input[0] in channels_last}
    gathered = {n.output[0] for n in graph.node if n.op_type == "Gather" and n.input[0] in pixel_rows}
    assert len(gathered) == 2
    products = [n for n in graph.node if n.op_type == "Mul" and set(n.input) & gathered]
    assert len(products) == 2
    # the weights are formed per pixel in (B, 1, H, W) and reshaped to (pixels, 1) after: 1 - frac on an
    # (N, 1) tensor takes onnxruntime's CPU EP ~80x as long
    producers = {out: node for node in graph.node for out in node.output}
    assert not [
        n.name for n in graph.node if n.op_type == "Sub" and producers[n.input[1]].op_type == "Reshape"
    ]
    weights = [producers[name] for n in products for name in n.input if name not in gathered]
    assert [(w.op_type, producers[w.input[0]].op_type) for w in weights] == [("Reshape", "Mul")] * 2
