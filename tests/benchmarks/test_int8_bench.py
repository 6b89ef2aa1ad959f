"""`python -m benchmarks.int8` on tests/tiny_onnx.py's graph in both roles (its int8 figures mean something only
on a real int8 export: tests/export/test_reduced_precision.py): the rows, the ratio and the per-frame errors come
from the measured numbers; a missing model is one line and exit 1."""

from __future__ import annotations

import json
import statistics
from pathlib import Path

import pytest

from benchmarks import int8 as bench
from tests.conftest import ModuleDir
from tests.openvino_ep import requires_openvino
from tests.tiny_onnx import write_tiny_model


@pytest.fixture(scope="module")
def model(module_dir: ModuleDir) -> Path:
    return write_tiny_model(module_dir("int8bench") / "tiny.onnx", (64, 128), flip=True)


@requires_openvino
def test_rows_ratio_and_errors_come_from_the_measurements(model: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "rows.json"
    argv = ["--model", str(model), "--model-int8", str(model), "--runs", "3", "--warmup", "1"]
    assert bench.main([*argv, "--json-out", str(out)]) == 0
    printed = capsys.readouterr().out
    rows = {row["session"]: row for row in json.loads(out.read_text())}
    assert set(rows) == set(bench.SESSIONS)
    baseline = statistics.median(rows["bf16"]["samples_s"])
    for name, row in rows.items():
        assert len(row["samples_s"]) == 3 and row["median_s"] == statistics.median(row["samples_s"])
        assert row["ratio_to_baseline"] == pytest.approx(row["median_s"] / baseline)
        assert set(row["rel_err"]) == {p.name for p in bench.DEFAULT_IMAGES}
        assert all(0 <= value < 0.02 for value in row["rel_err"].values()), row  # the tiny graph in bf16/f32
        assert row["provider"] == "OpenVINOExecutionProvider"
        assert f"{name} " in printed
    assert rows["bf16"]["ratio_to_baseline"] == 1.0
    assert rows["int8-f32"]["precision"] == "f32" and "ratio = median / median of bf16" in printed


def test_a_missing_model_is_one_line(tmp_path: Path, capsys) -> None:
    code = bench.main(
        ["--model", str(tmp_path / "absent.onnx"), "--model-int8", str(tmp_path / "absent.onnx")]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1 and err == [f"{bench.PROG}: error: not found: {tmp_path / 'absent.onnx'}"]
