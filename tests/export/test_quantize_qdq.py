"""`mrm-export --quantize int8 --int8-backend onnxruntime` (export/quantize_qdq.py): one QDQ file that the
service serves on the CPU EP, within the 1 % bar on held-out frames; its quantized sums and ReLUs, its warps'
weights in their dequantization, its reconstruction error on uint8, and its shapes read before dequantizing;
where `auto` picks it; its 7- or 8-bit weights; what it refuses."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from export.cli import main
from export.onnx_export import read_rgb
from export.quantize import ExportError, relative_errors, resolve_backend
from export.quantize_qdq import (
    MOVED_OPS,
    QDQ_PRESET,
    convolution_layers,
    qdq_tag,
    read_shapes_before_dequantize,
    resolve_qdq_overflow_fix,
)
from export.widen_layers import MIN_CHANNELS, MIN_INPUT_CHANNELS
from export.wrapper import DisparityGraph
from model.checkpoint import load_checkpoint
from service.contract import CPU_EP
from service.engine.cpu import cpu_class, cpu_flags
from service.engine.session import SessionConfig, load_session
from tests.conftest import ModuleDir
from tests.export.test_onnx_export import write_he_checkpoint
from tests.export.test_quantize import ARGS, HELD_OUT, _export, printed_errors
from tests.openvino_ep import OPENVINO_EXPECTED

NET_SIZE = (64, 128)


def _random_int8(output: Path) -> list[str]:
    """mrm-export arguments: a random-init network at 64x128, int8 by onnxruntime into `output`."""
    return [
        "--random-init",
        "--output",
        str(output),
        *ARGS,
        "--quantize",
        "int8",
        "--int8-backend",
        "onnxruntime",
    ]


@pytest.fixture(scope="module")
def qdq(module_dir: ModuleDir) -> tuple[Path, Path, str]:
    folder = module_dir("qdq")
    held_out = folder / "held_out"
    held_out.mkdir()
    for index, source in enumerate(HELD_OUT):
        shutil.copy(source, held_out / f"{index}.png")
    checkpoint = write_he_checkpoint(folder / "he.pt", trained=True)
    output = folder / "out" / "int8.onnx"
    output.parent.mkdir()
    argv = ["--checkpoint", str(checkpoint), "--output", str(output), *ARGS, "--verify-images", str(held_out)]
    code, printed = _export([*argv, "--quantize", "int8", "--int8-backend", "onnxruntime"])
    assert code == 0
    return output, checkpoint, printed


def test_the_qdq_export_is_one_file_with_its_measurements(qdq) -> None:
    output, _, printed = qdq
    assert [p.name for p in output.parent.iterdir()] == ["int8.onnx"]  # no IR, no temporary folder
    model = onnx.load(str(output))
    ops = {node.op_type for node in model.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear", "Conv"} <= ops and "EPContext" not in ops
    meta = {p.key: p.value for p in model.metadata_props}
    fix = resolve_qdq_overflow_fix("auto", cpu_class(cpu_flags()))
    assert meta["mrm.quantization"] == qdq_tag(fix) and meta["mrm.int8_preset"] == QDQ_PRESET
    assert meta["mrm.int8_cpu_class"] == cpu_class(cpu_flags()) and meta["mrm.int8_overflow_fix"] == fix
    mean, worst = float(meta["mrm.int8_mean_rel_error"]), float(meta["mrm.int8_worst_frame_rel_error"])
    assert 0 < mean <= worst and mean <= 0.01
    assert "int8: onnxruntime QDQ" in printed
    assert printed_errors(printed) == pytest.approx((mean, worst), rel=1e-3)


def test_the_qdq_graph_quantizes_the_layers_and_moves_their_tensors_as_uint8(qdq) -> None:
    graph = onnx.load(str(qdq[0])).graph
    producers = {output: node for node in graph.node for output in node.output}

    def reads_dequantized(node: onnx.NodeProto) -> list[bool]:
        return [getattr(producers.get(name), "op_type", "") == "DequantizeLinear" for name in node.input]

    consumers = {name: node.op_type for node in graph.node for name in node.input}
    adds = {
        node.name: consumers.get(node.output[0]) == "QuantizeLinear"
        for node in graph.node
        if node.op_type == "Add"
    }
    # the layers' sums are quantized; the output resize's and the flip blend's sums (outside the network) stay fp32
    assert any(adds.values()) and all(
        name.startswith("/network/") for name, quantized in adds.items() if quantized
    )
    assert [name for name, quantized in adds.items() if not quantized and not name.startswith("/network/")]
    # every ReLU is folded into the quantization of the tensor before it: none is left
    assert not [node for node in graph.node if node.op_type == "Relu"]
    moved = [
        node.op_type
        for node in graph.node
        if node.op_type in MOVED_OPS
        and reads_dequantized(node)[0]
        and consumers.get(node.output[0]) == "QuantizeLinear"
    ]
    assert {"Gather", "Transpose"} <= set(moved)  # the warps' gathers and reorders move uint8 tensors
    # the disparity heads' 1 and 2 output channels are computed 16 wide (export.widen_layers)
    initializers = {tensor.name: tensor for tensor in graph.initializer}
    conv_weights = [producers[node.input[1]].input[0] for node in graph.node if node.op_type == "Conv"]
    assert min(int(initializers[name].dims[0]) for name in conv_weights) == MIN_CHANNELS
    shapes = [producers.get(node.input[0]) for node in graph.node if node.op_type == "Shape"]
    assert shapes and not [node for node in shapes if node is not None and node.op_type == "DequantizeLinear"]


def test_every_convolution_but_the_first_reads_four_channels_or_more(qdq) -> None:
    from onnx import numpy_helper

    graph = onnx.load(str(qdq[0])).graph
    producers = {output: node for node in graph.node for output in node.output}
    initializers = {tensor.name: tensor for tensor in graph.initializer}
    narrowings = [node for node in graph.node if node.op_type == "Slice" and "/narrow" in node.name]
    wide = {
        node.name.split("/")[-3]
        for node in narrowings
        if int(numpy_helper.to_array(initializers[node.input[2]])[0]) == MIN_INPUT_CHANNELS
    }
    # the disparities, and the up-sampled ones through their interleaves; not the output (export.widen_layers)
    disparities = {f"disp{scale}" for scale in range(7)} | {f"updisp{scale}" for scale in range(1, 7)}
    assert wide == disparities | {"r_res1", "r_res2", "upres1", "upres2"}
    inputs = {
        node.name: int(initializers[producers[node.input[1]].input[0]].dims[1])
        for node in graph.node
        if node.op_type == "Conv"
    }
    assert {name for name, channels in inputs.items() if channels < MIN_INPUT_CHANNELS} == {
        "/network/stem/conv1/Conv"
    }


def test_the_correlation_is_read_48_channels_wide_with_zero_weights_for_7(qdq) -> None:
    from onnx import numpy_helper

    graph = onnx.load(str(qdq[0])).graph
    producers = {output: node for node in graph.node for output in node.output}
    initializers = {tensor.name: tensor for tensor in graph.initializer}
    conv = next(node for node in graph.node if node.name == "/network/refinement/r_conv1_1/Conv")
    weight = numpy_helper.to_array(initializers[producers[conv.input[1]].input[0]])
    # the 41 shifts and 7 more of the scores for the convolution (export.band_qdq.widen_band)
    assert weight.shape[1] == 48 and weight[:, :41].any() and not weight[:, 41:].any()


def test_the_three_warps_dequantize_their_gathered_rows_with_their_weights(qdq) -> None:
    graph = onnx.load(str(qdq[0])).graph
    producers = {output: node for node in graph.node for output in node.output}

    def gathered(name: str) -> bool:
        node = producers.get(name)
        if node is not None and node.op_type == "QuantizeLinear":
            node = producers.get(node.input[0])
        return node is not None and node.op_type == "Gather"

    corners = [
        node
        for node in graph.node
        if node.op_type == "DequantizeLinear"
        and [a.i for a in node.attribute if a.name == "axis"] == [0]
        and gathered(node.input[0])
    ]
    assert len(corners) == 6  # two corners each (export.warp_qdq)
    dequantized = {node.output[0] for node in graph.node if node.op_type == "DequantizeLinear"}
    assert not [
        node
        for node in graph.node
        if node.op_type == "Mul"
        and node.name.startswith("/network/")  # the flip blend's products (outside the network) are not warps
        and any(name in dequantized and gathered(producers[name].input[0]) for name in node.input)
    ]


def test_the_reconstruction_error_is_summed_on_uint8(qdq) -> None:
    graph = onnx.load(str(qdq[0])).graph
    # e_L's |F - w(F)| (export.absdiff_qdq): no fp32 absolute value is left in the network, and one negated scale
    assert not [node for node in graph.node if node.op_type == "Abs" and node.name.startswith("/network/")]
    negated = [tensor for tensor in graph.initializer if tensor.name.endswith("_negated")]
    assert len(negated) == 1 and float(onnx.numpy_helper.to_array(negated[0])) < 0


def _node(op: str, inputs: list[str], name: str) -> onnx.NodeProto:
    return onnx.helper.make_node(op, inputs, [name], name=name)


def test_the_convolution_layers_are_convs_their_sums_and_relus() -> None:
    nodes = [
        _node("Conv", ["x", "w"], "a"),
        _node("Conv", ["x", "w"], "b"),
        _node("Add", ["a", "b"], "ab"),
        _node("Conv", ["x", "w"], "c"),
        _node("Add", ["ab", "c"], "abc"),
        _node("Relu", ["abc"], "layer"),
        _node("Mul", ["layer", "x"], "m"),
        _node("Add", ["m", "layer"], "warp_sum"),  # one input not from a layer
        _node("Relu", ["m"], "warp_relu"),
        _node("Relu", ["a"], "conv_relu"),
    ]
    graph = onnx.helper.make_graph(nodes, "layers", [], [])
    assert convolution_layers(graph) == ["a", "b", "ab", "c", "abc", "layer", "conv_relu"]


def _quantize_dequantize_shape() -> onnx.ModelProto:
    """x (1, 2, 3) float -> QuantizeLinear -> DequantizeLinear -> (Relu -> y, Shape -> shape)."""
    from onnx import TensorProto, helper, numpy_helper

    scale = numpy_helper.from_array(np.array(0.1, np.float32), "scale")
    zero = numpy_helper.from_array(np.array(0, np.uint8), "zero")
    nodes = [
        helper.make_node("QuantizeLinear", ["x", "scale", "zero"], ["q"]),
        helper.make_node("DequantizeLinear", ["q", "scale", "zero"], ["dq"]),
        helper.make_node("Relu", ["dq"], ["y"]),
        helper.make_node("Shape", ["dq"], ["shape"]),
    ]
    graph = helper.make_graph(
        nodes,
        "qdq_shape",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 2, 3])],
        [
            helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2, 3]),
            helper.make_tensor_value_info("shape", TensorProto.INT64, [3]),
        ],
        [scale, zero],
    )
    return helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])


def test_a_shape_reads_the_quantized_tensor_with_the_same_answers() -> None:
    model = _quantize_dequantize_shape()
    x = np.linspace(-1, 2, 6, dtype=np.float32).reshape(1, 2, 3)

    def run(m: onnx.ModelProto) -> list[np.ndarray]:
        session = ort.InferenceSession(m.SerializeToString(), providers=[CPU_EP])
        return session.run(None, {"x": x})

    before = run(model)
    assert read_shapes_before_dequantize(model.graph) == 1
    assert [node.input[0] for node in model.graph.node if node.op_type == "Shape"] == ["q"]
    after = run(model)
    assert after[1].tolist() == [1, 2, 3] and np.array_equal(before[0], after[0])
    assert read_shapes_before_dequantize(model.graph) == 0  # nothing left to rewire


def test_onnxruntime_loads_it_without_a_warning(qdq, capfd) -> None:
    capfd.readouterr()
    ort.InferenceSession(str(qdq[0]), providers=[CPU_EP])  # onnxruntime's default log level: warnings
    # e.g. none of the export's rewrites leaves an initializer that nothing reads
    assert "[W:onnxruntime" not in capfd.readouterr().err


def test_the_service_serves_it_on_the_cpu_provider_close_to_fp32_pytorch(qdq) -> None:
    output, checkpoint, _ = qdq
    graph = DisparityGraph(load_checkpoint(checkpoint), NET_SIZE, True).eval()
    session = load_session(output, SessionConfig(provider="cpu"))
    assert session.provider == CPU_EP and session.precision == "int8+f32"
    assert session.int8 is not None and session.int8.status == "checked"
    image = read_rgb(HELD_OUT[0])
    with torch.no_grad():
        fp32_px = graph(torch.from_numpy(image[None])).numpy()[0]
    int8_px, _ = session.predict_with_uncertainty(image)
    assert np.abs(fp32_px).mean() > 1.0  # He-init weights: disparities of several px
    rel = relative_errors(fp32_px, int8_px)
    assert rel.mean() < 1e-2 and rel.max() > 1e-4  # within the bar, and not the fp32 graph


def test_an_error_over_the_limit_writes_nothing(tmp_path: Path, capsys) -> None:
    output = tmp_path / "out" / "m.onnx"
    code = main([*_random_int8(output), "--max-int8-error", "0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and err[-1].startswith("mrm-export: error: int8 mean relative error")
    assert list(output.parent.iterdir()) == []


def test_auto_is_nncf_exactly_where_openvino_runs() -> None:
    assert resolve_backend("auto") == ("nncf" if OPENVINO_EXPECTED else "onnxruntime")
    assert resolve_backend("onnxruntime") == "onnxruntime"
    with pytest.raises(ExportError, match="must be one of auto, nncf, onnxruntime"):
        resolve_backend("tensorrt")


def test_the_qdq_backend_refuses_first_layer(tmp_path: Path, capsys) -> None:
    output = tmp_path / "m.onnx"
    assert main([*_random_int8(output), "--int8-overflow-fix", "first_layer"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (
        "mrm-export: error: onnxruntime's int8 quantizes every layer alike: overflow_fix must be auto, "
        "enable (7-bit weights) or disable (8-bit), not first_layer"
    )
    assert not output.exists()


def test_auto_has_8_bit_weights_exactly_with_exact_int8_dot_products() -> None:
    exact, saturating = ("amx", "avx512_vnni", "avx_vnni"), ("avx512", "avx2", "other")
    assert [resolve_qdq_overflow_fix("auto", cpu) for cpu in exact] == ["disable"] * 3
    assert [resolve_qdq_overflow_fix("auto", cpu) for cpu in saturating] == ["enable"] * 3
    assert resolve_qdq_overflow_fix("enable", "amx") == "enable"
    assert resolve_qdq_overflow_fix("disable", "avx2") == "disable"


def _weight_levels(model: onnx.ModelProto) -> int:
    """The largest |q| of the per-channel int8 weights (the int8 initializers dequantized along an axis; the
    int32 biases are too)."""
    per_channel = {
        node.input[0]
        for node in model.graph.node
        if node.op_type == "DequantizeLinear" and any(a.name == "axis" for a in node.attribute)
    }
    arrays = [onnx.numpy_helper.to_array(t) for t in model.graph.initializer if t.name in per_channel]
    tensors = [array for array in arrays if array.dtype == np.int8]
    assert tensors
    return max(int(np.abs(t.astype(np.int32)).max()) for t in tensors)


@pytest.mark.parametrize(("fix", "levels", "bits"), [("enable", 64, 7), ("disable", 127, 8)])
def test_overflow_fix_sets_the_weights_width(tmp_path: Path, fix: str, levels: int, bits: int) -> None:
    output = tmp_path / "m.onnx"
    # the random network's ~0.01 px disparities miss the 1 % bar: this test is about the weights
    assert main([*_random_int8(output), "--int8-overflow-fix", fix, "--max-int8-error", "1"]) == 0
    model = onnx.load(str(output))
    # symmetric MinMax: each channel's largest weight on the last level
    assert _weight_levels(model) == levels
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["mrm.int8_overflow_fix"] == fix and f"{bits}-bit weights" in meta["mrm.quantization"]
