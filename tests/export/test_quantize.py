"""`mrm-export --quantize int8` at a small network size: the files it writes (an EPContext wrapper and its
OpenVINO IR), their metadata, that the service serves them on OpenVINO and refuses them on the CPU EP, the
accuracy on held-out real images against the fp32 PyTorch module, and the refusals that write nothing.
tests/export/test_reduced_precision.py measures int8 at the served network size."""

from __future__ import annotations

import contextlib
import io
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import onnx
import openvino as ov
import pytest
import torch

from export.cli import main
from export.onnx_export import ExportError, read_rgb
from export.quantize import (
    DEFAULT_OVERFLOW_FIX,
    QUANTIZATION_TAG,
    ir_paths,
    packaged_calibration_images,
    quantize_model,
    relative_errors,
    resolve_overflow_fix,
)
from export.wrapper import DisparityGraph
from model.checkpoint import load_checkpoint
from service.contract import (
    CPU_EP,
    META_INT8_CPU_CLASS,
    META_INT8_MEAN_REL_ERROR,
    META_INT8_OVERFLOW_FIX,
    META_INT8_PRESET,
    META_INT8_WORST_FRAME_REL_ERROR,
    OPENVINO_EP,
)
from service.engine.cpu import cpu_class, cpu_flags
from service.engine.session import SessionConfig, load_session, resolve_precision
from service.errors import ModelLoadError
from tests.conftest import DATA, ModuleDir
from tests.export.test_onnx_export import write_he_checkpoint
from tests.openvino_ep import requires_openvino

NET_SIZE = (64, 128)
#: Held out: none of these is a calibration frame (the packaged KITTI object frames).
HELD_OUT = (
    DATA / "middlebury2003_cones_Q" / "left.png",
    DATA / "sceneflow_flyingthings3d_sample" / "RGB_cleanpass" / "left" / "A-0032-0006.png",
)
KITTI_2015_LEFT = DATA / "kitti2015_stereo_sample" / "training" / "image_2" / "000046_10.png"
ARGS = ["--net-size", "64x128"]


def _export(argv: list[str]) -> tuple[int, str]:
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = main(argv)
    return code, stdout.getvalue()


@pytest.fixture(scope="module")
def quantized(module_dir: ModuleDir) -> tuple[Path, Path, str]:
    folder = module_dir("quantize")
    held_out = folder / "held_out"
    held_out.mkdir()
    for index, source in enumerate(HELD_OUT):
        shutil.copy(source, held_out / f"{index}.png")
    checkpoint = write_he_checkpoint(folder / "he.pt", trained=True)
    output = folder / "int8.onnx"
    argv = ["--checkpoint", str(checkpoint), "--output", str(output), *ARGS]
    code, printed = _export([*argv, "--verify-images", str(held_out), "--quantize", "int8"])
    assert code == 0
    return output, checkpoint, printed


def test_packaged_calibration_frames_are_the_kitti_object_frames() -> None:
    frames = packaged_calibration_images()
    assert [p.name for p in frames] == [f"kitti_object_00000{i}.png" for i in range(3)]
    source = DATA / "kitti_object_lidar_sample" / "training" / "image_2"
    for index, frame in enumerate(frames):
        assert frame.read_bytes() == (source / f"00000{index}.png").read_bytes()


@requires_openvino
def test_int8_export_is_an_epcontext_wrapper_of_an_nncf_ir(quantized) -> None:
    output, _, printed = quantized
    xml, binary = ir_paths(output)
    assert sorted(p.name for p in output.parent.iterdir() if p.name.startswith("int8")) == [
        "int8.bin",
        "int8.onnx",
        "int8.xml",
    ]
    wrapper = onnx.load(str(output))
    (node,) = wrapper.graph.node
    attributes = {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}
    assert (node.op_type, node.domain) == ("EPContext", "com.microsoft")
    assert attributes["ep_cache_context"] == b"int8.xml" and attributes["embed_mode"] == 0
    assert [i.name for i in wrapper.graph.input] == ["image"]
    assert [o.name for o in wrapper.graph.output] == ["disparity", "uncertainty"]
    meta = {p.key: p.value for p in wrapper.metadata_props}
    assert (meta["mrm.trained"], meta["mrm.net_width"]) == ("true", "128")
    assert meta["mrm.quantization"] == QUANTIZATION_TAG
    ir = ov.Core().read_model(str(xml))
    fake_quantize = [op for op in ir.get_ops() if op.get_type_name() == "FakeQuantize"]
    assert len(fake_quantize) >= 20
    assert binary.stat().st_size < 60e6  # int8 weights: ~1 byte per parameter (42.6 M), not 4
    assert "mean rel error" in printed and f"{len(fake_quantize)} FakeQuantize" in printed


def printed_errors(printed: str) -> tuple[float, float]:
    """(mean, worst image) relative error as `mrm-export` printed them (4 digits; the metadata holds 5, so the
    two agree to rounding, not digit for digit)."""
    found = re.search(r"mean rel error (\S+) \(worst image (\S+)\)", printed)
    assert found is not None, printed
    return float(found.group(1)), float(found.group(2))


@requires_openvino
def test_int8_metadata_records_the_cpu_class_the_errors_and_the_quantization(quantized) -> None:
    output, _, printed = quantized
    meta = {p.key: p.value for p in onnx.load(str(output)).metadata_props}
    assert meta[META_INT8_CPU_CLASS] == cpu_class(cpu_flags())
    resolved = resolve_overflow_fix(DEFAULT_OVERFLOW_FIX, cpu_class(cpu_flags()))
    assert (meta[META_INT8_OVERFLOW_FIX], meta[META_INT8_PRESET]) == (resolved, "performance")
    mean, worst = float(meta[META_INT8_MEAN_REL_ERROR]), float(meta[META_INT8_WORST_FRAME_REL_ERROR])
    assert 0 < mean <= worst <= 1, (
        mean,
        worst,
    )  # the worst image's mean is at least the mean over all images
    assert printed_errors(printed) == pytest.approx((mean, worst), rel=1e-3)


