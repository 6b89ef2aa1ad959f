"""`python -m benchmarks.int8_conv` on a small size: one row per input channel count, each a real onnxruntime
session of a QDQ graph that it fuses into a `QLinearConv`, the ratio column against 4 channels; bad sizes are one
line, exit 2."""

from __future__ import annotations

import onnx
import onnxruntime as ort
import pytest

from benchmarks import int8_conv as bench


def test_every_channel_count_is_timed_against_four(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench.main(["--height", "8", "--width", "16", "--out-channels", "8", "--runs", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = {int(line.split()[0]): line.split() for line in lines[2:]}
    assert list(rows) == list(bench.CHANNELS)
    assert rows[bench.BASELINE][2] == "1.00x" and all(float(row[1]) > 0 for row in rows.values())


def test_the_timed_graph_runs_as_one_int8_convolution(tmp_path) -> None:  # type: ignore[no-untyped-def]
    options = ort.SessionOptions()
    options.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    ort.InferenceSession(bench.qdq_conv(2, 8, 8, 16), options, providers=["CPUExecutionProvider"])
    ops = [node.op_type for node in onnx.load(options.optimized_model_filepath).graph.node]
    assert "QLinearConv" in ops and "Conv" not in ops


def test_a_size_below_one_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_info:
        bench.main(["--height", "0"])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "must be at least 1" in err


def test_chosen_counts_are_timed_against_the_chosen_baseline(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["--height", "8", "--width", "16", "--out-channels", "8", "--runs", "2"]
    assert bench.main([*argv, "--channels", "41,48", "--baseline", "41"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[1].split()[-1] == "41"
    rows = {int(line.split()[0]): line.split() for line in lines[2:]}
    assert list(rows) == [41, 48] and rows[41][2] == "1.00x"


@pytest.mark.parametrize(
    ("extra", "reason"),
    [(["--channels", "4,x"], "--channels"), (["--baseline", "5"], "--baseline 5 is not one of --channels")],
)
def test_bad_counts_are_one_line(capsys: pytest.CaptureFixture[str], extra: list[str], reason: str) -> None:
    with pytest.raises(SystemExit) as exit_info:
        bench.main(extra)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and reason in err
