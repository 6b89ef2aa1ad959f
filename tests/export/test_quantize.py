"""`mrm-export --quantize int8` at a small network size: what is quantized, metadata, and the accuracy of the
int8 graph against the fp32 PyTorch module on held-out real images."""

from __future__ import annotations

import contextlib
import io
import shutil
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

from export.cli import main
from export.onnx_export import read_rgb
from export.quantize import FLOAT_MODULES, relative_errors
from export.wrapper import DisparityGraph
from model.checkpoint import load_checkpoint
from tests.conftest import DATA, KITTI_LEFT, KITTI_RIGHT
from tests.export.test_onnx_export import write_he_checkpoint

NET_SIZE = (64, 128)
OBJECT_FRAMES = DATA / "kitti_object_lidar_sample" / "training" / "image_2"


@pytest.fixture(scope="module")
def quantized(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    folder = tmp_path_factory.mktemp("quantize")
    calibration = folder / "calibration"
    calibration.mkdir()
    for index, source in enumerate([KITTI_LEFT, KITTI_RIGHT, OBJECT_FRAMES / "000002.png"]):
        shutil.copy(source, calibration / f"{index}.png")
    checkpoint = write_he_checkpoint(folder / "he.pt", trained=True)
    output = folder / "int8.onnx"
    argv = ["--checkpoint", str(checkpoint), "--output", str(output), "--net-size", "64x128"]
    argv += ["--verify-images", str(calibration), "--quantize", "int8", "--calibration-dir", str(calibration)]
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        assert main(argv) == 0
    return output, checkpoint, stdout.getvalue()


def test_int8_model_quantizes_convs_and_keeps_heads_and_post_processing_float(quantized) -> None:
    output, _, printed = quantized
    model = onnx.load(str(output), load_external_data=False)
    nodes = list(model.graph.node)
    dequantized = {o for n in nodes if n.op_type == "DequantizeLinear" for o in n.output}
    quantize_inputs = {n.input[0] for n in nodes if n.op_type == "QuantizeLinear"}
    convs = [n for n in nodes if n.op_type == "Conv"]
    int8_convs = [n for n in convs if n.input[0] in dequantized]
    assert len(int8_convs) >= 20
    heads = [n for n in convs if n.name.startswith(FLOAT_MODULES)]
    # disp0..6, c_conv1a/b: one Conv each; r_res0..2 convolve cat[features, disparity] as two per-part Convs
    assert {prefix for prefix in FLOAT_MODULES if any(n.name.startswith(prefix) for n in heads)} == set(
        FLOAT_MODULES
    )
    assert len(heads) == 9 + 3 * 2
    initializers = {t.name for t in model.graph.initializer}
    for node in heads:  # float weights and bias, float arithmetic, and the output (px) is never quantized
        assert set(node.input[1:]) <= initializers, node.name
        assert node.output[0] not in quantize_inputs, node.name
    for node in nodes:
        if node.op_type == "ConvTranspose":  # no int8 kernel on the CPU EP: float weights
            assert set(node.input[1:]) <= initializers, node.name
        elif node.op_type not in ("QuantizeLinear", "DequantizeLinear"):
            outside_network = not node.name.startswith("/network/")
            # resize-in, flip blend, resize-back, rescale: float all the way
            assert not (outside_network and set(node.input) & dequantized), node.name
    assert model.graph.output[0].name == "disparity"
    meta = {p.key: p.value for p in model.metadata_props}
    assert (
        meta["mrm.trained"] == "true"
        and meta["mrm.net_width"] == "128"
        and "int8" in meta["mrm.quantization"]
    )
    assert "mean rel error" in printed and "speed CPU" in printed and "speed-up" in printed


def test_int8_disparity_stays_close_to_fp32_pytorch_on_held_out_images(quantized) -> None:
    output, checkpoint, _ = quantized
    graph = DisparityGraph(load_checkpoint(checkpoint), NET_SIZE, True).eval()
    session = ort.InferenceSession(str(output), providers=["CPUExecutionProvider"])
    errors = []
    for image in [
        read_rgb(OBJECT_FRAMES / "000000.png"),
        cv2.resize(read_rgb(OBJECT_FRAMES / "000001.png"), (640, 480)),
    ]:
        batch = image[None]
        (int8_px,) = session.run(["disparity"], {"image": batch})
        with torch.no_grad():
            fp32_px = graph(torch.from_numpy(batch)).numpy()
        assert int8_px.shape == fp32_px.shape
        assert np.abs(fp32_px).mean() > 1.0  # He-init weights: disparities of several px
        errors.append(relative_errors(fp32_px, int8_px))
    rel = np.concatenate(errors)
    # measured ~1e-3 mean / ~4e-3 p99 (He-init weights, 128x256); trained weights have other statistics
    assert rel.mean() < 1e-2 and np.percentile(rel, 99) < 5e-2
    assert rel.max() > 0  # it is a different graph, not the fp32 one


def test_relative_errors_floor_at_one_percent_of_the_maximum() -> None:
    fp32 = np.array([[100.0, 10.0, 0.0]], dtype=np.float32)
    int8 = np.array([[101.0, 10.5, 0.5]], dtype=np.float32)
    np.testing.assert_allclose(relative_errors(fp32, int8), [0.01, 0.05, 0.5])


def test_empty_calibration_dir_fails_in_one_line(tmp_path: Path, capsys) -> None:
    (tmp_path / "empty").mkdir()
    empty = str(tmp_path / "empty")
    argv = ["--random-init", "--output", str(tmp_path / "m.onnx"), "--net-size", "64x128"]
    code = main([*argv, "--quantize", "int8", "--calibration-dir", empty])
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("mrm-export: error: no images") and not (tmp_path / "m.onnx").exists()
