"""`python -m benchmarks.ray_throughput`: the table's ratio is the medians'
quotient over the local engine's, bad arguments exit 2 (a full run, Ray actors and all, is the benchmark's)."""

from __future__ import annotations

import statistics

import pytest

from benchmarks import ray_throughput as bench


def test_the_ratio_is_the_medians_quotient() -> None:
    rates = {bench.LOCAL: [2.0, 4.0, 3.0], "ray --actors 2": [1.0, 1.5, 0.5]}
    table = bench.format_table(rates, 12).splitlines()
    assert table[0].startswith("12 frames per round, 3 rounds")
    ratio = statistics.median(rates["ray --actors 2"]) / statistics.median(rates[bench.LOCAL])
    assert table[-1].split()[3:5] == ["1.00", f"{ratio:.2f}"]


@pytest.mark.parametrize("flag", ["--copies", "--rounds", "--actors"])
def test_a_count_below_one_exits_2(flag: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exited:
        bench.main(["--model", "m.onnx", flag, "0"])
    assert exited.value.code == 2
    assert "must be at least 1" in capsys.readouterr().err
