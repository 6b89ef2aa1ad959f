"""Look-ups over an exported ONNX graph and the clean-up after a rewrite, shared by the graph rewrites of `export`.

`GraphIndex`: a graph's tensors' producers and readers by name, and the value of any tensor the file fixes
(`GraphIndex.constant`), which the rewrites need to know that a pad, a slice's bounds or a divisor is what they
assume. `drop_unread`, `drop_unused_initializers`, `forget_value_info`: what a rewrite leaves behind, removed, so
that the file holds no dead nodes and onnxruntime warns about nothing at load.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: The exporter's opset for the constant subgraphs (every export is opset 17..20; these ops are the same there).
_ONNX_OPSET = 17
#: The views of a warp's fp32 result (`model.layers._sample_horizontal`): to and from channels-last pixel rows,
#: and its cast back to the input's dtype (`is_float_view`).
VIEW_OPS = ("Reshape", "Transpose", "Cast")


@dataclass
class GraphIndex:
    """Look-ups over an `onnx.GraphProto`'s nodes, by tensor name."""

    graph: Any
    initializers: dict[str, Any] = field(init=False)
    producers: dict[str, Any] = field(init=False)
    consumers: dict[str, list[Any]] = field(init=False)
    outputs: set[str] = field(init=False)

    def __post_init__(self) -> None:
        self.initializers = {tensor.name: tensor for tensor in self.graph.initializer}
        self.producers = {output: node for node in self.graph.node for output in node.output}
        self.consumers = {}
        for node in self.graph.node:
            for name in node.input:
                self.consumers.setdefault(name, []).append(node)
        self.outputs = {value.name for value in self.graph.output}

    def only_reader(self, name: str) -> Any | None:
        """The one node that reads tensor `name`, or None (several readers, none, or a graph output)."""
        readers = self.consumers.get(name, [])
        return readers[0] if len(readers) == 1 and name not in self.outputs else None

    def has_zero_grid(self, node: Any) -> bool:
        """Whether `node` (a QuantizeLinear or DequantizeLinear) has a constant scalar scale and zero point 0."""
        scale = self.constant(node.input[1])
        zero = self.constant(node.input[2]) if len(node.input) > 2 else None
        return (
            scale is not None and scale.size == 1 and zero is not None and zero.size == 1 and not zero.any()
        )

    def constant(self, name: str) -> np.ndarray | None:
        """The value of tensor `name` if the file fixes it (an initializer, or computed from constants only: the
        exporter builds `F.pad`'s pads from a dozen Constant / ConstantOfShape / Concat / Slice / Reshape
        nodes), else None. Evaluated by onnx's reference evaluator on those nodes alone."""
        from onnx import helper, numpy_helper
        from onnx.reference import ReferenceEvaluator

        if name in self.initializers:
            return numpy_helper.to_array(self.initializers[name])
        ancestors: set[int] = set()
        todo = [name]
        while todo:
            tensor = todo.pop()
            if not tensor or tensor in self.initializers:
                continue
            node = self.producers.get(tensor)
            if node is None:  # a graph input: not a constant
                return None
            if id(node) not in ancestors:
                ancestors.add(id(node))
                todo.extend(node.input)
        nodes = [
            node for node in self.graph.node if id(node) in ancestors
        ]  # in the graph's (topological) order
        used = {value for node in nodes for value in node.input if value in self.initializers}
        graph = helper.make_graph(
            nodes,
            "constant",
            [],
            [helper.make_empty_tensor_value_info(name)],
            [self.initializers[v] for v in used],
        )
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", _ONNX_OPSET)])
        values: Any = ReferenceEvaluator(model).run(None, {})  # a list of arrays (its stub says otherwise)
        return np.asarray(values[0])


def is_float_view(node: Any) -> bool:
    """Whether `node` is one of `VIEW_OPS`, a `Cast` only to float32 (the type of the warps' sums)."""
    if node.op_type not in VIEW_OPS:
        return False
    return node.op_type != "Cast" or [a.i for a in node.attribute if a.name == "to"] == [1]  # FLOAT


def drop_unread(graph: Any, op_types: tuple[str, ...]) -> None:
    """Remove from `graph` (in place) every node of `op_types` whose outputs nothing reads (no node and no graph
    output), until none is left: a removed node's inputs may leave others unread. Only for side-effect-free ops."""
    outputs = {value.name for value in graph.output}
    while True:
        read = {name for node in graph.node for name in node.input} | outputs
        dead = [node for node in graph.node if node.op_type in op_types and not set(node.output) & read]
        if not dead:
            return
        for node in dead:
            graph.node.remove(node)


def drop_unused_initializers(graph: Any) -> None:
    """Remove from `graph` (in place) the initializers that no node and no graph output reads."""
    used = {name for node in graph.node for name in node.input} | {value.name for value in graph.output}
    kept = [tensor for tensor in graph.initializer if tensor.name in used]
    del graph.initializer[:]
    graph.initializer.extend(kept)


def forget_value_info(graph: Any, names: set[str]) -> None:
    """Remove from `graph` (in place) the recorded types and shapes of tensors `names` (retyped or gone)."""
    kept = [info for info in graph.value_info if info.name not in names]
    del graph.value_info[:]
    graph.value_info.extend(kept)
