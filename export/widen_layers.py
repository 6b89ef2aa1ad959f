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

Where such a layer has fewer than `MIN_INPUT_CHANNELS` channels and only convolutions read it (`group` 1, the
weight an initializer, the layer the data input), besides `Slice`s of its own channels and `Shape`s read for H
and W, the convolutions read `MIN_INPUT_CHANNELS` of its widened channels instead (the added ones are the zeros
above) with zero weights for them: the same sums again. Its `Slice` keeps them, or, where channel `Slice`s read
it too, a copy of that `Slice` does, for the convolutions only (onnxruntime fuses slices that split a tensor into
one `Split`). The phases of a polyphase interleave (`export.polyphase`, which reads its channel count at run
time) are kept so together, where only such convolutions read the interleaved result. Why: onnxruntime's int8
convolution takes a slow path for 1 to 3 input channels (`python -m benchmarks.int8_conv`; the figures are in
docs/benchmarks.md).

A layer is widened only when every one of its convolutions has its weight (and bias, if any) as an initializer,
`group` 1, and the same output channel count; its initializers are copied, never changed in place (another node
may share them).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from export.graph_index import GraphIndex, drop_unused_initializers

#: Output channels a narrow layer is widened to.
MIN_CHANNELS = 16
#: Channels a widened layer keeps for readers that are all convolutions (module docstring): the fastest input
#: channel count for onnxruntime's int8 convolution (`benchmarks.int8_conv`).
MIN_INPUT_CHANNELS = 4
#: The layout operators of a polyphase interleave, from its phases to its result (`export.polyphase`).
_INTERLEAVE_OPS = ("Transpose", "Unsqueeze", "Concat", "Reshape")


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


def _reads_spatial_size(node: Any, index: GraphIndex) -> bool:
    """Whether `node` is a `Shape` whose every reader is a `Gather` of its H or W (a polyphase layer's size)."""
    readers = index.consumers.get(node.output[0], [])
    if node.op_type != "Shape" or node.attribute or not readers:
        return False
    picks = [index.constant(r.input[1]) if r.op_type == "Gather" else None for r in readers]
    return all(
        pick is not None and pick.size == 1 and int(pick.reshape(())) in (2, 3, -1, -2) for pick in picks
    )


def _reads_channels_only(node: Any, name: str, channels: int, index: GraphIndex) -> bool:
    """Whether `node` reads tensor `name` of `channels` channels as a convolution that can take zero channels
    more (its data input, `group` 1, its weight an initializer), as a `Slice` of channels within the first
    `channels` (axis 1, step 1), or as a `Shape` read for H and W only."""
    if node.op_type == "Conv":
        groups = [a.i for a in node.attribute if a.name == "group"]
        return (
            node.input[0] == name
            and name not in node.input[1:]
            and groups in ([], [1])
            and (node.input[1] in index.initializers)
        )
    if node.op_type == "Shape":
        return _reads_spatial_size(node, index)
    if node.op_type != "Slice" or node.input[0] != name or len(node.input) < 4:
        return False
    bounds = [index.constant(bound) for bound in node.input[1:]]
    if any(bound is None or bound.size != 1 for bound in bounds):
        return False
    start, end, axis, *step = (int(bound.reshape(())) for bound in bounds if bound is not None)
    return axis == 1 and 0 <= start < end <= channels and step in ([], [1])


def _read_only_by_convolutions(name: str, channels: int, index: GraphIndex) -> bool:
    """Whether tensor `name` of `channels` channels is read, and only as `_reads_channels_only` allows."""
    readers = index.consumers.get(name, [])
    return (
        channels < MIN_INPUT_CHANNELS
        and name not in index.outputs
        and bool(readers)
        and all(_reads_channels_only(node, name, channels, index) for node in readers)
    )


def _channels_at_run_time(shape: str, index: GraphIndex) -> bool:
    """Whether a `Reshape`'s `shape` takes its last entry, the channel count of a channels-last stack, at run
    time: from a `Concat` whose last part the file does not fix (as `export.polyphase` writes it)."""
    node = index.producers.get(shape)
    return node is not None and node.op_type == "Concat" and index.constant(node.input[-1]) is None


def _interleave_of(name: str, index: GraphIndex) -> str | None:
    """The result of the polyphase interleave (`export.polyphase`) that tensor `name` is a phase of, or None.

    From `name`, each tensor on the way is read by one of `_INTERLEAVE_OPS` (as its data) and otherwise by `Shape`s
    only (the interleave reads its channel count so), every `Reshape` on the way takes its channel count at run
    time (`_channels_at_run_time`), and at least one `Concat` stacks; the result is the first tensor read by
    anything else."""
    stacked = False
    while name not in index.outputs:
        readers = [node for node in index.consumers.get(name, []) if node.op_type != "Shape"]
        if len(readers) != 1 or readers[0].op_type not in _INTERLEAVE_OPS:
            break
        node = readers[0]
        if node.op_type != "Concat" and node.input[0] != name:
            return None
        if node.op_type == "Reshape" and not _channels_at_run_time(node.input[1], index):
            return None
        stacked = stacked or node.op_type == "Concat"
        name = node.output[0]
    return name if stacked else None


