"""`export.polyphase`: a deconvolution as s*s 2x2 phase convolutions, interleaved, equals it to float rounding,
layer by layer (random weights and biases, odd and even sizes, batch 2, both kernels of the network) and through
the whole network; its phases use every kernel tap once; an export with `deconv="polyphase"` has neither
ConvTranspose nor DepthToSpace, records the form, and passes the export's own verification; its QDQ int8 model
quantizes every convolution, the phases included; where `auto` picks it."""

from __future__ import annotations

from pathlib import Path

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


def test_qdq_int8_of_the_polyphase_export_quantizes_every_convolution(
    polyphase_export, tmp_path: Path
) -> None:  # type: ignore[no-untyped-def]
    from export.quantize_qdq import quantize_qdq

    output = tmp_path / "int8.onnx"
    report = quantize_qdq(polyphase_export.output, output, evaluation_images=[KITTI_LEFT])
    graph = onnx.load(str(output)).graph
    producer = {out: node.op_type for node in graph.node for out in node.output}
    convs = [node for node in graph.node if node.op_type == "Conv"]
    assert "ConvTranspose" not in {node.op_type for node in graph.node}
    assert len(convs) == CONVS + PHASES
    assert all(producer.get(node.input[1]) == "DequantizeLinear" for node in convs)
    assert report.mean_rel_error <= 0.01


def test_auto_is_polyphase_where_onnxruntime_runs_the_model() -> None:
    assert resolve_deconv("auto", "onnxruntime") == "polyphase"
    assert resolve_deconv("auto", "nncf") == "transposed"
    assert resolve_deconv("auto", None) == ("transposed" if OPENVINO_EXPECTED else "polyphase")
    for form in DECONV_FORMS:
        assert resolve_deconv(form, "onnxruntime") == form
    with pytest.raises(ValueError, match="must be auto or one of"):
        resolve_deconv("winograd", None)
