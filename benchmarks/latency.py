"""`mrm-bench`: latency of an exported monoResMatch graph on this CPU, measured against its FLOP floor.

The same ONNX graph (input `image` uint8 (N, H, W, 3), output `disparity` float32 (N, H, W)) is run on one real
frame (KITTI 2015 000046_10, 1242x375, shipped as package data in `export/verify_data`, unless `--image`) through every configuration asked for:

- `cpu-fp32`: onnxruntime's CPU execution provider (the reference of every error figure);
- `openvino-fp32` / `openvino-bf16`: the OpenVINO execution provider on its CPU device with the OpenVINO
  inference precision hint f32 / bf16 (AMX where the CPU has it), set through the EP's `load_config`;
- `openvino-int8`, `openvino-int8-f32`: the NNCF int8 model (`--model-int8`, `mrm-export --quantize int8`: an
  OpenVINO IR in an EPContext node, which runs on OpenVINO only) with what NNCF left float in bf16 (the
  service's hint on AMX) / in f32;
- `cpu-int8`: the int8 model on onnxruntime's CPU EP (an onnxruntime QDQ export, `mrm-export --quantize int8
  --int8-backend onnxruntime`, what `auto` makes where the OpenVINO EP cannot run; an NNCF model fails there);
- `cuda`, `tensorrt`: onnxruntime's CUDA EP, and its TensorRT EP with CUDA behind it (fp32 graph; the
  `serve-gpu` extra's onnxruntime-gpu): "skipped, not available" where this onnxruntime build lacks them;

each with every thread count of `--threads` and with the flip-averaging model (`--model`) and the single-pass
model (`--model-noflip`) when given. `http` starts a real `mrm-serve` on 127.0.0.1 (default settings: the
service picks its provider) with each of those models (`http-int8`: the int8 ones) and POSTs the frame file
itself as multipart, asking for the
service's default 16-bit PNG answer, two requests followed by the same inference twice in this process, the
second of each pair timed (`benchmarks.harness.time_interleaved`): the `ovh ms`
column is served p50 minus in-process p50 (HTTP, multipart, decode, encode, thread hops); its cold start is
the time from process start to `/readyz` 200.

Each figure: `--warmup` untimed runs (the first one's time is reported, OpenVINO compiles there), then
`--runs` timed runs; median and p95 (nearest rank) in seconds.

The FLOP floor, measured in the same run: FLOPs of the network pass (torch.utils.flop_counter at the model's net
size; 2 passes with flip) divided by the fastest GEMM rate this machine reaches in fp32 or bf16 (torch matmul of
two n x n matrices of each dtype, median of several runs, for each thread count): on a CPU with native bf16 (AMX,
AVX512-BF16) both are timed and bf16 wins; elsewhere bf16 is emulated, far slower, and only fp32 is timed. Every
figure is also given as a ratio to that floor.
The error of a configuration is mean |d - d_ref| / mean |d_ref| against `cpu-fp32` of the same flip variant at
the largest thread count ("mean relative"), with the largest |d - d_ref| in px beside it.

Every engine configuration runs the served session (`service.engine.session.open_exact` through
`benchmarks.harness.open_engine`: the service's session options and arena policy, `release_after_pixels`) and
its `predict`; each row names what it timed: provider and precision (the configuration's name), threads and
streams.

The 1-minute load average and the share of the cores the process got while timing (its CPU time / (wall time x
threads)) are reported with each figure, so that figures taken on a contended machine can be told apart.
"""

from __future__ import annotations

import argparse
import io
import json
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.harness import (
    DEFAULT_FRAME,
    EngineConfig,
    Timing,
    console_script,
    decode_frame,
    describe_machine,
    free_port,
    machine_info,
    media_type,
    open_engine,
    read_frame,
    relative_error,
    serving,
    short_reason,
    time_interleaved,
    time_runs,
)
from model.atomic import write_bytes_atomic
from model.cli_common import CliError, OneLineArgumentParser
from service.contract import CPU_EP, CUDA_EP, OPENVINO_EP, TENSORRT_EP
from service.engine.cpu import cpu_flags
from service.engine.openvino import available_providers, unavailable_reason
from service.engine.session import available_cores, resolve_precision
from service.errors import ModelLoadError

