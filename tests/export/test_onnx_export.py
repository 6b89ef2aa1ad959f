"""`export_model` / `mrm-export` on the real network at a small network size (64x128): contract, metadata,
symmetry, the W/net_w rescale, odd sizes and batches, bad checkpoints, and failing verification."""

from __future__ import annotations

import hashlib
import importlib.metadata
import importlib.resources
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch

import export.onnx_export as onnx_export
from export import frames
from export.cli import main
from export.onnx_export import KITTI_BASELINE_M, KITTI_FOCAL_RATIO, ExportReport, export_model, read_rgb
from model.checkpoint import load_checkpoint, save_checkpoint
from model.network import ModelConfig, build_model
from tests.conftest import KITTI_LEFT, ModuleDir
from tests.openvino_ep import requires_openvino

NET_SIZE = (64, 128)
HEADS = {f"disp{s}" for s in range(7)} | {"r_res0", "r_res1", "r_res2"}


def he_init_network(seed: int = 1000) -> torch.nn.Module:
    """The golden recipe's kind of random weights (He normal, small biases, head biases 4): unlike the reference
    initialisation, which gives disparities of ~0.05 px, these give several px everywhere."""
    net = build_model()
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, module in net.named_modules():
            if isinstance(module, torch.nn.Conv2d | torch.nn.ConvTranspose2d):
                weight = module.weight
                fan_in = (
                    weight[0].numel()
                    if isinstance(module, torch.nn.Conv2d)
                    else weight.shape[0] * weight[0, 0].numel()
                )
                weight.copy_(torch.randn(weight.shape, generator=generator) * math.sqrt(2.0 / fan_in))
                assert module.bias is not None
                module.bias.copy_(torch.randn(module.bias.shape, generator=generator) * 0.01)
                if name.rsplit(".", 1)[-1] in HEADS:
                    module.bias.fill_(4.0)
    return net


def write_he_checkpoint(path: Path, **extra: object) -> Path:
    save_checkpoint(path, he_init_network(), ModelConfig(), step=10, **extra)
    return path


def run(session: ort.InferenceSession, batch: np.ndarray) -> np.ndarray:
    (disp,) = session.run(["disparity"], {"image": np.ascontiguousarray(batch)})
    return disp


@pytest.fixture(scope="module")
def trained_export(module_dir: ModuleDir) -> tuple[ExportReport, Path]:
    """A checkpoint export (He-init weights marked trained, a train_config with its own camera), flip on."""
    folder = module_dir("export")
    checkpoint = write_he_checkpoint(
        folder / "he.pt", trained=True, train_config={"baseline_m": 0.3, "focal_ratio": 0.8, "steps": 5}
    )
    report = export_model(
        folder / "model.onnx", checkpoint=checkpoint, net_size=NET_SIZE, verify_images=[KITTI_LEFT]
    )
    return report, checkpoint


@pytest.fixture(scope="module")
def session(trained_export: tuple[ExportReport, Path]) -> ort.InferenceSession:
    return ort.InferenceSession(str(trained_export[0].output), providers=["CPUExecutionProvider"])


