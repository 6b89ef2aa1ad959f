"""`export.widen_layers`: a convolution layer with fewer than 16 output channels computes 16 (zero filters) and
slices the first back off after its ReLU, with the same outputs on onnxruntime; wide layers, grouped convolutions
and convolutions whose weights the file does not fix are left alone; a narrow layer read only by convolutions
(and channel slices and size reads) keeps 4 channels for them, with zero weights on the added ones, and the same
outputs; one with another reader keeps its own."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from export.widen_layers import MIN_CHANNELS, MIN_INPUT_CHANNELS, widen_narrow_layers
from service.contract import CPU_EP

RNG = np.random.default_rng(0)


def _conv(
    name: str, source: str, c_in: int, c_out: int, bias: bool
) -> tuple[onnx.NodeProto, list[onnx.TensorProto]]:
    weight = numpy_helper.from_array(RNG.standard_normal((c_out, c_in, 3, 3)).astype(np.float32), f"{name}_w")
    tensors = [weight]
    inputs = [source, weight.name]
    if bias:
        tensors.append(numpy_helper.from_array(RNG.standard_normal(c_out).astype(np.float32), f"{name}_b"))
        inputs.append(tensors[-1].name)
    return helper.make_node("Conv", inputs, [name], name=name, pads=[1, 1, 1, 1]), tensors


def _model(c_out: int) -> onnx.ModelProto:
    """x (1, 4, 8, 8), y (1, 3, 8, 8) -> layer = Relu(conv(x) + conv(y) + bias) with `c_out` channels,
    -> out = Relu(conv(layer)) with MIN_CHANNELS (wide); both are outputs."""
    a, a_tensors = _conv("a", "x", 4, c_out, bias=True)
    b, b_tensors = _conv("b", "y", 3, c_out, bias=False)
    head, head_tensors = _conv("head", "layer", c_out, MIN_CHANNELS, bias=True)
    nodes = [
        a,
        b,
        helper.make_node("Add", ["a", "b"], ["sum"], name="sum"),
        helper.make_node("Relu", ["sum"], ["layer"], name="relu"),
        head,
        helper.make_node("Relu", ["head"], ["out"], name="head_relu"),
    ]
    graph = helper.make_graph(
        nodes,
        "layers",
        [
            helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4, 8, 8]),
            helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 3, 8, 8]),
        ],
        [
            helper.make_tensor_value_info("layer", TensorProto.FLOAT, [1, c_out, 8, 8]),
            helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, MIN_CHANNELS, 8, 8]),
        ],
        [*a_tensors, *b_tensors, *head_tensors],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


FEEDS = {
    "x": RNG.standard_normal((1, 4, 8, 8)).astype(np.float32),
    "y": RNG.standard_normal((1, 3, 8, 8)).astype(np.float32),
}


def _run(model: onnx.ModelProto) -> list[np.ndarray]:
    onnx.checker.check_model(model)
    return ort.InferenceSession(model.SerializeToString(), providers=[CPU_EP]).run(None, FEEDS)


def _weight_channels(model: onnx.ModelProto) -> dict[str, int]:
    initializers = {tensor.name: tensor for tensor in model.graph.initializer}
    return {n.name: int(initializers[n.input[1]].dims[0]) for n in model.graph.node if n.op_type == "Conv"}


def test_a_narrow_layer_is_widened_with_the_same_outputs() -> None:
    model = _model(2)
    before = _run(model)
    assert widen_narrow_layers(model.graph) == 1
    after = _run(model)
    # both parts of the layer are widened; the wide head keeps its own weights and reads the narrow tensor
    assert _weight_channels(model) == {"a": MIN_CHANNELS, "b": MIN_CHANNELS, "head": MIN_CHANNELS}
    head = next(node for node in model.graph.node if node.name == "head")
    assert head.input[:2] == ["layer", "head_w"]
    slices = [node for node in model.graph.node if node.op_type == "Slice"]
    assert [(s.input[0], s.output[0]) for s in slices] == [("layer/wide", "layer")]
    assert after[0].shape == (1, 2, 8, 8)
    for expected, got in zip(before, after, strict=True):
        np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-6)
    # the originals are gone (nothing reads them), the copies are there
    names = {tensor.name for tensor in model.graph.initializer}
    assert "a_w" not in names and "a/widened_1" in names


def test_wide_grouped_and_unknown_layers_are_left_alone() -> None:
    wide = _model(MIN_CHANNELS)
    assert widen_narrow_layers(wide.graph) == 0
    grouped = _model(2)
    grouped.graph.node[0].attribute.append(helper.make_attribute("group", 2))
    assert widen_narrow_layers(grouped.graph) == 0
    computed = _model(2)  # a weight the file computes: not an initializer
    computed.graph.node[1].input[1] = "x"
    assert widen_narrow_layers(computed.graph) == 0


def _read_by_convolutions(readers: tuple[str, ...]) -> onnx.ModelProto:
    """x (1, 4, 8, 8) -> layer = Relu(conv(x)), 2 channels, read by a convolution (-> out), a Shape for its height
    (-> height), and by each of `readers`: "slice" (its second channel -> picked), "add" (layer + layer -> doubled)."""
    a, a_tensors = _conv("a", "x", 4, 2, bias=True)
    head, head_tensors = _conv("head", "layer", 2, MIN_CHANNELS, bias=True)
    bounds = [numpy_helper.from_array(np.array([v], np.int64), f"pick_{i}") for i, v in enumerate((1, 2, 1))]
    two = numpy_helper.from_array(np.array(2, np.int64), "two")
    nodes = [
        a,
        helper.make_node("Relu", ["a"], ["layer"], name="relu"),
        head,
        helper.make_node("Relu", ["head"], ["out"], name="head_relu"),
        helper.make_node("Shape", ["layer"], ["shape"], name="shape"),
        helper.make_node("Gather", ["shape", "two"], ["height"], name="height"),
    ]
    outputs = [
        helper.make_tensor_value_info("out", TensorProto.FLOAT, [1, MIN_CHANNELS, 8, 8]),
        helper.make_tensor_value_info("height", TensorProto.INT64, []),
    ]
    if "slice" in readers:
        nodes.append(helper.make_node("Slice", ["layer", *(b.name for b in bounds)], ["picked"], name="pick"))
        outputs.append(helper.make_tensor_value_info("picked", TensorProto.FLOAT, [1, 1, 8, 8]))
    if "add" in readers:
        nodes.append(helper.make_node("Add", ["layer", "layer"], ["doubled"], name="double"))
        outputs.append(helper.make_tensor_value_info("doubled", TensorProto.FLOAT, [1, 2, 8, 8]))
    graph = helper.make_graph(
        nodes,
        "read_by_convolutions",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 4, 8, 8])],
        outputs,
        [*a_tensors, *head_tensors, *bounds, two],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def _widths(model: onnx.ModelProto) -> tuple[int, int, int]:
    """The channels the layer's narrowing Slice keeps, those of the Slice the head reads, and the input
    channels of the head's weight."""
    initializers = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    producers = {out: node for node in model.graph.node for out in node.output}
    narrowing = next(node for node in model.graph.node if node.name == "relu/narrow")
    head = next(node for node in model.graph.node if node.name == "head")
    read = producers[head.input[0]]
    return (
        int(initializers[narrowing.input[2]][0]),
        int(initializers[read.input[2]][0]),
        int(initializers[head.input[1]].shape[1]),
    )