PROG = "mrm-bench"

#: name -> (execution provider, OpenVINO inference precision hint or None, needs the int8 model)
ENGINE_CONFIGS: dict[str, tuple[str, str | None, bool]] = {
    "cpu-fp32": (CPU_EP, None, False),
    "openvino-fp32": (OPENVINO_EP, "f32", False),
    "openvino-bf16": (OPENVINO_EP, "bf16", False),
    "openvino-int8": (OPENVINO_EP, "bf16", True),
    "openvino-int8-f32": (OPENVINO_EP, "f32", True),
    "cpu-int8": (CPU_EP, None, True),
    "cuda": (CUDA_EP, None, False),
    "tensorrt": (TENSORRT_EP, None, False),
}
HTTP_CONFIG = "http"
#: name -> serves the int8 model
HTTP_CONFIGS: Mapping[str, bool] = {HTTP_CONFIG: False, "http-int8": True}
ALL_CONFIGS = (*ENGINE_CONFIGS, *HTTP_CONFIGS)
INT8_CONFIGS = (*(n for n, c in ENGINE_CONFIGS.items() if c[2]), *(n for n, i in HTTP_CONFIGS.items() if i))


@dataclass(frozen=True)
class Result:
    """One configuration on one model. `error` is set (and the figures are None) when it could not run."""

    config: str
    provider: str
    precision: str
    threads: int
    flip: bool
    model: str
    #: OpenVINO inference streams of the session (1: latency; the service's default)
    streams: int = 1
    load_s: float | None = None
    timing: Timing | None = None
    floor_s: float | None = None
    rel_err: float | None = None
    max_abs_err_px: float | None = None
    #: `http` only: served p50 - in-process p50 of the same inference (interleaved), seconds
    overhead_s: float | None = None
    error: str | None = None  # why it did not run (status "failed" or "skipped")
    status: str = "ok"  # "ok", "failed" (it should have run) or "skipped" (not available here)
    extra: Mapping[str, Any] = field(default_factory=dict)

    @property
    def median_s(self) -> float | None:
        return None if self.timing is None else self.timing.median_s

    @property
    def p95_s(self) -> float | None:
        return None if self.timing is None else self.timing.p95_s

    @property
    def ratio_to_floor(self) -> float | None:
        """median / floor: how far from the FLOP floor of the same work (1.0 = at the floor)."""
        if self.median_s is None or not self.floor_s:
            return None
        return self.median_s / self.floor_s

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        out["median_s"] = self.median_s
        out["p95_s"] = self.p95_s
        out["ratio_to_floor"] = self.ratio_to_floor
        return out


@dataclass(frozen=True)
class Floor:
    """The GEMM rates per dtype (GEMM_DTYPES) and thread count, and the FLOPs of one network pass."""

    gflop_per_pass: float
    net_size: tuple[int, int]
    gemm_size: int
    gemm_tflops: Mapping[str, Mapping[int, float]]  # dtype -> threads -> median TFLOP/s
    gemm_samples_s: Mapping[str, Mapping[int, tuple[float, ...]]]

    @property
    def threads(self) -> list[int]:
        """The thread counts timed, ascending (the same for every dtype)."""
        return sorted(next(iter(self.gemm_tflops.values())))

    def dtype(self, threads: int) -> str:
        """The dtype of the fastest GEMM on `threads` threads: the floor's."""
        return max(self.gemm_tflops, key=lambda dtype: self.gemm_tflops[dtype][threads])

    def seconds(self, flip: bool, threads: int) -> float:
        """2 x GFLOP (flip) or 1 x GFLOP at the fastest GEMM rate of `threads`."""
        passes = 2 if flip else 1
        rate = self.gemm_tflops[self.dtype(threads)][threads]
        return passes * self.gflop_per_pass * 1e9 / (rate * 1e12)


