"""A tiny ONNX graph with the export's contract, for tests that need a servable model but not the network.

Contract (service/engine/session.py): input `image` uint8 (N, H, W, 3) with dynamic N/H/W, output `disparity` float32
(N, H, W), and every `mrm.*` metadata key the service parses. Arithmetic, all in float32:

    disparity[n, y, x] = 0.1 * mean(image[n, y, x, :]) + offset + row_step * y

so tests can check numbers (`tiny_disparity`) and tell rows apart (orientation, crops). With flip on, like an
export, it has the optional output `uncertainty` float32 (N, H, W) as well (`tiny_uncertainty`):

    uncertainty[n, y, x] = UNCERTAINTY_SCALE * mean(image[n, y, x, :])

Building it needs only
`onnx` (the `dev` extra), not torch: the service tests run where only the `serve` and `dev` extras are installed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from service import contract
from service.contract import INPUT_NAME, OUTPUT_NAME, UNCERTAINTY_NAME

OPSET = 18
#: The offsets of the flip and no-flip variants differ, so a benchmark comparing the two sees two models.
FLIP_OFFSET, NOFLIP_OFFSET = 1.5, 1.0
#: uncertainty = UNCERTAINTY_SCALE * mean RGB (flip only).
UNCERTAINTY_SCALE = 0.02


def tiny_metadata(net_size: tuple[int, int], flip: bool) -> dict[str, str]:
    """The `mrm.*` metadata_props of an untrained export at `net_size` (H, W)."""
    return {
        contract.META_VERSION: "0.0-test",
        contract.META_TRAINED: "false",
        contract.META_CHECKPOINT_SHA256: "",
        contract.META_NET_HEIGHT: str(net_size[0]),
        contract.META_NET_WIDTH: str(net_size[1]),
        contract.META_FLIP: "true" if flip else "false",
        contract.META_TRAIN_BASELINE_M: "0.54",
        contract.META_TRAIN_FOCAL_RATIO: "0.58",
        contract.META_OPSET: str(OPSET),
        contract.META_SOURCE: "tests/tiny_onnx.py",
    }


def _row_ramp_nodes(row_step: float) -> tuple[list[onnx.NodeProto], list[onnx.TensorProto]]:
    """Nodes computing `ramp` (H, 1) = row_step * y from the input's dynamic height."""
    inits = [
        numpy_helper.from_array(np.array(1, np.int64), "h_axis"),
        numpy_helper.from_array(np.array(0, np.int64), "zero"),
        numpy_helper.from_array(np.array(1, np.int64), "one"),
        numpy_helper.from_array(np.array([1], np.int64), "col_axis"),
        numpy_helper.from_array(np.array(row_step, np.float32), "row_step"),
    ]
    nodes = [
        helper.make_node("Shape", [INPUT_NAME], ["shape"]),
        helper.make_node("Gather", ["shape", "h_axis"], ["height"], axis=0),
        helper.make_node("Range", ["zero", "height", "one"], ["rows"]),
        helper.make_node("Cast", ["rows"], ["rows_f"], to=TensorProto.FLOAT),
        helper.make_node("Mul", ["rows_f", "row_step"], ["ramp_1d"]),
        helper.make_node("Unsqueeze", ["ramp_1d", "col_axis"], ["ramp"]),
    ]
    return nodes, inits


