"""`service.engine.cpu`: the CPU class from /proc/cpuinfo flags, and the int8 check at load: a real session of
tests/tiny_onnx.py's model tagged as int8, with the CPU flags injected where the session reads them."""

from __future__ import annotations

import logging
from pathlib import Path

import onnx
import pytest

from service.contract import META_INT8_CPU_CLASS, META_INT8_OVERFLOW_FIX, META_QUANTIZATION
from service.engine.cpu import cpu_class, cpu_flags, cpu_model_name, describe_cpu, int8_check
from service.engine.session import SessionConfig, load_session
from service.errors import ModelLoadError

AMX = frozenset({"avx2", "avx512f", "avx512bw", "avx512_vnni", "avx512_bf16", "amx_bf16", "amx_int8"})
SKYLAKE = frozenset({"avx2", "avx512f", "avx512bw", "avx512dq"})
CASCADE_LAKE = frozenset({"avx2", "avx512f", "avx512bw", "avx512_vnni"})
ALDER_LAKE = frozenset({"avx2", "avx_vnni"})


def test_class_from_flags_best_first() -> None:
    assert cpu_class(AMX) == "amx"
    assert cpu_class(CASCADE_LAKE) == "avx512_vnni"
    assert cpu_class(ALDER_LAKE) == "avx_vnni"
    assert cpu_class(SKYLAKE) == "avx512"
    assert cpu_class(frozenset({"avx2", "fma"})) == "avx2"
    assert cpu_class(frozenset()) == "other"


def test_model_name_and_description_from_cpuinfo(tmp_path: Path) -> None:
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text(
        "processor\t: 0\nmodel name\t: Intel(R) Xeon(R) Gold 6130\nflags\t\t: fpu avx2 avx512f avx512bw\n"
    )
    assert cpu_flags(cpuinfo) == frozenset({"fpu", "avx2", "avx512f", "avx512bw"})
    assert cpu_model_name(cpuinfo) == "Intel(R) Xeon(R) Gold 6130"
    assert (
        describe_cpu(cpu_flags(cpuinfo), cpuinfo)
        == "Intel(R) Xeon(R) Gold 6130; class avx512 (avx512bw avx512f avx2)"
    )
    assert cpu_model_name(tmp_path / "absent") == "unknown CPU"


@pytest.mark.parametrize(
    ("checked_on", "fix", "flags", "status"),
    [
        ("amx", "first_layer", AMX, "checked"),
        ("amx", "first_layer", CASCADE_LAKE, "equivalent"),  # exact int8 dot products on both
        ("amx", "first_layer", SKYLAKE, "worse"),  # measured exact, saturating 16-bit sums here
        ("amx", "disable", frozenset({"avx2"}), "worse"),
        ("avx512_vnni", "disable", frozenset({"avx2"}), "worse"),  # an 8-bit QDQ model on an AVX2 CPU
        ("avx512_vnni", "enable", frozenset({"avx2"}), "equivalent"),  # a 7-bit one
        ("amx", "enable", SKYLAKE, "equivalent"),  # 7-bit weights: the 16-bit sums cannot saturate
        ("avx512", "first_layer", AMX, "equivalent"),  # measured on the worse class
        (None, "first_layer", AMX, "unrecorded"),
    ],
)
def test_int8_check(checked_on: str | None, fix: str, flags: frozenset[str], status: str) -> None:
    check = int8_check(checked_on, fix, flags)
    assert check.status == status and check.refused == (status == "worse")
    assert check.here == cpu_class(flags) and check.checked_on == checked_on
    assert check.here in check.reason


def _int8_tagged(model_path: Path, out: Path, checked_on: str | None, fix: str = "first_layer") -> Path:
    """The tiny model with an int8 export's metadata (it stays float: the check reads only the metadata)."""
    model = onnx.load(str(model_path))
    model.metadata_props.add(key=META_QUANTIZATION, value="int8 test tag")
    if checked_on is not None:
        model.metadata_props.add(key=META_INT8_CPU_CLASS, value=checked_on)
    model.metadata_props.add(key=META_INT8_OVERFLOW_FIX, value=fix)
    onnx.save(model, str(out))
    return out


def test_an_int8_model_measured_with_vnni_is_refused_without_it(
    model_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = _int8_tagged(model_path, tmp_path / "int8.onnx", "amx")
    monkeypatch.setattr("service.engine.session.cpu_flags", lambda: SKYLAKE)
    with pytest.raises(
        ModelLoadError, match=r"refusing the int8 model: .*measured on amx.*this CPU \(avx512\)"
    ):
        load_session(path, SessionConfig(provider="cpu"))
    monkeypatch.setattr("service.engine.session.cpu_flags", lambda: AMX)
    session = load_session(path, SessionConfig(provider="cpu"))
    assert session.int8 is not None and session.int8.status == "checked"


def test_an_unrecorded_int8_model_loads_with_a_warning(
    model_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    path = _int8_tagged(model_path, tmp_path / "legacy.onnx", None)
    monkeypatch.setattr("service.engine.session.cpu_flags", lambda: SKYLAKE)
    with caplog.at_level(logging.WARNING, logger="service.engine.session"):
        session = load_session(path, SessionConfig(provider="cpu"))
    assert session.int8 is not None and session.int8.status == "unrecorded"
    assert any("int8 unrecorded" in record.getMessage() for record in caplog.records)


def test_a_float_model_has_no_int8_check(model_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("service.engine.session.cpu_flags", lambda: SKYLAKE)
    assert load_session(model_path, SessionConfig(provider="cpu")).int8 is None
