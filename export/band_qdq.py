"""The correlation's band cut out of its scores as uint8 in a QDQ int8 graph: `quantize_scores`.

`model.layers.correlation_1d` computes its scores with one `MatMul`, then cuts the band of shifts out of them
with data movements only (`Reshape`, a `Pad` of the flat rows, a `Slice`, a `Transpose`) and divides by the
channel count; the QDQ graph then quantizes the result for the next convolution. Here the `QuantizeLinear`
moves to the `MatMul`'s output instead, with its scale times the divisor, and the movements run on uint8: a
quarter of the bytes, and no division. Exact, bit for bit: quantizing is elementwise, so it commutes with the
movements (the `Pad` fills with the zero point, the quantization of the 0 it filled with), and for a divisor c
that is a power of two, x / c is exact and round(x / c / s) = round(x / (c * s)). Only such a divisor is folded;
a graph without this chain is left alone.

Then the band is widened for the convolutions that read it (`widen_band`): its `Slice` keeps the first multiple
of `BAND_CHANNEL_MULTIPLE` entries of each row instead of the 2 * max_disp + 1 shifts (41 -> 48), the `Reshape`
after it takes that width, and each convolution gets zero weights for the added channels. Exact, bit for bit:
the added channels hold the next entries of the scores' rows (values, quantized like the rest), and a zero weight
takes nothing from any value. After the calibration, so the scale is the shifts' own. Why: onnxruntime's int8
convolution runs 41 input channels at about half the rate of 48 (`python -m benchmarks.int8_conv --channels
41,48`; docs/benchmarks.md). A row has block + 2 * max_disp + 1 entries with block >= 64
(`model.layers.CORRELATION_BLOCK`), so the widened slice always finds them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from export.graph_index import GraphIndex, drop_unread, drop_unused_initializers, forget_value_info

#: The data movements of the band (module docstring).
_MOVES = ("Reshape", "Pad", "Slice", "Transpose")
#: The band is widened to a multiple of this many channels for its convolutions (module docstring).
BAND_CHANNEL_MULTIPLE = 16
#: The nodes of a `Reshape`'s computed shape, removed once nothing reads them.
_SHAPE_OPS = ("Constant", "Shape", "Gather", "Unsqueeze", "Concat")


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


def _band_slice(index: GraphIndex, chain: _Chain) -> tuple[Any, Any, int] | None:
    """(the `Slice` that cuts the band, the `Reshape` after it, its shift count) of `chain`, or None: a slice
    from 0 of the last axis of the 5-D rows (B, H, blocks, block, entries), step 1, then a `Reshape` that
    `widen_band` can give a new width (no `allowzero`)."""
    for move, after in zip(chain.moves, chain.moves[1:], strict=False):
        if move.op_type != "Slice" or len(move.input) < 4 or not all(move.input[1:]):
            continue
        bounds = [index.constant(name) for name in move.input[1:]]
        if any(bound is None for bound in bounds):
            continue
        starts, ends, axes, *steps = (np.asarray(bound).reshape(-1).tolist() for bound in bounds)
        allowzero = [a.i for a in after.attribute if a.name == "allowzero"]
        last_axis = axes in ([-1], [4]) and starts == [0] and len(ends) == 1 and steps in ([], [[1]])
        if last_axis and after.op_type == "Reshape" and allowzero in ([], [0]):
            return move, after, int(ends[0])
    return None


def _shape_ends_with(index: GraphIndex, shape: str, channels: int) -> bool:
    """Whether the `Reshape` target `shape` has 4 entries, the last `channels`: a constant, or a `Concat` (the
    exporter's, of sizes read at run time) whose last part is the constant `channels`."""
    value = index.constant(shape)
    if value is not None:
        return value.shape == (4,) and int(value[-1]) == channels
    concat = index.producers.get(shape)
    if concat is None or concat.op_type != "Concat" or len(concat.input) != 4:
        return False
    last = index.constant(concat.input[-1])
    return last is not None and last.reshape(-1).tolist() == [channels]


def _band_weight(index: GraphIndex, conv: Any, data: str, channels: int) -> Any | None:
    """The `DequantizeLinear` of `conv`'s weight if `conv` is a convolution reading `data` as its data input with a
    weight of `channels` input channels (so `group` 1) dequantized from an initializer for it alone, else None."""
    weight = index.producers.get(conv.input[1]) if conv.op_type == "Conv" else None
    if weight is None or conv.input[0] != data or weight.op_type != "DequantizeLinear":
        return None
    quantized = index.initializers.get(weight.input[0])
    if quantized is None or index.only_reader(weight.output[0]) is not conv or quantized.dims[1] != channels:
        return None
    return weight


def _band_convolutions(index: GraphIndex, band: str, channels: int) -> list[Any] | None:
    """The weight `DequantizeLinear`s (`_band_weight`) of the convolutions that read `band` through a
    `DequantizeLinear` each, or None if anything else reads it."""
    weights = []
    for dequantize in index.consumers.get(band, []):
        convs = index.consumers.get(dequantize.output[0], [])
        if dequantize.op_type != "DequantizeLinear" or not convs or dequantize.output[0] in index.outputs:
            return None
        for conv in convs:
            weight = _band_weight(index, conv, dequantize.output[0], channels)
            if weight is None:
                return None
            weights.append(weight)
    return weights or None


def widen_band(graph: Any, index: GraphIndex, chain: _Chain, band: str) -> set[str]:
    """Widen the band `band` that `chain` (rewritten by `_requantize`) cuts out to a multiple of
    `BAND_CHANNEL_MULTIPLE` channels for the convolutions reading it (module docstring); the tensors that it
    widened (none if it did not)."""
    from onnx import numpy_helper

    found = _band_slice(index, chain)
    if found is None or not _shape_ends_with(index, found[1].input[1], found[2]):
        return set()
    band_slice, reshape, channels = found
    wide = -(-channels // BAND_CHANNEL_MULTIPLE) * BAND_CHANNEL_MULTIPLE
    weights = _band_convolutions(index, band, channels) if wide != channels else None
    if weights is None:
        return set()
    # (B, H, blocks, block, wide) -> (B, H, blocks * block, wide): B and H copied (0), the columns inferred
    for name, value in ((f"{band}/wide_ends", [wide]), (f"{band}/wide_shape", [0, 0, -1, wide])):
        graph.initializer.append(numpy_helper.from_array(np.array(value, np.int64), name))
    band_slice.input[2], reshape.input[1] = f"{band}/wide_ends", f"{band}/wide_shape"
    for weight in weights:
        array = numpy_helper.to_array(index.initializers[weight.input[0]])
        padded = np.pad(array, ((0, 0), (0, wide - channels), (0, 0), (0, 0)))  # zero weights: nothing taken
        graph.initializer.append(numpy_helper.from_array(padded, f"{weight.input[0]}/wide"))
        weight.input[0] = f"{weight.input[0]}/wide"
    dequantized = {reader.output[0] for reader in index.consumers[band]}
    return {node.output[0] for node in chain.moves[chain.moves.index(band_slice) :]} | dequantized


def quantize_scores(graph: Any) -> int:
    """Move each `QuantizeLinear` of `graph` (an `onnx.GraphProto` of a QDQ model, changed in place) that reads a
    `MatMul`'s output through data movements and a power-of-two division to that output, and widen its band where
    only convolutions read it (module docstring); the number moved. Only quantizations with a scalar scale and
    zero point are moved; the divisors and the band's shapes left unread go."""
    moved = 0
    index = GraphIndex(graph)
    for quantize in [node for node in graph.node if node.op_type == "QuantizeLinear"]:
        scale = index.constant(quantize.input[1])
        zero = index.constant(quantize.input[2]) if len(quantize.input) > 2 else None
        chain = _chain(index, quantize)
        if chain is None or scale is None or scale.size != 1 or zero is None or zero.size != 1:
            continue
        renamed = {node.output[0] for node in chain.moves} | {chain.divide.output[0] if chain.divide else ""}
        band = quantize.output[0]
        _requantize(graph, quantize, chain, scale)
        forget_value_info(graph, renamed)  # now uint8, or gone
        moved += 1
        index = GraphIndex(graph)  # afresh: the rewrite changed the graph
        widened = widen_band(graph, index, chain, band)
        if widened:
            forget_value_info(graph, widened)
            index = GraphIndex(graph)
    # the divisors and the band's old shapes, not left for onnxruntime to warn about
    drop_unread(graph, _SHAPE_OPS)
    drop_unused_initializers(graph)
    return moved
