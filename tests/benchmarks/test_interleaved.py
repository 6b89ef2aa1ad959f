"""`python -m benchmarks.interleaved` and `python -m benchmarks.int8_isa` on tests/tiny_onnx.py's graph (their
figures mean something only on real exports): the rows come from the measurements; bad input is one line."""

from __future__ import annotations

import json
import statistics
from pathlib import Path

import pytest

from benchmarks import int8_isa, interleaved
from tests.conftest import KITTI_LEFT
from tests.tiny_onnx import write_tiny_model


@pytest.fixture(scope="module")
def model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_tiny_model(tmp_path_factory.mktemp("interleaved") / "tiny.onnx", (64, 128), flip=True)


def test_interleaved_rows_and_ratios_come_from_the_samples(model: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "rows.json"
    argv = ["--models", str(model), str(model), "--runs", "3", "--warmup", "1", "--json-out", str(out)]
    assert interleaved.main(argv) == 0
    rows = json.loads(out.read_text())
    assert len(rows) == 2 and rows[0]["ratio_to_first"] == 1.0
    for row in rows:
        assert len(row["samples_s"]) == 3 and row["median_s"] == statistics.median(row["samples_s"])
    assert rows[1]["ratio_to_first"] == pytest.approx(rows[1]["median_s"] / rows[0]["median_s"])
    assert "3 interleaved rounds" in capsys.readouterr().out


def test_int8_isa_runs_each_cap_in_its_own_process(model: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "isa.json"
    argv = ["--model", str(model), "--models-int8", str(model), "--images", str(KITTI_LEFT)]
    assert int8_isa.main([*argv, "--caps", "none,AVX512_CORE", "--json-out", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert set(rows) == {"none", "AVX512_CORE"}
    assert rows["AVX512_CORE"][str(model)]["precision"] == "f32"  # what a CPU without bf16 resolves to
    for by_model in rows.values():
        row = by_model[str(model)]
        assert 0 <= row["mean"] <= row["worst"] < 0.02, row  # the tiny graph, float on OpenVINO


def test_missing_models_are_one_line(tmp_path: Path, capsys) -> None:
    absent = tmp_path / "absent.onnx"
    assert interleaved.main(["--models", str(absent)]) == 1
    assert int8_isa.main(["--model", str(absent), "--models-int8", str(absent)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        f"{interleaved.PROG}: error: not found: {absent}",
        f"{int8_isa.PROG}: error: not found: {absent}",
    ]
