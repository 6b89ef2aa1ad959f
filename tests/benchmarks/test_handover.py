"""`python -m benchmarks.handover` on tests/tiny_onnx.py's graph (its figures mean something only on real
exports): every case is timed each round, the first is the base, and bad input is one line."""

from __future__ import annotations

from pathlib import Path

import pytest

from benchmarks import handover
from tests.conftest import ModuleDir
from tests.tiny_onnx import write_tiny_model


@pytest.fixture(scope="module")
def model(module_dir: ModuleDir) -> Path:
    return write_tiny_model(module_dir("handover") / "tiny.onnx", (64, 128), flip=True)


def test_every_case_is_timed_each_round(model: Path) -> None:
    samples, pause_cpu_s = handover.time_cases(model, handover.DEFAULT_FRAME, runs=2, pause_s=0.01)
    assert list(samples) == list(handover.CASES)
    assert all(len(values) == 2 and min(values) > 0 for values in samples.values())
    assert pause_cpu_s >= 0


def test_the_table_has_a_row_per_case_against_the_first(model: Path, capsys) -> None:
    assert handover.main(["--model", str(model), "--runs", "2", "--pause-s", "0.01"]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = {line[:24].strip(): line.split() for line in lines[1:5]}
    assert list(rows) == list(handover.CASES)
    assert rows["right after A"][-1] == "1.000"
    assert lines[5].startswith("2 rounds; pause 0.010 s")


def test_a_missing_model_is_one_line(capsys) -> None:
    assert handover.main(["--model", "missing.onnx"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not found: missing.onnx" in err


@pytest.mark.parametrize("argv", [["--runs", "0"], ["--pause-s", "0"]])
def test_bad_arguments_are_one_line(model: Path, argv: list[str], capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        handover.main(["--model", str(model), *argv])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--runs must be >= 1 and --pause-s > 0" in err
