"""The warps of a QDQ int8 graph with their interpolation weights in the dequantization: `dequantize_warps`.

A corner of a warp (`model.layers._sample_horizontal`) is `Mul(w, P[i])`: a per-pixel weight w, (B*H*W, 1),
times a `Gather` of channels-last pixel rows P, (B*H*W, C). Where P is a quantized tensor, P = (q - z) * s, the
corner is exactly the per-axis dequantization of the gathered uint8 rows with the scale s * w along the pixel
axis: one pass over the (B*H*W, C) tensor instead of two, a `DequantizeLinear` and a broadcast `Mul`, which is
onnxruntime's slow (N, C) x (N, 1) path. The same values to float rounding: (q - z) * (s * w) against
((q - z) * s) * w.

Where P is itself the sum of two such corners (the refinement warps a warped tensor back), P is quantized first
with its corners' scale and zero point, and its rows are gathered as uint8, a quarter of the bytes of fp32. That
grid holds P: its weights are 1 - f and f at a sample inside the image and 0 outside, so each value of P is a
convex combination of two values on the grid, or 0. This quantization is the one rounding `dequantize_warps`
adds (at most half a step of the grid); the export's accuracy check measures it with the rest of the int8 graph.

Only corners whose zero point is 0 are folded (the warped tensors are ReLU outputs, whose range starts at 0): a
per-axis zero point would be a (B*H*W,) tensor of its own. The weight must be a `Reshape` to (-1, 1) of a
tensor in the pixels' order, as `_sample_horizontal` forms it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from export.graph_index import GraphIndex, drop_unread, forget_value_info, is_float_view


@dataclass(frozen=True)
class _Grid:
    """The quantization grid of a tensor: the names of its scalar scale and zero point."""

    scale: str
    zero_point: str


@dataclass
class _Graph:
    """`graph`'s look-ups, the grids found so far, the nodes to emit, the tables quantized, the retyped tensors."""

    graph: Any
    index: GraphIndex
    grids: dict[str, _Grid] = field(default_factory=dict)
    nodes: list[Any] = field(default_factory=list)
    quantized_tables: dict[str, str] = field(default_factory=dict)
    retyped: set[str] = field(default_factory=set)


def _pixel_weight(g: _Graph, name: str) -> str | None:
    """The tensor that `name` reshapes to (-1, 1) (a corner's weight, module docstring), or None."""
    node = g.index.producers.get(name)
    if node is None or node.op_type != "Reshape":
        return None
    shape = g.index.constant(node.input[1])
    return str(node.input[0]) if shape is not None and shape.tolist() == [-1, 1] else None


def _zero_grid(g: _Graph, dequantize: Any) -> _Grid | None:
    """The grid of a `DequantizeLinear` with a scalar scale and a zero point of 0, or None."""
    if not g.index.has_zero_grid(dequantize):
        return None
    return _Grid(scale=str(dequantize.input[1]), zero_point=str(dequantize.input[2]))


def _table_grid(g: _Graph, name: str) -> _Grid | None:
    """The grid of the sum of corners that `name` views (between them: `is_float_view` nodes only), or None."""
    node = g.index.producers.get(name)
    while name not in g.grids and node is not None and is_float_view(node):
        name = node.input[0]
        node = g.index.producers.get(name)
    return g.grids.get(name)


def _is_row_gather(node: Any) -> bool:
    """Whether `node` is a `Gather` of rows (axis 0), as the warps' pixel gathers are."""
    return (
        node is not None
        and node.op_type == "Gather"
        and [a.i for a in node.attribute if a.name == "axis"] in ([], [0])
    )


def _dequantized_rows(g: _Graph, name: str) -> tuple[str, _Grid] | None:
    """If `name` is the `DequantizeLinear` (zero point 0) of quantized gathered rows: those rows and their grid."""
    node = g.index.producers.get(name)
    if node is None or node.op_type != "DequantizeLinear":
        return None
    quantize = g.index.producers.get(node.input[0])
    grid = _zero_grid(g, node)
    if grid is None or quantize is None or quantize.op_type != "QuantizeLinear":
        return None
    return (str(node.input[0]), grid) if _is_row_gather(g.index.producers.get(quantize.input[0])) else None


