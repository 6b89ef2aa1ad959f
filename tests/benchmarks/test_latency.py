"""`mrm-bench` (benchmarks/latency.py): structure of its table and JSON, and that every derived figure comes from the
measured numbers. A stand-in graph with the export's contract (tests/tiny_onnx.py without its row ramp:
disparity = 0.1 * mean over RGB + 1, or + 1.5 with flip, so the two variants differ; `mrm.*` metadata for a
64x128 net) keeps this fast; the real graph's accuracy is tests/export/test_reduced_precision.py.
"""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks import latency as bench
from service.engine.cpu import cpu_flags
from service.engine.openvino import unavailable_reason
from service.engine.session import available_cores
from tests.conftest import KITTI_LEFT, ModuleDir
from tests.openvino_ep import OPENVINO_EXPECTED
from tests.tiny_onnx import write_int8_wrapper, write_tiny_model

NET_SIZE = (64, 128)
#: torch.utils.flop_counter of the paper's convolutions and deconvolutions at 384x1280 (they scale with the area).
GFLOP_384x1280 = 242.98712832


@pytest.fixture(scope="module")
def models(module_dir: ModuleDir) -> dict[str, Path]:
    folder = module_dir("bench")
    return {
        "flip": write_tiny_model(folder / "flip.onnx", NET_SIZE, flip=True, row_step=0.0),
        "noflip": write_tiny_model(folder / "noflip.onnx", NET_SIZE, flip=False, row_step=0.0),
    }


FAST = ["--runs", "2", "--threads", "1,2", "--gemm-size", "128", "--gemm-runs", "2"]


@pytest.fixture(scope="module")
def report(models: dict[str, Path]) -> dict:
    import contextlib
    import io

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        status = bench.main(
            [
                "--model",
                str(models["flip"]),
                "--model-noflip",
                str(models["noflip"]),
                "--configs",
                "cpu-fp32,openvino-bf16,openvino-int8",
                "--json",
                *FAST,
            ]
        )
    assert status == 0
    return json.loads(out.getvalue())


def test_json_has_every_configuration_threads_and_flip(report: dict) -> None:
    rows = {(r["config"], r["threads"], r["flip"]): r for r in report["results"]}
    expected = {
        (c, t, f)
        for c in ("cpu-fp32", "openvino-bf16", "openvino-int8")
        for t in (1, 2)
        for f in (True, False)
    }
    assert set(rows) == expected
    for (config, _, _), row in rows.items():
        if config.startswith("openvino") and not OPENVINO_EXPECTED:
            assert row["status"] == "skipped" and row["error"].startswith("OpenVINOExecutionProvider not ")
            assert str(unavailable_reason()) in row["error"] and row["median_s"] is None
        elif config == "openvino-int8":
            assert row["status"] == "skipped" and row["error"] == "no int8 model given"
            assert row["median_s"] is None and row["ratio_to_floor"] is None
        else:
            assert row["status"] == "ok", row
            assert len(row["timing"]["samples_s"]) == 2
    assert report["image_size"] == [1242, 375]


