"""int8 for onnxruntime's CPU EP: the verified fp32 graph quantized by onnxruntime itself (QDQ), one ONNX file.

For CPUs where the OpenVINO EP does not run (the plugin offers no device on AMD CPUs, `service.engine.openvino`),
so the NNCF route of `export.quantize` cannot be served. Route: `onnxruntime.quantization.quantize_static` in QDQ
format on the convolutions, their sums and their ReLUs (onnxruntime fuses each convolution into a `QLinearConv`,
each sum into a `QLinearAdd`, and drops each ReLU into the quantization of the tensor before it; the correlation's
products stay fp32, its band is cut out as uint8, `export.band_qdq`, and the warps' interpolation weights go into
the dequantization of their gathered rows, `export.warp_qdq`, and the refinement's |F - w(F)| is summed on
uint8, `export.absdiff_qdq`), per-channel symmetric int8 weights, uint8
activations, MinMax calibration on real frames (each at its own size). The weights have 7 bits (`reduce_range`, recorded as overflow_fix `enable`) or 8
(`disable`); `auto` takes 8 where this CPU has exact int8 dot products (VNNI, AMX) and 7 elsewhere
(`resolve_qdq_overflow_fix`). Why: without VNNI onnxruntime, like oneDNN, sums the u8 x s8 pairs in a saturating
16-bit intermediate (`service.engine.cpu`, and `quantize_static`'s own docstring); 7-bit weights keep every pair
in range, as NNCF's `overflow_fix=enable` does, so such a model is served on every CPU class, while 8-bit ones, a
quarter of the error on a VNNI CPU (docs/export.md), are refused by the service on a CPU without VNNI. NNCF's
`first_layer` has no counterpart: `quantize_static` quantizes every layer alike.
Why those operators: with the sums and ReLUs quantized, consecutive convolutions pass uint8 tensors to each other
instead of dequantizing to fp32, adding or rectifying and quantizing again; and a `Transpose`, `Reshape`,
`Gather` or `Slice` of a quantized tensor (the warps' pixel gathers, the reorders) moves it as uint8, with its
scale, so exactly (`quantize_static` leaves those of fp32 tensors alone). The layers with 1 or 2 output channels
are quantized widened to 16 (`export.widen_layers`: the same numbers, faster int8 kernels). The deconvolutions
are quantized when the fp32 export wrote them as polyphase convolutions (`export.polyphase`, what `mrm-export
--deconv auto` does for this backend; a `ConvTranspose` runs in fp32 on the CPU EP), and so are the stacks of
their interleaves, with one range for all of a deconvolution's phases (`polyphase_interleaves`), so that they
are uint8 copies; other concatenations stay fp32 (quantizing them took longer: docs/benchmarks.md). Every `Shape` of a dequantized tensor reads the quantized tensor
instead (`read_shapes_before_dequantize`): the same shape, without dequantizing a whole tensor to read it.

Checks as `export.quantize`: the file passes the service's contract on the CPU EP, and the int8 disparity on the
held-out images against the fp32 graph on the CPU EP must have a mean relative error of at most `max_rel_error`,
else `ExportError` and nothing is written (the file is written in a temporary folder beside OUTPUT and renamed
into place after the checks).
"""

from __future__ import annotations

import logging
import os
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from export.absdiff_qdq import quantize_abs_differences
from export.band_qdq import quantize_scores
from export.onnx_export import ExportError, check_contract, read_rgb
from export.quantize import (
    AUTO_OVERFLOW_FIX,
    MAX_REL_ERROR,
    QuantizationReport,
    check_error,
    default_images,
    int8_metadata,
    measure,
)
from export.warp_qdq import dequantize_warps
from export.widen_layers import widen_narrow_layers
from service.contract import CPU_EP, INPUT_NAME, META_INT8_PRESET, META_QUANTIZATION
from service.engine.cpu import EXACT_INT8_CLASSES, OVERFLOW_FIX_ALL, cpu_class, cpu_flags

log = logging.getLogger(__name__)

#: The overflow_fix values this backend takes (module docstring), 7-bit weights first.
QDQ_OVERFLOW_FIXES = (OVERFLOW_FIX_ALL, "disable")
#: `mrm.int8_preset` of a QDQ model.
QDQ_PRESET = "onnxruntime-qdq-minmax"
#: The operators of the convolution layers quantized (module docstring, `convolution_layers`).
QUANTIZED_OPS = ("Conv", "Add", "Relu")
#: The data movements that move a quantized tensor as uint8 (module docstring).
MOVED_OPS = ("Transpose", "Reshape", "Gather", "Slice")
#: The stacking operators of a polyphase interleave, quantized in the interleaves only (`polyphase_interleaves`).
INTERLEAVE_OPS = ("Unsqueeze", "Concat")
#: What may stand between a phase's ReLU or a stack and the `Unsqueeze` that stacks it: the reorder to NHWC and
#: the merge of a stack's axes (`export.polyphase`), the `Slice` of a widened layer (`export.widen_layers`).
_STACK_MOVES = ("Transpose", "Reshape", "Slice")


