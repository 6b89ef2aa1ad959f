"""The GPU settings (`MRM_PROVIDER=cuda|tensorrt`) on a machine without a GPU: the provider chain each setting
asks onnxruntime for, the fallback to the CPU provider with its one warning line, and what /v1/model then
says. Real onnxruntime sessions on tests/tiny_onnx.py's graph; where the onnxruntime build has no CUDA EP
(mainline onnxruntime with the OpenVINO plugin here), the "available but fails to start" case is made by listing the CUDA EP as
available: onnxruntime is then really asked for it and really starts without it."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import onnxruntime as ort
import pytest
import tomllib

from service.contract import CPU_EP, CUDA_EP, TENSORRT_EP
from service.engine import session as session_module
from service.engine.session import GPU_CHAINS, SessionConfig, load_session
from service.settings import PROVIDERS, Settings
from tests.conftest import REPO
from tests.service.conftest import start_server

HAS_CUDA = CUDA_EP in ort.get_available_providers()


def _warnings(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]


def test_every_setting_maps_to_its_provider_chain(tmp_path: Path) -> None:
    config = SessionConfig(cache_dir=tmp_path)
    chain = session_module._provider_chain
    assert chain(CPU_EP, config) == [CPU_EP]
    assert chain(CUDA_EP, config) == [CUDA_EP, CPU_EP]
    trt, cuda, cpu = chain(TENSORRT_EP, config)
    assert (trt[0], cuda, cpu) == (TENSORRT_EP, CUDA_EP, CPU_EP)
    assert trt[1] == {"trt_engine_cache_enable": "True", "trt_engine_cache_path": str(tmp_path)}
    openvino = json.loads(session_module._openvino_options(2, "bf16", config)["load_config"])["CPU"]
    assert openvino["CACHE_DIR"] == str(tmp_path)
    assert "CACHE_DIR" not in session_module._openvino_options(2, "bf16", SessionConfig())["load_config"]
    assert GPU_CHAINS == {"cuda": (CUDA_EP,), "tensorrt": (TENSORRT_EP, CUDA_EP)}
    assert set(PROVIDERS) == {"auto", "cpu", "openvino", "cuda", "tensorrt"}
    assert Settings(provider="tensorrt").provider == "tensorrt"


@pytest.mark.parametrize("provider", ["cuda", "tensorrt"])
def test_absent_gpu_provider_falls_back_to_cpu_with_one_warning(
    provider: str, model_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    name = session_module._PROVIDER_NAMES[provider]
    available = [p for p in ort.get_available_providers() if p not in (CUDA_EP, TENSORRT_EP)]
    monkeypatch.setattr(ort, "get_available_providers", lambda: available)
    caplog.set_level(logging.WARNING, logger="service")
    session = load_session(model_path, SessionConfig(provider=provider), warmup_runs=1)  # type: ignore[arg-type]
    assert session.providers == (CPU_EP,)
    (line,) = [w for w in _warnings(caplog) if "UNTRAINED" not in w]
    assert f"no {name}" in line and f"falling back to {CPU_EP}" in line


def test_gpu_provider_that_fails_to_start_falls_back_to_cpu_with_one_warning(
    model_path: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    if HAS_CUDA:  # a CUDA build: a device that does not exist makes the CUDA EP fail to start
        monkeypatch.setattr(
            session_module, "_provider_chain", lambda *_: [(CUDA_EP, {"device_id": "999"}), CPU_EP]
        )
    else:  # listed as available, onnxruntime is asked for it and starts without it
        real = ort.get_available_providers()
        monkeypatch.setattr(ort, "get_available_providers", lambda: [CUDA_EP, *real])
    caplog.set_level(logging.WARNING, logger="service")
    session = load_session(model_path, SessionConfig(provider="cuda"), warmup_runs=1)
    assert session.providers == (CPU_EP,)
    (line,) = [w for w in _warnings(caplog) if "UNTRAINED" not in w]
    assert f"with {CUDA_EP}, trying the next provider" in line
    assert HAS_CUDA or "did not initialise" in line
    assert "\n" not in line


def test_serve_gpu_extra_is_serve_with_onnxruntime_gpu() -> None:
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    gpu, serve = extras["serve-gpu"], extras["serve"]
    assert [d for d in gpu if not d.startswith("onnxruntime")] == [
        d for d in serve if not d.startswith("onnxruntime")
    ]
    assert [d for d in gpu if d.startswith("onnxruntime")] == ["onnxruntime-gpu>=1.20"]


def test_server_reports_the_cpu_provider_after_a_gpu_fallback(tmp_path: Path, model_path: Path) -> None:
    proc = start_server(tmp_path, "--model", str(model_path), env={"MRM_PROVIDER": "tensorrt"})
    try:
        proc.wait_until("/readyz", 200)
        info = proc.wait_until("/v1/model", 200).json()
    finally:
        proc.stop()
    fallbacks = [line for line in proc.log().splitlines() if "falling back to" in line]
    if HAS_CUDA and info["provider"] != CPU_EP:  # a GPU machine: TensorRT, or CUDA behind it, runs
        assert info["provider"] in (TENSORRT_EP, CUDA_EP) and not fallbacks
        return
    assert (info["provider"], info["providers"]) == (CPU_EP, [CPU_EP])
    assert len(fallbacks) == 1 and "WARNING" in fallbacks[0] and TENSORRT_EP in fallbacks[0]
