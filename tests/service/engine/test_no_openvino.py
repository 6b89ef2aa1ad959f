"""What the service says where the OpenVINO EP cannot run (an AMD CPU: the plugin claims Intel CPUs only).

These run on every machine: the CPU's vendor and the plugin's answer are injected where this one differs.
"""

from __future__ import annotations

from pathlib import Path

import pytest

import service.engine.openvino as openvino
import service.engine.session as session
from service.contract import OPENVINO_EP
from service.engine.cpu import cpu_vendor
from service.engine.session import SessionConfig, load_session
from service.errors import ModelLoadError
from tests.openvino_ep import OPENVINO_EXPECTED
from tests.tiny_onnx import write_int8_wrapper

AMD_REASON = "the OpenVINO EP plugin offers no device on this CPU (AMD EPYC, vendor AuthenticAMD)"


def test_the_vendor_comes_from_proc_cpuinfo(tmp_path: Path) -> None:
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nvendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC\n")
    assert cpu_vendor(cpuinfo) == "AuthenticAMD"
    cpuinfo.write_text("processor\t: 0\n")
    assert cpu_vendor(cpuinfo) == "unknown" and cpu_vendor(tmp_path / "absent") == "unknown"


def test_the_reason_names_the_cpu_and_the_plugins_rule(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(openvino, "cpu_vendor", lambda: "AuthenticAMD")
    monkeypatch.setattr(openvino, "cpu_model_name", lambda: "AMD EPYC")
    assert openvino._no_device_reason() == AMD_REASON + ": it runs on Intel CPUs only"
    monkeypatch.setattr(openvino, "cpu_vendor", lambda: openvino.INTEL_VENDOR)
    assert "offers no CPU device" in openvino._no_device_reason()


def test_the_reason_is_none_exactly_where_openvino_runs() -> None:
    assert (openvino.unavailable_reason() is None) == (OPENVINO_EP in openvino.available_providers())
    assert (openvino.unavailable_reason() is None) == OPENVINO_EXPECTED


def test_an_int8_model_without_openvino_says_what_is_missing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(session, "unavailable_reason", lambda: AMD_REASON)
    with pytest.raises(ModelLoadError) as raised:
        load_session(write_int8_wrapper(tmp_path / "m.onnx"), SessionConfig(provider="cpu"))
    message = raised.value.detail  # uncut (the log's and the CLI's line)
    assert "\n" not in message and "EPContext" in message
    assert message.endswith(f"runs on the OpenVINO EP only, and {AMD_REASON}: serve the fp32 export")
    assert "serve the fp32 export" in raised.value.public_detail


def test_a_float_model_that_fails_gets_no_openvino_note(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(session, "unavailable_reason", lambda: AMD_REASON)
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(b"not an onnx model")
    with pytest.raises(ModelLoadError) as raised:
        load_session(broken, SessionConfig(provider="cpu"))
    assert "OpenVINO EP only" not in str(raised.value)
