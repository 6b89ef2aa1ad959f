"""Where the tests expect the OpenVINO EP: Linux x86_64 with an Intel CPU.

The `onnxruntime-ep-openvino` plugin offers a device on Intel CPUs only (`service.engine.openvino`), so on an AMD
CPU the service runs on onnxruntime's CPU EP and int8 models cannot run. Tests of the OpenVINO path are skipped
there with `requires_openvino`; what the service, the export and the image do instead is tested there
(`tests/service/engine/test_no_openvino.py` and the `SERVED_PROVIDER` checks). On an Intel CPU a missing plugin
fails those tests instead of skipping them.
"""

from __future__ import annotations

import platform
import sys

import pytest

from service.contract import CPU_EP, OPENVINO_EP
from service.engine.cpu import cpu_model_name, cpu_vendor
from service.engine.openvino import INTEL_VENDOR
from service.engine.session import resolve_precision

#: Whether the OpenVINO EP must run on this machine.
OPENVINO_EXPECTED = (
    sys.platform == "linux" and platform.machine() == "x86_64" and cpu_vendor() == INTEL_VENDOR
)
#: The provider the service's `auto` runs a float model on here.
SERVED_PROVIDER = OPENVINO_EP if OPENVINO_EXPECTED else CPU_EP
#: The precision the service reports for a float model here: OpenVINO's hint (bf16 where the CPU has it), or f32
#: on the CPU EP, which has no bf16 kernels (an AMD CPU with AVX512-BF16 included).
SERVED_PRECISION = resolve_precision("auto") if OPENVINO_EXPECTED else "f32"
#: Skips a test of the OpenVINO path where the plugin cannot offer a device.
requires_openvino = pytest.mark.skipif(
    not OPENVINO_EXPECTED,
    reason=f"the OpenVINO EP plugin runs on Intel CPUs only (this CPU: {cpu_model_name()}, {cpu_vendor()})",
)
