"""int8 with NNCF: the verified fp32 graph as an OpenVINO model, quantized post-training, run by onnxruntime.

Route: `openvino.Core().read_model` reads the fp32 ONNX (batch fixed to 1, H and W dynamic, as the service runs
it), `nncf.quantize` (PERFORMANCE preset: symmetric int8 activations and per-channel int8 weights, fast bias
correction) calibrates it on real frames, `openvino.save_model` writes the IR, and a one-node ONNX graph (an
`EPContext` node of `com.microsoft`, `source=OpenVINOExecutionProvider`, `embed_mode=0`) wraps it with the
contract's inputs, outputs and `mrm.*` metadata plus `mrm.quantization`. onnxruntime runs that wrapper on the
OpenVINO plugin EP (`service.engine.openvino`) and on nothing else: the CPU EP refuses it at load time.

Files: OUTPUT (the wrapper) and, beside it, OUTPUT with the suffixes `.xml` and `.bin` (the IR it names); keep
the three together. They are written in a temporary folder next to OUTPUT and renamed into place only after the
checks pass, the wrapper last, so an OUTPUT that exists is complete.

Why this route: NNCF on the OpenVINO model places the FakeQuantize nodes where OpenVINO's CPU plugin fuses them
(the alternatives tried are in docs/benchmarks.md). Whatever NNCF leaves float runs in the service's precision
hint (bf16 on AMX).

Checks: the wrapper passes the service's contract (`check_contract`); the int8 disparity on the evaluation
images (held out: the packaged verification frame by default, not a calibration frame) against the fp32 graph
on the CPU EP, per pixel |d_int8 - d_fp32| / max(|d_fp32|, 1 % of the image's max |d_fp32|), must have a mean of
at most `max_rel_error`, else `ExportError` and nothing is written. Speed is measured by `mrm-bench`
(`openvino-int8`), not here (a process that just ran PyTorch and NNCF is no place to time).
"""

from __future__ import annotations

import logging
import os
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from export.frames import packaged_calibration_images
from export.onnx_export import ExportError, check_contract, make_session, packaged_verify_frame, read_rgb
from service.contract import (
    CPU_EP,
    INPUT_NAME,
    META_INT8_CPU_CLASS,
    META_INT8_MEAN_REL_ERROR,
    META_INT8_OVERFLOW_FIX,
    META_INT8_PRESET,
    META_INT8_WORST_FRAME_REL_ERROR,
    META_QUANTIZATION,
    OPENVINO_EP,
    OUTPUT_NAME,
)
from service.engine.cpu import EXACT_INT8_CLASSES, cpu_class, cpu_flags

log = logging.getLogger(__name__)

#: Relative errors are floored at this fraction of the image's max |disparity|.
REL_ERROR_FLOOR = 0.01
#: Largest mean relative error (fraction) of an int8 model against fp32 that `quantize_model` writes by default.
MAX_REL_ERROR = 0.01
QUANTIZATION_TAG = "int8 NNCF 3.4 (PERFORMANCE preset, fast bias correction) OpenVINO IR in an EPContext node"
#: The packaged calibration frames (`export/calibration_data`, KITTI object frames; see their README).
#: The IR files' suffixes beside the wrapper.
IR_SUFFIXES = (".xml", ".bin")
#: NNCF's `overflow_fix` by its name here (`mrm.int8_overflow_fix`): 7-bit weights on every layer, on the
#: first layer only (NNCF's default), or nowhere. Why: without VNNI, oneDNN sums u8 x s8 pairs in a saturating
#: 16-bit intermediate; 7-bit weights keep every pair in range (`service.engine.cpu`).
OVERFLOW_FIXES = ("enable", "first_layer", "disable")
#: `auto` (`resolve_overflow_fix`): first_layer where this CPU has exact int8 dot products (VNNI, AMX: there 7-bit
#: weights on every layer only cost accuracy, docs/export.md), enable elsewhere (the 16-bit sums saturate).
AUTO_OVERFLOW_FIX = "auto"
DEFAULT_OVERFLOW_FIX = AUTO_OVERFLOW_FIX
PRESET = "performance"