def test_derived_figures_come_from_the_measured_numbers(report: dict) -> None:
    floor = report["floor"]
    # The FLOP count at 64x128: the convolutions' 384x1280 count scaled by the area, plus the correlation's
    # matrix products (model.layers.correlation_1d), which do not scale with it: at H/2 x W/2 = 32 x 64 one
    # 64-column block per row against its 104-column window, 16 channels.
    correlation = 2 * 32 * 64 * 104 * 16 / 1e9
    expected = GFLOP_384x1280 * (64 * 128) / (384 * 1280) + correlation
    assert floor["gflop_per_pass"] == pytest.approx(expected, rel=1e-9)
    assert tuple(floor["gemm_tflops"]) == bench.floor_dtypes(cpu_flags())
    for dtype, per_threads in floor["gemm_samples_s"].items():
        for threads, samples in per_threads.items():
            rate = 2 * 128**3 / float(np.median(samples)) / 1e12
            assert floor["gemm_tflops"][dtype][threads] == pytest.approx(rate, rel=1e-12)
    for threads in ("1", "2"):  # the floor is the faster of the two
        fastest = max(floor["gemm_tflops"], key=lambda dtype: floor["gemm_tflops"][dtype][threads])
        assert floor["floor_dtype"][f"t{threads}"] == fastest
    for row in report["results"]:
        if row["status"] != "ok":
            continue
        samples = row["timing"]["samples_s"]
        assert row["median_s"] == pytest.approx(float(np.median(samples)), rel=1e-12)
        assert row["p95_s"] == max(samples)  # nearest rank of 2 samples
        passes = 2 if row["flip"] else 1
        rate = max(rates[str(row["threads"])] for rates in floor["gemm_tflops"].values())
        assert row["floor_s"] == pytest.approx(
            passes * floor["gflop_per_pass"] * 1e9 / (rate * 1e12), rel=1e-12
        )
        assert row["ratio_to_floor"] == pytest.approx(row["median_s"] / row["floor_s"], rel=1e-12)
        # share = CPU time / (wall x threads): the CPU time is at most every core busy for the wall time, give or
        # take the kernel's accounting of other threads' time (ticks of a few ms; these runs take a few ms)
        wall_s = sum(samples)
        cpu_s = row["timing"]["cpu_share"] * row["threads"] * wall_s
        assert 0.0 <= cpu_s <= available_cores() * wall_s + 0.02


def test_error_is_against_cpu_fp32_of_the_same_variant(report: dict) -> None:
    for row in report["results"]:
        if row["status"] != "ok":
            continue
        if row["config"] in ("cpu-fp32", "openvino-fp32"):
            # mean RGB / 10 + offset in float32: the same on every engine to rounding
            assert row["rel_err"] < 1e-6 and row["max_abs_err_px"] < 1e-4
        else:  # bf16 keeps 8 significant bits: |error| <= 2^-8 of values around 10..27
            assert row["rel_err"] < 2**-8
            assert row["max_abs_err_px"] <= 27 * 2**-8


def test_table_lists_the_floor_and_one_line_per_figure(models: dict[str, Path], capsys) -> None:
    status = bench.main(["--model", str(models["flip"]), "--configs", "cpu-fp32", *FAST])
    assert status == 0
    text = capsys.readouterr().out
    lines = text.splitlines()
    assert lines[0].startswith("$ mrm-bench --model ")
    assert any(line.startswith("network: 4.06 GFLOP per pass at 64x128") for line in lines)
    dtypes = bench.floor_dtypes(cpu_flags())
    assert sum(line.startswith("GEMM 128x128") and all(d in line for d in dtypes) for line in lines) == 2
    header = next(i for i, line in enumerate(lines) if line.startswith("config"))
    for column in ("p50 s", "p95 s", "floor s", "p50/flr", "rel err"):
        assert column in lines[header]
    rows = [line.split() for line in lines[header + 2 :] if line.startswith("cpu-fp32")]
    assert [(r[1], r[2]) for r in rows] == [("1", "on"), ("2", "on")]
    for r in rows:
        p50, flr, ratio = float(r[5]), float(r[7]), float(r[8])
        # p50 and floor are printed with 3 decimals (±0.0005 each), the ratio with 2 (±0.005)
        rounding = 0.005 + 0.0005 * (1 + ratio) / flr
        assert ratio == pytest.approx(p50 / flr, abs=rounding)


