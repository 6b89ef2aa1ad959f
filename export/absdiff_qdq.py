"""The refinement's reconstruction error |A - B| computed on uint8 in a QDQ int8 graph: `quantize_abs_differences`.

e_L = |F^0 - w(F^0)| (`model.refinement`) reaches the QDQ graph as a `Sub` of A, the dequantized feature
(q_a - 0) * s, and B, the back-warped feature in fp32 (`export.warp_qdq`), an `Abs`, and a `QuantizeLinear` to
(s_o, 0) for r_conv0: with A's dequantization, four fp32 passes over a full-resolution 32-channel tensor. Here B
is quantized on A's grid where its warp's sum is formed, so that its reorders move uint8, and

    |A - B| = relu(A - B) + relu(B - A),

each relu a `DequantizeLinear` pair, an `Add` and a `QuantizeLinear` to zero point 0, whose saturation at 0 is
the relu: the second input is dequantized with the scale -s. onnxruntime fuses each of the three sums into a
`QLinearAdd`, one pass over uint8 each. Exact for the quantized B: round(relu(x) / s_o) + round(relu(-x) / s_o)
= round(|x| / s_o), one of the two being 0, and the saturation at 255 is the one the `QuantizeLinear` had. B on
A's grid is the one rounding added, half a step of s at most; the export's accuracy check measures it with the rest.

Only a difference whose A and output grids have zero point 0 (a ReLU's output, an absolute value) is rewritten,
and only where B is an `Add` or a `DequantizeLinear` (a warp's sum) reached through `Reshape`, `Transpose` and
casts to float; anything else is left alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from export.graph_index import VIEW_OPS, GraphIndex, drop_unread, forget_value_info, is_float_view

#: The fp32 producers a B may have: a warp's sum of corners, or one dequantized tensor.
_SUMS = ("Add", "DequantizeLinear")


@dataclass(frozen=True)
class _Difference:
    """One |A - B| to rewrite: its `Sub`, `Abs` and output `QuantizeLinear`, A's dequantization, and B's views
    from its sum (first to last)."""

    sub: Any
    abs: Any
    quantize: Any
    dequantize_a: Any
    views: tuple[Any, ...]
    b_sum: str


def _views_from_sum(index: GraphIndex, name: str) -> tuple[tuple[Any, ...], str] | None:
    """The views (`VIEW_OPS`, casts to float only) from a `_SUMS` output to tensor `name`, first to last, and that
    output; None where something else stands between, or a view has another reader."""
    views: list[Any] = []
    node = index.producers.get(name)
    while node is not None and node.op_type in VIEW_OPS:
        if not is_float_view(node) or index.only_reader(node.output[0]) is None:
            return None
        views.insert(0, node)
        name = node.input[0]
        node = index.producers.get(name)
    if node is None or node.op_type not in _SUMS or index.only_reader(name) is None:
        return None
    return tuple(views), name


def _difference(index: GraphIndex, quantize: Any) -> _Difference | None:
    """The |A - B| that `quantize` quantizes (module docstring), or None."""
    abs_node = index.producers.get(quantize.input[0])
    if abs_node is None or abs_node.op_type != "Abs" or index.only_reader(abs_node.output[0]) is None:
        return None
    sub = index.producers.get(abs_node.input[0])
    if sub is None or sub.op_type != "Sub" or index.only_reader(sub.output[0]) is None:
        return None
    dequantize_a = index.producers.get(sub.input[0])
    if dequantize_a is None or dequantize_a.op_type != "DequantizeLinear":
        return None
    if not (index.has_zero_grid(dequantize_a) and index.has_zero_grid(quantize)):
        return None
    found = _views_from_sum(index, sub.input[1])
    if found is None:
        return None
    return _Difference(sub, abs_node, quantize, dequantize_a, *found)


def _relu_of_difference(
    first: str, second: str, grid: tuple[str, str, str], out: tuple[str, str], name: str
) -> list[Any]:
    """relu(first - second) on uint8 (module docstring): the nodes, whose last output is `name`. `grid` is the
    inputs' (scale, negated scale, zero point), `out` the result's (scale, zero point)."""
    from onnx import helper

    scale, negated, zero = grid
    return [
        helper.make_node("DequantizeLinear", [first, scale, zero], [f"{name}_plus"], name=f"{name}_plus"),
        helper.make_node(
            "DequantizeLinear", [second, negated, zero], [f"{name}_minus"], name=f"{name}_minus"
        ),
        helper.make_node("Add", [f"{name}_plus", f"{name}_minus"], [f"{name}_sum"], name=f"{name}_sum"),
        helper.make_node("QuantizeLinear", [f"{name}_sum", *out], [name], name=name),
    ]


def _quantize_b(graph: Any, difference: _Difference) -> str:
    """Quantize B on A's grid at its sum, its views moving uint8 (its casts dropped); B's quantized name."""
    from onnx import helper

    scale, zero = difference.dequantize_a.input[1], difference.dequantize_a.input[2]
    quantized = f"{difference.b_sum}_on_grid"
    source = quantized
    for view in difference.views:
        if view.op_type == "Cast":  # to float: B is uint8 now
            graph.node.remove(view)
            continue
        view.input[0] = source
        source = view.output[0]
    at = next(i for i, node in enumerate(graph.node) if difference.b_sum in node.output) + 1
    graph.node.insert(
        at, helper.make_node("QuantizeLinear", [difference.b_sum, scale, zero], [quantized], name=quantized)
    )
    return source


def _rewrite(graph: Any, index: GraphIndex, difference: _Difference) -> None:
    """Replace `difference`'s Sub and Abs by the three uint8 sums of the module docstring."""
    from onnx import helper, numpy_helper

    scale, zero = difference.dequantize_a.input[1], difference.dequantize_a.input[2]
    negated = f"{scale}_negated"
    if negated not in index.initializers:
        value = -np.asarray(index.constant(scale), dtype=np.float32)
        graph.initializer.append(numpy_helper.from_array(value, negated))
    a, b = difference.dequantize_a.input[0], _quantize_b(graph, difference)
    out = (difference.quantize.input[1], difference.quantize.input[2])
    base = difference.abs.output[0]
    parts = [f"{base}_a_minus_b", f"{base}_b_minus_a"]
    nodes = _relu_of_difference(a, b, (scale, negated, zero), out, parts[0])
    nodes += _relu_of_difference(b, a, (scale, negated, zero), out, parts[1])
    nodes += [
        helper.make_node("DequantizeLinear", [part, *out], [f"{part}_dq"], name=f"{part}_dq")
        for part in parts
    ]
    nodes.append(helper.make_node("Add", [f"{parts[0]}_dq", f"{parts[1]}_dq"], [base], name=base))
    at = next(i for i, node in enumerate(graph.node) if node is difference.sub)
    graph.node.remove(difference.sub)
    graph.node.remove(difference.abs)
    for node in reversed(nodes):
        graph.node.insert(at, node)
    difference.quantize.input[0] = base


def quantize_abs_differences(graph: Any) -> int:
    """Compute each quantized |A - B| of `graph` (an `onnx.GraphProto` of a QDQ model, changed in place) on uint8
    (module docstring); the number rewritten. A's dequantizations left unread go."""
    rewritten = 0
    index = GraphIndex(graph)
    for quantize in [node for node in graph.node if node.op_type == "QuantizeLinear"]:
        difference = _difference(index, quantize)
        if difference is None:
            continue
        _rewrite(graph, index, difference)
        forget_value_info(graph, {view.output[0] for view in difference.views} | {difference.sub.output[0]})
        rewritten += 1
        index = GraphIndex(graph)  # afresh: the rewrite changed the graph
    drop_unread(graph, ("DequantizeLinear",))
    return rewritten
