"""`python -m benchmarks.codec` on tests/tiny_onnx.py's graph: one row per step, the sizes are those of the real
encoders' outputs, the ratio column is each median over its Pillow baseline's (decoder or encoder); a missing
image is one line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks import codec as bench
from service.maps.codec import encode_png16
from tests.conftest import KITTI_LEFT, ModuleDir
from tests.tiny_onnx import write_tiny_model


@pytest.fixture(scope="module")
def model(module_dir: ModuleDir) -> Path:
    return write_tiny_model(module_dir("codec") / "tiny.onnx", (64, 128), flip=True)


def test_every_step_is_measured_and_sized(model: Path) -> None:
    upload = KITTI_LEFT.read_bytes()
    disp = np.linspace(1, 40, 375 * 1242, dtype=np.float32).reshape(375, 1242)
    figures = bench.measure(bench.steps(upload, disp), runs=2)
    assert list(figures) == ["decode", bench.DECODE_BASELINE, "png16 isal", "png16 zlib", bench.BASELINE]
    assert figures["decode"][1] == 0 and figures["png16 isal"][1] == len(encode_png16(disp))
    assert all(seconds > 0 for seconds, _ in figures.values())
    table = bench.format_table(figures, 2).splitlines()
    decode = figures["decode"][0] / figures[bench.DECODE_BASELINE][0]
    assert table[1].split()[-3:] == [f"{decode:.2f}x", "decode", "pillow"]
    encode = figures["png16 isal"][0] / figures[bench.BASELINE][0]
    assert table[3].split()[-3:] == [f"{encode:.2f}x", "pillow", "png"]


def test_cli_prints_the_table(model: Path, capsys) -> None:
    assert bench.main(["--model", str(model), "--runs", "2"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 6 and lines[1].startswith("decode")


def test_missing_image_is_one_line(model: Path, tmp_path: Path, capsys) -> None:
    assert bench.main(["--model", str(model), "--image", str(tmp_path / "no.png")]) == 1
    assert capsys.readouterr().err.strip() == f"{bench.PROG}: error: image not found: {tmp_path / 'no.png'}"
