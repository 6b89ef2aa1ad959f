"""`python -m benchmarks.profile` on a small real export (64x128, flip, seeded random weights), on OpenVINO and on
onnxruntime's CPU EP: the stage table has every stage of the network, each with time, and both tables sum to the
total of the runtime's node timings."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks import profile as bench
from tests.conftest import KITTI_LEFT, ModuleDir
from tests.openvino_ep import OPENVINO_EXPECTED

NET_SIZE = (64, 128)
#: Stages every export has nodes in (a runtime may insert nothing of its own, and fuse post-processing away).
NETWORK_STAGES = ("pre-processing", "stem", "initial estimator", "warps", "correlation", "refinement")


@pytest.fixture(scope="module")
def model(module_dir: ModuleDir) -> Path:
    from export.onnx_export import export_model

    path = module_dir("profile") / "small.onnx"
    export_model(path, checkpoint=None, net_size=NET_SIZE, verify_images=[KITTI_LEFT])
    return path


@pytest.mark.parametrize("runtime", ["openvino", "onnxruntime"])
def test_stage_rows_cover_the_network_and_sum_to_the_total(
    model: Path, runtime: str, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "profile.json"
    argv = ["--model", str(model), "--image", str(KITTI_LEFT), "--runs", "2", "--warmup", "1"]
    argv += ["--runtime", runtime]
    assert bench.main([*argv, "--json-out", str(out)]) == 0
    profile = json.loads(out.read_text())
    assert list(profile["by_stage_ms"]) == list(bench.STAGES)
    assert all(profile["by_stage_ms"][stage] > 0 for stage in NETWORK_STAGES), profile["by_stage_ms"]
    assert sum(profile["by_stage_ms"].values()) == pytest.approx(profile["total_ms"], rel=1e-9)
    assert sum(profile["by_type_ms"].values()) == pytest.approx(profile["total_ms"], rel=1e-9)
    assert profile["runtime"] == runtime
    assert any(kind.startswith("Conv") for kind in profile["by_type_ms"])
    printed = capsys.readouterr().out
    assert all(f"\n{stage} " in printed for stage in NETWORK_STAGES)


def test_the_stage_of_an_inserted_node_is_that_of_the_node_it_is_named_after() -> None:
    stages = {"/network/stem/conv1/Conv": "stem", "/network/stem/conv1": "stem-short"}
    by_length = sorted(stages, key=len, reverse=True)
    assert bench.stage_of("/network/stem/conv1/Conv_abcd_acdb", stages, by_length) == "stem"
    assert bench.stage_of("Reorder_7", stages, by_length) == bench.INSERTED


def test_a_missing_model_is_one_line(tmp_path: Path, capsys) -> None:
    assert bench.main(["--model", str(tmp_path / "absent.onnx")]) == 1
    assert capsys.readouterr().err.strip() == f"{bench.PROG}: error: not found: {tmp_path / 'absent.onnx'}"


def test_auto_profiles_the_runtime_the_service_serves_on() -> None:
    assert bench.resolve_runtime("auto") == ("openvino" if OPENVINO_EXPECTED else "onnxruntime")
    assert bench.resolve_runtime("onnxruntime") == "onnxruntime"