def _phases_of(result: str, index: GraphIndex) -> set[str]:
    """The tensors an interleave's `result` stacks: back through `_INTERLEAVE_OPS` (every input of a `Concat`,
    the data input of the others) to the first tensor that none of them writes."""
    node = index.producers.get(result)
    if node is None or node.op_type not in _INTERLEAVE_OPS:
        return {result}
    sources = node.input if node.op_type == "Concat" else node.input[:1]
    return set().union(*(_phases_of(name, index) for name in sources))


def _keep(slices: list[Any], convs: list[Any], index: GraphIndex) -> None:
    """Make each of `slices` keep MIN_INPUT_CHANNELS channels, and give each of `convs` (which read them) zero
    weights for the added ones."""
    from onnx import numpy_helper

    for slice_node in slices:
        ends = numpy_helper.from_array(
            np.array([MIN_INPUT_CHANNELS], np.int64), f"{slice_node.output[0]}/narrow_ends_wide"
        )
        index.graph.initializer.append(ends)
        slice_node.input[2] = ends.name
    for conv in convs:
        weight = numpy_helper.to_array(index.initializers[conv.input[1]])
        padding = ((0, 0), (0, MIN_INPUT_CHANNELS - weight.shape[1]), (0, 0), (0, 0))
        wide = numpy_helper.from_array(np.pad(weight, padding), f"{conv.name}/wide_inputs")
        index.graph.initializer.append(wide)
        index.initializers[wide.name] = wide
        conv.input[1] = wide.name


def _convolutions_slice(name: str, index: GraphIndex) -> Any:
    """A copy of the narrowing `Slice` of tensor `name`, inserted after it, that the convolutions reading `name`
    read instead. Why: the channel `Slice`s reading `name` stay on the narrow tensor, where onnxruntime fuses
    those that split it into one `Split`."""
    from onnx import helper

    narrowing = index.producers[name]
    copy = helper.make_node(
        "Slice", list(narrowing.input), [f"{name}/for_convolutions"], name=f"{narrowing.name}_conv"
    )
    position = next(i for i, node in enumerate(index.graph.node) if node is narrowing)
    index.graph.node.insert(position + 1, copy)
    for conv in [node for node in index.consumers[name] if node.op_type == "Conv"]:
        conv.input[0] = copy.output[0]
    return index.graph.node[position + 1]


def _keep_for_convolutions(narrowings: list[tuple[str, int]], index: GraphIndex) -> None:
    """Keep MIN_INPUT_CHANNELS channels of each narrowed tensor of `narrowings` (name, channels) that only
    convolutions read, directly or as a phase of an interleave all of whose phases are such (module docstring)."""
    channels_of = dict(narrowings)
    interleaves: dict[str, list[str]] = {}
    for name, channels in narrowings:
        if _read_only_by_convolutions(name, channels, index):
            convs = [node for node in index.consumers[name] if node.op_type == "Conv"]
            sliced = any(node.op_type == "Slice" for node in index.consumers[name])
            _keep([_convolutions_slice(name, index) if sliced else index.producers[name]], convs, index)
            continue
        result = _interleave_of(name, index)
        if result is not None:
            interleaves.setdefault(result, []).append(name)
    for result, phases in interleaves.items():
        widths = {channels_of[name] for name in phases}
        whole = _phases_of(result, index) == set(phases) and len(widths) == 1
        if whole and _read_only_by_convolutions(result, widths.pop(), index):
            convs = [node for node in index.consumers[result] if node.op_type == "Conv"]
            _keep([index.producers[name] for name in phases], convs, index)


def widen_narrow_layers(graph: Any) -> int:
    """Widen every narrow layer of `graph` (an `onnx.GraphProto`, changed in place; module docstring), and keep
    `MIN_INPUT_CHANNELS` of it where only convolutions read it; the number of layers widened."""
    index = GraphIndex(graph)
    nodes: list[Any] = []
    narrowings: list[tuple[str, int]] = []  # the narrowed tensors (nodes are copied into the graph below)
    for node in graph.node:
        nodes.append(node)
        convs = (
            _layer_convs(index.producers.get(node.input[0]), index.producers)
            if node.op_type == "Relu"
            else None
        )
        channels = _narrow_channels(convs, index.initializers) if convs else None
        if convs and channels is not None and channels < MIN_CHANNELS:
            _widen(convs, graph, index.initializers)
            nodes.append(_narrowing(node, channels, graph))
            narrowings.append((nodes[-1].output[0], channels))
    del graph.node[:]
    graph.node.extend(nodes)
    index = GraphIndex(graph)
    _keep_for_convolutions(narrowings, index)
    drop_unused_initializers(graph)
    return len(narrowings)
