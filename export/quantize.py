"""Static int8 quantization (QDQ) of an exported monoResMatch graph, measured against the fp32 graph.

What is quantized (`QUANTIZED_OP_TYPES`, `FLOAT_MODULES`): the network's Conv layers with their ReLUs, weights
int8 per output channel (symmetric), activations uint8 (asymmetric), ranges from MinMax calibration on real
images. What stays float:

- everything outside the network: the input resize matrices, the flip blend, the resize back and the x W/net_w
  rescale contain no Conv, so quantizing by op type leaves them alone;
- the ten disparity heads (`disp0..6`, `r_res0..2`): their outputs are disparities in pixels that feed the warps
  and the answer, and 8 bits over a 0..200 px range is a step of ~0.8 px;
- the two correlation projections (`c_conv1a`, `c_conv1b`), whose outputs are multiplied together by the
  correlation (their errors would multiply as well);
- every ConvTranspose: onnxruntime's CPU EP has no int8 transposed-convolution kernel, so a quantized one runs
  in float between extra Quantize/Dequantize nodes (slower and less accurate);
- the warps (Gather) and the correlation arithmetic (MatMul and reshapes), by op type.

The model is optimised at onnxruntime's hardware-independent BASIC level first (constant folding, Pad folded into
Conv), so each quantized Conv reads its input straight from the previous quantized layer.

`quantize_model` measures every model it writes against its fp32 graph (`QuantizationReport`), because the error
and the speed-up depend on the weights' activation statistics and on the execution provider; the figures
measured so far are in the README. Calibration at 384x1280 needs several GB of RAM (onnxruntime's calibrator
runs an unoptimised graph).

Error: per pixel |d_int8 - d_fp32| / max(|d_fp32|, 1 % of that image's max |d_fp32|) (the floor keeps near-zero
disparities from dominating), summarised as mean and 99th percentile over all pixels of the evaluation images.
Speed-up: median wall time of fp32 / int8 on the same image and session settings (one warm-up run each).
"""

from __future__ import annotations

import logging
import statistics
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from export.onnx_export import ExportError, check_contract, make_session, read_rgb
from model.atomic import atomic_path
from service.contract import CPU_EP, INPUT_NAME, META_QUANTIZATION, OPENVINO_EP, OUTPUT_NAME

log = logging.getLogger(__name__)

QUANTIZED_OP_TYPES = ("Conv", "Relu")
#: Node-name prefixes (module paths in the exported graph) whose nodes stay float.
FLOAT_MODULES = (
    *(f"/network/initial/disp{s}/" for s in range(7)),
    *(f"/network/refinement/r_res{s}/" for s in range(3)),
    "/network/refinement/c_conv1a/",
    "/network/refinement/c_conv1b/",
)
#: Relative errors are floored at this fraction of the image's max |disparity|.
REL_ERROR_FLOOR = 0.01
QUANTIZATION_TAG = "int8 QDQ: Conv+ReLU, per-channel int8 weights, uint8 activations, MinMax calibration"


@dataclass(frozen=True)
class SpeedFigure:
    """Median seconds per image of the fp32 and int8 graphs on one execution provider."""

    provider: str
    height: int
    width: int
    fp32_seconds: float
    int8_seconds: float

    @property
    def speedup(self) -> float:
        return self.fp32_seconds / self.int8_seconds


@dataclass(frozen=True)
class QuantizationReport:
    """What `quantize_model` wrote and measured (errors relative to the fp32 graph, see the module docstring)."""

    output: Path
    calibration_images: int
    evaluation_images: int
    quantized_convs: int  # Conv nodes that read a dequantized input (run as QLinearConv on the CPU EP)
    float_nodes_kept: tuple[str, ...]
    mean_rel_error: float
    p99_rel_error: float
    max_abs_error_px: float
    speed: tuple[SpeedFigure, ...]
    unavailable: tuple[str, ...]  # "provider: reason" for providers that did not load or run the int8 graph