def _rows_of_a_sum(g: _Graph, name: str) -> tuple[str, _Grid] | None:
    """If `name` is the only-read `Gather` of rows of a sum of corners: `name`, its table then quantized on the
    sum's grid (module docstring), and that grid."""
    gather = g.index.producers.get(name)
    if gather is None or not _is_row_gather(gather) or len(g.index.consumers[name]) != 1:
        return None
    grid = _table_grid(g, gather.input[0])
    if grid is None:
        return None
    gather.input[0] = _quantized_table(g, str(gather.input[0]), grid, before=gather)
    g.retyped.add(name)  # its rows are uint8 now
    return name, grid


def _quantized_table(g: _Graph, table: str, grid: _Grid, before: Any) -> str:
    """The uint8 `QuantizeLinear` of `table` on `grid`, emitted once per table, ahead of node `before`."""
    from onnx import helper

    if table not in g.quantized_tables:
        quantized = f"{table}_warp_quantized"
        node = helper.make_node(
            "QuantizeLinear", [table, grid.scale, grid.zero_point], [quantized], name=quantized
        )
        g.nodes.insert(next(i for i, emitted in enumerate(g.nodes) if emitted is before), node)
        g.quantized_tables[table] = quantized
    return g.quantized_tables[table]


def _flat_weight_shape(g: _Graph) -> str:
    """The name of a (1,) int64 initializer [-1], added once."""
    from onnx import numpy_helper

    name = "warp_weight_flat_shape"
    if name not in g.index.initializers:
        tensor = numpy_helper.from_array(np.array([-1], dtype=np.int64), name)
        g.graph.initializer.append(tensor)
        g.index.initializers[name] = tensor
    return name


def _fold_corner(g: _Graph, mul: Any) -> bool:
    """Emit the per-axis dequantization that replaces corner `mul` (module docstring); False if it is not one."""
    from onnx import helper

    for weight_input, rows_input in ((0, 1), (1, 0)):
        weight = _pixel_weight(g, mul.input[weight_input])
        rows = (
            None
            if weight is None
            else _dequantized_rows(g, mul.input[rows_input]) or _rows_of_a_sum(g, mul.input[rows_input])
        )
        if weight is None or rows is None:
            continue
        quantized, grid = rows
        prefix = f"{mul.output[0]}_warp_weight"
        g.nodes += [
            helper.make_node(
                "Reshape", [weight, _flat_weight_shape(g)], [f"{prefix}_flat"], name=f"{prefix}_flat"
            ),
            helper.make_node(
                "Mul", [f"{prefix}_flat", grid.scale], [f"{prefix}_scale"], name=f"{prefix}_scale"
            ),
            helper.make_node(
                "DequantizeLinear", [quantized, f"{prefix}_scale"], [mul.output[0]], name=mul.name, axis=0
            ),
        ]
        g.grids[mul.output[0]] = grid
        return True
    return False


def _sum_grid(g: _Graph, add: Any) -> None:
    """Record the grid of `add` if it sums two folded corners on one grid."""
    grids = [g.grids.get(name) for name in add.input]
    if len(grids) == 2 and grids[0] is not None and grids[0] == grids[1]:
        g.grids[add.output[0]] = grids[0]


def dequantize_warps(graph: Any) -> int:
    """Fold the warp corners of `graph` (an `onnx.GraphProto` of a QDQ model, changed in place) into per-axis
    dequantizations (module docstring); the number of corners folded. Nodes stay in topological order."""
    g = _Graph(graph, GraphIndex(graph))
    folded = 0
    for node in graph.node:
        if node.op_type == "Mul" and _fold_corner(g, node):
            folded += 1
            continue
        g.nodes.append(node)
        if node.op_type == "Add":
            _sum_grid(g, node)
    del graph.node[:]
    graph.node.extend(g.nodes)
    drop_unread(graph, ("DequantizeLinear",))  # the folded corners' former rows
    forget_value_info(graph, g.retyped)  # recorded as fp32
    return folded