@dataclass(frozen=True)
class QuantizationReport:
    """What `quantize_model` wrote and measured (errors relative to the fp32 graph, see the module docstring)."""

    output: Path
    calibration_images: int
    evaluation_images: int
    fake_quantize_nodes: int
    mean_rel_error: float
    #: the largest of the images' own mean relative errors
    worst_image_rel_error: float
    #: `service.engine.cpu.cpu_class` of the machine that measured the errors
    cpu_class: str
    overflow_fix: str
    p99_rel_error: float
    max_abs_error_px: float
    #: who quantized: `nncf` (this module) or `onnxruntime` (`export.quantize_qdq`)
    backend: str = "nncf"


def ir_paths(output: Path) -> tuple[Path, Path]:
    """The IR (xml, bin) that the wrapper at `output` names."""
    xml, binary = (output.with_suffix(suffix) for suffix in IR_SUFFIXES)
    return xml, binary


def relative_errors(fp32_px: np.ndarray, int8_px: np.ndarray) -> np.ndarray:
    """Per-pixel |int8 - fp32| / max(|fp32|, REL_ERROR_FLOOR * max |fp32|), flattened (float64)."""
    reference = np.abs(fp32_px.astype(np.float64))
    floor = max(REL_ERROR_FLOOR * float(reference.max()), float(np.finfo(np.float32).tiny))
    return (np.abs(int8_px.astype(np.float64) - fp32_px) / np.maximum(reference, floor)).ravel()


def resolve_overflow_fix(overflow_fix: str, cpu: str) -> str:
    """`overflow_fix` with `auto` resolved for the CPU class `cpu` (`service.engine.cpu.cpu_class`)."""
    if overflow_fix != AUTO_OVERFLOW_FIX:
        return overflow_fix
    return "first_layer" if cpu in EXACT_INT8_CLASSES else "enable"


def quantize_ir(
    fp32_model: Path, calibration_images: Sequence[Path], overflow_fix: str = "first_layer"
) -> Any:
    """The NNCF int8 `openvino.Model` of the fp32 ONNX at `fp32_model`, calibrated on `calibration_images`
    (each at its own size, one (1, H, W, 3) uint8 batch each), with `overflow_fix` (one of OVERFLOW_FIXES)."""
    import nncf
    import openvino as ov

    fixes = {"enable": nncf.OverflowFix.ENABLE, "first_layer": nncf.OverflowFix.FIRST_LAYER}
    fix = fixes.get(overflow_fix, nncf.OverflowFix.DISABLE)

    model = ov.Core().read_model(str(fp32_model))
    model.reshape({INPUT_NAME: ov.PartialShape([1, -1, -1, 3])})
    frames = [np.ascontiguousarray(read_rgb(path)[None]) for path in calibration_images]
    return nncf.quantize(
        model,
        nncf.Dataset(frames),
        preset=nncf.QuantizationPreset.PERFORMANCE,
        fast_bias_correction=True,
        subset_size=len(frames),
        advanced_parameters=nncf.AdvancedQuantizationParameters(overflow_fix=fix),
    )


