"""Zero `Pad` nodes folded into the `Conv` they feed, in an exported ONNX graph: `fold_pads_into_convs(graph)`.

The network pads explicitly where TF's 'SAME' padding is asymmetric (the stride-2 convolutions pad 0 before
and 1 after, `model.layers.ConvReLU`), which exports as `Pad` -> `Conv`. ONNX `Conv` takes asymmetric pads
itself, so such a pair is one `Conv` with the spatial pads added to its own: the same sums. Why in the file:
onnxruntime folds the pair at load time in an fp32 graph, but not once quantization has put a
QuantizeLinear / DequantizeLinear pair between them, so the QDQ int8 model ran every such `Pad` in fp32 on the
full activation (docs/export.md#tf-same-pads-folded-into-the-convolutions has the figure).

A `Pad` is folded only when all of these hold: mode `constant` with value 0 (absent, or a constant 0), no
`axes` input, pads known in the file (an initializer or a `Constant`, possibly through `Cast`), none of them
negative and none on the batch or channel axes of a 4-D tensor, and its output read by exactly one node, a
`Conv` (as its data input, with explicit pads) and not a graph output.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from export.graph_index import GraphIndex, drop_unread

#: Pads of a 4-D Pad: (begin N, C, H, W, end N, C, H, W); a Conv's: (begin H, W, end H, W).
_PAD_LENGTH = 8
#: Operators a folded Pad's pads are computed with, removed once nothing reads them.
_PURE = ("Constant", "ConstantOfShape", "Concat", "Slice", "Reshape", "Transpose", "Cast")


def _attribute(node: Any, name: str) -> Any | None:
    return next((a for a in node.attribute if a.name == name), None)


def _zero_constant_pad(pad: Any, index: GraphIndex) -> list[int] | None:
    """The spatial pads (top, left, bottom, right) of a zero, 4-D, non-negative `Pad` on H and W only, else None."""
    mode = _attribute(pad, "mode")
    if mode is not None and mode.s not in (b"", b"constant"):
        return None
    if len(pad.input) > 3 and pad.input[3]:  # axes
        return None
    if len(pad.input) > 2 and pad.input[2]:
        value = index.constant(pad.input[2])
        if value is None or np.any(value != 0):
            return None
    pads = index.constant(pad.input[1])
    if pads is None or pads.size != _PAD_LENGTH or np.any(pads < 0):
        return None
    n0, c0, top, left, n1, c1, bottom, right = (int(v) for v in pads.reshape(-1))
    return [top, left, bottom, right] if n0 == c0 == n1 == c1 == 0 else None


def _foldable_conv(pad: Any, index: GraphIndex) -> Any | None:
    """The one Conv reading `pad`'s output, as its data input only, with explicit pads; else None."""
    readers = index.consumers.get(pad.output[0], [])
    if pad.output[0] in index.outputs or len(readers) != 1:
        return None
    conv = readers[0]
    if conv.op_type != "Conv" or conv.input[0] != pad.output[0] or pad.output[0] in conv.input[1:]:
        return None
    auto_pad = _attribute(conv, "auto_pad")
    return conv if auto_pad is None or auto_pad.s in (b"", b"NOTSET") else None


def _add_pads(conv: Any, spatial: list[int]) -> None:
    """Add `spatial` (top, left, bottom, right) to `conv`'s own pads, in place."""
    from onnx import helper

    own = _attribute(conv, "pads")
    total = [a + b for a, b in zip(own.ints if own is not None else [0, 0, 0, 0], spatial, strict=True)]
    if own is not None:
        conv.attribute.remove(own)
    conv.attribute.append(helper.make_attribute("pads", total))


def fold_pads_into_convs(graph: Any) -> int:
    """Fold every foldable `Pad` of `graph` (an `onnx.GraphProto`, in place; module docstring) into its `Conv`
    and drop the nodes that only computed its pads; the number folded."""
    index = GraphIndex(graph)
    folded = 0
    for pad in [node for node in graph.node if node.op_type == "Pad"]:
        spatial = _zero_constant_pad(pad, index)
        conv = None if spatial is None else _foldable_conv(pad, index)
        if conv is None or spatial is None:
            continue
        _add_pads(conv, spatial)
        conv.input[0] = pad.input[0]
        graph.node.remove(pad)
        folded += 1
    drop_unread(graph, _PURE)  # the folded pads' sources
    return folded