@dataclass(frozen=True)
class Report:
    command: str
    machine: Mapping[str, Any]
    image: str
    image_size: tuple[int, int]  # (width, height)
    floor: Floor
    results: tuple[Result, ...]

    def to_dict(self) -> dict[str, Any]:
        floor = asdict(self.floor)
        floor["floor_s"] = {
            f"{'flip' if flip else 'noflip'}-t{t}": self.floor.seconds(flip, t)
            for t in self.floor.threads
            for flip in (True, False)
        }
        floor["floor_dtype"] = {f"t{t}": self.floor.dtype(t) for t in self.floor.threads}
        return {
            "command": self.command,
            "machine": dict(self.machine),
            "image": self.image,
            "image_size": list(self.image_size),
            "floor": floor,
            "results": [r.to_dict() for r in self.results],
        }


# ----------------------------------------------------------------------------------------------- the floor


def network_gflop(net_size: tuple[int, int]) -> float:
    """GFLOP (torch.utils.flop_counter: 2 per multiply-add) of one network pass at `net_size`, on the meta
    device (shapes only, nothing computed)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from model.network import build_model

    with torch.device("meta"):
        net = build_model().eval()
        image = torch.empty(1, 3, *net_size)
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        net(image)
    return counter.get_total_flops() / 1e9


#: The GEMM dtypes the floor may be timed in.
GEMM_DTYPES = ("fp32", "bf16")


def floor_dtypes(flags: frozenset[str]) -> tuple[str, ...]:
    """The GEMM dtypes to time on a CPU with `flags`: bf16 only where it is native (where the service's `auto`
    precision is bf16, `service.engine.session.resolve_precision`): emulated it is far slower than fp32 (a 4096
    GEMM takes minutes), so it cannot be the fastest."""
    return GEMM_DTYPES if resolve_precision("auto", flags) == "bf16" else ("fp32",)


def gemm_rate(dtype: str, threads: int, size: int, runs: int) -> tuple[float, tuple[float, ...]]:
    """Median TFLOP/s of a (size x size) @ (size x size) torch matmul in `dtype` (GEMM_DTYPES) on `threads`
    threads (2 size^3 FLOP each), after two untimed runs; and the seconds of each timed run."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        generator = torch.Generator().manual_seed(0)
        torch_dtype = {"fp32": torch.float32, "bf16": torch.bfloat16}[dtype]
        a = torch.randn(size, size, generator=generator).to(torch_dtype)
        b = torch.randn(size, size, generator=generator).to(torch_dtype)
        for _ in range(2):
            torch.matmul(a, b)
        samples = []
        for _ in range(runs):
            start = time.perf_counter()
            torch.matmul(a, b)
            samples.append(time.perf_counter() - start)
    finally:
        torch.set_num_threads(previous)
    median = float(np.median(samples))
    return 2.0 * size**3 / median / 1e12, tuple(samples)


def measure_floor(net_size: tuple[int, int], threads: Sequence[int], gemm_size: int, gemm_runs: int) -> Floor:
    dtypes = floor_dtypes(cpu_flags())
    rates: dict[str, dict[int, float]] = {dtype: {} for dtype in dtypes}
    samples: dict[str, dict[int, tuple[float, ...]]] = {dtype: {} for dtype in dtypes}
    for dtype in dtypes:
        for t in sorted(set(threads)):
            rates[dtype][t], samples[dtype][t] = gemm_rate(dtype, t, gemm_size, gemm_runs)
    return Floor(network_gflop(net_size), net_size, gemm_size, rates, samples)


# ------------------------------------------------------------------------------------------- the sessions


def make_session(model: Path, provider: str, precision_hint: str | None, threads: int) -> Any:
    """The raw onnxruntime session of configuration (`provider`, OpenVINO hint `precision_hint`, `threads`),
    built by the service's factory (`benchmarks.harness.open_engine`)."""
    return open_engine(model, engine_config(provider, precision_hint, threads)).ort_session


