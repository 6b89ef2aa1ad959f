"""The one onnxruntime session of the service: provider choice, threads, model contract, warm-up.

The model must follow `service.contract` (checked on load: `check_io`, `parse_metadata` into `ModelInfo`).

The project's one session factory: `load_session` opens the served session (provider fallback, warm-up);
`open_exact` builds the same session on one named provider for the export's verification, the ONNX evaluation and
the benchmarks; `inspect_model` reads a model's contract and metadata without compiling it.

OpenVINO runs as mainline onnxruntime's plugin EP (`service.engine.openvino`), which compiles the graph with N fixed to 1;
`predict_batch` runs a batch image by image there. An int8 model (an OpenVINO IR in an EPContext node,
`mrm.quantization`) runs only on OpenVINO: on the CPU EP it fails to load, with the reason.
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnxruntime as ort

from service.contract import (
    CPU_EP,
    CUDA_EP,
    INPUT_NAME,
    META_QUANTIZATION,
    OPENVINO_EP,
    OUTPUT_NAME,
    TENSORRT_EP,
    UNCERTAINTY_NAME,
    ContractError,
    ModelInfo,
    check_io,
    has_uncertainty,
    parse_metadata,
    tensor_specs,
)
from service.engine.cpu import Int8Check, cpu_flags, model_int8_check
from service.engine.memory import release_freed_memory
from service.engine.openvino import add_openvino, available_providers, provider_options, unavailable_reason
from service.errors import ModelLoadError
from service.settings import RELEASE_AFTER_PIXELS, Precision, Provider

log = logging.getLogger(__name__)

_PROVIDER_NAMES = {"cpu": CPU_EP, "openvino": OPENVINO_EP, "cuda": CUDA_EP, "tensorrt": TENSORRT_EP}
#: GPU settings -> the provider chain handed to onnxruntime (CUDA takes what TensorRT cannot build), before
#: the CPU EP. A GPU setting that cannot run falls back to the CPU EP with a warning instead of failing:
#: the same image then serves on machines with and without a GPU.
GPU_CHAINS: Mapping[str, tuple[str, ...]] = {"cuda": (CUDA_EP,), "tensorrt": (TENSORRT_EP, CUDA_EP)}
#: CPU flags (/proc/cpuinfo) with which OpenVINO runs bf16 natively.
BF16_CPU_FLAGS = ("amx_bf16", "avx512_bf16")


@dataclass(frozen=True)
class SessionConfig:
    """How to run the model.

    `provider`: `auto` tries OpenVINO first and falls back to the plain CPU provider when it is absent or fails
    to load or to run the warm-up; `openvino` fails instead of falling back; `cuda` / `tensorrt` fall back to
    the CPU provider with one warning (`GPU_CHAINS`). `threads`: intra-op threads of
    either provider, 0 = the cores available. `precision`: OpenVINO's INFERENCE_PRECISION_HINT (auto = bf16
    where the CPU runs it natively, `resolve_precision`). `openvino_options`: OpenVINO EP provider options,
    overriding the service's (`service.engine.openvino.provider_options`). `session_config`: onnxruntime session config
    entries (`SessionOptions.add_session_config_entry`, e.g. `session.intra_op.allow_spinning`).
    """

    provider: Provider = "auto"
    threads: int = 0
    precision: Precision = "auto"
    openvino_options: Mapping[str, str] = field(default_factory=dict)
    session_config: Mapping[str, str] = field(default_factory=dict)
    #: compiled-model cache folder (OpenVINO `cache_dir`, TensorRT engine cache); None = compile every start
    cache_dir: Path | None = None
    #: OpenVINO inference streams: 1 for latency; N to serve N concurrent `predict` calls in parallel
    streams: int = 1
    #: runs on at least this many pixels (N x H x W) shrink the CPU arena afterwards (`DepthSession`)
    release_after_pixels: int = RELEASE_AFTER_PIXELS


def available_cores() -> int:
    """The CPU cores this process may run on (its affinity mask: honours containers pinned to cores)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def resolve_precision(precision: Precision, flags: frozenset[str] | None = None) -> str:
    """`auto` -> "bf16" where the CPU has one of BF16_CPU_FLAGS (where it is several times the fp32
    GEMM rate), else "f32"; explicit values are returned as they are."""
    if precision != "auto":
        return precision
    flags = cpu_flags() if flags is None else flags
    return "bf16" if any(flag in flags for flag in BF16_CPU_FLAGS) else "f32"


def check_model(session: ort.InferenceSession) -> ModelInfo:
    """The contract's I/O check and metadata of an open session; ModelLoadError (one line) if it is broken."""
    try:
        check_io(tensor_specs(session.get_inputs()), tensor_specs(session.get_outputs()))
        return parse_metadata(session.get_modelmeta().custom_metadata_map)
    except ContractError as exc:
        raise ModelLoadError(str(exc)) from exc