def qdq_tag(overflow_fix: str) -> str:
    """`mrm.quantization` of a QDQ model quantized with `overflow_fix` (one of QDQ_OVERFLOW_FIXES)."""
    bits = 7 if overflow_fix == OVERFLOW_FIX_ALL else 8
    return f"int8 onnxruntime QDQ (convolutions, sums, ReLUs; per-channel {bits}-bit weights, uint8 activations, MinMax)"


def resolve_qdq_overflow_fix(overflow_fix: str, cpu: str) -> str:
    """`overflow_fix` for this backend with `auto` resolved for the CPU class `cpu` (module docstring);
    ExportError (one line) for `first_layer` or an unknown value."""
    if overflow_fix == AUTO_OVERFLOW_FIX:
        return "disable" if cpu in EXACT_INT8_CLASSES else OVERFLOW_FIX_ALL
    if overflow_fix not in QDQ_OVERFLOW_FIXES:
        raise ExportError(
            f"onnxruntime's int8 quantizes every layer alike: overflow_fix must be {AUTO_OVERFLOW_FIX}, "
            f"{OVERFLOW_FIX_ALL} (7-bit weights) or disable (8-bit), not {overflow_fix}"
        )
    return overflow_fix


class _Frames:
    """onnxruntime's `CalibrationDataReader` protocol over image files: one (1, H, W, 3) uint8 feed each."""

    def __init__(self, images: Sequence[Path]) -> None:
        self._feeds: Iterator[dict[str, np.ndarray]] = ({INPUT_NAME: read_rgb(path)[None]} for path in images)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._feeds, None)


def _not_the_preprocessing_hint(record: logging.LogRecord) -> bool:
    """False for onnxruntime.quantization's advice (on the root logger) to run its model pre-processing, which
    this graph does not need: onnxruntime's own optimiser fuses the QDQ pairs at load time."""
    return "pre-processing before quantization" not in record.getMessage()


def _write_qdq(fp32_model: Path, target: Path, calibration_images: Sequence[Path], overflow_fix: str) -> int:
    """The QDQ model of `fp32_model` at `target` with `overflow_fix` (one of QDQ_OVERFLOW_FIXES); the number of
    its QuantizeLinear nodes."""
    import onnx

    widened = target.with_name(f"widened-{target.name}")  # beside target: in the export's temporary folder
    nodes, interleaves = _write_widened(fp32_model, widened)
    log.info("quantize: onnxruntime QDQ calibration on %d images", len(calibration_images))
    reader: Any = _Frames(calibration_images)
    root = logging.getLogger()
    root.addFilter(_not_the_preprocessing_hint)
    try:
        _quantize_static(
            widened, target, reader, nodes, interleaves, reduce_range=overflow_fix == OVERFLOW_FIX_ALL
        )
    finally:
        root.removeFilter(_not_the_preprocessing_hint)
        widened.unlink()
    model = onnx.load(str(target))
    read_shapes_before_dequantize(model.graph)
    dequantize_warps(model.graph)
    quantize_abs_differences(model.graph)
    quantize_scores(model.graph)
    onnx.save(model, str(target))
    return sum(1 for node in model.graph.node if node.op_type == "QuantizeLinear")


def _write_widened(fp32_model: Path, widened: Path) -> tuple[list[str], list[Interleave]]:
    """Write `fp32_model` with its narrow layers widened (`export.widen_layers`) to `widened`; the names of the
    nodes to quantize in it (`convolution_layers`, every MOVED_OPS node, the interleaves' stacking nodes) and
    its polyphase interleaves."""
    import onnx

    model = onnx.load(str(fp32_model))
    widen_narrow_layers(model.graph)
    onnx.save(model, str(widened))
    moves = [node.name for node in model.graph.node if node.op_type in MOVED_OPS]
    interleaves = polyphase_interleaves(model.graph)
    stacks = [name for interleave in interleaves for name in interleave.nodes]
    return convolution_layers(model.graph) + moves + stacks, interleaves


def read_shapes_before_dequantize(graph: Any) -> int:
    """Point every `Shape` node of `graph` (an `onnx.GraphProto`, changed in place) that reads a
    `DequantizeLinear` output at that node's quantized input instead; the number rewired. Exact: dequantizing
    keeps the shape. Why: onnxruntime gives each consumer of a quantized tensor a `DequantizeLinear` of its own,
    so a `Shape` (the exported network reads sizes at run time) made it dequantize a whole tensor for its shape."""
    producers = {output: node for node in graph.node for output in node.output}
    rewired = 0
    for node in graph.node:
        source = producers.get(node.input[0]) if node.op_type == "Shape" else None
        if source is not None and source.op_type == "DequantizeLinear":
            node.input[0] = source.input[0]
            rewired += 1
    return rewired


