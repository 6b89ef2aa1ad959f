"""The assembled network: parameter counts (docs/network.md#parameter-count), shapes, size check, init
statistics, ONNX export.

Shape and count tests build the network on the meta device (no weights, no compute), so they are instant at
any resolution; the init and export tests share one real network.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from PIL import Image
from torch import Tensor, nn

from model import build_model
from model.layers import ConvReLU, DeconvReLU
from model.network import REFERENCE_PARAMETER_COUNT, SIZE_MULTIPLE, MonoResMatch, count_parameters
from tests.conftest import KITTI_LEFT

STAGE_COUNTS = {"stem": 511_456, "initial": 41_476_356, "refinement": 598_045}
# std of a normal truncated at ±2 sigma, as a fraction of sigma: sqrt(1 - 4 phi(2) / (2 Phi(2) - 1))
TRUNCATED_STD_FACTOR = math.sqrt(
    1 - 4 * math.exp(-2) / math.sqrt(2 * math.pi) / (2 * (0.5 * (1 + math.erf(2 / math.sqrt(2)))) - 1)
)


@pytest.fixture(scope="module")
def meta_net() -> MonoResMatch:
    with torch.device("meta"):
        return build_model().eval()


@pytest.fixture(scope="module")
def real_net() -> MonoResMatch:
    torch.manual_seed(0)
    return build_model().eval()


def test_per_stage_parameter_counts(meta_net: MonoResMatch) -> None:
    for stage, expected in STAGE_COUNTS.items():
        assert count_parameters(getattr(meta_net, stage)) == expected, stage
    assert count_parameters(meta_net) == REFERENCE_PARAMETER_COUNT == 42_585_857
    assert sum(STAGE_COUNTS.values()) == REFERENCE_PARAMETER_COUNT


@pytest.mark.parametrize(("height", "width"), [(384, 1280), (192, 640)])
def test_output_shapes(meta_net: MonoResMatch, height: int, width: int) -> None:
    with torch.no_grad():
        out = meta_net(torch.empty(2, 3, height, width, device="meta"))
    assert [tuple(t.shape) for t in out.initial] == [(2, 2, height >> s, width >> s) for s in range(7)]
    assert [tuple(t.shape) for t in out.refined] == [(2, 1, height >> s, width >> s) for s in range(3)]


@pytest.mark.parametrize(("height", "width"), [(100, 128), (128, 100), (192, 650)])
def test_size_not_multiple_of_64_names_both(meta_net: MonoResMatch, height: int, width: int) -> None:
    with pytest.raises(ValueError, match=f"H={height}, W={width}") as info:
        meta_net(torch.empty(1, 3, height, width, device="meta"))
    assert str(SIZE_MULTIPLE) in str(info.value)


def _xavier_layers(net: nn.Module) -> list[tuple[str, ConvReLU | DeconvReLU, float]]:
    """(name, layer, TF contrib Xavier-normal sigma) for every conv and deconv."""
    layers = []
    for name, module in net.named_modules():
        if isinstance(module, ConvReLU | DeconvReLU):
            kh, kw = module.kernel_size
            fans = kh * kw * (module.in_channels + module.out_channels)  # fan_in + fan_out
            layers.append((name, module, math.sqrt(1.3 * 2 / fans)))
    return layers


def test_xavier_normal_truncated_init_and_zero_biases(real_net: MonoResMatch) -> None:
    layers = _xavier_layers(real_net)
    assert len(layers) == 5 + 9 + 1 + 6 * 4 + 16  # stem + encoder + disp6 + 6 decoder levels + refinement
    checked_std = 0
    for name, layer, sigma in layers:
        weight: Tensor = layer.weight.detach()
        bias = layer.bias
        assert bias is not None and not bias.any(), f"{name}: bias not zero"
        assert float(weight.abs().max()) <= 2 * sigma * (1 + 1e-6), f"{name}: not truncated at 2 sigma"
        n = weight.numel()
        if n >= 4096:
            std = float(weight.std())
            assert std == pytest.approx(sigma * TRUNCATED_STD_FACTOR, rel=0.05), name
            assert abs(float(weight.mean())) < 6 * sigma / math.sqrt(n), name
            checked_std += 1
    assert checked_std >= 35
    # the 1.3 factor makes the truncated std equal to plain Xavier's sqrt(2 / (fan_in + fan_out))
    assert math.sqrt(1.3) * TRUNCATED_STD_FACTOR == pytest.approx(1.0, abs=0.005)
    # conv6_1's 9.4 M samples: P(|w| > sigma) is 0.2848 truncated at 2 sigma, 0.3173 for a plain normal
    conv6_1 = real_net.get_submodule("initial.conv6_1")
    assert isinstance(conv6_1, ConvReLU)
    big = conv6_1.weight.detach()
    sigma = math.sqrt(1.3 * 2 / (9 * 2048))
    truncated_tail = (math.erf(2 / math.sqrt(2)) - math.erf(1 / math.sqrt(2))) / math.erf(2 / math.sqrt(2))
    assert float((big.abs() > sigma).double().mean()) == pytest.approx(truncated_tail, abs=0.002)


class _AllOutputs(nn.Module):
    """Flattens `NetworkOutput` into the 10 tensors (7 initial, 3 refined) for ONNX."""

    def __init__(self, net: MonoResMatch) -> None:
        super().__init__()
        self.net = net

    def forward(self, image: Tensor) -> tuple[Tensor, ...]:
        out = self.net(image)
        return (*out.initial, *out.refined)


def _kitti_image(height: int, width: int) -> Tensor:
    """The real KITTI left image, nearest-resized as the reference input pipeline, (1, 3, H, W) in [0, 1]."""
    if not KITTI_LEFT.is_file():
        pytest.fail(f"real test data missing: {KITTI_LEFT}")
    with Image.open(KITTI_LEFT) as img:
        rgb = np.asarray(img.convert("RGB").resize((width, height), Image.Resampling.NEAREST))
    return torch.from_numpy(rgb.astype(np.float32) / 255.0).permute(2, 0, 1)[None]


@pytest.mark.slow  # 3 forward passes of the full network at 192x640 and an ONNX export
def test_onnx_export_matches_torch(real_net: MonoResMatch, tmp_path) -> None:
    import onnx
    import onnxruntime as ort

    image = _kitti_image(192, 640)
    wrapper = _AllOutputs(real_net).eval()
    with torch.no_grad():
        expected = [t.numpy() for t in wrapper(image)]
    path = tmp_path / "mrm.onnx"
    names = [f"initial{s}" for s in range(7)] + [f"refined{s}" for s in range(3)]
    # legacy TorchScript exporter: opset 17 as asked, and a faster export than dynamo (dynamo also works)
    torch.onnx.export(
        wrapper,
        (image,),
        str(path),
        opset_version=17,
        dynamo=False,
        input_names=["image"],
        output_names=names,
    )
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    assert max(op.version for op in model.opset_import if op.domain in ("", "ai.onnx")) >= 17
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    got = session.run(None, {"image": image.numpy()})
    assert len(got) == 10
    for name, ours, ref in zip(names, got, expected, strict=True):
        assert ours.shape == ref.shape, name
        scale = float(np.abs(ref).max())
        assert scale > 0, f"{name}: all-zero output, comparison would be vacuous"
        assert float(np.abs(ours - ref).max()) <= 1e-4 * scale, name
