"""`export.fold_pads`: a zero `Pad` -> `Conv` becomes one `Conv` with the pads added to its own, the outputs
identical on onnxruntime; every other kind of `Pad` (non-zero value, reflect mode, channel pads, a second
reader, pads computed from an input) is left alone; a real export keeps no Pad in front of a Conv."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper, numpy_helper

from export.fold_pads import fold_pads_into_convs

WEIGHT = np.random.default_rng(0).standard_normal((4, 3, 3, 3)).astype(np.float32)


def _model(
    pads: list[int], *, value: float = 0.0, mode: str = "constant", extra_reader: bool = False
) -> onnx.ModelProto:
    """x (1, 3, 8, 10) -> Pad (pads from Constant -> Cast, as the exporter writes them) -> Conv 3x3 stride 2,
    own pads (1, 0, 0, 1) -> y; with `extra_reader` the padded tensor is also a graph output."""
    nodes = [
        helper.make_node("Constant", [], ["pads32"], value=numpy_helper.from_array(np.array(pads, np.int32))),
        helper.make_node("Cast", ["pads32"], ["pads"], to=TensorProto.INT64),
        helper.make_node(
            "Constant", [], ["value"], value=numpy_helper.from_array(np.array(value, np.float32))
        ),
        helper.make_node("Pad", ["x", "pads", "value"], ["padded"], mode=mode),
        helper.make_node("Conv", ["padded", "w"], ["y"], strides=[2, 2], pads=[1, 0, 0, 1]),
    ]
    outputs = [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["n", "c", "h", "w"])]
    if extra_reader:
        outputs.append(helper.make_tensor_value_info("padded", TensorProto.FLOAT, ["n", "c", "h", "w"]))
    graph = helper.make_graph(
        nodes,
        "pad_conv",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 8, 10])],
        outputs,
        [numpy_helper.from_array(WEIGHT, "w")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


def _run(model: onnx.ModelProto) -> np.ndarray:
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL  # no folding of its own
    session = ort.InferenceSession(model.SerializeToString(), options, providers=["CPUExecutionProvider"])
    x = np.random.default_rng(1).standard_normal((1, 3, 8, 10)).astype(np.float32)
    return session.run(["y"], {"x": x})[0]


def test_a_zero_pad_is_folded_into_its_conv_with_identical_outputs() -> None:
    model = _model([0, 0, 0, 1, 0, 0, 1, 2])  # (begin N, C, H, W, end N, C, H, W)
    expected = _run(model)
    assert fold_pads_into_convs(model.graph) == 1
    onnx.checker.check_model(model, full_check=True)
    assert [node.op_type for node in model.graph.node] == ["Conv"]  # the pads' Constant / Cast went too
    pads = next(a for a in model.graph.node[0].attribute if a.name == "pads")
    assert list(pads.ints) == [1, 1, 1, 3]  # (top, left, bottom, right): own + folded
    got = _run(model)
    assert got.shape == expected.shape
    np.testing.assert_array_equal(got, expected)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"pads": [0, 0, 0, 1, 0, 0, 1, 0], "value": 0.5},
        {"pads": [0, 0, 1, 1, 0, 0, 1, 1], "mode": "reflect"},
        {"pads": [0, 1, 0, 0, 0, 0, 1, 0]},  # a channel pad: a Conv cannot express it
        {"pads": [0, 0, 0, 1, 0, 0, 1, 0], "extra_reader": True},
    ],
)
def test_other_pads_are_left_alone(kwargs: dict) -> None:
    model = _model(**kwargs)
    before = model.SerializeToString()
    assert fold_pads_into_convs(model.graph) == 0
    assert model.SerializeToString() == before


def test_pads_computed_from_an_input_are_left_alone() -> None:
    model = _model([0, 0, 0, 1, 0, 0, 1, 0])
    pad = next(node for node in model.graph.node if node.op_type == "Pad")
    pad.input[1] = "runtime_pads"
    model.graph.input.append(helper.make_tensor_value_info("runtime_pads", TensorProto.INT64, [8]))
    assert fold_pads_into_convs(model.graph) == 0
