"""The session module on a model with the export's contract (tests/tiny_onnx.py): contract checks, metadata,
providers, threads, predictions. tests/export/test_served_export.py runs it on a real export."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest

from service.contract import CPU_EP, OPENVINO_EP
from service.engine.openvino import available_providers, provider_options, unavailable_reason
from service.engine.session import (
    DepthSession,
    SessionConfig,
    available_cores,
    cpu_flags,
    load_session,
    resolve_precision,
    session_options,
)
from service.errors import ModelLoadError
from tests.openvino_ep import OPENVINO_EXPECTED
from tests.service.conftest import NET_SIZE, ReferenceDisparities, Variant
from tests.tiny_onnx import tiny_disparity

HAS_OPENVINO = OPENVINO_EP in available_providers()


def _has_openvino_else_check_its_absence(model_path: Path) -> bool:
    """True where onnxruntime has the OpenVINO EP, which it must where `OPENVINO_EXPECTED`. Elsewhere checks
    what the service does without it (`auto` on the CPU provider, `openvino` a ModelLoadError naming why) and
    returns False: the OpenVINO tests then have nothing more to check there, and none is skipped."""
    assert HAS_OPENVINO or not OPENVINO_EXPECTED, (
        "no OpenVINO EP: install the serve extra (onnxruntime-ep-openvino)"
    )
    if HAS_OPENVINO:
        return True
    assert load_session(model_path, SessionConfig(provider="auto")).providers == (CPU_EP,)
    with pytest.raises(ModelLoadError, match="requested but onnxruntime offers only") as raised:
        load_session(model_path, SessionConfig(provider="openvino"))
    assert str(unavailable_reason()) in str(raised.value)
    return False


def _rewrite(model_path: Path, out: Path, edit: object) -> Path:
    model = onnx.load(str(model_path))
    edit(model)  # type: ignore[operator]
    onnx.save(model, str(out))
    return out


@pytest.fixture(scope="module")
def cpu_session(model_path: Path) -> DepthSession:
    return load_session(model_path, SessionConfig(provider="cpu"))


def test_metadata_of_the_export(cpu_session: DepthSession) -> None:
    info = cpu_session.info
    assert (info.net_height, info.net_width) == NET_SIZE
    assert info.flip is True and info.trained is False
    assert info.train_baseline_m > 0 and 0 < info.train_focal_ratio < 5
    assert info.opset >= 17
    assert info.model_id.startswith(f"monoresmatch-{info.version}-")
    assert set(info.metadata) >= {"mrm.version", "mrm.trained", "mrm.net_height"}


def test_predict_matches_plain_onnxruntime(
    cpu_session: DepthSession, reference: ReferenceDisparities, variants: dict[str, Variant]
) -> None:
    for name in ("kitti.png", "small_64x20.png", "kitti_exif6.png"):
        rgb = variants[name].expected_rgb
        disp_px = cpu_session.predict(np.ascontiguousarray(rgb))
        assert disp_px.shape == rgb.shape[:2] and disp_px.dtype == np.float32
        np.testing.assert_allclose(disp_px, reference[name])


def test_the_model_computes_its_known_answer(cpu_session: DepthSession, variants: dict[str, Variant]) -> None:
    """The fixture's arithmetic (tests/tiny_onnx.py) as numpy computes it: the numbers the other tests compare
    are those of a known function of the pixels, row ramp included."""
    for name in ("kitti.png", "small_64x20.png", "kitti_exif6.png"):
        rgb = np.ascontiguousarray(variants[name].expected_rgb)
        expected = tiny_disparity(rgb[None], flip=True)[0]
        np.testing.assert_allclose(cpu_session.predict(rgb), expected, rtol=1e-6)
    grey = np.full((4, 6, 3), 100, np.uint8)  # 0.1 * 100 + 1.5 (flip) + 0.01 per row
    ramp = np.float32([11.5, 11.51, 11.52, 11.53])[:, None].repeat(6, axis=1)
    np.testing.assert_allclose(cpu_session.predict(grey), ramp, rtol=1e-6)


def test_predict_rejects_wrong_arrays(cpu_session: DepthSession) -> None:
    with pytest.raises(ValueError, match="uint8"):
        cpu_session.predict(np.zeros((32, 32, 3), np.float32))
    with pytest.raises(ValueError, match=r"\(N, H, W, 3\)"):
        cpu_session.predict(np.zeros((32, 32, 4), np.uint8))


def test_session_config_entries_reach_onnxruntime(model_path: Path) -> None:
    config = SessionConfig(provider="cpu", session_config={"session.intra_op.allow_spinning": "0"})
    options = load_session(model_path, config).ort_session.get_session_options()
    assert options.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    assert options.intra_op_num_threads == available_cores()


def test_concurrent_streams_share_out_the_intra_op_threads(model_path: Path) -> None:
    shared = [session_options(4, SessionConfig(streams=n)).intra_op_num_threads for n in (1, 2, 3, 8)]
    assert shared == [4, 2, 1, 1]
    session = load_session(model_path, SessionConfig(provider="cpu", threads=2, streams=2))
    assert session.threads == 2 and session.ort_session.get_session_options().intra_op_num_threads == 1


def test_cpu_provider_with_threads_defaulting_to_the_cores(
    model_path: Path, cpu_session: DepthSession
) -> None:
    assert cpu_session.providers == (CPU_EP,)
    assert cpu_session.threads == available_cores()
    assert load_session(model_path, SessionConfig(provider="cpu", threads=1)).threads == 1


def test_auto_prefers_openvino_and_agrees_with_cpu(
    model_path: Path, variants: dict[str, Variant], reference: ReferenceDisparities
) -> None:
    """Provider choice and the numbers of the OpenVINO path in f32. (bf16 accuracy means something only on the
    real network: it is tested on the golden-recipe network at 384x1280 in
    tests/export/test_reduced_precision.py.)"""
    if not _has_openvino_else_check_its_absence(model_path):
        return
    auto = load_session(model_path, SessionConfig(provider="auto"), warmup_runs=1)
    assert auto.provider == OPENVINO_EP and auto.precision == resolve_precision("auto")
    exact = load_session(model_path, SessionConfig(provider="auto", precision="f32"))
    cpu = reference["kitti.png"]
    ov = exact.predict(variants["kitti.png"].expected_rgb)
    np.testing.assert_allclose(ov, cpu, rtol=0, atol=1e-4 * float(np.abs(cpu).max()))


def test_precision_auto_is_bf16_only_where_the_cpu_runs_it(tmp_path: Path) -> None:
    assert resolve_precision("auto", frozenset({"avx512f", "amx_bf16"})) == "bf16"
    assert resolve_precision("auto", frozenset({"avx512f", "avx512_bf16"})) == "bf16"
    assert resolve_precision("auto", frozenset({"avx2", "avx512f"})) == "f32"
    assert resolve_precision("f32", frozenset({"amx_bf16"})) == "f32"
    assert resolve_precision("bf16", frozenset()) == "bf16"
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx512f amx_bf16\nbugs\t\t: spectre\n")
    assert cpu_flags(cpuinfo) == frozenset({"fpu", "sse2", "avx512f", "amx_bf16"})
    assert cpu_flags(tmp_path / "absent") == frozenset()


def test_openvino_options_fix_the_batch_and_carry_threads_streams_precision_cache(tmp_path: Path) -> None:
    """The plugin reads the CPU settings only from load_config (service.engine.openvino)."""
    options = provider_options(3, "bf16")
    assert json.loads(options["load_config"]) == {
        "CPU": {"INFERENCE_PRECISION_HINT": "bf16", "INFERENCE_NUM_THREADS": "3", "NUM_STREAMS": "1"}
    }
    assert options["reshape_input"].startswith("image[1,1..")
    cached = json.loads(provider_options(2, "f32", streams=2, cache_dir=tmp_path)["load_config"])["CPU"]
    assert (cached["NUM_STREAMS"], cached["CACHE_DIR"]) == ("2", str(tmp_path))
    assert (
        provider_options(2, "f32", {"reshape_input": "image[1,64,64,3]"})["reshape_input"]
        == "image[1,64,64,3]"
    )


def test_cpu_provider_reports_f32(cpu_session: DepthSession) -> None:
    assert cpu_session.precision == "f32"


def test_openvino_session_serves_any_size_and_batches(
    model_path: Path, reference: ReferenceDisparities, variants: dict[str, Variant]
) -> None:
    """Compiled for N = 1 with dynamic H, W: every size gives the CPU answer, a batch runs image by image."""
    if not _has_openvino_else_check_its_absence(model_path):
        return
    session = load_session(model_path, SessionConfig(provider="openvino", precision="f32"))
    assert (session.provider, session.precision) == (OPENVINO_EP, "f32")
    names = ("kitti.png", "small_64x20.png")
    images = [np.ascontiguousarray(variants[name].expected_rgb) for name in names]
    for name, rgb in zip(names, images, strict=True):
        disp_px = session.predict(rgb)
        assert disp_px.shape == rgb.shape[:2]
        np.testing.assert_allclose(
            disp_px, reference[name], rtol=0, atol=1e-4 * float(np.abs(reference[name]).max())
        )
    batch = np.stack([images[0], images[0][::-1].copy()])
    out = session.predict_batch(batch)
    assert out.shape == batch.shape[:3]
    np.testing.assert_array_equal(out[0], session.predict(images[0]))
    assert load_session(model_path, SessionConfig(provider="openvino", precision="bf16")).precision == "bf16"


def test_auto_falls_back_to_cpu_when_openvino_fails(model_path: Path) -> None:
    if not _has_openvino_else_check_its_absence(model_path):
        return
    bad = {"load_config": json.dumps({"CPU": {"INFERENCE_PRECISION_HINT": "NOT-A-PRECISION"}})}
    broken = SessionConfig(provider="auto", openvino_options=bad)
    assert load_session(model_path, broken).providers == (CPU_EP,)
    strict = SessionConfig(provider="openvino", openvino_options=bad)
    with pytest.raises(
        ModelLoadError, match=r"could not load .*OpenVINOExecutionProvider: .*NOT-A-PRECISION"
    ):
        load_session(model_path, strict)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ModelLoadError, match="model file not found"):
        load_session(tmp_path / "absent.onnx", SessionConfig())


def test_not_an_onnx_file(tmp_path: Path) -> None:
    path = tmp_path / "garbage.onnx"
    path.write_bytes(b"this is not a protobuf" * 10)
    with pytest.raises(ModelLoadError, match="onnxruntime could not load"):
        load_session(path, SessionConfig(provider="cpu"))


def test_missing_metadata_is_named(model_path: Path, tmp_path: Path) -> None:
    def drop(model: onnx.ModelProto) -> None:
        kept = [p for p in model.metadata_props if p.key not in ("mrm.trained", "mrm.flip")]
        del model.metadata_props[:]
        model.metadata_props.extend(kept)

    path = _rewrite(model_path, tmp_path / "no_meta.onnx", drop)
    with pytest.raises(ModelLoadError, match=r"lacks mrm\.trained, mrm\.flip"):
        load_session(path, SessionConfig(provider="cpu"))


def test_wrong_input_name_is_rejected(model_path: Path, tmp_path: Path) -> None:
    def rename(model: onnx.ModelProto) -> None:
        model.graph.input[0].name = "pixels"
        for node in model.graph.node:
            node.input[:] = ["pixels" if name == "image" else name for name in node.input]

    path = _rewrite(model_path, tmp_path / "renamed.onnx", rename)
    with pytest.raises(ModelLoadError, match=r"inputs are \['pixels'\]"):
        load_session(path, SessionConfig(provider="cpu"))