def wrapper_model(fp32_model: Path, xml_name: str, int8_metadata: dict[str, str] | None = None) -> Any:
    """The one-node EPContext ONNX naming the IR `xml_name` (relative to the wrapper's folder), with the fp32
    graph's inputs, outputs, opsets and metadata plus `mrm.quantization` and `int8_metadata`."""
    import onnx
    from onnx import helper

    fp32 = onnx.load(str(fp32_model), load_external_data=False)
    node = helper.make_node(
        "EPContext",
        [value.name for value in fp32.graph.input],
        [value.name for value in fp32.graph.output],
        name="openvino_int8",
        domain="com.microsoft",
        embed_mode=0,
        main_context=1,
        ep_cache_context=xml_name,
        source=OPENVINO_EP,
    )
    graph = helper.make_graph([node], fp32.graph.name, list(fp32.graph.input), list(fp32.graph.output))
    opsets = [*fp32.opset_import, helper.make_opsetid("com.microsoft", 1)]
    wrapper = helper.make_model(graph, opset_imports=opsets, producer_name="mrm-export")
    wrapper.ir_version = fp32.ir_version
    for prop in fp32.metadata_props:
        wrapper.metadata_props.add(key=prop.key, value=prop.value)
    wrapper.metadata_props.add(key=META_QUANTIZATION, value=QUANTIZATION_TAG)
    for key, value in (int8_metadata or {}).items():
        wrapper.metadata_props.add(key=key, value=value)
    return wrapper


def int8_metadata(report: QuantizationReport) -> dict[str, str]:
    """The `mrm.int8_*` keys of a measured int8 model (`service.contract`)."""
    return {
        META_INT8_CPU_CLASS: report.cpu_class,
        META_INT8_MEAN_REL_ERROR: f"{report.mean_rel_error:.4e}",
        META_INT8_WORST_FRAME_REL_ERROR: f"{report.worst_image_rel_error:.4e}",
        META_INT8_OVERFLOW_FIX: report.overflow_fix,
        META_INT8_PRESET: PRESET,
    }


def run_all(model: Path, images: Sequence[Path], provider: str) -> list[np.ndarray]:
    """The disparity of each image through `model` on `provider` (OpenVINO: the service's precision hint)."""
    session = make_session(model, provider, "auto")
    short = provider.replace("ExecutionProvider", "")
    return [
        session.run([OUTPUT_NAME], {INPUT_NAME: read_rgb(path)[None]})[0]
        for path in tqdm(
            images, desc=f"run {model.name} ({short})", unit="image", file=sys.stderr, disable=None
        )
    ]


def _write_int8(fp32_model: Path, target: Path, calibration_images: Sequence[Path], overflow_fix: str) -> int:
    """The IR beside `target` and the wrapper at `target`; the number of FakeQuantize nodes."""
    import onnx
    import openvino as ov

    log.info(
        "quantize: NNCF calibration on %d images (overflow_fix %s)", len(calibration_images), overflow_fix
    )
    quantized = quantize_ir(fp32_model, calibration_images, overflow_fix)
    xml, _ = ir_paths(target)
    ov.save_model(quantized, str(xml))
    onnx.save(wrapper_model(fp32_model, xml.name), str(target))
    return sum(1 for op in quantized.get_ops() if op.get_type_name() == "FakeQuantize")


def measure(
    fp32_model: Path,
    int8_model: Path,
    provider: str,
    images: Sequence[Path],
    *,
    output: Path,
    calibration_images: int,
    nodes: int,
    overflow_fix: str,
    backend: str,
) -> QuantizationReport:
    """The report of the int8 model `int8_model` (to be moved to `output`; made from `calibration_images`
    frames, `nodes` quantizer nodes, by `backend` with `overflow_fix`): its errors on `provider` against
    `fp32_model` on the CPU EP on `images`, and this machine's CPU class."""
    log.info("quantize: int8 vs fp32 on %d images", len(images))
    fp32_px = run_all(fp32_model, images, CPU_EP)  # one session at a time: each holds GBs at 384x1280
    int8_px = run_all(int8_model, images, provider)
    pairs = list(zip(fp32_px, int8_px, strict=True))
    per_image = [relative_errors(ref, got) for ref, got in pairs]
    rel = np.concatenate(per_image)
    return QuantizationReport(
        output=output,
        calibration_images=calibration_images,
        evaluation_images=len(images),
        fake_quantize_nodes=nodes,
        mean_rel_error=float(rel.mean()),
        worst_image_rel_error=max(float(image.mean()) for image in per_image),
        cpu_class=cpu_class(cpu_flags()),
        overflow_fix=overflow_fix,
        p99_rel_error=float(np.percentile(rel, 99)),
        max_abs_error_px=max(float(np.abs(got.astype(np.float64) - ref).max()) for ref, got in pairs),
        backend=backend,
    )


