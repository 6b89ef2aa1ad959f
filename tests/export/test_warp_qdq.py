"""`export.warp_qdq`: in a QDQ graph of a ReLU layer warped right and back left (the refinement's e_L), each warp
corner becomes one per-axis dequantization; a warp of a quantized tensor gives the same values to float rounding,
the warp of a warp, whose table is quantized on the first warp's grid, is within half a step of that grid; a corner on a grid with a
non-zero zero point is left alone; onnxruntime then gathers every warp's rows as uint8."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import numpy_helper

from export.warp_qdq import dequantize_warps
from model.layers import warp_left, warp_right
from tests.export.qdq_graphs import quantized_module

SHAPE = (1, 3, 6, 16)  # (B, C, H, W)
#: The corners of the two warps
CORNERS = 4


class Warped(torch.nn.Module):
    """A ReLU layer f warped right with d; with `back`, warped back left with d too."""

    def __init__(self, back: bool) -> None:
        super().__init__()
        self.conv = torch.nn.Conv2d(SHAPE[1], 8, 3, padding=1)
        self.back = back

    def forward(self, x: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
        synth = warp_right(torch.relu(self.conv(x)), disp)
        return warp_left(synth, disp) if self.back else synth


def _inputs(seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    disp = rng.uniform(-3.0, 6.0, (SHAPE[0], 1, *SHAPE[2:])).astype(np.float32)
    return {"x": rng.standard_normal(SHAPE).astype(np.float32), "disp": disp}


def _quantized(folder: Path, back: bool) -> onnx.ModelProto:
    """`Warped(back)` quantized as `export.quantize_qdq` quantizes the network: the layer, and the warps' data
    movements as uint8."""
    torch.manual_seed(0)
    feeds = [_inputs(seed) for seed in range(4)]
    return quantized_module(Warped(back), feeds, folder, ["Conv", "Relu", "Transpose", "Reshape", "Gather"])


@pytest.fixture(scope="module")
def one_warp(tmp_path_factory: pytest.TempPathFactory) -> onnx.ModelProto:
    return _quantized(tmp_path_factory.mktemp("one_warp"), back=False)


@pytest.fixture(scope="module")
def two_warps(tmp_path_factory: pytest.TempPathFactory) -> onnx.ModelProto:
    return _quantized(tmp_path_factory.mktemp("two_warps"), back=True)


def _run(model: onnx.ModelProto, seed: int) -> np.ndarray:
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return session.run(None, _inputs(seed))[0]


def _folded(model: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    folded = onnx.ModelProto()
    folded.CopyFrom(model)
    return folded, dequantize_warps(folded.graph)


def _grid_step(model: onnx.ModelProto) -> float:
    """The scale of the layer's ReLU output: the grid of the first warp's rows."""
    initializers = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    return float(next(v for name, v in initializers.items() if "Relu" in name and name.endswith("_scale")))


def test_each_corner_becomes_one_per_axis_dequantization(two_warps: onnx.ModelProto) -> None:
    folded, count = _folded(two_warps)
    assert count == CORNERS
    per_axis = [
        node
        for node in folded.graph.node
        if node.op_type == "DequantizeLinear" and [a.i for a in node.attribute if a.name == "axis"] == [0]
    ]
    assert len(per_axis) == CORNERS
    # each corner's product per value is gone; its scale costs one product per pixel instead
    assert sum(node.op_type == "Mul" for node in folded.graph.node) == sum(
        node.op_type == "Mul" for node in two_warps.graph.node
    )
    assert sum(node.op_type == "QuantizeLinear" for node in folded.graph.node) == 1 + sum(
        node.op_type == "QuantizeLinear" for node in two_warps.graph.node
    )  # the second warp's table
    onnx.checker.check_model(folded, full_check=True)


@pytest.mark.parametrize("seed", [5, 6])
def test_a_warp_of_a_quantized_tensor_is_unchanged_to_float_rounding(
    one_warp: onnx.ModelProto, seed: int
) -> None:
    folded, count = _folded(one_warp)
    expected = _run(one_warp, seed)
    assert count == CORNERS // 2 and np.abs(expected).max() > 0
    np.testing.assert_allclose(_run(folded, seed), expected, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("seed", [5, 6])
def test_the_warp_of_a_warp_is_within_half_a_step(two_warps: onnx.ModelProto, seed: int) -> None:
    expected = _run(two_warps, seed)
    assert np.abs(expected).max() > 0
    # the second warp's rows are the first's rounded to the grid: each value moves by at most half a step
    assert np.abs(_run(_folded(two_warps)[0], seed) - expected).max() <= _grid_step(two_warps) / 2 * (
        1 + 1e-5
    )


def test_a_grid_with_a_zero_point_is_left_alone(two_warps: onnx.ModelProto) -> None:
    shifted = onnx.ModelProto()
    shifted.CopyFrom(two_warps)
    for tensor in shifted.graph.initializer:
        if "Relu" in tensor.name and tensor.name.endswith("_zero_point"):
            tensor.CopyFrom(numpy_helper.from_array(np.array(3, dtype=np.uint8), tensor.name))
    assert _folded(shifted)[1] == 0


def test_onnxruntime_gathers_every_warps_rows_as_uint8(two_warps: onnx.ModelProto, tmp_path: Path) -> None:
    options = ort.SessionOptions()
    options.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    ort.InferenceSession(
        _folded(two_warps)[0].SerializeToString(), options, providers=["CPUExecutionProvider"]
    )
    graph = onnx.load(str(tmp_path / "optimized.onnx")).graph
    producers = {out: node for node in graph.node for out in node.output}
    consumers = {name: node for node in graph.node for name in node.input}
    gathers = [node for node in graph.node if node.op_type == "Gather"]
    rows = [node for node in gathers if getattr(producers.get(node.input[0]), "op_type", "") != "Shape"]
    assert len(rows) == CORNERS
    # each read by a per-axis dequantization, which takes integers only: the rows were gathered as uint8
    readers = [consumers[node.output[0]] for node in rows]
    assert {(node.op_type, *(a.i for a in node.attribute if a.name == "axis")) for node in readers} == {
        ("DequantizeLinear", 0)
    }