def test_http_path_runs_a_real_server(models: dict[str, Path]) -> None:
    assert bench.console_script("mrm-serve") is not None, (
        "mrm-serve is not installed (pip install -e '.[serve]')"
    )
    result = bench.run_http(
        "http",
        models["flip"],
        KITTI_LEFT.read_bytes(),
        None,
        bench.Floor(1.0, NET_SIZE, 128, {"fp32": {2: 1.0}}, {"fp32": {2: (1.0,)}}),
        2,
        1,
        2,
        120.0,
    )
    assert result.status == "ok", result.error
    assert (result.config, result.flip) == ("http", True)
    assert result.provider in ("CPUExecutionProvider", "OpenVINOExecutionProvider")
    assert result.load_s is not None and result.load_s > 0  # the cold start
    assert result.timing is not None and len(result.timing.samples_s) == 2
    assert result.rel_err == 0.0  # compared with itself when no reference is given
    local_s = result.extra["in_process_samples_s"]
    assert len(local_s) == 2 and result.extra["in_process_provider"] == result.provider
    assert result.overhead_s == pytest.approx(result.timing.median_s - float(np.median(local_s)))


def test_http_path_serves_the_single_pass_model_against_its_own_floor(models: dict[str, Path]) -> None:
    floor = bench.Floor(1.0, NET_SIZE, 128, {"fp32": {2: 1.0}}, {"fp32": {2: (1.0,)}})
    result = bench.run_http(
        "http", models["noflip"], KITTI_LEFT.read_bytes(), None, floor, 2, 1, 2, 120.0, flip=False
    )
    assert result.status == "ok", result.error
    assert result.flip is False and result.model == str(models["noflip"])
    assert result.floor_s == floor.seconds(False, 2) and floor.seconds(False, 2) < floor.seconds(True, 2)


def test_bad_arguments_exit_2_with_one_line(capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        bench.main(["--configs", "cpu-fp64"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown config" in err


def test_missing_model_is_a_one_line_failure(tmp_path: Path, capsys) -> None:
    assert bench.main(["--model", str(tmp_path / "absent.onnx")]) == 1
    assert capsys.readouterr().err == f"mrm-bench: error: model not found: {tmp_path / 'absent.onnx'}\n"


def test_gpu_configurations_report_not_available_without_a_gpu(models: dict[str, Path], capsys) -> None:
    import onnxruntime as ort

    status = bench.main(["--model", str(models["flip"]), "--configs", "cuda,tensorrt", "--json", *FAST])
    rows = {r["config"]: r for r in json.loads(capsys.readouterr().out)["results"] if r["threads"] == 2}
    available = ort.get_available_providers()
    assert set(rows) == {"cuda", "tensorrt"}
    for name, provider in (("cuda", "CUDAExecutionProvider"), ("tensorrt", "TensorrtExecutionProvider")):
        row = rows[name]
        assert (row["provider"], row["precision"]) == (provider, "fp32")
        if provider not in available:
            assert (row["status"], row["error"]) == ("skipped", f"{provider} not available")
            assert row["median_s"] is None
    assert status == (0 if all(r["status"] != "failed" for r in rows.values()) else 1)


def test_bf16_is_timed_for_the_floor_only_where_it_is_native() -> None:
    assert bench.floor_dtypes(frozenset({"avx2", "fma"})) == ("fp32",)
    assert bench.floor_dtypes(frozenset({"avx512f", "avx512bw"})) == ("fp32",)
    assert bench.floor_dtypes(frozenset({"avx512_bf16"})) == ("fp32", "bf16")
    assert bench.floor_dtypes(frozenset({"amx_bf16", "amx_int8"})) == ("fp32", "bf16")


def test_the_cpu_provider_skips_an_nncf_int8_model(models: dict[str, Path], tmp_path: Path) -> None:
    wrapper = write_int8_wrapper(tmp_path / "int8.onnx")
    assert bench.is_openvino_ir(wrapper) and not bench.is_openvino_ir(models["flip"])
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        argv = ["--model", str(models["flip"]), "--model-int8", str(wrapper), "--configs", "cpu-int8"]
        assert bench.main([*argv, "--json", *FAST]) == 0
    rows = json.loads(out.getvalue())["results"]
    assert [(row["status"], row["error"]) for row in rows] == [
        ("skipped", "an NNCF int8 model runs on OpenVINO only")
    ] * 2  # 1 and 2 threads