def convolution_layers(graph: Any) -> list[str]:
    """Names of the nodes of the convolution layers in `graph` (an `onnx.GraphProto`): every `Conv`, every
    `Add` of two convolutions or of a convolution and such a sum (`model.layers.ConvReLU` on the parts of a
    concatenation), and every `Relu` of either. Why not every `Add` and `Relu`: the warps' interpolation and
    the output resize add too, and quantizing those puts the disparity itself through 8 bits."""
    producers = {output: node for node in graph.node for output in node.output}
    layers: set[str] = set()
    for node in graph.node:  # topological order: a sum's inputs are classified before it
        inputs = [producers.get(name) for name in node.input]
        from_layers = [source is not None and source.name in layers for source in inputs]
        if (
            node.op_type == "Conv"
            or (node.op_type == "Add" and all(from_layers))
            or (node.op_type == "Relu" and from_layers[0])
        ):
            layers.add(node.name)
    return [node.name for node in graph.node if node.name in layers]


@dataclass(frozen=True)
class Interleave:
    """One polyphase interleave of a graph (`export.polyphase`): `tensors`, its phases' ReLU outputs and its
    `Concat`s' outputs, which get one quantization range; `nodes`, its `Unsqueeze` and `Concat` nodes."""

    tensors: tuple[str, ...]
    nodes: tuple[str, ...]


def polyphase_interleaves(graph: Any) -> list[Interleave]:
    """The polyphase interleaves of `graph` (an `onnx.GraphProto`): every outermost `Concat` whose inputs are all
    `Unsqueeze`s of ReLU outputs or of such stacks, through `_STACK_MOVES` only.

    Why: the phases of one deconvolution quantized with one range (their union: the range of the interleaved
    tensor, which the next layer's quantization already takes) stack as uint8 in onnxruntime's `QLinearConcat`,
    a copy when its inputs' scales equal its output's, instead of dequantizing s*s phases to fp32 to stack them."""
    producers = {output: node for node in graph.node for output in node.output}
    trees = {}
    for node in graph.node:
        tensors: list[str] = []
        nodes: list[str] = []
        if node.op_type == "Concat" and _stacks_phases(node, producers, tensors, nodes):
            trees[node.name] = Interleave(tuple(tensors), tuple(nodes))
    inner = {name for tree in trees.values() for name in tree.nodes[:-1]}
    return [tree for name, tree in trees.items() if name not in inner]


def _stacks_phases(concat: Any, producers: dict[str, Any], tensors: list[str], nodes: list[str]) -> bool:
    """Whether every input of `concat` is an `Unsqueeze` of a ReLU output or of such a stack, through
    `_STACK_MOVES`; collects the ReLU and `Concat` outputs into `tensors` and the `Unsqueeze` and
    `Concat` names into `nodes`, `concat` last."""
    for name in concat.input:
        unsqueeze = producers.get(name)
        if unsqueeze is None or unsqueeze.op_type != "Unsqueeze":
            return False
        source = producers.get(unsqueeze.input[0])
        while source is not None and source.op_type in _STACK_MOVES:
            source = producers.get(source.input[0])
        if source is None or not (
            source.op_type == "Relu"
            or (source.op_type == "Concat" and _stacks_phases(source, producers, tensors, nodes))
        ):
            return False
        if source.op_type == "Relu":
            tensors.append(source.output[0])
        nodes.append(unsqueeze.name)
    tensors.append(concat.output[0])
    nodes.append(concat.name)
    return True


def share_interleave_ranges(ranges: Any, interleaves: Sequence[Interleave]) -> Any:
    """`ranges` (onnxruntime's `TensorsData` of MinMax ranges) with every tensor of each interleave given the
    union of the ranges its ReLU outputs have (`polyphase_interleaves`); `ranges` itself is unchanged."""
    from onnxruntime.quantization.calibrate import TensorData, TensorsData

    shared = dict(ranges.items())
    for interleave in interleaves:
        phases = [shared[name] for name in interleave.tensors if name in shared]
        if not phases:  # no calibrated ReLU: nothing to share
            continue
        lowest = min(np.float32(phase.range_value[0]) for phase in phases)
        highest = max(np.float32(phase.range_value[1]) for phase in phases)
        for name in interleave.tensors:
            shared[name] = TensorData(lowest=lowest, highest=highest)
    return TensorsData(ranges.calibration_method, shared)