def engine_config(provider: str, precision_hint: str | None, threads: int) -> EngineConfig:
    """The `EngineConfig` of a configuration: the hint where OpenVINO runs, "f32" elsewhere; one stream."""
    return EngineConfig(provider, "bf16" if precision_hint == "bf16" else "f32", threads)


def model_net_size(model: Path) -> tuple[tuple[int, int], bool]:
    """((net_h, net_w), flip) from the model's `mrm.*` metadata (`service.engine.session.inspect_model`)."""
    from service.engine.session import inspect_model

    try:
        info = inspect_model(model)
    except ModelLoadError as exc:
        raise CliError(str(exc)) from None
    return (info.net_height, info.net_width), info.flip


def run_engine(
    name: str,
    model: Path,
    flip: bool,
    threads: int,
    image: np.ndarray,
    reference: np.ndarray | None,
    floor: Floor,
    warmup: int,
    runs: int,
) -> tuple[Result, np.ndarray | None]:
    """Time configuration `name` on `model`; returns the result and the disparity it produced."""
    provider, hint, _ = ENGINE_CONFIGS[name]
    config = engine_config(provider, hint, threads)
    base = Result(name, provider, config_precision(name), threads, flip, str(model), streams=config.streams)
    try:
        start = time.perf_counter()
        session = open_engine(model, config)
        load_s = time.perf_counter() - start
        timing, disp_px = time_runs(lambda: session.predict(image), warmup, runs, threads)
    except Exception as exc:  # onnxruntime raises its own exception types (Fail, RuntimeException, ...)
        return replace(base, error=short_reason(exc), status="failed"), None
    rel, max_abs = relative_error(disp_px, reference if reference is not None else disp_px)
    result = replace(
        base,
        load_s=load_s,
        timing=timing,
        floor_s=floor.seconds(flip, threads),
        rel_err=rel,
        max_abs_err_px=max_abs,
    )
    return result, disp_px


def config_precision(name: str) -> str:
    """The precision part of a configuration's name: "bf16" of `openvino-bf16`; fp32 for `cuda`/`tensorrt`."""
    return name.split("-", 1)[1] if "-" in name else "fp32"


# ---------------------------------------------------------------------------------------------- HTTP path


def run_http(
    name: str,
    model: Path,
    upload: bytes,
    reference: np.ndarray | None,
    floor: Floor,
    threads: int,
    warmup: int,
    runs: int,
    ready_timeout_s: float,
    *,
    flip: bool = True,
) -> Result:
    """POST /v1/depth (multipart field `image`, 16-bit PNG answer: the service's defaults) to a fresh
    `mrm-serve`, pairs of requests interleaved with pairs of the same inference in this process
    (`benchmarks.harness.time_interleaved`; `service.engine.session` with the service's default settings, on the
    decoded upload). The latency is the client's; the overhead, served p50
    minus in-process p50, is what HTTP, multipart parsing, decoding, encoding and thread hops add. The error
    figure comes from one more request for the float32 .npy answer. `flip`: whether `model` averages a flipped
    pass (its floor is two passes)."""
    import httpx

    from service.engine.session import SessionConfig, load_session

    base = Result(name, "?", "service default", threads, flip, str(model))
    files = {"image": ("frame", upload, media_type(upload))}
    try:
        port = free_port()
        with serving(model, port, {}, ready_timeout_s) as cold_start_s, httpx.Client(timeout=600.0) as client:
            info = client.get(f"http://127.0.0.1:{port}/v1/model").json()
            url = f"http://127.0.0.1:{port}/v1/depth"
            local = load_session(model, SessionConfig(threads=int(info.get("threads") or threads)))
            image = decode_frame(upload)
            inference_ms: list[float] = []

            def post() -> bytes:
                response = client.post(url, files=files)
                response.raise_for_status()
                inference_ms.append(float(response.headers.get("x-mrm-inference-ms", "nan")))
                return response.content

            timing, local_timing, _ = time_interleaved(
                post, lambda: local.predict(image), warmup, runs, threads
            )
            npy = client.post(url, params={"format": "npy"}, files=files)
            npy.raise_for_status()
    except Exception as exc:  # startup, transport and HTTP errors all end this configuration
        return replace(base, error=short_reason(exc), status="failed")
    disp_px = np.load(io.BytesIO(npy.content))
    if reference is not None and disp_px.shape != reference.shape:
        return replace(
            base, error=f"response has shape {disp_px.shape}, expected {reference.shape}", status="failed"
        )
    rel, max_abs = relative_error(disp_px, reference if reference is not None else disp_px)
    server_ms = inference_ms[-runs:] if runs else inference_ms
    return replace(
        base,
        provider=str(info.get("provider", "?")),
        load_s=cold_start_s,
        timing=timing,
        floor_s=floor.seconds(flip, threads),
        rel_err=rel,
        max_abs_err_px=max_abs,
        overhead_s=timing.median_s - local_timing.median_s,
        extra={
            "cold_start_s": cold_start_s,
            "server_threads": info.get("threads"),
            "server_inference_median_s": float(np.median(server_ms)) / 1e3 if server_ms else None,
            "in_process_samples_s": list(local_timing.samples_s),
            "in_process_median_s": local_timing.median_s,
            "in_process_provider": local.provider,
        },
    )