class _DropPreprocessingAdvice(logging.Filter):
    """onnxruntime.quantization advises (on the root logger) to pre-process the model; `optimize_basic` does."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("Please consider")


class _ImageReader:
    """onnxruntime CalibrationDataReader over image files, one (1, H, W, 3) uint8 batch each.

    Every batch gets a size not seen before (a repeated size loses columns at its right edge, one per repeat):
    onnxruntime caches a memory pattern for each input shape it sees twice, and for the calibrator's unoptimised
    graph at 384x1280 each pattern holds GBs, so repeated sizes would multiply the calibration's memory.
    """

    def __init__(self, paths: Sequence[Path]) -> None:
        self._paths = list(paths)
        self._seen: set[tuple[int, int]] = set()
        self._iterator: Iterator[Path] = iter(
            tqdm(self._paths, desc="calibrate", unit="image", file=sys.stderr, disable=None)
        )

    def get_next(self) -> dict[str, np.ndarray] | None:
        path = next(self._iterator, None)
        if path is None:
            return None
        image = read_rgb(path)
        width = image.shape[1]
        while (image.shape[0], width) in self._seen and width > 1:
            width -= 1
        self._seen.add((image.shape[0], width))
        return {INPUT_NAME: np.ascontiguousarray(image[None, :, :width])}

    def rewind(self) -> None:
        self._seen.clear()
        self._iterator = iter(self._paths)


def optimize_basic(source: Path, target: Path) -> None:
    """onnxruntime's hardware-independent BASIC graph optimisations, saved to `target`."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    options.optimized_model_filepath = str(target)
    options.log_severity_level = 3
    ort.InferenceSession(str(source), options, providers=[CPU_EP])


def float_nodes(model: Any) -> list[str]:
    """Names of the nodes of `FLOAT_MODULES` in `model`."""
    return [node.name for node in model.graph.node if node.name.startswith(FLOAT_MODULES)]


def relative_errors(fp32_px: np.ndarray, int8_px: np.ndarray) -> np.ndarray:
    """Per-pixel |int8 - fp32| / max(|fp32|, REL_ERROR_FLOOR * max |fp32|), flattened (float64)."""
    reference = np.abs(fp32_px.astype(np.float64))
    floor = max(REL_ERROR_FLOOR * float(reference.max()), float(np.finfo(np.float32).tiny))
    return (np.abs(int8_px.astype(np.float64) - fp32_px) / np.maximum(reference, floor)).ravel()


def _median_seconds(session: Any, batch: np.ndarray, runs: int) -> float:
    """Median wall time of `runs` runs after one warm-up run."""
    session.run([OUTPUT_NAME], {INPUT_NAME: batch})
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        session.run([OUTPUT_NAME], {INPUT_NAME: batch})
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def measure_speed(
    fp32_model: Path, int8_model: Path, image: np.ndarray, runs: int
) -> tuple[list[SpeedFigure], list[str]]:
    """fp32 vs int8 on the CPU EP and, when installed, the OpenVINO EP (CPU device): one warm-up, then the
    median of `runs`; one session alive at a time (each holds GBs at 384x1280)."""
    import onnxruntime as ort

    providers = [CPU_EP] + ([OPENVINO_EP] if OPENVINO_EP in ort.get_available_providers() else [])
    batch = np.ascontiguousarray(image[None])
    figures: list[SpeedFigure] = []
    unavailable: list[str] = []
    for provider in providers:
        try:
            seconds = [
                _median_seconds(make_session(model, provider), batch, runs)
                for model in (fp32_model, int8_model)
            ]
        except Exception as exc:  # an EP that cannot compile a graph raises many types
            unavailable.append(f"{provider}: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}")
            continue
        figures.append(
            SpeedFigure(
                provider=provider.replace("ExecutionProvider", ""),
                height=int(image.shape[0]),
                width=int(image.shape[1]),
                fp32_seconds=seconds[0],
                int8_seconds=seconds[1],
            )
        )
    return figures, unavailable


def _run_all(model: Path, images: Sequence[Path]) -> list[np.ndarray]:
    """The disparity of each image through `model` on the CPU EP."""
    session = make_session(model, CPU_EP)
    name = model.name
    return [
        session.run([OUTPUT_NAME], {INPUT_NAME: read_rgb(path)[None]})[0]
        for path in tqdm(images, desc=f"run {name}", unit="image", file=sys.stderr, disable=None)
    ]


def _quantize_static(
    source: Path, target: Path, calibration_images: Sequence[Path], keep_float: list[str]
) -> None:
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static

    quantize_static(
        str(source),
        str(target),
        _ImageReader(calibration_images),
        quant_format=QuantFormat.QDQ,
        op_types_to_quantize=list(QUANTIZED_OP_TYPES),
        per_channel=True,
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        nodes_to_exclude=keep_float,
        calibrate_method=CalibrationMethod.MinMax,
    )


