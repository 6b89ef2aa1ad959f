"""The graph's resize-in, flip blend, resize-back and x W/net_w, against independent references.

The network is replaced by a stand-in module whose disparity is a known function of its input, so the whole
exported pipeline (onnxruntime, CPU EP) can be compared with: numpy nearest indexing / torch's own antialiased
resize for the input, `tests.oracles.postprocess_np.post_process_disparity` (the reference blend), `cv2.resize(INTER_LINEAR)`
and x W / net_w, on real KITTI frames.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from export.onnx_export import read_rgb
from export.wrapper import (
    NEAREST_MAX_SHRINK,
    DisparityGraph,
    network_input,
    resize_taps,
    resize_to_network,
)
from model.network import NetworkOutput
from model.postprocess import FlipBlend, ramp_masks, resize_disparity_to_input
from tests.conftest import DATA, KITTI_LEFT, ModuleDir
from tests.oracles.postprocess_np import post_process_disparity

NET_SIZE = (384, 1280)  # the stand-in costs nothing, so the default network size is used
OBJECT_FRAMES = DATA / "kitti_object_lidar_sample" / "training" / "image_2"
LUMA = (0.299, 0.587, 0.114)


class StandIn(nn.Module):
    """Disparity = 40 * luma + 0.01 * column + 3 * row / h: depends on the image and is not mirror-symmetric."""

    def forward(self, x: Tensor) -> NetworkOutput:
        luma = LUMA[0] * x[:, 0:1] + LUMA[1] * x[:, 1:2] + LUMA[2] * x[:, 2:3]
        cols = torch.arange(x.shape[-1], dtype=torch.float32).view(1, 1, 1, -1)
        rows = torch.arange(x.shape[-2], dtype=torch.float32).view(1, 1, -1, 1) / x.shape[-2]
        return NetworkOutput(initial=(), refined=(40.0 * luma + 0.01 * cols + 3.0 * rows,))


def stand_in_np(x_hwc: np.ndarray) -> np.ndarray:
    """numpy twin of StandIn for one (h, w, 3) float image in [0, 1]."""
    h, w = x_hwc.shape[:2]
    luma = LUMA[0] * x_hwc[..., 0] + LUMA[1] * x_hwc[..., 1] + LUMA[2] * x_hwc[..., 2]
    return 40.0 * luma + 0.01 * np.arange(w)[None, :] + 3.0 * (np.arange(h)[:, None] / h)


def reference_net_input(image: np.ndarray, net_size: tuple[int, int]) -> np.ndarray:
    """(H, W, 3) uint8 -> (net_h, net_w, 3) float64 in [0, 1], independently of export.wrapper: per axis, nearest
    (src = floor(i * in / out)) unless the axis shrinks by more than NEAREST_MAX_SHRINK, then torch's own
    antialiased bilinear kernel (F.interpolate(antialias=True)) on that axis alone."""
    x = torch.from_numpy(image.astype(np.float64) / 255.0).permute(2, 0, 1)[None]  # (1, 3, H, W)
    for axis, out in ((2, net_size[0]), (3, net_size[1])):
        size = x.shape[axis]
        target = list(x.shape[2:])
        target[axis - 2] = out
        if size > NEAREST_MAX_SHRINK * out:
            x = F.interpolate(x, size=tuple(target), mode="bilinear", antialias=True, align_corners=False)
        else:
            index = torch.from_numpy((np.arange(out) * size) // out)
            x = torch.index_select(x, axis, index)
    return x[0].permute(1, 2, 0).numpy()


def reference_pipeline(image: np.ndarray, net_size: tuple[int, int], flip: bool) -> np.ndarray:
    """The reference test path with the stand-in network: disparity (H, W) in px of the input."""
    height, width = image.shape[:2]
    x = reference_net_input(image, net_size)
    disp = stand_in_np(x)
    if flip:
        disp = post_process_disparity(np.stack([disp, stand_in_np(x[:, ::-1])]))
    resized = cv2.resize(disp.astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)
    return resized * (width / net_size[1])


def export_session(
    module: nn.Module, path: Path, output_names: list[str] | None = None
) -> ort.InferenceSession:
    """`module` traced on a KITTI-sized uint8 `image` (1, 375, 1242, 3), exported to `path` with N, H, W dynamic
    (and the first three axes of each of `output_names`), opened on the CPU EP."""
    axes = {name: {0: "N", 1: "H", 2: "W"} for name in ["image", *(output_names or [])]}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module,
            (torch.zeros(1, 375, 1242, 3, dtype=torch.uint8),),
            str(path),
            input_names=["image"],
            output_names=output_names,
            dynamic_axes=axes,
            opset_version=17,
            dynamo=False,
        )
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


def export_stand_in(path: Path, flip: bool) -> ort.InferenceSession:
    return export_session(DisparityGraph(StandIn(), NET_SIZE, flip).eval(), path, ["disparity"])


@pytest.fixture(scope="module")
def images() -> dict[str, np.ndarray]:
    kitti = read_rgb(KITTI_LEFT)
    return {
        "1242x375 (nearest)": kitti,
        "640x480 (rows antialiased, columns nearest)": cv2.resize(
            read_rgb(OBJECT_FRAMES / "000000.png"), (640, 480), interpolation=cv2.INTER_AREA
        ),
        "1920x1080 (antialiased)": cv2.resize(
            read_rgb(OBJECT_FRAMES / "000001.png"), (1920, 1080), interpolation=cv2.INTER_LINEAR
        ),
        "333x97 (odd, antialiased)": cv2.resize(kitti, (333, 97), interpolation=cv2.INTER_AREA),
    }


@pytest.fixture(scope="module")
def sessions(module_dir: ModuleDir) -> dict[bool, ort.InferenceSession]:
    folder = module_dir("standin")
    return {flip: export_stand_in(folder / f"flip_{flip}.onnx", flip) for flip in (True, False)}


@pytest.mark.parametrize("flip", [True, False])
def test_exported_pipeline_matches_reference_test_path(images, sessions, flip: bool) -> None:
    for name, image in images.items():
        (got,) = sessions[flip].run(["disparity"], {"image": image[None]})
        expected = reference_pipeline(image, NET_SIZE, flip)
        assert got.shape == (1, *image.shape[:2]) and got.dtype == np.float32, name
        scale = np.abs(expected).max()
        # cv2 rounds its sampling coordinate to float32 (~1e-4 px near x = 1280): tolerance relative to the range
        np.testing.assert_allclose(got[0], expected, rtol=0, atol=2e-4 * scale, err_msg=name)
        assert np.abs(got[0] - expected).mean() < 1e-5 * scale, name


def test_flip_blend_is_not_a_plain_mean(images, sessions) -> None:
    image = images["1242x375 (nearest)"]
    (got,) = sessions[True].run(["disparity"], {"image": image[None]})
    x = reference_net_input(image, NET_SIZE)
    mean = 0.5 * (stand_in_np(x) + stand_in_np(x[:, ::-1])[:, ::-1])
    plain = cv2.resize(mean.astype(np.float32), (1242, 375), interpolation=cv2.INTER_LINEAR) * (1242 / 1280)
    border = slice(0, 40)  # the left 5 % comes from the mirrored pass only
    assert np.abs(got[0][:, border] - plain[:, border]).max() > 1.0


def test_eager_module_equals_exported_graph(images, sessions) -> None:
    graph = DisparityGraph(StandIn(), NET_SIZE, True).eval()
    batch = np.stack([images["1242x375 (nearest)"], images["1242x375 (nearest)"][:, ::-1]])
    (got,) = sessions[True].run(["disparity"], {"image": batch})
    with torch.no_grad():
        expected = graph(torch.from_numpy(np.ascontiguousarray(batch))).numpy()
    assert got.shape == (2, 375, 1242)
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-4)


def test_flip_blend_equals_numpy_reference() -> None:
    rng = np.random.default_rng(1)
    disp = rng.uniform(0, 90, size=(3, 2, 24, 128)).astype(np.float32)
    blend = FlipBlend(128)
    got = blend(torch.from_numpy(disp[:, 0:1]), torch.from_numpy(disp[:, 1:2]))[:, 0].numpy()
    for k in range(3):
        np.testing.assert_allclose(got[k], post_process_disparity(disp[k]), rtol=1e-6, atol=1e-5)
    l_mask, r_mask = ramp_masks(128)
    assert l_mask[0] == 1.0 and l_mask[-1] == 0.0 and np.array_equal(r_mask, l_mask[::-1])


def _dense(in_size: int, out_size: int) -> torch.Tensor:
    """`resize_taps` as the (out_size, in_size) float64 matrix it applies."""
    index, weight = resize_taps(torch.tensor(in_size), out_size)
    rows = torch.arange(out_size).unsqueeze(1).expand_as(index)
    return torch.zeros(out_size, in_size, dtype=torch.float64).index_put_(
        (rows, index), weight.double(), True
    )


@pytest.mark.parametrize(
    ("in_size", "out_size"), [(375, 384), (1242, 1280), (640, 1280), (384, 384), (420, 384)]
)
def test_resize_taps_nearest_is_exact_reference_indexing(in_size: int, out_size: int) -> None:
    """Enlarging, equal, and shrinking by <= NEAREST_MAX_SHRINK (420 -> 384): TF1 nearest, bit-exact."""
    source = (np.arange(out_size) * in_size) // out_size
    index, weight = resize_taps(torch.tensor(in_size), out_size)
    np.testing.assert_array_equal(index.numpy(), source[:, None])
    assert torch.equal(weight, torch.ones(out_size, 1))
    x = torch.rand(1, 3, in_size, in_size)
    got = resize_to_network(x, (out_size, out_size))
    assert torch.equal(got, x[:, :, source][:, :, :, source])
    if in_size <= out_size:  # torch's nearest agrees where it enlarges
        assert torch.equal(got, F.interpolate(x, size=(out_size, out_size), mode="nearest"))


@pytest.mark.parametrize(
    ("in_size", "out_size"),
    [(1080, 384), (1920, 1280), (480, 384), (97, 64), (4000, 1280), (423, 384), (1281, 64)],
)
def test_resize_taps_antialiased_matches_torch(in_size: int, out_size: int) -> None:
    """Every source pixel in a tap's support is taken (the normalised sums would show a missing one)."""
    assert in_size > NEAREST_MAX_SHRINK * out_size
    x = torch.rand(1, 2, in_size, 7, dtype=torch.float64)
    torch_aa = F.interpolate(x, size=(out_size, 7), mode="bilinear", antialias=True, align_corners=False)
    # rows, and the same along the columns (the other axis keeps its size, which the filter leaves alone)
    for image, expected in ((x, torch_aa), (x.transpose(2, 3), torch_aa.transpose(2, 3))):
        ours = resize_to_network(image.float(), (expected.shape[2], expected.shape[3]))
        np.testing.assert_allclose(ours.double().numpy(), expected.numpy(), rtol=0, atol=2e-6)
    dense = _dense(in_size, out_size)
    np.testing.assert_allclose(
        torch.matmul(dense, x[0, 0]).numpy(), torch_aa[0, 0].numpy(), rtol=0, atol=2e-6
    )
    np.testing.assert_allclose(dense.sum(dim=1).numpy(), 1.0, atol=1e-6)
    index, _ = resize_taps(torch.tensor(in_size), out_size)
    assert int(index.min()) >= 0 and int(index.max()) < in_size