def test_export_writes_a_verified_model_with_dynamic_uint8_interface(trained_export) -> None:
    report, _ = trained_export
    assert report.output.is_file() and report.cases
    assert all(case.passed for case in report.cases)
    assert report.max_abs_diff_px <= onnx_export.ABS_TOL_PX and report.max_rel_diff <= onnx_export.REL_TOL
    assert min(case.max_abs_disp_px for case in report.cases) > 1.0  # a meaningful comparison, not of zeros
    model = onnx.load(str(report.output), load_external_data=False)
    assert [o.version for o in model.opset_import if o.domain in ("", "ai.onnx")] == [17]
    (image,) = model.graph.input
    disparity, uncertainty = model.graph.output  # flip on: the uncertainty output too
    assert (image.name, image.type.tensor_type.elem_type) == ("image", onnx.TensorProto.UINT8)
    assert (disparity.name, disparity.type.tensor_type.elem_type) == ("disparity", onnx.TensorProto.FLOAT)
    assert (uncertainty.name, uncertainty.type.tensor_type.elem_type) == (
        "uncertainty",
        onnx.TensorProto.FLOAT,
    )
    assert [d.dim_param or d.dim_value for d in image.type.tensor_type.shape.dim] == ["N", "H", "W", 3]
    assert [d.dim_param for d in disparity.type.tensor_type.shape.dim] == ["N", "H", "W"]
    assert [d.dim_param for d in uncertainty.type.tensor_type.shape.dim] == ["N", "H", "W"]
    assert not any(n.op_type == "Pad" and n.input[-1] == "" for n in model.graph.node)
    padded = {n.output[0] for n in model.graph.node if n.op_type == "Pad"}
    assert not any(n.op_type == "Conv" and n.input[0] in padded for n in model.graph.node)  # export.fold_pads
    assert sum(n.op_type == "Conv" and _pads(n)[0] != _pads(n)[2] for n in model.graph.node) >= 8  # stride 2
    assert not list(report.output.parent.glob(".*tmp*"))  # no temporary files left behind


def _pads(node: onnx.NodeProto) -> list[int]:
    return next((list(a.ints) for a in node.attribute if a.name == "pads"), [0, 0, 0, 0])


def test_metadata_of_a_checkpoint_export(trained_export) -> None:
    report, checkpoint = trained_export
    model = onnx.load(str(report.output), load_external_data=False)
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["mrm.version"] == importlib.metadata.version("monoresmatch")
    assert meta["mrm.trained"] == "true"
    assert meta["mrm.checkpoint_sha256"] == hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    assert (meta["mrm.net_height"], meta["mrm.net_width"]) == ("64", "128")
    assert meta["mrm.flip"] == "true"
    assert float(meta["mrm.train_baseline_m"]) == 0.3  # from the checkpoint's train_config
    assert float(meta["mrm.train_focal_ratio"]) == 0.8
    assert meta["mrm.opset"] == "17"
    assert (
        meta["mrm.deconv"] == "transposed"
    )  # export_model's default; the CLI's auto: tests/export/test_polyphase.py
    assert dict(report.metadata) == meta


def test_both_outputs_are_verified(trained_export) -> None:
    report, _ = trained_export
    by_output = {(c.name, c.provider, c.output) for c in report.cases}
    providers = {c.provider for c in report.cases}
    assert by_output == {(KITTI_LEFT.name, p, o) for p in providers for o in ("disparity", "uncertainty")}
    uncertainty_cases = [c for c in report.cases if c.output == "uncertainty"]
    assert all(c.passed for c in uncertainty_cases)
    assert "uncertainty" in onnx_export.format_cases(report.cases)


def test_uncertainty_is_the_disagreement_of_the_image_and_its_mirror(trained_export, session) -> None:
    """At the network size (no resize, x W/net_w = 1): |d - fliplr(d_flip)| of the raw network outputs, before
    the blend, computed here from the checkpoint's network alone; and where the two passes disagree, the
    blended disparity lies between them."""
    _, checkpoint = trained_export
    network = load_checkpoint(checkpoint).eval()
    image = cv2.resize(read_rgb(KITTI_LEFT), NET_SIZE[::-1], interpolation=cv2.INTER_AREA)
    disp, uncertainty = session.run(["disparity", "uncertainty"], {"image": image[None]})
    x = torch.from_numpy(image).permute(2, 0, 1)[None].float() / 255.0
    with torch.no_grad():
        direct = network(x).refined[0][0, 0].numpy().astype(np.float64)
        mirrored = network(torch.flip(x, dims=[3])).refined[0][0, 0].numpy()[:, ::-1].astype(np.float64)
    expected = np.abs(direct - mirrored)
    np.testing.assert_allclose(uncertainty[0], expected, rtol=0, atol=1e-4 * np.abs(direct).max())
    assert expected.mean() > 1e-3 and (uncertainty >= 0).all()  # the passes differ: not a map of zeros
    low, high = np.minimum(direct, mirrored), np.maximum(direct, mirrored)
    tolerance = 1e-4 * np.abs(direct).max()
    assert ((disp[0] >= low - tolerance) & (disp[0] <= high + tolerance)).all()


