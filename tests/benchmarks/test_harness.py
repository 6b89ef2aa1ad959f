"""`benchmarks.harness`: the statistics every benchmark reports, the packaged frames and the machine's line."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from benchmarks import harness
from service.engine.cpu import ISA_FLAGS, cpu_class, cpu_flags, cpu_model_name
from tests.conftest import KITTI_LEFT


def test_percentile_is_nearest_rank() -> None:
    samples = [float(v) for v in range(1, 21)]
    assert harness.percentile(samples, 95) == 19.0
    assert harness.percentile(samples, 50) == 10.0
    assert harness.percentile([3.0, 1.0, 2.0], 95) == 3.0
    with pytest.raises(ValueError):
        harness.percentile([], 50)


def test_relative_error_known_answer() -> None:
    ref = np.array([[1.0, 3.0], [2.0, 2.0]], np.float32)  # mean |ref| = 2
    disp = ref + np.array([[0.1, -0.3], [0.0, 0.2]], np.float32)  # mean |diff| = 0.15
    rel, max_abs = harness.relative_error(disp, ref)
    assert rel == pytest.approx(0.075, rel=1e-6)
    assert max_abs == pytest.approx(0.3, rel=1e-6)
    assert harness.relative_error(np.zeros(3), np.zeros(3)) == (0.0, 0.0)
    assert math.isinf(harness.relative_error(np.ones(3), np.zeros(3))[0])


def test_the_default_frame_is_package_data_and_decodes_as_the_service_does() -> None:
    from service.maps.codec import decode_image

    assert "tests" not in harness.DEFAULT_FRAME.parts
    assert harness.DEFAULT_FRAME.read_bytes() == KITTI_LEFT.read_bytes()
    rgb = harness.read_frame(harness.DEFAULT_FRAME)
    assert rgb.shape == (375, 1242, 3) and rgb.dtype == np.uint8
    assert np.array_equal(rgb, decode_image(KITTI_LEFT.read_bytes(), max_pixels=10**8))
    assert len(harness.packaged_frames()) == 4 and harness.packaged_frames()[0] == harness.DEFAULT_FRAME


def test_an_unreadable_frame_is_a_one_line_cli_error(tmp_path: Path) -> None:
    bad = tmp_path / "not-an-image.png"
    bad.write_bytes(b"plain text")
    with pytest.raises(harness.CliError, match="cannot read image") as exc:
        harness.read_frame(bad)
    assert "\n" not in str(exc.value)


def test_machine_line_names_the_cpu_and_the_isa_flags_it_has(tmp_path: Path) -> None:
    cpuinfo = tmp_path / "cpuinfo"
    cpuinfo.write_text("processor\t: 0\nmodel name\t: Test CPU 9000\nflags\t\t: fpu avx512f amx_bf16\n")
    assert cpu_model_name(cpuinfo) == "Test CPU 9000"
    machine = harness.machine_info()
    assert set(machine["isa"]) <= set(ISA_FLAGS) and machine["class"] == cpu_class(cpu_flags())
    fake = {**machine, "cpu": "Test CPU 9000", "class": "avx512", "isa": ["avx512f", "amx_bf16"]}
    line = harness.describe_machine(fake)
    assert line.startswith("machine: Test CPU 9000, ") and "class avx512, ISA avx512f, amx_bf16;" in line


def test_engine_rows_run_the_served_session(tmp_path: Path) -> None:
    from service.contract import CPU_EP
    from tests.tiny_onnx import write_tiny_model

    model = write_tiny_model(tmp_path / "tiny.onnx", (64, 128), flip=True)
    config = harness.EngineConfig(CPU_EP, "f32", 1)
    session = harness.open_engine(model, config)
    assert (session.provider, session.threads, session.precision) == (CPU_EP, 1, "f32")
    assert config.describe() == "CPU f32, 1 threads, 1 streams"
    assert session.predict(harness.read_frame(harness.DEFAULT_FRAME)).shape == (375, 1242)


def test_interleaved_timing_takes_the_second_call_of_each_pair() -> None:
    # Each side runs twice in a row and only the second call is timed, so a timed call follows one of its own
    # (as a request in a stream does), never the other side's.
    calls: list[str] = []
    slow = {"served": 0.02, "local": 0.0}

    def call(name: str) -> Callable[[], str]:
        def run() -> str:
            calls.append(name)
            time.sleep(slow[name] if len(calls) % 2 else 0.0)  # the first of each pair is slow
            return f"{name}{len(calls)}"

        return run

    served, local, out = harness.time_interleaved(call("served"), call("local"), warmup=1, runs=3, threads=1)
    assert calls == ["served", "local"] + ["served", "served", "local", "local"] * 3
    assert out == "served12"  # the last timed served call's output
    assert len(served.samples_s) == len(local.samples_s) == 3
    assert max(served.samples_s) < 0.02 <= served.first_s