def test_auto_overflow_fix_is_first_layer_only_with_exact_int8_dot_products() -> None:
    assert [resolve_overflow_fix("auto", cpu) for cpu in ("amx", "avx512_vnni", "avx_vnni")] == [
        "first_layer"
    ] * 3
    assert [resolve_overflow_fix("auto", cpu) for cpu in ("avx512", "avx2", "other")] == ["enable"] * 3
    assert resolve_overflow_fix("disable", "avx512") == "disable"


def test_an_unknown_overflow_fix_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ExportError, match="overflow_fix must be one of enable, first_layer, disable, auto"):
        quantize_model(tmp_path / "fp32.onnx", tmp_path / "int8.onnx", overflow_fix="always")


@requires_openvino
def test_service_runs_int8_on_openvino_close_to_fp32_pytorch_on_held_out_images(quantized) -> None:
    output, checkpoint, _ = quantized
    graph = DisparityGraph(load_checkpoint(checkpoint), NET_SIZE, True).eval()
    session = load_session(output, SessionConfig())
    assert session.provider == OPENVINO_EP and session.info.metadata["mrm.quantization"] == QUANTIZATION_TAG
    assert session.precision == f"int8+{resolve_precision('auto')}"
    errors = []
    for image in [read_rgb(HELD_OUT[0]), cv2.resize(read_rgb(KITTI_2015_LEFT), (640, 480))]:
        int8_px, uncertainty_px = session.predict_with_uncertainty(image)
        with torch.no_grad():
            fp32_px = graph(torch.from_numpy(image[None])).numpy()[0]
        assert int8_px.shape == fp32_px.shape == uncertainty_px.shape
        assert np.abs(fp32_px).mean() > 1.0  # He-init weights: disparities of several px
        errors.append(relative_errors(fp32_px, int8_px))
    rel = np.concatenate(errors)
    assert rel.mean() < 1e-2 and np.percentile(rel, 99) < 5e-2
    assert rel.max() > 1e-4  # a different computation, not the fp32 graph


@requires_openvino
def test_the_cpu_provider_refuses_an_int8_model_in_one_line(quantized) -> None:
    output, _, _ = quantized
    with pytest.raises(
        ModelLoadError, match="EPContext node generated by 'OpenVINOExecutionProvider'"
    ) as exc:
        load_session(output, SessionConfig(provider="cpu"))
    assert "\n" not in str(exc.value) and CPU_EP in str(exc.value)


@requires_openvino
def test_an_error_over_the_limit_writes_nothing(tmp_path: Path, capsys) -> None:
    (tmp_path / "verify").mkdir()
    shutil.copy(HELD_OUT[0], tmp_path / "verify" / "left.png")
    output = tmp_path / "out" / "m.onnx"
    argv = ["--random-init", "--output", str(output), *ARGS, "--verify-images", str(tmp_path / "verify")]
    code = main([*argv, "--quantize", "int8", "--max-int8-error", "0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert err[-1].startswith("mrm-export: error: int8 mean relative error") and "exceeds 0.000%" in err[-1]
    assert list(output.parent.iterdir()) == []  # no model, no IR, no temporary folder


def test_empty_calibration_dir_fails_in_one_line(tmp_path: Path, capsys) -> None:
    (tmp_path / "empty").mkdir()
    argv = ["--random-init", "--output", str(tmp_path / "m.onnx"), *ARGS]
    code = main([*argv, "--quantize", "int8", "--calibration-dir", str(tmp_path / "empty")])
    assert code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("mrm-export: error: no images") and not (tmp_path / "m.onnx").exists()


@pytest.mark.parametrize(
    "flag", [["--calibration-dir", "."], ["--max-int8-error", "0.01"], ["--int8-overflow-fix", "enable"]]
)
def test_int8_options_need_quantize(flag: list[str], tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--random-init", "--output", str(tmp_path / "m.onnx"), *flag])
    assert exc.value.code == 2 and "only apply to --quantize int8" in capsys.readouterr().err


def test_relative_errors_floor_at_one_percent_of_the_maximum() -> None:
    fp32 = np.array([[100.0, 10.0, 0.0]], dtype=np.float32)
    int8 = np.array([[101.0, 10.5, 0.5]], dtype=np.float32)
    np.testing.assert_allclose(relative_errors(fp32, int8), [0.01, 0.05, 0.5])


def test_nncf_where_openvino_cannot_run_is_refused_before_any_work(
    tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    import service.engine.openvino as openvino

    reason = "the OpenVINO EP plugin offers no device on this CPU (AMD EPYC, vendor AuthenticAMD)"
    monkeypatch.setattr(openvino, "unavailable_reason", lambda: reason)
    output = tmp_path / "out" / "m.onnx"
    argv = ["--random-init", "--output", str(output), *ARGS, "--quantize", "int8", "--int8-backend", "nncf"]
    code = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and err[-1] == (
        f"mrm-export: error: int8 with NNCF needs the OpenVINO EP to measure and serve the model, but {reason}: "
        "use --int8-backend onnxruntime (or auto)"
    )
    assert not any("[1/4]" in line for line in err)  # the fp32 export never started
    assert not output.parent.exists() or list(output.parent.iterdir()) == []