def test_mirror_symmetric_image_gives_mirror_symmetric_disparity(session) -> None:
    """Exact for any weights: the blend masks are mirror images. Shown where the input resize is itself
    symmetric: identity, exact 2x enlargement (nearest), antialiased shrinking (1920 and 333 wide)."""
    half = read_rgb(KITTI_LEFT)[:, 300:621]
    symmetric = np.concatenate([half, half[:, ::-1]], axis=1)  # (375, 642, 3)
    for height, width in [(64, 128), (32, 64), (1080, 1920), (97, 333)]:
        image = cv2.resize(symmetric, (width, height), interpolation=cv2.INTER_AREA)
        image = np.concatenate([image[:, : width // 2], image[:, : width - width // 2][:, ::-1]], axis=1)
        assert np.array_equal(image, image[:, ::-1])
        disp = run(session, image[None])[0]
        assert disp.shape == (height, width)
        np.testing.assert_allclose(disp, disp[:, ::-1], rtol=1e-5, atol=1e-5 * np.abs(disp).max())


def test_disparity_scales_with_the_input_width(session) -> None:
    """The same scene at two widths: a 64x64 frame (nearest-enlarged to the 128-wide network input, i.e. each
    column twice) and the same frame with every column duplicated (64x128, the network input itself). The
    network sees identical pixels, so the narrow answer must be the wide one bilinear-halved and x 64/128."""
    small = cv2.resize(read_rgb(KITTI_LEFT), (64, 64), interpolation=cv2.INTER_AREA)
    wide = np.repeat(small, 2, axis=1)
    narrow_disp = run(session, small[None])[0]
    wide_disp = run(session, wide[None])[0]
    halved = 0.5 * (wide_disp[:, 0::2] + wide_disp[:, 1::2])
    np.testing.assert_allclose(narrow_disp, halved * 64 / 128, rtol=1e-5, atol=1e-6 * np.abs(wide_disp).max())
    assert np.abs(wide_disp).mean() > 1.0  # several px: the comparison is not between zeros


def test_odd_sizes_and_batches_keep_their_shapes(session) -> None:
    kitti = read_rgb(KITTI_LEFT)
    frames = np.stack([cv2.resize(kitti[:, offset : offset + 900], (333, 97)) for offset in (0, 171, 342)])
    batch = run(session, frames)
    assert batch.shape == (3, 97, 333) and batch.dtype == np.float32
    for k in range(3):  # each image of a batch is answered as if it were alone
        np.testing.assert_allclose(batch[k], run(session, frames[k : k + 1])[0], rtol=1e-5, atol=1e-5)
    assert not np.allclose(batch[0], batch[1])
    single = run(session, kitti[None, :, :5])  # 375x5: a sliver still works
    assert single.shape == (1, 375, 5)


@requires_openvino
def test_openvino_agrees_with_the_cpu_provider(trained_export, session) -> None:
    # the export extra installs the OpenVINO plugin EP on linux x86_64: it must be there
    from service.engine.openvino import available_providers

    assert "OpenVINOExecutionProvider" in available_providers()
    openvino = onnx_export.make_session(trained_export[0].output, "OpenVINOExecutionProvider")
    image = cv2.resize(read_rgb(KITTI_LEFT), (333, 97))[None]
    reference = run(session, image)
    np.testing.assert_allclose(run(openvino, image), reference, rtol=0, atol=1e-4 * np.abs(reference).max())


def test_cli_random_init_exports_untrained_single_pass_model(tmp_path: Path, capsys) -> None:
    output = tmp_path / "nested" / "random.onnx"
    code = main(
        ["--random-init", "--seed", "3", "--net-size", "64x128", "--no-flip", "--output", str(output)]
    )
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "WARNING" in captured.err and "UNTRAINED" in captured.err
    for size in ("1242x375", "640x480", "1920x1080"):  # the default verification set, figures on stdout
        assert size in captured.out
    model = onnx.load(str(output), load_external_data=False)
    assert [o.name for o in model.graph.output] == ["disparity"]  # no flip pass: no uncertainty
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["mrm.trained"] == "false" and meta["mrm.checkpoint_sha256"] == ""
    assert meta["mrm.flip"] == "false" and meta["mrm.net_width"] == "128"
    assert float(meta["mrm.train_baseline_m"]) == KITTI_BASELINE_M
    assert float(meta["mrm.train_focal_ratio"]) == pytest.approx(721.5377 / 1242) == KITTI_FOCAL_RATIO
    assert "seed=3" in meta["mrm.source"]


def _last_error_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err
    return lines[-1]


def test_missing_checkpoint_fails_in_one_line(tmp_path: Path, capsys) -> None:
    output = tmp_path / "m.onnx"
    assert main(["--checkpoint", str(tmp_path / "nope.pt"), "--output", str(output)]) == 1
    line = _last_error_line(capsys.readouterr().err)
    assert line.startswith("mrm-export: error: checkpoint not found:")
    assert not output.exists()


def test_checkpoint_with_wrong_keys_fails_in_one_line(tmp_path: Path, capsys) -> None:
    payload = {
        "format": "monoresmatch-checkpoint",
        "format_version": 1,
        "model_config": {},
        "model": {"encoder.weight": torch.zeros(3)},
    }
    torch.save(payload, tmp_path / "keys.pt")
    output = tmp_path / "m.onnx"
    assert main(["--checkpoint", str(tmp_path / "keys.pt"), "--output", str(output)]) == 1
    line = _last_error_line(capsys.readouterr().err)
    assert (
        line.startswith("mrm-export: error:")
        and "missing" in line
        and "unexpected 1 (encoder.weight)" in line
    )
    assert not output.exists()


def test_checkpoint_with_wrong_shapes_fails_in_one_line(tmp_path: Path, capsys) -> None:
    net = build_model()
    net.refinement.r_res0 = torch.nn.Conv2d(34, 2, 3)  # 2 output channels instead of 1
    save_checkpoint(tmp_path / "shapes.pt", net, ModelConfig())
    output = tmp_path / "m.onnx"
    assert (
        main(["--checkpoint", str(tmp_path / "shapes.pt"), "--output", str(output), "--net-size", "64x128"])
        == 1
    )
    line = _last_error_line(capsys.readouterr().err)
    assert (
        line.startswith("mrm-export: error:") and "mis-shaped" in line and "refinement.r_res0.weight" in line
    )
    assert not output.exists()


def test_not_a_checkpoint_fails_in_one_line(tmp_path: Path, capsys) -> None:
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    assert main(["--checkpoint", str(tmp_path / "junk.pt"), "--output", str(tmp_path / "m.onnx")]) == 1
    assert _last_error_line(capsys.readouterr().err).startswith("mrm-export: error: cannot read checkpoint")


@pytest.mark.parametrize(
    "argv",
    [
        ["--random-init", "--checkpoint", "x.pt", "--output", "m.onnx"],
        ["--random-init", "--output", "m.onnx", "--net-size", "100x128"],
        ["--random-init", "--output", "m.onnx", "--opset", "16"],
        ["--checkpoint", "x.pt", "--seed", "1", "--output", "m.onnx"],
        ["--random-init", "--output", "m.onnx", "--calibration-dir", "."],
        ["--random-init", "--output", "m.onnx", "--quantize", "int8", "--max-int8-error", "-1"],
    ],
)
def test_bad_arguments_exit_2_in_one_line(argv: list[str], capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and err.startswith("mrm-export: error:")


def test_graph_that_disagrees_with_pytorch_fails_and_writes_nothing(
    tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Corrupt one weight of the exported graph after the export and before the verification (a real
    mismatch, run through onnxruntime): exit 1, the figures printed, no output file, no temporary file."""
    finalize = onnx_export.finalize_model

    def finalize_then_corrupt(path: Path, metadata) -> None:
        finalize(path, metadata)
        model = onnx.load(str(path))
        (weight,) = [t for t in model.graph.initializer if t.name == "network.refinement.r_conv2_1.weight"]
        weight.CopyFrom(onnx.numpy_helper.from_array(onnx.numpy_helper.to_array(weight) * 1.01, weight.name))
        onnx.save(model, str(path))

    monkeypatch.setattr(onnx_export, "finalize_model", finalize_then_corrupt)
    verify = tmp_path / "verify"
    verify.mkdir()
    shutil.copy(KITTI_LEFT, verify / "kitti.png")
    output = tmp_path / "out" / "model.onnx"
    checkpoint = write_he_checkpoint(tmp_path / "he.pt")
    argv = ["--checkpoint", str(checkpoint), "--output", str(output), "--net-size", "64x128"]
    assert main([*argv, "--verify-images", str(verify)]) == 1
    captured = capsys.readouterr()
    assert "NO" in captured.out and "kitti.png" in captured.out
    assert _last_error_line(captured.err).startswith("mrm-export: error: ONNX output differs from PyTorch")
    assert not output.exists()
    assert list(output.parent.iterdir()) == []


def test_export_whose_metadata_the_service_refuses_is_not_written(
    tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A producer bug (a negative baseline in the metadata) is caught by the service's own parser before the
    file is written: exit 1 with the parser's reason in one line, no output file, no temporary file."""
    monkeypatch.setattr(onnx_export, "KITTI_BASELINE_M", -0.54)
    output = tmp_path / "out" / "model.onnx"
    argv = ["--random-init", "--net-size", "64x128", "--no-flip", "--output", str(output)]
    assert main(argv) == 1
    line = _last_error_line(capsys.readouterr().err)
    assert line.startswith("mrm-export: error: the model breaks the service's contract:")
    assert "mrm.train_baseline_m='-0.54' must be positive" in line
    assert not output.exists()
    assert list(output.parent.iterdir()) == []


def test_default_verification_images_come_from_the_package() -> None:
    """The shipped frame is the tests' KITTI frame, byte for byte, and the set has the three sizes."""
    shipped = importlib.resources.files("export").joinpath("verify_data").joinpath(frames.VERIFY_FRAME)
    assert shipped.read_bytes() == KITTI_LEFT.read_bytes()
    images = onnx_export.default_verification_images()
    assert [image.shape for _, image in images] == [(375, 1242, 3), (480, 640, 3), (1080, 1920, 3)]
    assert all(image.dtype == np.uint8 and image.std() > 10 for _, image in images)


@pytest.mark.slow
def test_default_network_size_exports_and_verifies(tmp_path: Path) -> None:
    """The default 384x1280 graph on the default verification set (three real sizes)."""
    report = export_model(tmp_path / "default.onnx", checkpoint=write_he_checkpoint(tmp_path / "he.pt"))
    assert report.net_size == (384, 1280) and len({(c.height, c.width) for c in report.cases}) == 3
    assert all(case.passed for case in report.cases)
    assert min(case.max_abs_disp_px for case in report.cases) > 1.0


@pytest.mark.parametrize("key", ["mrm.trained", "mrm.source", "source_sha256"])
def test_extra_metadata_may_only_add_mrm_keys(key: str, tmp_path: Path) -> None:
    with pytest.raises(onnx_export.ExportError, match="must be a new mrm"):
        export_model(
            tmp_path / "model.onnx",
            checkpoint=None,
            net_size=NET_SIZE,
            verify_images=[KITTI_LEFT],
            extra_metadata={key: "x"},
        )
    assert list(tmp_path.iterdir()) == []