def _calibrate(fp32_model: Path, reader: Any, cache: Path, interleaves: Sequence[Interleave]) -> None:
    """MinMax ranges of the tensors of `fp32_model`'s QUANTIZED_OPS over `reader`'s frames, each interleave's
    shared (`share_interleave_ranges`), written to `cache` (onnxruntime's calibration cache, which
    `quantize_static` reads instead of calibrating itself).

    Why not `quantize_static`'s own calibration: its session runs the graph with a ReduceMin and a ReduceMax on
    every calibrated tensor in onnxruntime's default node order, which kept those tensors alive (peak RSS 18 to
    24 GB for the 384x1280 flip graph: killed on a 24 GiB machine); the priority-based order frees each after
    its reductions (docs/export.md has the figures). And the moved tensors (MOVED_OPS) need no range of their own.
    """
    import onnxruntime as ort
    from onnxruntime.quantization import MinMaxCalibrater, save_tensors_data

    with tempfile.TemporaryDirectory(prefix=".mrm-calibration-", dir=cache.parent) as folder:
        # `create_calibrator`'s MinMax defaults, without the session it would build only to be replaced
        calibrator = MinMaxCalibrater(
            fp32_model, list(QUANTIZED_OPS), augmented_model_path=str(Path(folder) / "augmented.onnx")
        )
        calibrator.augment_graph()
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL  # as the calibrator's
        options.execution_order = ort.ExecutionOrder.PRIORITY_BASED
        calibrator.infer_session = ort.InferenceSession(
            calibrator.augmented_model_path, options, providers=[CPU_EP]
        )
        calibrator.collect_data(reader)
        save_tensors_data(share_interleave_ranges(calibrator.compute_data(), interleaves), cache)


def _quantize_static(
    fp32_model: Path,
    target: Path,
    reader: Any,
    nodes: list[str],
    interleaves: Sequence[Interleave],
    *,
    reduce_range: bool,
) -> None:
    """onnxruntime's static quantization with the settings of the module docstring (7-bit weights where
    `reduce_range`) on the nodes named `nodes` only (`_write_widened`), calibrated by `_calibrate`."""
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    cache = target.with_name(f"ranges-{target.stem}.json")  # beside target: in the export's temporary folder
    _calibrate(fp32_model, reader, cache, interleaves)
    try:
        quantize_static(
            str(fp32_model),
            str(target),
            None,
            quant_format=QuantFormat.QDQ,
            op_types_to_quantize=[*QUANTIZED_OPS, *MOVED_OPS, *INTERLEAVE_OPS],
            nodes_to_quantize=nodes,
            per_channel=True,
            reduce_range=reduce_range,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            calibrate_method=CalibrationMethod.MinMax,
            calibration_cache_path=str(cache),
        )
    finally:
        cache.unlink(missing_ok=True)


def _record(path: Path, report: QuantizationReport) -> None:
    """Add `mrm.quantization` and the measured `mrm.int8_*` keys to the model at `path`."""
    import onnx

    model = onnx.load(str(path))
    metadata = {
        **int8_metadata(report),
        META_INT8_PRESET: QDQ_PRESET,
        META_QUANTIZATION: qdq_tag(report.overflow_fix),
    }
    for key, value in metadata.items():
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(path))


def quantize_qdq(
    fp32_model: Path,
    output: Path,
    calibration_images: Sequence[Path] | None = None,
    evaluation_images: Sequence[Path] | None = None,
    *,
    max_rel_error: float = MAX_REL_ERROR,
    overflow_fix: str = AUTO_OVERFLOW_FIX,
) -> QuantizationReport:
    """Write the QDQ int8 model of `fp32_model` to `output` with `overflow_fix` (`resolve_qdq_overflow_fix`)
    and measure it (module docstring). Defaults and errors as `export.quantize.quantize_model`; `ExportError`
    (one line, nothing written) on failure."""
    overflow_fix = resolve_qdq_overflow_fix(overflow_fix, cpu_class(cpu_flags()))
    calibration_images, evaluation_images = default_images(calibration_images, evaluation_images)
    output = Path(output)
    with tempfile.TemporaryDirectory(prefix=".mrm-int8-", dir=output.resolve().parent) as folder:
        tmp = Path(folder) / output.name
        try:
            quantize_nodes = _write_qdq(Path(fp32_model), tmp, calibration_images, overflow_fix)
            check_contract(tmp, CPU_EP)
            report = measure(
                Path(fp32_model),
                tmp,
                CPU_EP,
                evaluation_images,
                output=output,
                calibration_images=len(calibration_images),
                nodes=quantize_nodes,
                overflow_fix=overflow_fix,
                backend="onnxruntime",
            )
            check_error(report.mean_rel_error, max_rel_error, len(evaluation_images))
            _record(tmp, report)
        except ExportError:
            raise
        except Exception as exc:  # onnxruntime and onnx raise many types
            raise ExportError(f"int8 failed: {' '.join(str(exc).split())[:300]}; nothing written") from exc
        os.replace(tmp, output)
    return report
