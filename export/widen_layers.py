"""The narrow convolution layers of an fp32 ONNX graph widened, for onnxruntime's int8 kernels:
`widen_narrow_layers(graph)`.

A layer is what `export.quantize_qdq.convolution_layers` quantizes: `Conv` nodes (the parts of a split
convolution, `model.layers.ConvReLU`) summed by `Add`s, then a `Relu`. Where a layer has fewer than
`MIN_CHANNELS` output channels (the disparity heads, 1 or 2; the polyphase phases of the disparities'
up-sampling), each of its convolutions gets zero filters and zero biases up to `MIN_CHANNELS`, and a `Slice`
after the `Relu` keeps the first channels under the `Relu`'s output name. The same numbers: the kept channels are
the same sums, the added ones are ReLU(0) = 0 and sliced off. Why: onnxruntime's `QLinearConv` (NHWC int8) runs
a convolution with 2 output channels slower than one with 16 (docs/benchmarks.md), while its fp32 kernels do
not care; so only the QDQ int8 route widens, and only the copy it quantizes (`export.quantize_qdq`).

A layer is widened only when every one of its convolutions has its weight (and bias, if any) as an initializer,
`group` 1, and the same output channel count; its initializers are copied, never changed in place (another node
may share them).
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: Output channels a narrow layer is widened to.
MIN_CHANNELS = 16


def _layer_convs(node: Any, producers: dict[str, Any]) -> list[Any] | None:
    """The `Conv` nodes that `node` sums (itself if a `Conv`, through `Add`s), or None if it is anything else."""
    if node is None:
        return None
    if node.op_type == "Conv":
        return [node]
    if node.op_type != "Add":
        return None
    convs: list[Any] = []
    for name in node.input:
        part = _layer_convs(producers.get(name), producers)
        if part is None:
            return None
        convs += part
    return convs


def _narrow_channels(convs: list[Any], initializers: dict[str, Any]) -> int | None:
    """The common output channel count of `convs` if they can be widened (module docstring), else None."""
    counts = set()
    for conv in convs:
        groups = [a.i for a in conv.attribute if a.name == "group"]
        if groups not in ([], [1]) or any(name not in initializers for name in conv.input[1:]):
            return None
        counts.add(int(initializers[conv.input[1]].dims[0]))
    return counts.pop() if len(counts) == 1 else None


def _widened(tensor: Any, name: str) -> Any:
    """A copy of initializer `tensor` (C_out, ...) named `name`, zero-padded to MIN_CHANNELS along axis 0."""
    from onnx import numpy_helper

    array = numpy_helper.to_array(tensor)
    wide = np.zeros((MIN_CHANNELS, *array.shape[1:]), array.dtype)
    wide[: array.shape[0]] = array
    return numpy_helper.from_array(wide, name)


def _widen(convs: list[Any], graph: Any, initializers: dict[str, Any]) -> None:
    """Point each of `convs` at widened copies of its weight and bias."""
    for conv in convs:
        for index in range(1, len(conv.input)):
            copy = _widened(initializers[conv.input[index]], f"{conv.name}/widened_{index}")
            graph.initializer.append(copy)
            conv.input[index] = copy.name


def _narrowing(relu: Any, channels: int, graph: Any) -> Any:
    """The `Slice` that keeps the first `channels` channels of `relu`'s output, under that output's name
    (`relu` now writes the wide tensor)."""
    from onnx import helper, numpy_helper

    name = relu.output[0]
    relu.output[0] = f"{name}/wide"
    bounds = [f"{name}/narrow_{part}" for part in ("starts", "ends", "axes")]
    for bound, value in zip(bounds, (0, channels, 1), strict=True):
        graph.initializer.append(numpy_helper.from_array(np.array([value], np.int64), bound))
    return helper.make_node("Slice", [relu.output[0], *bounds], [name], name=f"{relu.name}/narrow")


def _drop_unused_initializers(graph: Any) -> None:
    used = {name for node in graph.node for name in node.input} | {value.name for value in graph.output}
    kept = [tensor for tensor in graph.initializer if tensor.name in used]
    del graph.initializer[:]
    graph.initializer.extend(kept)


def widen_narrow_layers(graph: Any) -> int:
    """Widen every narrow layer of `graph` (an `onnx.GraphProto`, changed in place; module docstring); the
    number widened."""
    initializers = {tensor.name: tensor for tensor in graph.initializer}
    producers = {output: node for node in graph.node for output in node.output}
    nodes: list[Any] = []
    for node in graph.node:
        nodes.append(node)
        convs = _layer_convs(producers.get(node.input[0]), producers) if node.op_type == "Relu" else None
        channels = _narrow_channels(convs, initializers) if convs else None
        if convs and channels is not None and channels < MIN_CHANNELS:
            _widen(convs, graph, initializers)
            nodes.append(_narrowing(node, channels, graph))
    widened = len(nodes) - len(graph.node)
    del graph.node[:]
    graph.node.extend(nodes)
    _drop_unused_initializers(graph)
    return widened
