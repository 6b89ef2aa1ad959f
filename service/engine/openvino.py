"""OpenVINO on mainline onnxruntime: the `onnxruntime-ep-openvino` plugin execution provider.

The plugin is a shared library that onnxruntime loads at run time (`register_execution_provider_library`, once
per process); a session gets it through `SessionOptions.add_provider_for_devices` with the plugin's CPU device,
not through `InferenceSession(providers=...)`, and onnxruntime appends its CPU EP for what the plugin cannot run.
The plugin reads the CPU settings only from `load_config` (it ignores the `device_type`, `num_of_threads` and
`num_streams` provider options), so that is where `provider_options` puts threads, streams, precision and cache.

Why the plugin and not the onnxruntime-openvino build: it carries a newer OpenVINO (2026.4, not 2025.4), which
reads OpenVINO IR, so the int8 model NNCF writes (an IR wrapped in an EPContext node, `export.quantize`) runs
through onnxruntime; and it is mainline `onnxruntime`, the package users expect.

The plugin claims Intel hardware only (its factory skips a device whose vendor is not Intel's), so on an AMD
CPU it loads but offers no device: the service then runs on onnxruntime's CPU EP (the fp32 graph, or the
onnxruntime QDQ int8 model), and an NNCF int8 model, an OpenVINO IR, cannot run (`unavailable_reason` says why, in
the log and in every error that follows from it).

Batch fixed to 1 (`reshape_input`; H and W stay dynamic): with a dynamic batch OpenVINO picks shape-agnostic
kernels, markedly slower. The service infers one image per call anyway.
"""

from __future__ import annotations

import functools
import json
import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import onnxruntime as ort

from service.contract import INPUT_NAME, OPENVINO_EP
from service.engine.cpu import cpu_model_name, cpu_vendor

log = logging.getLogger(__name__)

#: Largest image side the OpenVINO EP compiles for (JPEG's limit; the service's max_pixels caps the area).
MAX_SIDE = 65535
#: The plugin's `ep_metadata["ov_device"]` of the CPU.
CPU_DEVICE = "CPU"
#: /proc/cpuinfo `vendor_id` of the only CPUs the plugin offers a device for.
INTEL_VENDOR = "GenuineIntel"


@functools.cache
def plugin_devices() -> tuple[Any, ...]:
    """The plugin's CPU devices (`onnxruntime.OrtEpDevice`), registering the plugin on the first call; empty
    when the plugin is not installed or does not load (logged once)."""
    try:
        import onnxruntime_ep_openvino as plugin
    except ImportError:
        return ()
    try:
        ort.register_execution_provider_library(OPENVINO_EP, plugin.get_library_path())
    except Exception as exc:  # onnxruntime raises its own types for a library it cannot load
        log.warning("the OpenVINO EP plugin did not load: %s", " ".join(str(exc).split()))
        return ()
    devices = tuple(
        device
        for device in ort.get_ep_devices()
        if device.ep_name == OPENVINO_EP and device.ep_metadata.get("ov_device") == CPU_DEVICE
    )
    if not devices:
        log.warning("%s: running on onnxruntime's CPU EP", _no_device_reason())
    return devices


def unavailable_reason() -> str | None:
    """Why the OpenVINO EP cannot run here, in one sentence; None where it can."""
    try:
        import onnxruntime_ep_openvino  # noqa: F401
    except ImportError:
        return "the OpenVINO EP plugin (pip package onnxruntime-ep-openvino) is not installed"
    return None if plugin_devices() else _no_device_reason()


def _no_device_reason() -> str:
    """Why the plugin, loaded, offers no CPU device."""
    vendor = cpu_vendor()
    if vendor != INTEL_VENDOR:
        return (
            f"the OpenVINO EP plugin offers no device on this CPU ({cpu_model_name()}, vendor {vendor}): it "
            "runs on Intel CPUs only"
        )
    return "the OpenVINO EP plugin offers no CPU device (its load warning above says why)"


def available_providers() -> list[str]:
    """onnxruntime's execution providers, OpenVINO first where the plugin is installed and loads."""
    names = list(ort.get_available_providers())
    if plugin_devices() and OPENVINO_EP not in names:
        names.insert(0, OPENVINO_EP)
    return names


def provider_options(
    threads: int,
    precision: str,
    overrides: Mapping[str, str] | None = None,
    streams: int = 1,
    cache_dir: Path | None = None,
) -> dict[str, str]:
    """The plugin's options as the service (and `mrm-bench`, `mrm-export`) use them: `threads` threads shared
    by `streams` streams (1 = latency), OpenVINO's INFERENCE_PRECISION_HINT `precision` ("bf16", "f32"), the
    compiled-model cache in `cache_dir` (None = none), batch fixed to 1; `overrides` last."""
    cpu_config = {
        "INFERENCE_PRECISION_HINT": precision,
        "INFERENCE_NUM_THREADS": str(threads),
        "NUM_STREAMS": str(streams),
    }
    if cache_dir is not None:
        cpu_config["CACHE_DIR"] = str(cache_dir)
    options = {
        "load_config": json.dumps({CPU_DEVICE: cpu_config}),
        "reshape_input": f"{INPUT_NAME}[1,1..{MAX_SIDE},1..{MAX_SIDE},3]",
    }
    options.update(overrides or {})
    return options


def add_openvino(options: ort.SessionOptions, plugin_options: Mapping[str, str]) -> None:
    """Make sessions created with `options` run on the plugin's CPU device with `plugin_options`.

    RuntimeError (one line) when the plugin is not installed or did not load."""
    devices = plugin_devices()
    if not devices:
        raise RuntimeError(unavailable_reason() or "the OpenVINO EP plugin is not available")
    options.add_provider_for_devices(list(devices), dict(plugin_options))
