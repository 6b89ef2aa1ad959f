"""`export.subpixel`: a deconvolution as a 3x3 conv + pixel_shuffle equals it to float rounding, layer by layer
(random weights and biases, odd and even sizes, both kernels of the network) and through the whole network; an
export with `deconv="subpixel"` has no ConvTranspose left and passes the export's own verification."""

from __future__ import annotations

from pathlib import Path

import onnx
import pytest
import torch

from export.subpixel import SubPixelDeconvReLU, subpixel_network
from model.layers import DeconvReLU
from tests.conftest import KITTI_LEFT
from tests.export.test_onnx_export import he_init_network, write_he_checkpoint

#: float32 rounding of sums of up to 9 * 1024 products, relative to the output's largest value
REL_TOL = 1e-5


@pytest.mark.parametrize(("kernel", "stride"), [(4, 2), (8, 4)])
@pytest.mark.parametrize(("height", "width"), [(1, 1), (3, 5), (6, 8), (7, 12)])
def test_layer_equals_the_deconvolution(kernel: int, stride: int, height: int, width: int) -> None:
    torch.manual_seed(kernel * 100 + height * 10 + width)
    deconv = DeconvReLU(6, 5, kernel, stride)
    torch.nn.init.normal_(deconv.bias)
    x = torch.randn(2, 6, height, width)
    with torch.no_grad():
        expected = deconv(x)
        got = SubPixelDeconvReLU(deconv)(x)
    assert got.shape == expected.shape == (2, 5, height * stride, width * stride)
    assert (got - expected).abs().max() <= REL_TOL * expected.abs().max()


def test_network_equals_the_original_and_keeps_module_names() -> None:
    network = he_init_network().eval()  # disparities of several px, not the default init's ~0.01
    converted = subpixel_network(network).eval()
    names = {name for name, module in network.named_modules() if isinstance(module, DeconvReLU)}
    assert len(names) == 18  # stem 2, initial 12, refinement 4
    assert {name for name, m in converted.named_modules() if isinstance(m, SubPixelDeconvReLU)} == names
    assert not any(isinstance(m, SubPixelDeconvReLU) for m in network.modules())  # the original is untouched
    x = torch.rand(1, 3, 64, 128)
    with torch.no_grad():
        expected = network(x).refined[0]
        got = converted(x).refined[0]
    assert float(expected.abs().max()) > 1.0
    assert (got - expected).abs().max() <= REL_TOL * expected.abs().max()


def test_subpixel_export_has_no_convtranspose_and_verifies(tmp_path: Path) -> None:
    from export.onnx_export import ABS_TOL_PX, export_model
    from export.onnx_export import REL_TOL as EXPORT_REL_TOL

    checkpoint = write_he_checkpoint(tmp_path / "he.pt")
    report = export_model(
        tmp_path / "sub.onnx",
        checkpoint=checkpoint,
        net_size=(64, 128),
        verify_images=[KITTI_LEFT],
        deconv="subpixel",
    )
    ops = {node.op_type for node in onnx.load(str(report.output)).graph.node}
    assert "DepthToSpace" in ops and "ConvTranspose" not in ops
    assert report.cases and all(case.passed for case in report.cases)
    assert max(case.max_abs_diff_px for case in report.cases) <= ABS_TOL_PX
    assert max(case.rel_diff for case in report.cases) <= EXPORT_REL_TOL