def tiny_model(
    net_size: tuple[int, int] = (128, 256), flip: bool = True, row_step: float = 0.01
) -> onnx.ModelProto:
    """The graph of the module docstring (offset FLIP_OFFSET or NOFLIP_OFFSET; the uncertainty output with
    flip), checked by the ONNX checker.

    `row_step=0` leaves the ramp out: a graph of one Cast, one ReduceMean and two element-wise ops.
    """
    image = helper.make_tensor_value_info(INPUT_NAME, TensorProto.UINT8, ["N", "H", "W", 3])
    disparity = helper.make_tensor_value_info(OUTPUT_NAME, TensorProto.FLOAT, ["N", "H", "W"])
    inits = [
        numpy_helper.from_array(np.array([3], np.int64), "channel_axis"),
        numpy_helper.from_array(np.array(0.1, np.float32), "scale"),
        numpy_helper.from_array(np.array(FLIP_OFFSET if flip else NOFLIP_OFFSET, np.float32), "offset"),
    ]
    last = "mean_offset" if row_step else OUTPUT_NAME
    nodes = [
        helper.make_node("Cast", [INPUT_NAME], ["image_f"], to=TensorProto.FLOAT),
        helper.make_node("ReduceMean", ["image_f", "channel_axis"], ["mean"], keepdims=0),
        helper.make_node("Mul", ["mean", "scale"], ["scaled"]),
        helper.make_node("Add", ["scaled", "offset"], [last]),
    ]
    if row_step:
        ramp_nodes, ramp_inits = _row_ramp_nodes(row_step)
        nodes += [*ramp_nodes, helper.make_node("Add", [last, "ramp"], [OUTPUT_NAME])]
        inits += ramp_inits
    outputs = [disparity]
    if flip:
        inits.append(numpy_helper.from_array(np.array(UNCERTAINTY_SCALE, np.float32), "uncertainty_scale"))
        nodes.append(helper.make_node("Mul", ["mean", "uncertainty_scale"], [UNCERTAINTY_NAME]))
        outputs.append(helper.make_tensor_value_info(UNCERTAINTY_NAME, TensorProto.FLOAT, ["N", "H", "W"]))
    graph = helper.make_graph(nodes, "tiny_monoresmatch", [image], outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], ir_version=9)
    for key, value in tiny_metadata(net_size, flip).items():
        model.metadata_props.add(key=key, value=value)
    onnx.checker.check_model(model, full_check=True)
    return model


def write_tiny_model(
    path: Path, net_size: tuple[int, int] = (128, 256), flip: bool = True, row_step: float = 0.01
) -> Path:
    """`tiny_model(...)` saved to `path`; returns `path`."""
    onnx.save(tiny_model(net_size, flip, row_step), str(path))
    return path


def tiny_disparity(images_rgb: np.ndarray, flip: bool = True, row_step: float = 0.01) -> np.ndarray:
    """The graph's answer in numpy: (N, H, W, 3) uint8 -> (N, H, W) float32 (equal to float32 rounding)."""
    mean = images_rgb.astype(np.float32).mean(axis=3, dtype=np.float32)
    offset = np.float32(FLIP_OFFSET if flip else NOFLIP_OFFSET)
    ramp = np.arange(images_rgb.shape[1], dtype=np.float32)[:, None] * np.float32(row_step)
    return (mean * np.float32(0.1) + offset + ramp).astype(np.float32)


def tiny_uncertainty(images_rgb: np.ndarray) -> np.ndarray:
    """The flip graph's `uncertainty` in numpy: (N, H, W, 3) uint8 -> (N, H, W) float32."""
    mean = images_rgb.astype(np.float32).mean(axis=3, dtype=np.float32)
    return (mean * np.float32(UNCERTAINTY_SCALE)).astype(np.float32)


def write_int8_wrapper(path: Path) -> Path:
    """A one-node EPContext model as `mrm-export --quantize int8 --int8-backend nncf` writes it (its IR need not exist: the CPU EP
    refuses the node before reading it)."""
    fp32 = tiny_model((128, 256), True)
    node = helper.make_node(
        "EPContext",
        [value.name for value in fp32.graph.input],
        [value.name for value in fp32.graph.output],
        domain="com.microsoft",
        embed_mode=0,
        ep_cache_context="m.xml",
        source=contract.OPENVINO_EP,
    )
    graph = helper.make_graph([node], "int8", list(fp32.graph.input), list(fp32.graph.output))
    opsets = [*fp32.opset_import, helper.make_opsetid("com.microsoft", 1)]
    model = helper.make_model(graph, opset_imports=opsets, ir_version=fp32.ir_version)
    for prop in fp32.metadata_props:
        model.metadata_props.add(key=prop.key, value=prop.value)
    model.metadata_props.add(key=contract.META_QUANTIZATION, value="int8")
    onnx.save(model, str(path))
    return path
