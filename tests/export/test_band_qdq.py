"""`export.band_qdq`: in a QDQ graph of a correlation between two ReLU layers followed by a convolution, the
quantization of the correlation moves to its scores, its band is cut out as uint8 and its division is folded into
the scale, and the band is widened to 16 channels for the convolution (zero weights for the added ones, not for a
grouped convolution); the graph gives the same output bit for bit; a divisor that is not a power of two is left
alone."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import numpy_helper

from export.band_qdq import BAND_CHANNEL_MULTIPLE, quantize_scores
from model.layers import correlation_1d
from service.engine.cpu import EXACT_INT8_CLASSES, cpu_class, cpu_flags
from tests.export.qdq_graphs import quantized_module

SHAPE = (1, 3, 4, 70)  # (B, C, H, W): 70 columns, so the blocks pad x and cut the result too
MAX_DISP = 5
#: Weight bits, as `reduce_range` (7) or not (8). Widening the band regroups the convolution's input channels.
#: Without VNNI or AMX, onnxruntime sums pairs of u8 x s8 products in saturating int16, so with 8-bit weights the
#: output may then differ in the last step, as 3 of 1024 values did on an AVX2 CPU. 7-bit weights cannot
#: saturate; the export uses them on such CPUs (`export.quantize_qdq`), and 8-bit ones where the sums are exact.
WEIGHT_BITS = (7, 8)


class Correlated(torch.nn.Module):
    """Two ReLU layers of 8 channels correlated, then a convolution (the refinement's c_conv1a/b, r_conv1_1)."""

    def __init__(self) -> None:
        super().__init__()
        self.a = torch.nn.Conv2d(SHAPE[1], 8, 3, padding=1)
        self.b = torch.nn.Conv2d(SHAPE[1], 8, 3, padding=1)
        self.after = torch.nn.Conv2d(2 * MAX_DISP + 1, 4, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        corr = correlation_1d(torch.relu(self.a(x)), torch.relu(self.b(x)), MAX_DISP)
        return self.after(corr)


class TwiceCorrelated(Correlated):
    """`Correlated`, and the other way round too (b against a), each through a convolution, summed."""

    def __init__(self) -> None:
        super().__init__()
        self.back = torch.nn.Conv2d(2 * MAX_DISP + 1, 4, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        a, b = torch.relu(self.a(x)), torch.relu(self.b(x))
        return self.after(correlation_1d(a, b, MAX_DISP)) + self.back(correlation_1d(b, a, MAX_DISP))


class GroupedAfter(Correlated):
    """`Correlated` with a grouped (per-channel) convolution after the correlation: not one to widen."""

    def __init__(self) -> None:
        super().__init__()
        self.after = torch.nn.Conv2d(
            2 * MAX_DISP + 1, 2 * MAX_DISP + 1, 3, padding=1, groups=2 * MAX_DISP + 1
        )


def _input(seed: int) -> dict[str, np.ndarray]:
    return {"x": np.random.default_rng(seed).standard_normal(SHAPE).astype(np.float32)}


@pytest.fixture(scope="module", params=WEIGHT_BITS, ids=lambda bits: f"{bits}-bit")
def qdq(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> onnx.ModelProto:
    """`Correlated` quantized as `export.quantize_qdq` quantizes the network (the layers; the data movements of
    quantized tensors, which leaves the band's movements of the fp32 scores alone), with 7- or 8-bit weights."""
    return _quantized(Correlated, tmp_path_factory.mktemp("band_qdq"), request.param)


def _quantized(module: type[Correlated], folder: Path, bits: int) -> onnx.ModelProto:
    torch.manual_seed(0)
    feeds = [_input(seed) for seed in range(4)]
    ops = ["Conv", "Relu", "Transpose", "Reshape", "Gather", "Slice"]
    return quantized_module(module(), feeds, folder, ops, reduce_range=bits == 7)


@pytest.mark.parametrize("bits", WEIGHT_BITS, ids=lambda bits: f"{bits}-bit")
def test_two_correlations_are_both_rewritten_bit_for_bit(tmp_path: Path, bits: int) -> None:
    twice = _quantized(TwiceCorrelated, tmp_path, bits)
    moved, count = _moved(twice)
    assert count == 2
    matmuls = {node.output[0] for node in moved.graph.node if node.op_type == "MatMul"}
    readers = [node.op_type for node in moved.graph.node if set(node.input) & matmuls]
    assert len(matmuls) == 2 and readers == ["QuantizeLinear"] * 2
    onnx.checker.check_model(moved, full_check=True)
    _skip_where_sums_saturate(twice)
    np.testing.assert_array_equal(_run(moved, 5), _run(twice, 5))


def _skip_where_sums_saturate(model: onnx.ModelProto) -> None:
    """Skip unless the model's int8 weights are 7-bit (|w| <= 64, `reduce_range`: 2 x 255 x 64 fits int16) or
    this CPU sums u8 x s8 products exactly (WEIGHT_BITS)."""
    weights = [
        numpy_helper.to_array(t) for t in model.graph.initializer if t.data_type == onnx.TensorProto.INT8
    ]
    eight_bit = any(np.abs(w.astype(np.int16)).max() > 64 for w in weights)
    if eight_bit and cpu_class(cpu_flags()) not in EXACT_INT8_CLASSES:
        pytest.skip("8-bit weights: bit for bit only with VNNI or AMX dot products")


def _moved(model: onnx.ModelProto) -> tuple[onnx.ModelProto, int]:
    moved = onnx.ModelProto()
    moved.CopyFrom(model)
    return moved, quantize_scores(moved.graph)


def _run(model: onnx.ModelProto, seed: int) -> np.ndarray:
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return session.run(None, _input(seed))[0]


def test_the_band_is_cut_out_of_quantized_scores(qdq: onnx.ModelProto) -> None:
    moved, count = _moved(qdq)
    assert count == 1
    matmul = next(node for node in moved.graph.node if node.op_type == "MatMul")
    readers = [node for node in moved.graph.node if matmul.output[0] in node.input]
    assert [node.op_type for node in readers] == ["QuantizeLinear"]
    assert not [node for node in moved.graph.node if node.op_type == "Div"]
    divisor = next(node for node in qdq.graph.node if node.op_type == "Div").input[1]
    names = {out for node in moved.graph.node for out in node.output} | {
        t.name for t in moved.graph.initializer
    }
    assert divisor not in names  # its Constant is gone with it, not left for onnxruntime to warn about
    # from that quantization to the convolution's dequantization, only data movements: the band, as uint8
    consumers = {name: node for node in moved.graph.node for name in node.input}
    band, node = [], consumers[readers[0].output[0]]
    while node.op_type != "DequantizeLinear":
        band.append(node.op_type)
        node = consumers[node.output[0]]
    assert {"Pad", "Slice", "Transpose"} <= set(band) <= {"Reshape", "Pad", "Slice", "Transpose"}
    assert consumers[node.output[0]].op_type == "Conv"
    onnx.checker.check_model(moved, full_check=True)


@pytest.mark.parametrize("seed", [5, 6])
def test_the_output_is_the_same_bit_for_bit(qdq: onnx.ModelProto, seed: int) -> None:
    _skip_where_sums_saturate(qdq)
    expected = _run(qdq, seed)
    assert np.abs(expected).max() > 0
    np.testing.assert_array_equal(_run(_moved(qdq)[0], seed), expected)


def test_a_divisor_that_is_not_a_power_of_two_is_left_alone(qdq: onnx.ModelProto) -> None:
    other = onnx.ModelProto()
    other.CopyFrom(qdq)
    producers = {out: node for node in other.graph.node for out in node.output}
    divide = next(node for node in other.graph.node if node.op_type == "Div")
    constant = producers[divide.input[1]]
    constant.attribute[0].t.CopyFrom(numpy_helper.from_array(np.array(6.0, dtype=np.float32)))
    assert _moved(other)[1] == 0


def _band_weights(model: onnx.ModelProto) -> list[np.ndarray]:
    """The int8 weights of the convolutions that read a correlation (a band cut out of a MatMul's scores)."""
    moves = ("Transpose", "Reshape", "Slice", "Pad")
    graph = model.graph
    producers = {out: node for node in graph.node for out in node.output}
    initializers = {tensor.name: numpy_helper.to_array(tensor) for tensor in graph.initializer}

    def from_band(name: str) -> bool:
        node = producers.get(name)
        while node is not None and node.op_type in ("DequantizeLinear", "QuantizeLinear", "Div", *moves):
            node = producers.get(node.input[0])
        return node is not None and node.op_type == "MatMul"

    return [
        initializers[producers[node.input[1]].input[0]]
        for node in graph.node
        if node.op_type == "Conv" and from_band(node.input[0])
    ]


def test_the_band_is_widened_for_its_convolution_with_zero_weights(qdq: onnx.ModelProto) -> None:
    (before,) = _band_weights(qdq)
    (after,) = _band_weights(_moved(qdq)[0])
    assert before.shape[1] == 2 * MAX_DISP + 1 and after.shape[1] == BAND_CHANNEL_MULTIPLE
    np.testing.assert_array_equal(after[:, : before.shape[1]], before)
    assert before.any() and not after[:, before.shape[1] :].any()


def test_a_grouped_convolution_is_moved_but_not_widened(tmp_path: Path) -> None:
    torch.manual_seed(0)
    feeds = [_input(seed) for seed in range(4)]
    grouped = quantized_module(GroupedAfter(), feeds, tmp_path, ["Conv", "Relu", "Transpose", "Reshape"])
    moved, count = _moved(grouped)
    assert count == 1
    assert [w.shape for w in _band_weights(moved)] == [w.shape for w in _band_weights(grouped)]
    onnx.checker.check_model(moved, full_check=True)
    np.testing.assert_array_equal(_run(moved, 5), _run(grouped, 5))