# -------------------------------------------------------------------------------------------- the models


def export_random(
    folder: Path, net_size: str | None, calibration_dir: Path | None, int8: bool
) -> dict[str, Path]:
    """`mrm-export --random-init` into `folder`: flip and no-flip models, and `int8` ones (calibrated on
    `calibration_dir`, else on mrm-export's own frames). Returns {"flip": ..., "noflip": ..., ["int8",
    "int8-noflip"]}."""
    exe = console_script("mrm-export")
    if exe is None:
        raise CliError("mrm-export is not installed (pip install -e '.[export]')")
    jobs: dict[str, list[str]] = {"flip": [], "noflip": ["--no-flip"]}
    if int8:
        quant = ["--quantize", "int8"]
        quant += ["--calibration-dir", str(calibration_dir)] if calibration_dir is not None else []
        jobs["int8"] = quant
        jobs["int8-noflip"] = ["--no-flip", *quant]
    models = {}
    for key, flags in jobs.items():
        output = folder / f"monoresmatch-random-{key}.onnx"
        command = [exe, "--random-init", "--output", str(output), *flags]
        if net_size:
            command += ["--net-size", net_size]
        sys.stderr.write(f"{PROG}: {' '.join(command)}\n")
        if subprocess.run(command, stdout=sys.stderr).returncode != 0:
            raise CliError(f"mrm-export failed for the {key} model")
        models[key] = output
    return models


# --------------------------------------------------------------------------------------------- the bench


@dataclass(frozen=True)
class Plan:
    models: Mapping[str, Path]  # "flip" / "noflip" / "int8" / "int8-noflip" -> path
    configs: tuple[str, ...]
    threads: tuple[int, ...]
    image_path: Path
    warmup: int
    runs: int
    gemm_size: int
    gemm_runs: int
    ready_timeout_s: float