@pytest.mark.parametrize(
    ("readers", "widths"),
    [
        ((), (MIN_INPUT_CHANNELS,) * 3),  # the narrowing itself is kept 4 wide
        (("slice",), (2, MIN_INPUT_CHANNELS, MIN_INPUT_CHANNELS)),  # the head gets a 4-wide copy of it
    ],
)
def test_a_layer_read_only_by_convolutions_is_read_four_channels_wide_with_the_same_outputs(
    readers: tuple[str, ...], widths: tuple[int, int, int]
) -> None:
    model = _read_by_convolutions(readers)
    before = ort.InferenceSession(model.SerializeToString(), providers=[CPU_EP]).run(None, {"x": FEEDS["x"]})
    assert widen_narrow_layers(model.graph) == 1
    assert _widths(model) == widths
    onnx.checker.check_model(model)
    after = ort.InferenceSession(model.SerializeToString(), providers=[CPU_EP]).run(None, {"x": FEEDS["x"]})
    assert int(after[1]) == 8 and [a.shape for a in after] == [b.shape for b in before]
    for expected, got in zip(before, after, strict=True):
        np.testing.assert_array_equal(got, expected)  # zero weights on zero channels: the same sums


def test_a_layer_with_another_reader_keeps_its_own_channels() -> None:
    model = _read_by_convolutions(("slice", "add"))
    assert widen_narrow_layers(model.graph) == 1
    assert _widths(model) == (2, 2, 2)