class DepthSession:
    """One onnxruntime session of a monoResMatch export. `predict` may be called from several threads."""

    def __init__(
        self,
        session: ort.InferenceSession,
        info: ModelInfo,
        path: Path,
        threads: int,
        precision: str,
        int8: Int8Check | None = None,
        release_after_pixels: int = RELEASE_AFTER_PIXELS,
    ) -> None:
        self._session = session
        self.info = info
        self.path = path
        self.threads = threads
        self.providers: tuple[str, ...] = tuple(session.get_providers())
        #: whether the graph has the optional `uncertainty` output (exports with flip)
        self.has_uncertainty = has_uncertainty(tensor_specs(session.get_outputs()))
        #: the arithmetic: the OpenVINO hint, or "f32" on the plain CPU provider; "int8+<hint>" for an int8
        #: model (what NNCF quantized in int8, the rest at the hint)
        hint = precision if self.provider == OPENVINO_EP else "f32"
        self.precision = f"int8+{hint}" if META_QUANTIZATION in info.metadata else hint
        #: an int8 model's accuracy on this CPU class (`service.engine.cpu.int8_check`); None for a float model
        self.int8 = int8
        #: runs on at least this many pixels shrink the CPU arena back at their end and return the freed heap
        #: pages to the system (`release_freed_memory`, under every entry point; the HTTP route trims once more
        #: after encoding), smaller ones keep it. Why not every run: a kept arena holds the working set of the
        #: network size (the peak is the same either way) and the next run allocates nothing, where a shrunk
        #: one faults it all in again (the cost is in docs/reliability.md). Larger images grow it; shrinking
        #: after them returns that growth.
        self.release_after_pixels = release_after_pixels
        self._keep_arena = ort.RunOptions()
        self._shrink_arena = ort.RunOptions()
        self._shrink_arena.add_run_config_entry("memory.enable_memory_arena_shrinkage", "cpu:0")
        #: seconds of one warm-up inference at the network size (None before `warm_up`): the first estimate of
        #: a request's run time, before any request has been timed
        self.warmup_run_s: float | None = None

    @property
    def ort_session(self) -> ort.InferenceSession:
        """The underlying onnxruntime session (for benchmarks and profiling)."""
        return self._session

    @property
    def provider(self) -> str:
        """The execution provider the graph runs on first (the others take nodes it cannot run)."""
        return self.providers[0]

    def predict(self, image_rgb: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB -> (H, W) float32 disparity in pixels of that image."""
        return self.predict_batch(image_rgb[None])[0]

    def predict_with_uncertainty(self, image_rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(H, W, 3) uint8 RGB -> ((H, W) disparity, (H, W) uncertainty), float32, both in pixels of that
        image, from one run. ValueError if the model has no uncertainty output (`has_uncertainty`)."""
        if not self.has_uncertainty:
            raise ValueError(f"the model has no {UNCERTAINTY_NAME!r} output")
        disp_px, uncertainty_px = self._run(image_rgb[None], [OUTPUT_NAME, UNCERTAINTY_NAME])
        return disp_px[0], uncertainty_px[0]

    def predict_batch(self, images_rgb: np.ndarray) -> np.ndarray:
        """(N, H, W, 3) uint8 RGB -> (N, H, W) float32 disparity in pixels of those images."""
        if self.provider == OPENVINO_EP and len(images_rgb) != 1:  # compiled for N = 1
            return np.stack([self.predict(image) for image in images_rgb])
        (disp_px,) = self._run(images_rgb, [OUTPUT_NAME])
        return disp_px

    def _run(self, images_rgb: np.ndarray, names: Sequence[str]) -> list[np.ndarray]:
        """The outputs `names` for a (N, H, W, 3) uint8 batch, each checked to be (N, H, W), as float32."""
        if images_rgb.dtype != np.uint8 or images_rgb.ndim != 4 or images_rgb.shape[3] != 3:
            raise ValueError(f"expected uint8 (N, H, W, 3), got {images_rgb.dtype} {images_rgb.shape}")
        feeds = {INPUT_NAME: np.ascontiguousarray(images_rgb)}
        batch, height, width = images_rgb.shape[:3]
        large = batch * height * width >= self.release_after_pixels
        outputs = self._session.run(list(names), feeds, self._shrink_arena if large else self._keep_arena)
        if large:
            release_freed_memory()
        for name, output in zip(names, outputs, strict=True):
            if output.shape != images_rgb.shape[:3]:
                raise RuntimeError(f"model returned {name} of shape {output.shape} for {images_rgb.shape}")
        return [np.asarray(output, dtype=np.float32) for output in outputs]

    def warm_up(self, runs: int) -> float:
        """Run `runs` inferences on a fixed random image at the network size; returns the seconds taken."""
        start = time.perf_counter()
        rng = np.random.default_rng(0)
        image = rng.integers(0, 256, size=(self.info.net_height, self.info.net_width, 3), dtype=np.uint8)
        for _ in range(runs):
            self.predict(image)
        elapsed = time.perf_counter() - start
        self.warmup_run_s = elapsed / runs if runs else None
        return elapsed


def _candidates(provider: Provider) -> list[str]:
    """Execution providers to try, in order, for a `provider` setting."""
    available = available_providers()
    if provider == "auto":
        return [CPU_EP] if OPENVINO_EP not in available else [OPENVINO_EP, CPU_EP]
    name = _PROVIDER_NAMES[provider]
    if provider in GPU_CHAINS:
        if name in available:
            return [name, CPU_EP]
        log.warning(
            "provider %r requested but this onnxruntime build has no %s (it offers %s): falling back to %s",
            provider,
            name,
            available,
            CPU_EP,
        )
        return [CPU_EP]
    if name not in available:
        why = f" ({unavailable_reason()})" if name == OPENVINO_EP else ""
        raise ModelLoadError(f"provider {provider!r} requested but onnxruntime offers only {available}{why}")
    return [name]


def session_options(threads: int, config: SessionConfig) -> ort.SessionOptions:
    """The served session's onnxruntime options: `threads` intra-op threads shared out among `config.streams`
    concurrent runs (at least 1 each), sequential, every graph optimisation, no memory pattern,
    `config.session_config`'s entries. Why share them: concurrent runs of one onnxruntime session share its
    intra-op pool, and each run's calling thread works too, so N runs on `threads` pool threads oversubscribe the
    cores (docs/benchmarks.md). Why public: the profiler (`benchmarks.profile`) adds onnxruntime's profiling to
    exactly these."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = max(1, threads // max(1, config.streams))
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # Every request may have its own image size: onnxruntime's memory pattern caches one arena plan per input
    # shape seen twice, so resident memory grew with every repeated size; without it, it stays flat.
    options.enable_mem_pattern = False
    for key, value in config.session_config.items():
        options.add_session_config_entry(key, value)
    return options


def _create(
    path: Path, provider: str, threads: int, precision: str, config: SessionConfig
) -> ort.InferenceSession:
    options = session_options(threads, config)
    if provider == OPENVINO_EP:
        add_openvino(options, _openvino_options(threads, precision, config))
        session = ort.InferenceSession(str(path), sess_options=options)
    else:
        session = ort.InferenceSession(
            str(path), sess_options=options, providers=_provider_chain(provider, config)
        )
    started = session.get_providers()[0]
    # onnxruntime only logs a warning when a provider fails to start (bad options, missing libraries).
    if started != provider and not (provider == TENSORRT_EP and started == CUDA_EP):
        raise RuntimeError(f"{provider} did not initialise (onnxruntime runs {session.get_providers()})")
    if started != provider:
        log.warning("%s did not initialise: running on its fallback %s", provider, started)
    return session


def _openvino_options(threads: int, precision: str, config: SessionConfig) -> dict[str, str]:
    """The OpenVINO plugin's options for `config` (`service.engine.openvino.provider_options`)."""
    return provider_options(threads, precision, config.openvino_options, config.streams, config.cache_dir)


def _provider_chain(provider: str, config: SessionConfig) -> Sequence[str | tuple[str, dict[str, str]]]:
    """What `ort.InferenceSession(providers=...)` gets to run on `provider` (not OpenVINO), the CPU EP last."""
    if provider == TENSORRT_EP:
        trt: dict[str, str] = {}
        if config.cache_dir is not None:
            trt = {"trt_engine_cache_enable": "True", "trt_engine_cache_path": str(config.cache_dir)}
        return [(TENSORRT_EP, trt), CUDA_EP, CPU_EP]
    return [provider, CPU_EP] if provider == CUDA_EP else [CPU_EP]


def _open(
    path: Path, provider: str, threads: int, precision: str, config: SessionConfig, warmup_runs: int
) -> DepthSession:
    start = time.perf_counter()
    session = _create(path, provider, threads, precision, config)
    info = check_model(session)
    int8 = _checked_int8(info)
    depth_session = DepthSession(
        session, info, path, threads, precision, int8, release_after_pixels=config.release_after_pixels
    )
    warm_s = depth_session.warm_up(warmup_runs)
    log.info(
        "loaded %s (%s) on %s (%s), %d threads, in %.2f s (warm-up: %d runs, %.2f s)",
        path,
        info.model_id,
        depth_session.provider,
        depth_session.precision,
        threads,
        time.perf_counter() - start,
        warmup_runs,
        warm_s,
    )
    return depth_session


def open_exact(path: Path, provider: str, config: SessionConfig | None = None) -> DepthSession:
    """`path` on exactly the execution provider `provider` (an EP name: `CPU_EP`, `OPENVINO_EP`, `CUDA_EP`,
    `TENSORRT_EP`), built as `load_session` builds the served session, without its fallback and warm-up.

    Only `config`'s threads (0 = `available_cores`), precision, streams, OpenVINO options, session config entries
    and cache folder are used (its `provider` is not). Why: benchmarks, the export's verification and the ONNX
    evaluation must run the session the service runs, on the provider they name. Raises ModelLoadError (one
    line) for a missing file or a broken contract, RuntimeError when `provider` did not start, onnxruntime's
    own exceptions when it cannot load the graph.
    """
    if not path.is_file():
        raise ModelLoadError(f"model file not found: {path}", f"model file not found: {path.name}")
    config = SessionConfig() if config is None else config
    threads = config.threads or available_cores()
    precision = resolve_precision(config.precision)
    session = _create(path, provider, threads, precision, config)
    return DepthSession(
        session,
        check_model(session),
        path,
        threads,
        precision,
        release_after_pixels=config.release_after_pixels,
    )


def inspect_model(path: Path) -> ModelInfo:
    """The contract check and metadata (`check_model`) of the model at `path`, read on the CPU EP with graph
    optimisations off (nothing is compiled: cheap at any net size). An int8 model (OpenVINO only) cannot be
    read here: use `open_exact(path, OPENVINO_EP)`. Raises ModelLoadError (one line)."""
    if not path.is_file():
        raise ModelLoadError(f"model file not found: {path}", f"model file not found: {path.name}")
    options = ort.SessionOptions()
    options.log_severity_level = 3
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    try:
        session = ort.InferenceSession(str(path), options, providers=[CPU_EP])
    except Exception as exc:  # onnxruntime raises its own exception types (Fail, InvalidProtobuf, ...)
        raise ModelLoadError(f"onnxruntime could not read {path}: {one_line(exc)}") from exc
    return check_model(session)


def _checked_int8(info: ModelInfo) -> Int8Check | None:
    """The int8 check of `info` on this CPU (None: a float model), logged; ModelLoadError where the model is
    known to be less accurate here than it was measured (`Int8Check.refused`)."""
    int8 = model_int8_check(info.metadata, cpu_flags())
    if int8 is None:
        return None
    if int8.refused:
        raise ModelLoadError(f"refusing the int8 model: {int8.reason}")
    (log.info if int8.status == "checked" else log.warning)("int8 %s: %s", int8.status, int8.reason)
    return int8


def one_line(exc: BaseException) -> str:
    """An exception's message on one line (onnxruntime's span several), for a single log line."""
    return " ".join(str(exc).split()) or type(exc).__name__


def load_session(path: Path, config: SessionConfig, warmup_runs: int = 0) -> DepthSession:
    """Open `path` with the configured provider, check the model contract, warm up `warmup_runs` times.

    Raises ModelLoadError with a one-line reason: missing file, not ONNX, contract or metadata violated, or
    no provider could load and run it. Logs a warning when the model is untrained.
    """
    if not path.is_file():
        raise ModelLoadError(f"model file not found: {path}", f"model file not found: {path.name}")
    threads = config.threads or available_cores()
    precision = resolve_precision(config.precision)
    failures: list[str] = []
    short_failures: list[str] = []
    for provider in _candidates(config.provider):
        try:
            depth_session = _open(path, provider, threads, precision, config, warmup_runs)
        except ModelLoadError:
            raise
        except Exception as exc:  # onnxruntime raises its own exception types (Fail, InvalidProtobuf, ...)
            failures.append(f"{provider}: {one_line(exc)}")
            short_failures.append(f"{provider}: {type(exc).__name__}")
            log.warning(
                "could not load %s with %s, trying the next provider: %s", path, provider, one_line(exc)
            )
            continue
        if not depth_session.info.trained:
            log.warning(
                "model %s is UNTRAINED (mrm.trained=false): its depth is meaningless",
                depth_session.info.model_id,
            )
        return depth_session
    why = unavailable_reason()
    if why is not None and any("EPContext" in failure for failure in failures):  # an int8 model
        needs = f"an int8 model (OpenVINO IR) runs on the OpenVINO EP only, and {why}: serve the fp32 export"
        failures.append(needs)
        short_failures.append(needs)
    raise ModelLoadError(
        f"onnxruntime could not load {path}: {'; '.join(failures)}",
        f"onnxruntime could not load {path.name}: {'; '.join(short_failures)} (details in the server log)",
    )
