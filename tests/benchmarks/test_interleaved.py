"""`python -m benchmarks.interleaved` and `python -m benchmarks.int8_isa` on tests/tiny_onnx.py's graph (their
figures mean something only on real exports): the rows come from the measurements; bad input is one line."""

from __future__ import annotations

import json
import statistics
from pathlib import Path

import numpy as np
import pytest

from benchmarks import int8_isa, interleaved
from benchmarks.harness import DEFAULT_FRAME, read_frame
from service.contract import CPU_EP
from tests.conftest import KITTI_LEFT, ModuleDir
from tests.openvino_ep import SERVED_PROVIDER, requires_openvino
from tests.tiny_onnx import tiny_disparity, write_tiny_model


@pytest.fixture(scope="module")
def model(module_dir: ModuleDir) -> Path:
    return write_tiny_model(module_dir("interleaved") / "tiny.onnx", (64, 128), flip=True)


def test_interleaved_rows_and_ratios_come_from_the_samples(model: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "rows.json"
    argv = ["--models", str(model), str(model), "--runs", "3", "--warmup", "1", "--json-out", str(out)]
    assert interleaved.main(argv) == 0
    rows = json.loads(out.read_text())
    assert len(rows) == 2 and rows[0]["ratio_to_first"] == 1.0
    for row in rows:
        assert len(row["samples_s"]) == 3 and row["median_s"] == statistics.median(row["samples_s"])
        assert row["provider"] == SERVED_PROVIDER and row["rel_err_to_first"] == 0.0  # the same model twice
    assert rows[1]["ratio_to_first"] == pytest.approx(rows[1]["median_s"] / rows[0]["median_s"])
    assert "3 interleaved rounds" in capsys.readouterr().out


def test_interleaved_on_the_cpu_provider_against_another_model(model: Path, tmp_path: Path) -> None:
    steeper = write_tiny_model(tmp_path / "steeper.onnx", (64, 128), flip=True, row_step=0.02)
    out = tmp_path / "rows.json"
    argv = ["--models", str(model), str(steeper), "--provider", "cpu", "--runs", "2", "--warmup", "0"]
    assert interleaved.main([*argv, "--json-out", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [row["provider"] for row in rows] == [CPU_EP, CPU_EP] and rows[0]["rel_err_to_first"] == 0.0
    image = read_frame(DEFAULT_FRAME)[None]
    base, other = tiny_disparity(image, row_step=0.01)[0], tiny_disparity(image, row_step=0.02)[0]
    expected = float(np.abs(other.astype(np.float64) - base).mean() / np.abs(base.astype(np.float64)).mean())
    assert rows[1]["rel_err_to_first"] == pytest.approx(expected, rel=1e-4)


@requires_openvino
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
