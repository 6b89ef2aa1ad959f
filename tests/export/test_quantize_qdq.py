"""`mrm-export --quantize int8 --int8-backend onnxruntime` (export/quantize_qdq.py): one QDQ file that the
service serves on the CPU EP, within the 1 % bar on held-out frames; where `auto` picks it; its 7- or 8-bit
weights; what it refuses."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from export.cli import main
from export.onnx_export import read_rgb
from export.quantize import ExportError, relative_errors, resolve_backend
from export.quantize_qdq import QDQ_PRESET, qdq_tag, resolve_qdq_overflow_fix
from export.wrapper import DisparityGraph
from model.checkpoint import load_checkpoint
from service.contract import CPU_EP
from service.engine.cpu import cpu_class, cpu_flags
from service.engine.session import SessionConfig, load_session
from tests.export.test_onnx_export import write_he_checkpoint
from tests.export.test_quantize import ARGS, HELD_OUT, _export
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
def qdq(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, str]:
    folder = tmp_path_factory.mktemp("qdq")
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
    assert "int8: onnxruntime QDQ" in printed and f"mean rel error {mean:.3e}" in printed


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