def _write_quantized(
    fp32_model: Path, target: Path, calibration_images: Sequence[Path]
) -> tuple[list[str], int]:
    """Optimise, calibrate and quantize `fp32_model` into `target`, tag it `mrm.quantization`, run the ONNX
    checker; (the nodes kept float, the number of quantized Convs)."""
    import onnx

    with tempfile.TemporaryDirectory(prefix=".mrm-quantize-", dir=target.parent) as work:
        optimized = Path(work) / "fp32_basic.onnx"
        log.info("quantize: onnxruntime BASIC optimisation")
        optimize_basic(fp32_model, optimized)
        kept = float_nodes(onnx.load(str(optimized), load_external_data=False))
        log.info(
            "quantize: calibrating on %d images (%d nodes kept float)", len(calibration_images), len(kept)
        )
        advice_filter = _DropPreprocessingAdvice()
        logging.getLogger().addFilter(advice_filter)
        try:
            _quantize_static(optimized, target, calibration_images, kept)
        finally:
            logging.getLogger().removeFilter(advice_filter)
    model = onnx.load(str(target))
    model.metadata_props.add(key=META_QUANTIZATION, value=QUANTIZATION_TAG)
    onnx.save(model, str(target))
    onnx.checker.check_model(str(target))
    dequantized = {o for n in model.graph.node if n.op_type == "DequantizeLinear" for o in n.output}
    return kept, sum(1 for n in model.graph.node if n.op_type == "Conv" and n.input[0] in dequantized)


def quantize_model(
    fp32_model: Path,
    output: Path,
    calibration_images: Sequence[Path],
    *,
    evaluation_images: Sequence[Path] | None = None,
    timing_runs: int = 3,
) -> QuantizationReport:
    """Write the int8 QDQ version of `fp32_model` to `output` (atomically) and measure it against fp32.

    `evaluation_images` default to the calibration images (then the errors are in-sample). The `mrm.*` metadata
    is kept and `mrm.quantization` added. Raises `ExportError` (one line) when there is nothing to calibrate on.
    """
    if not calibration_images:
        raise ExportError("no calibration images")
    evaluation = list(evaluation_images) if evaluation_images else list(calibration_images)
    with atomic_path(output, suffix=".tmp.onnx") as tmp:
        kept, quantized = _write_quantized(Path(fp32_model), tmp, calibration_images)
        check_contract(tmp)
        log.info("quantize: int8 vs fp32 on %d images", len(evaluation))
        fp32_px = _run_all(Path(fp32_model), evaluation)  # one session at a time: each holds GBs at 384x1280
        int8_px = _run_all(tmp, evaluation)
        pairs = list(zip(fp32_px, int8_px, strict=True))
        rel = np.concatenate([relative_errors(ref, got) for ref, got in pairs])
        max_abs = max(float(np.abs(got.astype(np.float64) - ref).max()) for ref, got in pairs)
        speed, unavailable = measure_speed(Path(fp32_model), tmp, read_rgb(evaluation[0]), timing_runs)
    return QuantizationReport(
        output=Path(output),
        calibration_images=len(calibration_images),
        evaluation_images=len(evaluation),
        quantized_convs=quantized,
        float_nodes_kept=tuple(kept),
        mean_rel_error=float(rel.mean()),
        p99_rel_error=float(np.percentile(rel, 99)),
        max_abs_error_px=max_abs,
        speed=tuple(speed),
        unavailable=tuple(unavailable),
    )


def format_report(report: QuantizationReport) -> str:
    """The int8 figures as text."""
    lines = [
        f"int8: {report.quantized_convs} Conv layers quantized; {len(report.float_nodes_kept)} nodes kept float "
        f"(disparity heads, correlation projections); calibration {report.calibration_images} images",
        f"int8 vs fp32 on {report.evaluation_images} images: mean rel error {report.mean_rel_error:.3e}, "
        f"p99 rel error {report.p99_rel_error:.3e}, max |diff| {report.max_abs_error_px:.3e} px",
    ]
    for figure in report.speed:
        lines.append(
            f"speed {figure.provider} ({figure.width}x{figure.height}): fp32 {figure.fp32_seconds:.3f} s, "
            f"int8 {figure.int8_seconds:.3f} s, speed-up x{figure.speedup:.2f}"
        )
    lines.extend(f"speed {reason} (not measured)" for reason in report.unavailable)
    return "\n".join(lines)
