"""The correlation's band cut out of its scores as uint8 in a QDQ int8 graph: `quantize_scores`.

`model.layers.correlation_1d` computes its scores with one `MatMul`, then cuts the band of shifts out of them
with data movements only (`Reshape`, a `Pad` of the flat rows, a `Slice`, a `Transpose`) and divides by the
channel count; the QDQ graph then quantizes the result for the next convolution. Here the `QuantizeLinear`
moves to the `MatMul`'s output instead, with its scale times the divisor, and the movements run on uint8: a
quarter of the bytes, and no division. Exact, bit for bit: quantizing is elementwise, so it commutes with the
movements (the `Pad` fills with the zero point, the quantization of the 0 it filled with), and for a divisor c
that is a power of two, x / c is exact and round(x / c / s) = round(x / (c * s)). Only such a divisor is folded;
a graph without this chain is left alone.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from export.graph_index import GraphIndex, drop_unread, drop_unused_initializers, forget_value_info

#: The data movements of the band (module docstring).
_MOVES = ("Reshape", "Pad", "Slice", "Transpose")


@dataclass(frozen=True)
class _Chain:
    """From a `MatMul`'s output `scores` to a `QuantizeLinear`: the movements in order, and the divisor."""

    scores: str
    moves: tuple[Any, ...]
    divide: Any | None
    divisor: float


def _power_of_two(value: np.ndarray | None) -> float | None:
    """`value` if it is a positive scalar power of two, else None."""
    if value is None or value.size != 1:
        return None
    number = float(value.reshape(()))
    return number if number > 0 and np.log2(number).is_integer() else None


def _zero_pad(index: GraphIndex, pad: Any) -> bool:
    """Whether `pad` fills with the constant 0 (the default) and pads every axis (no `axes` input)."""
    modes = [a.s for a in pad.attribute if a.name == "mode"]
    if modes not in ([], [b"constant"]) or len(pad.input) > 3:
        return False
    if len(pad.input) < 3 or not pad.input[2]:
        return True
    value = index.constant(pad.input[2])
    return value is not None and not value.any()


def _chain(index: GraphIndex, quantize: Any) -> _Chain | None:
    """The chain from a `MatMul` to `quantize` (module docstring), or None."""
    moves: list[Any] = []
    divide, divisor = None, 1.0
    name = quantize.input[0]
    node = index.producers.get(name)
    while node is not None and index.only_reader(name) is not None:
        if node.op_type == "Div" and divide is None:
            step = _power_of_two(index.constant(node.input[1]))
            if step is None:
                return None
            divide, divisor = node, step
        elif node.op_type in _MOVES and (node.op_type != "Pad" or _zero_pad(index, node)):
            moves.insert(0, node)
        else:
            break
        name = node.input[0]
        node = index.producers.get(name)
    if node is None or node.op_type != "MatMul" or not moves:
        return None
    return _Chain(scores=name, moves=tuple(moves), divide=divide, divisor=divisor)


def _requantize(graph: Any, quantize: Any, chain: _Chain, scale: np.ndarray) -> None:
    """Rewrite `chain` (`_chain`) in place so that `quantize`, of scale `scale`, quantizes its scores and its
    movements carry uint8. In place, not by rebuilding the node list: the caller's nodes stay the graph's."""
    from onnx import helper, numpy_helper

    folded = f"{quantize.input[1]}_times_{chain.divisor:g}"
    graph.initializer.append(
        numpy_helper.from_array((scale * np.float32(chain.divisor)).astype(np.float32), folded)
    )
    quantized = f"{chain.scores}_quantized"
    zero_point = quantize.input[2]
    source = quantized
    for move in chain.moves:
        move.input[0] = source
        if move.op_type == "Pad":
            del move.input[2:]
            move.input.append(zero_point)  # the quantized 0
        source = move.output[0]
    chain.moves[-1].output[0] = quantize.output[0]
    for node in (quantize, chain.divide):
        if node is not None:
            graph.node.remove(node)
    first = next(i for i, node in enumerate(graph.node) if node is chain.moves[0])
    graph.node.insert(
        first,
        helper.make_node("QuantizeLinear", [chain.scores, folded, zero_point], [quantized], name=quantized),
    )


def quantize_scores(graph: Any) -> int:
    """Move each `QuantizeLinear` of `graph` (an `onnx.GraphProto` of a QDQ model, changed in place) that reads a
    `MatMul`'s output through data movements and a power-of-two division to that output (module docstring); the
    number moved. Only quantizations with a scalar scale and zero point are moved; the divisors left unread go."""
    moved = 0
    index = GraphIndex(graph)
    for quantize in [node for node in graph.node if node.op_type == "QuantizeLinear"]:
        scale = index.constant(quantize.input[1])
        zero = index.constant(quantize.input[2]) if len(quantize.input) > 2 else None
        chain = _chain(index, quantize)
        if chain is None or scale is None or scale.size != 1 or zero is None or zero.size != 1:
            continue
        renamed = {node.output[0] for node in chain.moves} | {chain.divide.output[0] if chain.divide else ""}
        _requantize(graph, quantize, chain, scale)
        forget_value_info(graph, renamed)  # now uint8, or gone
        moved += 1
        index = GraphIndex(graph)  # afresh: the rewrite changed the graph
    drop_unread(graph, ("Constant",))  # the divisors, not left for onnxruntime to warn about
    drop_unused_initializers(graph)
    return moved
