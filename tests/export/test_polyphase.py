"""`export.polyphase`: a deconvolution as s*s 2x2 phase convolutions, interleaved, equals it to float rounding,
layer by layer (random weights and biases, odd and even sizes, batch 2, both kernels of the network) and through
the whole network; its phases use every kernel tap once; an export with `deconv="polyphase"` has neither
ConvTranspose nor DepthToSpace, records the form, and passes the export's own verification; its QDQ int8 model
quantizes every convolution, the phases included, and stacks each deconvolution's phases as uint8 with one scale,
which onnxruntime runs without reordering the NHWC int8 convolutions' outputs; where `auto` picks it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import onnx
import pytest
import torch

from export.options import DECONV_FORMS, resolve_deconv
from export.polyphase import PolyphaseDeconvReLU, phase_taps, phase_weights, polyphase_network
from model.layers import DeconvReLU
from service.contract import META_DECONV
from tests.conftest import KITTI_LEFT, ModuleDir
from tests.export.test_onnx_export import he_init_network, write_he_checkpoint
from tests.openvino_ep import OPENVINO_EXPECTED

#: float32 rounding of sums of up to 4 * 1024 products, relative to the output's largest value
REL_TOL = 1e-5
KERNELS = [(4, 2), (8, 4)]
#: the network's convolutions, and the phases of its deconvolutions (17 with stride 2, one with stride 4)
CONVS = 60
PHASES = 17 * 4 + 16


@pytest.mark.parametrize(("kernel", "stride"), KERNELS)
def test_the_phases_use_every_tap_once(kernel: int, stride: int) -> None:
    padding = (kernel - stride) // 2
    used = [t for r in range(stride) for t in phase_taps(r, stride, padding, kernel)[1]]
    assert sorted(used) == list(range(kernel))
    weight = torch.randn(3, 2, kernel, kernel)
    phases, pads = phase_weights(weight, stride, padding)
    assert phases.shape == (stride * stride, 2, 3, 2, 2)
    assert sorted(phases.flatten().tolist()) == sorted(weight.flatten().tolist())  # a permutation of the taps
    assert all(top + bottom == 1 and left + right == 1 for top, left, bottom, right in pads)


def test_a_kernel_without_two_adjacent_taps_is_refused() -> None:
    with pytest.raises(ValueError, match="not two adjacent"):
        phase_taps(0, 2, 2, 6)  # k6 s2: three taps per phase


@pytest.mark.parametrize(("kernel", "stride"), KERNELS)
@pytest.mark.parametrize(("height", "width"), [(1, 1), (3, 5), (6, 8), (7, 12)])
def test_layer_equals_the_deconvolution(kernel: int, stride: int, height: int, width: int) -> None:
    torch.manual_seed(kernel * 100 + height * 10 + width)
    deconv = DeconvReLU(6, 5, kernel, stride)
    torch.nn.init.normal_(deconv.bias)
    x = torch.randn(2, 6, height, width)
    with torch.no_grad():
        expected = deconv(x)
        got = PolyphaseDeconvReLU(deconv)(x)
    assert got.shape == expected.shape == (2, 5, height * stride, width * stride)
    assert (got - expected).abs().max() <= REL_TOL * expected.abs().max()


def test_network_equals_the_original_and_keeps_module_names() -> None:
    network = he_init_network().eval()  # disparities of several px, not the default init's ~0.01
    converted = polyphase_network(network).eval()
    names = {name for name, module in network.named_modules() if isinstance(module, DeconvReLU)}
    assert len(names) == 18  # stem 2, initial 12, refinement 4
    assert {name for name, m in converted.named_modules() if isinstance(m, PolyphaseDeconvReLU)} == names
    assert not any(isinstance(m, PolyphaseDeconvReLU) for m in network.modules())  # the original is untouched
    x = torch.rand(2, 3, 64, 128)
    with torch.no_grad():
        expected = network(x).refined[0]
        got = converted(x).refined[0]
    assert float(expected.abs().max()) > 1.0
    assert (got - expected).abs().max() <= REL_TOL * expected.abs().max()


@pytest.fixture(scope="module")
def polyphase_export(module_dir: ModuleDir):  # type: ignore[no-untyped-def]
    from export.onnx_export import export_model

    folder = module_dir("polyphase")
    checkpoint = write_he_checkpoint(folder / "he.pt")
    return export_model(
        folder / "poly.onnx",
        checkpoint=checkpoint,
        net_size=(64, 128),
        verify_images=[KITTI_LEFT],
        deconv="polyphase",
    )


def test_polyphase_export_has_plain_convolutions_and_verifies(polyphase_export) -> None:  # type: ignore[no-untyped-def]
    from export.onnx_export import ABS_TOL_PX
    from export.onnx_export import REL_TOL as EXPORT_REL_TOL

    model = onnx.load(str(polyphase_export.output))
    ops = {node.op_type for node in model.graph.node}
    assert "ConvTranspose" not in ops and "DepthToSpace" not in ops
    phases = [
        {a.name: list(a.ints) for a in node.attribute}
        for node in model.graph.node
        if node.op_type == "Conv"
        and any(a.name == "kernel_shape" and list(a.ints) == [2, 2] for a in node.attribute)
    ]
    assert len(phases) == PHASES
    # every phase pads one side only, in both directions (top != bottom, left != right)
    assert all(p["pads"][0] != p["pads"][2] and p["pads"][1] != p["pads"][3] for p in phases)
    assert {p.key: p.value for p in model.metadata_props}[META_DECONV] == "polyphase"
    cases = polyphase_export.cases
    assert cases and all(case.passed for case in cases)
    assert max(case.max_abs_diff_px for case in cases) <= ABS_TOL_PX
    assert max(case.rel_diff for case in cases) <= EXPORT_REL_TOL


@pytest.fixture(scope="module")
def polyphase_int8(polyphase_export, module_dir: ModuleDir):  # type: ignore[no-untyped-def]
    from export.quantize_qdq import quantize_qdq

    output = module_dir("polyphase-int8") / "int8.onnx"
    return output, quantize_qdq(polyphase_export.output, output, evaluation_images=[KITTI_LEFT])


def test_qdq_int8_of_the_polyphase_export_quantizes_every_convolution(polyphase_int8) -> None:  # type: ignore[no-untyped-def]
    output, report = polyphase_int8
    graph = onnx.load(str(output)).graph
    producer = {out: node.op_type for node in graph.node for out in node.output}
    convs = [node for node in graph.node if node.op_type == "Conv"]
    assert "ConvTranspose" not in {node.op_type for node in graph.node}
    assert len(convs) == CONVS + PHASES
    assert all(producer.get(node.input[1]) == "DequantizeLinear" for node in convs)
    assert report.mean_rel_error <= 0.01


def _scale(graph: onnx.GraphProto, node: onnx.NodeProto) -> float:
    """The scale of a QuantizeLinear or DequantizeLinear `node` (an initializer of `graph`)."""
    (scale,) = [t for t in graph.initializer if t.name == node.input[1]]
    return float(onnx.numpy_helper.to_array(scale))


def _interleaves(fp32_model: Path) -> list[Any]:
    """`export.quantize_qdq.polyphase_interleaves` of the graph that the QDQ route quantizes: `fp32_model` widened."""
    from export.quantize_qdq import polyphase_interleaves
    from export.widen_layers import widen_narrow_layers

    fp32 = onnx.load(str(fp32_model))
    widen_narrow_layers(fp32.graph)
    return polyphase_interleaves(fp32.graph)


def test_the_int8_interleaves_stack_uint8_with_one_scale(polyphase_export, polyphase_int8) -> None:  # type: ignore[no-untyped-def]
    interleaves = _interleaves(polyphase_export.output)
    # one per deconvolution: s*s phases, s row stacks and the stack of the rows
    assert sorted(len(i.tensors) for i in interleaves) == [4 + 2 + 1] * 17 + [16 + 4 + 1]
    graph = onnx.load(str(polyphase_int8[0])).graph
    producers = {out: node for node in graph.node for out in node.output}
    consumers = {name: node for node in graph.node for name in node.input}
    stacks = {name for interleave in interleaves for name in interleave.nodes}
    concats = [node for node in graph.node if node.name in stacks and node.op_type == "Concat"]
    assert len(concats) == 17 * 3 + 5
    for concat in concats:  # dequantized inputs and a quantized output, all with one scale: a uint8 copy
        scales = {_scale(graph, producers[name]) for name in concat.input}
        assert {producers[name].op_type for name in concat.input} == {"DequantizeLinear"}
        assert consumers[concat.output[0]].op_type == "QuantizeLinear"
        assert scales == {_scale(graph, consumers[concat.output[0]])}


def test_onnxruntime_runs_the_int8_interleaves_without_layout_transposes(
    polyphase_export, polyphase_int8, tmp_path: Path
) -> None:  # type: ignore[no-untyped-def]
    import onnxruntime as ort

    from service.contract import CPU_EP

    scopes = {name.rsplit("/", 1)[0] + "/" for i in _interleaves(polyphase_export.output) for name in i.nodes}
    assert len(scopes) == 18
    options = ort.SessionOptions()
    options.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    ort.InferenceSession(str(polyphase_int8[0]), options, providers=[CPU_EP])
    graph = onnx.load(options.optimized_model_filepath, load_external_data=False).graph
    consumers: dict[str, list[str]] = {}
    for node in graph.node:
        for name in node.input:
            consumers.setdefault(name, []).append(node.op_type)
    ops = [node.op_type for node in graph.node]
    assert ops.count("QLinearConcat") == 17 * 3 + 5  # every stack of the interleaves, in uint8
    # the phases' NHWC int8 convolutions hand their output to the NHWC interleave as it is
    phases = [n for n in graph.node if n.op_type == "QLinearConv" and n.name.startswith(tuple(scopes))]
    assert len(phases) == PHASES
    assert not [n.name for n in phases if "Transpose" in consumers.get(n.output[0], [])]


def test_its_narrow_layers_read_four_channels_wide_give_the_same_disparity_bit_for_bit(
    polyphase_export,
) -> None:  # type: ignore[no-untyped-def]
    import onnxruntime as ort

    from export.onnx_export import read_rgb
    from export.widen_layers import MIN_INPUT_CHANNELS, widen_narrow_layers
    from service.contract import CPU_EP, INPUT_NAME

    model = onnx.load(str(polyphase_export.output))
    feed = {INPUT_NAME: read_rgb(KITTI_LEFT)[None]}
    expected = ort.InferenceSession(model.SerializeToString(), providers=[CPU_EP]).run(None, feed)
    widen_narrow_layers(model.graph)
    initializers = {t.name: onnx.numpy_helper.to_array(t) for t in model.graph.initializer}
    ends = [
        initializers[n.input[2]][0] for n in model.graph.node if n.op_type == "Slice" and "/narrow" in n.name
    ]
    # nine disparities read by convolutions (two of them through a 4-wide copy), the 4 phases of 8 up-samplings
    assert ends.count(MIN_INPUT_CHANNELS) == 9 + 8 * 4
    got = ort.InferenceSession(model.SerializeToString(), providers=[CPU_EP]).run(None, feed)
    for want, have in zip(expected, got, strict=True):
        np.testing.assert_array_equal(have, want)


def test_auto_is_polyphase_where_onnxruntime_runs_the_model() -> None:
    assert resolve_deconv("auto", "onnxruntime") == "polyphase"
    assert resolve_deconv("auto", "nncf") == "transposed"
    assert resolve_deconv("auto", None) == ("transposed" if OPENVINO_EXPECTED else "polyphase")
    for form in DECONV_FORMS:
        assert resolve_deconv(form, "onnxruntime") == form
    with pytest.raises(ValueError, match="must be auto or one of"):
        resolve_deconv("winograd", None)
