"""`python -m benchmarks.throughput` on tests/tiny_onnx.py's graph: both modes run over the real frames, the
table's ratio is the medians' quotient; bad arguments exit 2."""

from __future__ import annotations

import statistics
from pathlib import Path

import pytest

from benchmarks import throughput as bench
from tests.conftest import ModuleDir
from tests.tiny_onnx import write_tiny_model


@pytest.fixture(scope="module")
def model(module_dir: ModuleDir) -> Path:
    return write_tiny_model(module_dir("throughput") / "tiny.onnx", (64, 128), flip=True)


def test_both_modes_run_every_frame_and_the_ratio_is_the_medians(model: Path, tmp_path: Path) -> None:
    frames = bench.copy_frames(tmp_path, 1)
    assert [p.read_bytes() for p in frames] == [p.read_bytes() for p in bench.FRAMES]
    rates, configs = bench.images_per_s(model, frames, (1, 2), rounds=2)
    assert set(rates) == {1, 2} and all(len(v) == 2 and min(v) > 0 for v in rates.values())
    assert [configs[jobs].streams for jobs in (1, 2)] == [1, 2]
    table = bench.format_table(rates, len(frames), configs)
    ratio = statistics.median(rates[2]) / statistics.median(rates[1])
    assert (
        f"{ratio:6.2f}" in table.splitlines()[-1]
        and f"{len(bench.FRAMES)} frames per round, 2 rounds" in table
    )
    assert all(configs[jobs].describe() in table for jobs in (1, 2))


def test_jobs_one_is_refused(model: Path, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        bench.main(["--model", str(model), "--jobs", "1"])
    assert exc.value.code == 2 and "--jobs at least 2" in capsys.readouterr().err