def default_images(
    calibration_images: Sequence[Path] | None, evaluation_images: Sequence[Path] | None
) -> tuple[Sequence[Path], Sequence[Path]]:
    """The calibration and evaluation images, None meaning the packaged calibration frames and the packaged
    verification frame (which is not one of them); ExportError where either is empty."""
    if calibration_images is None:
        calibration_images = packaged_calibration_images()
    if evaluation_images is None:
        evaluation_images = [packaged_verify_frame()]
    if not calibration_images or not evaluation_images:
        raise ExportError("int8 needs calibration and evaluation images")
    return calibration_images, evaluation_images


def check_error(mean_rel_error: float, max_rel_error: float, images: int) -> None:
    """ExportError when the mean relative error is above the limit."""
    if not mean_rel_error <= max_rel_error:
        raise ExportError(
            f"int8 mean relative error {mean_rel_error:.3%} exceeds {max_rel_error:.3%} against fp32 on "
            f"{images} images; nothing written"
        )


def _move_into_place(work: Path, output: Path) -> None:
    """Rename the IR, then the wrapper, from `work` to `output`'s folder (same file system)."""
    for path in (*ir_paths(output), output):
        os.replace(work / path.name, path)


#: `--int8-backend`: NNCF (an OpenVINO IR, this module), onnxruntime's QDQ (`export.quantize_qdq`), or `auto`.
INT8_BACKENDS = ("auto", "nncf", "onnxruntime")


def resolve_backend(backend: str) -> str:
    """`backend` with `auto` resolved: `nncf` where the OpenVINO EP runs (the faster int8 there), else
    `onnxruntime` (its model runs on the CPU EP). ExportError (one line, before any work) for `nncf` where the
    OpenVINO EP cannot run: its model could be neither measured nor served here (an AMD CPU, say)."""
    from service.engine.openvino import unavailable_reason

    if backend not in INT8_BACKENDS:
        raise ExportError(f"the int8 backend must be one of {', '.join(INT8_BACKENDS)} (got {backend!r})")
    why = unavailable_reason()
    if backend == "auto":
        return "nncf" if why is None else "onnxruntime"
    if backend == "nncf" and why is not None:
        raise ExportError(
            f"int8 with NNCF needs the OpenVINO EP to measure and serve the model, but {why}: use "
            "--int8-backend onnxruntime (or auto)"
        )
    return backend


def quantize_int8(
    fp32_model: Path,
    output: Path,
    calibration_images: Sequence[Path] | None = None,
    evaluation_images: Sequence[Path] | None = None,
    *,
    max_rel_error: float = MAX_REL_ERROR,
    overflow_fix: str = DEFAULT_OVERFLOW_FIX,
    backend: str = "auto",
) -> QuantizationReport:
    """The int8 model of `fp32_model` by `backend` (`resolve_backend`): `quantize_model` (NNCF) or
    `export.quantize_qdq.quantize_qdq`, each with `overflow_fix` resolved its own way; the same checks,
    ExportError (one line, nothing written) on failure."""
    if resolve_backend(backend) == "nncf":
        quantize = quantize_model
    else:
        from export.quantize_qdq import quantize_qdq as quantize
    return quantize(
        fp32_model,
        output,
        calibration_images,
        evaluation_images,
        max_rel_error=max_rel_error,
        overflow_fix=overflow_fix,
    )