class _NetworkInput(nn.Module):
    def forward(self, image: Tensor) -> Tensor:
        return network_input(image, NET_SIZE)


def test_exported_network_input_of_a_kitti_frame_is_the_reference_nearest_bit_for_bit(tmp_path: Path) -> None:
    """In onnxruntime, its graph optimisations on: with 0/1 matrices they fold the 1/255 into the products (6e-8
    off); the taps gather."""
    session = export_session(_NetworkInput(), tmp_path / "input.onnx")
    image = read_rgb(KITTI_LEFT)
    (got,) = session.run(None, {"image": image[None]})
    rows, cols = ((np.arange(out) * size) // out for out, size in zip(NET_SIZE, image.shape[:2], strict=True))
    assert np.array_equal(
        got[0].transpose(1, 2, 0), image[rows][:, cols].astype(np.float32) / np.float32(255.0)
    )


@pytest.mark.parametrize(("height", "width"), [(375, 1242), (97, 333), (1080, 1920), (480, 640), (384, 1280)])
def test_resize_back_matches_cv2_inter_linear(height: int, width: int) -> None:
    rng = np.random.default_rng(height)
    disp = rng.uniform(0, 100, size=(2, 1, 384, 1280)).astype(np.float32)
    got = resize_disparity_to_input(
        torch.from_numpy(disp), torch.tensor(height), torch.tensor(width), (384, 1280)
    )
    assert got.shape == (2, 1, height, width)
    for k in range(2):
        expected = cv2.resize(disp[k, 0], (width, height), interpolation=cv2.INTER_LINEAR) * (width / 1280)
        # white noise of range 100 between neighbours: cv2's float32 coordinate costs up to ~1e-4 px * 100
        np.testing.assert_allclose(got[k, 0].numpy(), expected, rtol=0, atol=1e-4 * width / 1280 * 100)
