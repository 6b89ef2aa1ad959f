"""GET /v1/model's int8 fields, through Starlette's TestClient on tests/tiny_onnx.py's model: None for a float
model; for an int8-tagged one, the class it was measured on and how this CPU (flags injected) relates to it."""

from __future__ import annotations

from pathlib import Path

import onnx
import pytest
from fastapi.testclient import TestClient

from service.contract import META_INT8_CPU_CLASS, META_INT8_OVERFLOW_FIX, META_QUANTIZATION
from service.http.app import create_app
from service.settings import Settings
from tests.service.conftest import wait_ready

VNNI = frozenset({"avx2", "avx512f", "avx512bw", "avx512_vnni"})


def _model_json(path: Path) -> dict[str, object]:
    with TestClient(create_app(Settings(model_path=path, provider="cpu"))) as client:
        wait_ready(client)
        return client.get("/v1/model").json()


def test_float_model_has_no_int8_fields(model_path: Path) -> None:
    info = _model_json(model_path)
    assert (info["int8_status"], info["int8_checked_on"], info["int8_reason"]) == (None, None, None)


def test_int8_model_reports_where_it_was_checked(
    model_path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    model = onnx.load(str(model_path))
    for key, value in (
        (META_QUANTIZATION, "int8 test tag"),
        (META_INT8_CPU_CLASS, "amx"),
        (META_INT8_OVERFLOW_FIX, "enable"),
    ):
        model.metadata_props.add(key=key, value=value)
    onnx.save(model, str(tmp_path / "int8.onnx"))
    monkeypatch.setattr("service.engine.session.cpu_flags", lambda: VNNI)
    info = _model_json(tmp_path / "int8.onnx")
    assert info["int8_status"] == "equivalent" and info["int8_checked_on"] == "amx"
    assert "avx512_vnni" in str(info["int8_reason"])