def quantize_model(
    fp32_model: Path,
    output: Path,
    calibration_images: Sequence[Path] | None = None,
    evaluation_images: Sequence[Path] | None = None,
    *,
    max_rel_error: float = MAX_REL_ERROR,
    overflow_fix: str = DEFAULT_OVERFLOW_FIX,
) -> QuantizationReport:
    """Write the int8 model of `fp32_model` to `output` (+ its IR, module docstring) and measure it.

    `calibration_images` default to the packaged frames (`packaged_calibration_images`), `evaluation_images` to
    the packaged verification frame (`export.onnx_export.packaged_verify_frame`), which is not one of them.
    `overflow_fix` is NNCF's (OVERFLOW_FIXES, or `auto`: `resolve_overflow_fix` for this CPU). The wrapper records this machine's CPU class, the errors and how
    it was quantized (`int8_metadata`).
    Raises `ExportError` (one line; nothing written) where the OpenVINO EP cannot run (`resolve_backend`),
    when there is nothing to calibrate or evaluate on, when the
    wrapper breaks the contract, or when the mean relative error exceeds `max_rel_error`."""
    if overflow_fix not in (*OVERFLOW_FIXES, AUTO_OVERFLOW_FIX):
        choices = ", ".join((*OVERFLOW_FIXES, AUTO_OVERFLOW_FIX))
        raise ExportError(f"overflow_fix must be one of {choices} (got {overflow_fix!r})")
    resolve_backend("nncf")
    here = cpu_class(cpu_flags())
    overflow_fix = resolve_overflow_fix(overflow_fix, here)
    calibration_images, evaluation_images = default_images(calibration_images, evaluation_images)
    output = Path(output)
    with tempfile.TemporaryDirectory(prefix=".mrm-int8-", dir=output.resolve().parent) as folder:
        tmp = Path(folder) / output.name
        try:
            fake_quantize = _write_int8(Path(fp32_model), tmp, calibration_images, overflow_fix)
            check_contract(tmp, OPENVINO_EP)
            report = measure(
                Path(fp32_model),
                tmp,
                OPENVINO_EP,
                evaluation_images,
                output=output,
                calibration_images=len(calibration_images),
                nodes=fake_quantize,
                overflow_fix=overflow_fix,
                backend="nncf",
            )
            check_error(report.mean_rel_error, max_rel_error, len(evaluation_images))
            _record(Path(fp32_model), tmp, report)
        except ExportError:
            raise
        except Exception as exc:  # NNCF, OpenVINO and onnxruntime raise many types
            raise ExportError(f"int8 failed: {' '.join(str(exc).split())[:300]}; nothing written") from exc
        _move_into_place(Path(folder), output)
    return report


def _record(fp32_model: Path, wrapper: Path, report: QuantizationReport) -> None:
    """Rewrite the wrapper at `wrapper` with the measured `int8_metadata`."""
    import onnx

    onnx.save(wrapper_model(fp32_model, ir_paths(wrapper)[0].name, int8_metadata(report)), str(wrapper))


def format_report(report: QuantizationReport) -> str:
    """The int8 figures as text."""
    xml, binary = ir_paths(report.output)
    if report.backend == "nncf":
        made = (
            f"int8: NNCF placed {report.fake_quantize_nodes} FakeQuantize nodes; calibration "
            f"{report.calibration_images} images; IR {xml.name} + {binary.name} beside {report.output.name}"
        )
    else:
        made = (
            f"int8: onnxruntime QDQ, {report.fake_quantize_nodes} QuantizeLinear nodes; calibration "
            f"{report.calibration_images} images; one file, runs on the CPU EP"
        )
    speed = "openvino-int8" if report.backend == "nncf" else "cpu-int8"
    return "\n".join(
        [
            made,
            f"int8 vs fp32 on {report.evaluation_images} held-out images ({report.cpu_class} CPU, overflow_fix "
            f"{report.overflow_fix}): mean rel error {report.mean_rel_error:.3e} (worst image "
            f"{report.worst_image_rel_error:.3e}), p99 rel error {report.p99_rel_error:.3e}, "
            f"max |diff| {report.max_abs_error_px:.3e} px (speed: mrm-bench --configs {speed})",
        ]
    )
