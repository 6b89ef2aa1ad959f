"""`export.absdiff_qdq`: in a QDQ graph of the refinement's e_L (a ReLU layer, warped right and back left, its
absolute difference from itself quantized for a convolution), |A - B| becomes three uint8 sums that onnxruntime
fuses into `QLinearAdd`s; the result is exactly the quantized |A - B_q|, with B_q within half a step of B; a
difference whose A has a non-zero zero point is left alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from export.absdiff_qdq import quantize_abs_differences
from export.warp_qdq import dequantize_warps
from model.layers import warp_left, warp_right
from tests.export.qdq_graphs import quantized_module

SHAPE = (1, 3, 6, 16)  # (B, C, H, W)


class Difference(torch.nn.Module):
    """e = |f - w_L(w_R(f, d), d)| for a layer f (a ReLU layer, or with `relu=False` a bare convolution), read
    by a convolution."""

    def __init__(self, relu: bool) -> None:
        super().__init__()
        self.conv = torch.nn.Conv2d(SHAPE[1], 8, 3, padding=1)
        self.head = torch.nn.Conv2d(8, 4, 3, padding=1)
        self.relu = relu

    def forward(self, x: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
        f = self.conv(x)
        f = torch.relu(f) if self.relu else f
        return self.head(torch.abs(f - warp_left(warp_right(f, disp), disp)))


def _inputs(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    disp = rng.uniform(-3.0, 6.0, (SHAPE[0], 1, *SHAPE[2:])).astype(np.float32)
    return {"x": rng.standard_normal(SHAPE).astype(np.float32), "disp": disp}


def _quantized(folder: Path, relu: bool) -> onnx.ModelProto:
    """`Difference(relu)` quantized and its warps folded, as `export.quantize_qdq` does the network."""
    torch.manual_seed(0)
    feeds = [_inputs(seed) for seed in range(4)]
    model = quantized_module(
        Difference(relu), feeds, folder, ["Conv", "Relu", "Transpose", "Reshape", "Gather"]
    )
    dequantize_warps(model.graph)
    return model


@pytest.fixture(scope="module")
def qdq(tmp_path_factory: pytest.TempPathFactory) -> onnx.ModelProto:
    return _quantized(tmp_path_factory.mktemp("absdiff"), relu=True)


def _rewritten(model: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    rewritten = onnx.ModelProto()
    rewritten.CopyFrom(model)
    return rewritten, quantize_abs_differences(rewritten.graph)


def _with_outputs(model: onnx.ModelProto, outputs: dict[str, int]) -> onnx.ModelProto:
    """`model` with tensors `outputs` (name: element type) as graph outputs too."""
    exposed = onnx.ModelProto()
    exposed.CopyFrom(model)
    exposed.graph.output.extend(
        helper.make_tensor_value_info(name, kind, None) for name, kind in outputs.items()
    )
    return exposed


def _run(model: onnx.ModelProto, seed: int) -> list[np.ndarray]:
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return session.run(None, _inputs(seed))


def _difference_tensors(model: onnx.ModelProto) -> tuple[onnx.NodeProto, onnx.NodeProto, str]:
    """In the quantized graph: the quantization of |A - B|, the dequantization of A, and B's name."""
    producers = {output: node for node in model.graph.node for output in node.output}
    abs_node = next(node for node in model.graph.node if node.op_type == "Abs")
    quantize = next(node for node in model.graph.node if node.input and node.input[0] == abs_node.output[0])
    sub = producers[abs_node.input[0]]
    return quantize, producers[sub.input[0]], sub.input[1]


def test_the_difference_becomes_three_uint8_sums_that_onnxruntime_fuses(qdq, tmp_path: Path) -> None:
    rewritten, count = _rewritten(qdq)
    assert count == 1

    def count(model: onnx.ModelProto, op: str) -> int:
        return sum(node.op_type == op for node in model.graph.node)

    assert (count(rewritten, "Abs"), count(rewritten, "Sub")) == (0, count(qdq, "Sub") - 1)  # the warps' stay
    options = ort.SessionOptions()
    options.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    ort.InferenceSession(rewritten.SerializeToString(), options, providers=["CPUExecutionProvider"])
    optimized = onnx.load(str(tmp_path / "optimized.onnx")).graph
    assert sum(node.op_type == "QLinearAdd" for node in optimized.node) == 3


def test_it_is_the_quantized_difference_of_b_on_a_grid_exactly(qdq) -> None:
    quantize, dequantize_a, b = _difference_tensors(qdq)
    initializers = {t.name: numpy_helper.to_array(t) for t in qdq.graph.initializer}
    step, out_step = float(initializers[dequantize_a.input[1]]), float(initializers[quantize.input[1]])
    before = _with_outputs(qdq, {b: TensorProto.FLOAT})
    rewritten, _ = _rewritten(qdq)
    b_q = next(node.output[0] for node in rewritten.graph.node if node.name.endswith("_on_grid"))
    exposed = {
        dequantize_a.input[0]: TensorProto.UINT8,
        b_q: TensorProto.UINT8,
        quantize.output[0]: TensorProto.UINT8,
    }
    after = _with_outputs(rewritten, exposed)
    for seed in (10, 11):
        b_float = _run(before, seed)[1]
        _, a_q, b_grid, e_q = _run(after, seed)
        rows = b_grid.shape
        b_nhwc = b_float.transpose(0, 2, 3, 1).reshape(rows)
        assert np.abs(b_grid * np.float32(step) - b_nhwc).max() <= step / 2 * (1 + 1e-5)
        # the fp32 chain that was replaced, on B_q: dequantize, subtract, absolute value, quantize
        a_float = a_q.transpose(0, 2, 3, 1).reshape(rows).astype(np.float32) * np.float32(step)
        difference = np.abs(a_float - b_grid.astype(np.float32) * np.float32(step))
        expected = np.clip(np.rint(difference / np.float32(out_step)), 0, 255)
        assert np.array_equal(e_q.transpose(0, 2, 3, 1).reshape(rows), expected)


def test_a_difference_of_a_layer_without_relu_is_left_alone(tmp_path: Path) -> None:
    model = _quantized(tmp_path, relu=False)
    _, dequantize_a, _ = _difference_tensors(model)
    zero_point = next(t for t in model.graph.initializer if t.name == dequantize_a.input[2])
    assert numpy_helper.to_array(zero_point) != 0  # a conv's own range, negative values included
    rewritten, count = _rewritten(model)
    assert count == 0
    assert rewritten.SerializeToString() == model.SerializeToString()