def read_image(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of the frame at `path` (`benchmarks.harness.read_frame`)."""
    if not path.is_file():
        raise CliError(f"image not found: {path}")
    return read_frame(path)


def reference_disparity(model: Path, image: np.ndarray, threads: int) -> np.ndarray:
    """The `cpu-fp32` disparity (H, W) of `image`: what every error figure is measured against."""
    return open_engine(model, engine_config(CPU_EP, None, threads)).predict(image)


def skipped(name: str, threads: int, flip: bool, reason: str) -> Result:
    provider = ENGINE_CONFIGS[name][0] if name in ENGINE_CONFIGS else "?"
    precision = config_precision(name) if name in ENGINE_CONFIGS else "service default"
    return Result(name, provider, precision, threads, flip, "-", error=reason, status="skipped")


def is_openvino_ir(model: Path) -> bool:
    """Whether `model` is an EPContext wrapper of an OpenVINO IR (an NNCF int8 export), which the CPU EP
    cannot run."""
    import onnx

    graph = onnx.load(str(model), load_external_data=False).graph
    return any(node.op_type == "EPContext" for node in graph.node)


def unavailable(provider: str) -> str:
    """The skip reason of a configuration whose `provider` onnxruntime lacks here (for OpenVINO: why)."""
    why = unavailable_reason() if provider == OPENVINO_EP else None
    return f"{provider} not available" + (f": {why}" if why else "")


def run_bench(plan: Plan, command: str) -> Report:
    """Measure the floor, then every (config, threads, flip) of `plan` for which a model was given."""
    from tqdm import tqdm

    variants = [(flip, key) for flip, key in ((True, "flip"), (False, "noflip")) if key in plan.models]
    if not variants:
        raise CliError("no model to measure (give --model and/or --model-noflip, or --export-random)")
    sizes = {model_net_size(plan.models[key])[0] for _, key in variants}
    if len(sizes) != 1:
        raise CliError(f"the models have different net sizes {sorted(sizes)}")
    net_size = sizes.pop()
    for flip, key in variants:
        if model_net_size(plan.models[key])[1] != flip:
            raise CliError(f"{plan.models[key]}: mrm.flip does not match its role ({key})")
    image = read_image(plan.image_path)
    upload = plan.image_path.read_bytes()
    max_threads = max(plan.threads)
    available = available_providers()
    floor = measure_floor(net_size, plan.threads, plan.gemm_size, plan.gemm_runs)

    jobs = [
        (flip, key, name, threads)
        for flip, key in variants
        for name in plan.configs
        for threads in ((max_threads,) if name in HTTP_CONFIGS else plan.threads)
    ]
    results: list[Result] = []
    references: dict[bool, np.ndarray] = {}
    for flip, key, name, threads in tqdm(jobs, desc=PROG, unit="config", file=sys.stderr, disable=None):
        if flip not in references:
            references[flip] = reference_disparity(plan.models[key], image, max_threads)
        if name in HTTP_CONFIGS:
            results.append(_http_job(plan, (name, flip, key), threads, upload, references[flip], floor))
            continue
        provider, _, needs_int8 = ENGINE_CONFIGS[name]
        model = plan.models.get(("int8" if flip else "int8-noflip") if needs_int8 else key)
        if provider not in available:
            results.append(skipped(name, threads, flip, unavailable(provider)))
        elif model is None:
            results.append(skipped(name, threads, flip, "no int8 model given"))
        elif provider == CPU_EP and needs_int8 and is_openvino_ir(model):
            results.append(skipped(name, threads, flip, "an NNCF int8 model runs on OpenVINO only"))
        else:
            result, _ = run_engine(
                name, model, flip, threads, image, references[flip], floor, plan.warmup, plan.runs
            )
            results.append(result)
    height, width = image.shape[:2]
    return Report(command, machine_info(), str(plan.image_path), (width, height), floor, tuple(results))


def _http_job(
    plan: Plan, job: tuple[str, bool, str], threads: int, upload: bytes, reference: np.ndarray, floor: Floor
) -> Result:
    """One HTTP configuration, `job` = (name, flip, the fp32 model's role): that model (or its int8 one)
    served; `reference` is the fp32 model's `cpu-fp32` disparity of the upload (the frame decoded as the service
    decodes it)."""
    name, flip, key = job
    model = plan.models.get(("int8" if flip else "int8-noflip") if HTTP_CONFIGS[name] else key)
    if console_script("mrm-serve") is None:
        return skipped(name, threads, flip, "mrm-serve is not installed")
    if model is None:
        return skipped(name, threads, flip, "no int8 model given")
    return run_http(
        name,
        model,
        upload,
        reference,
        floor,
        threads,
        plan.warmup,
        plan.runs,
        plan.ready_timeout_s,
        flip=flip,
    )


def _fmt(value: float | None, spec: str) -> str:
    """`value` formatted with `spec` ("8.3f"), or a dash right-aligned to the same width when missing."""
    if value is None:
        return "-".rjust(int(spec.split(".")[0]))
    return format(value, spec)


def format_table(report: Report) -> str:
    """The report as a plain-text table (seconds; ratio = median / FLOP floor of the same work)."""
    floor = report.floor
    m = report.machine
    lines = [
        f"$ {report.command}",
        describe_machine(m),
        f"image: {report.image} ({report.image_size[0]}x{report.image_size[1]})",
        f"network: {floor.gflop_per_pass:.2f} GFLOP per pass at {floor.net_size[0]}x{floor.net_size[1]} "
        "(torch.utils.flop_counter; x2 with flip)",
    ]
    for t in floor.threads:
        rates = ", ".join(f"{dtype} {floor.gemm_tflops[dtype][t]:.3f}" for dtype in floor.gemm_tflops)
        lines.append(
            f"GEMM {floor.gemm_size}x{floor.gemm_size}, {t} thread(s): {rates} TFLOP/s (median) -> floor at "
            f"{floor.dtype(t)}: {floor.seconds(True, t):.3f} s flip, {floor.seconds(False, t):.3f} s single pass"
        )
    header = (
        f"{'config':<19}{'thr':>4}{'flip':>5}{'load s':>8}{'first s':>9}{'p50 s':>8}{'p95 s':>8}"
        f"{'floor s':>9}{'p50/flr':>8}{'rel err':>9}{'max|e| px':>10}{'ovh ms':>8}{'cpu':>5}{'load':>6}{'str':>4}  note"
    )
    lines += ["", header, "-" * len(header)]
    for r in report.results:
        timing = r.timing
        note = r.error or (
            "" if r.config not in HTTP_CONFIGS else f"provider {r.provider}; load s = cold start"
        )
        lines.append(
            f"{r.config:<19}{r.threads:>4}{'on' if r.flip else 'off':>5}{_fmt(r.load_s, '8.2f')}"
            f"{_fmt(None if timing is None else timing.first_s, '9.3f')}{_fmt(r.median_s, '8.3f')}{_fmt(r.p95_s, '8.3f')}"
            f"{_fmt(r.floor_s, '9.3f')}{_fmt(r.ratio_to_floor, '8.2f')}{_fmt(r.rel_err, '9.2e')}"
            f"{_fmt(r.max_abs_err_px, '10.2e')}{_fmt(None if r.overhead_s is None else r.overhead_s * 1e3, '8.1f')}"
            f"{_fmt(None if timing is None else timing.cpu_share, '5.2f')}"
            f"{_fmt(None if timing is None else timing.load_avg_1m, '6.1f')}{r.streams:>4}  {note}"
        )
    lines.append(
        "rel err = mean|d - d_ref| / mean|d_ref| vs cpu-fp32 (same flip, most threads); cpu = CPU time / "
        "(wall x threads) while timing (~1 uncontended); load = 1-min load average; ovh ms (http) = served p50 "
        "- in-process p50 of the same inference, interleaved"
    )
    return "\n".join(lines) + "\n"


def _positive_int(text: str) -> int:
    value = int(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {text}")
    return value


def _thread_list(text: str) -> tuple[int, ...]:
    try:
        values = tuple(sorted({int(part) for part in text.split(",") if part.strip()}))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated thread counts, got {text!r}") from None
    if not values or values[0] <= 0:
        raise argparse.ArgumentTypeError(f"thread counts must be positive, got {text!r}")
    return values


def _config_list(text: str) -> tuple[str, ...]:
    names = tuple(dict.fromkeys(part.strip() for part in text.split(",") if part.strip()))
    unknown = [n for n in names if n not in ALL_CONFIGS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown config(s) {unknown or text!r}; choose from {', '.join(ALL_CONFIGS)}"
        )
    return names


def build_parser() -> argparse.ArgumentParser:
    cores = available_cores()
    parser = OneLineArgumentParser(
        prog=PROG,
        description="Latency of an exported monoResMatch graph per onnxruntime configuration and over HTTP, "
        "against the FLOP floor (fastest fp32 or bf16 GEMM) measured in the same run.",
    )
    parser.add_argument("--model", type=Path, help="flip-averaging ONNX model (mrm-export default)")
    parser.add_argument("--model-noflip", type=Path, help="single-pass ONNX model (mrm-export --no-flip)")
    parser.add_argument("--model-int8", type=Path, help="int8 flip model (mrm-export --quantize int8)")
    parser.add_argument("--model-int8-noflip", type=Path, help="int8 single-pass model")
    parser.add_argument(
        "--export-random",
        action="store_true",
        help="make the models with `mrm-export --random-init` in a temporary folder (untrained!)",
    )
    parser.add_argument("--net-size", help="HxW for --export-random (mrm-export's default otherwise)")
    parser.add_argument(
        "--calibration-dir",
        type=Path,
        help="with --export-random: calibrate its int8 models on these images (default: mrm-export's frames)",
    )
    parser.add_argument(
        "--configs",
        type=_config_list,
        default=ALL_CONFIGS,
        help=f"comma-separated subset of {','.join(ALL_CONFIGS)} (default: all)",
    )
    parser.add_argument(
        "--threads",
        type=_thread_list,
        default=tuple(sorted({1, cores})),
        help=f"comma-separated thread counts (default: 1,{cores})",
    )
    parser.add_argument(
        "--image",
        type=Path,
        default=DEFAULT_FRAME,
        help="frame to run (default: the packaged KITTI 1242x375)",
    )
    parser.add_argument("--runs", type=_positive_int, default=5, help="timed runs per configuration (5)")
    parser.add_argument("--warmup", type=_positive_int, default=1, help="untimed runs first (1)")
    parser.add_argument(
        "--gemm-size", type=_positive_int, default=4096, help="n of the n x n GEMMs of the floor (4096)"
    )
    parser.add_argument("--gemm-runs", type=_positive_int, default=5, help="timed GEMM runs (5)")
    parser.add_argument(
        "--ready-timeout-s", type=float, default=300.0, help="how long to wait for mrm-serve's /readyz (300)"
    )
    parser.add_argument("--json", action="store_true", help="print the report as JSON instead of the table")
    parser.add_argument("--json-out", type=Path, help="also write the JSON report to this file")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the bench; 0 when every available configuration ran (unavailable ones are listed as skipped), 1 when
    one failed or the bench could not start, 2 for bad arguments."""
    args = build_parser().parse_args(argv)
    command = " ".join([PROG, *(sys.argv[1:] if argv is None else argv)])
    try:
        with tempfile.TemporaryDirectory(prefix="mrm-bench-") as tmp:
            models: dict[str, Path] = {}
            if args.export_random:
                int8 = any(name in INT8_CONFIGS for name in args.configs)
                models.update(export_random(Path(tmp), args.net_size, args.calibration_dir, int8))
            for key, path in (
                ("flip", args.model),
                ("noflip", args.model_noflip),
                ("int8", args.model_int8),
                ("int8-noflip", args.model_int8_noflip),
            ):
                if path is not None:
                    if not Path(path).is_file():
                        raise CliError(f"model not found: {path}")
                    models[key] = Path(path)
            plan = Plan(
                models=models,
                configs=args.configs,
                threads=args.threads,
                image_path=args.image,
                warmup=args.warmup,
                runs=args.runs,
                gemm_size=args.gemm_size,
                gemm_runs=args.gemm_runs,
                ready_timeout_s=args.ready_timeout_s,
            )
            report = run_bench(plan, command)
    except CliError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return exc.exit_code
    if args.json_out is not None:
        write_bytes_atomic(args.json_out, (json.dumps(report.to_dict(), indent=2) + "\n").encode("utf-8"))
    if args.json:
        sys.stdout.write(json.dumps(report.to_dict(), indent=2) + "\n")
    else:
        sys.stdout.write(format_table(report))
    return 1 if any(r.status == "failed" for r in report.results) else 0


if __name__ == "__main__":
    sys.exit(main())
