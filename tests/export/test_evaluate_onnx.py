"""`mrm-evaluate --model M.onnx` (export.evaluate_onnx): the graph run by the service's session factory, scored
exactly as its saved predictions are."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from export.evaluate_onnx import main
from export.frames import read_rgb
from model.eval import evaluate
from service.engine.session import SessionConfig, load_session
from tests.conftest import DATA
from tests.tiny_onnx import write_tiny_model

K2015 = DATA / "kitti2015_stereo_sample"
K2015_CALIB = K2015 / "calib_raw_2011_09_26" / "calib_cam_to_cam.txt"


def _metrics(argv: list[str], out: Path, capsys: pytest.CaptureFixture[str]) -> dict:
    assert main([*argv, "--output", str(out)]) == 0, capsys.readouterr().err
    return json.loads(out.read_text())


def test_onnx_scores_equal_those_of_its_saved_predictions(tmp_path: Path, capsys) -> None:
    model = write_tiny_model(tmp_path / "tiny.onnx", (64, 128), flip=True)
    session = load_session(model, SessionConfig(provider="cpu"))
    predictions = tmp_path / "pred"
    predictions.mkdir()
    for image in sorted((K2015 / "training" / "image_2").glob("*_10.png")):
        np.save(predictions / f"{image.stem}.npy", session.predict(read_rgb(image)))
    common = ["--dataset", "kitti2015", "--data-root", str(K2015), "--calib", str(K2015_CALIB)]
    from_onnx = _metrics(["--model", str(model), *common], tmp_path / "onnx.json", capsys)
    from_files = _metrics(["--predictions", str(predictions), *common], tmp_path / "files.json", capsys)
    assert from_onnx == from_files and from_onnx["n_images"] >= 1


def test_model_layer_alone_refuses_onnx_with_one_line(tmp_path: Path, capsys) -> None:
    model = write_tiny_model(tmp_path / "tiny.onnx", (64, 128), flip=False)
    argv = ["--model", str(model), "--dataset", "kitti2015", "--data-root", str(K2015)]
    with pytest.raises(SystemExit) as exc:
        evaluate.main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        exc.value.code == 1
        and err[-1].startswith("mrm-evaluate: error:")
        and "export.evaluate_onnx" in err[-1]
    )


def test_a_file_that_is_not_onnx_is_a_one_line_error(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a graph")
    with pytest.raises(SystemExit) as exc:
        main(["--model", str(bad), "--dataset", "kitti2015", "--data-root", str(K2015)])
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 1 and err[-1].startswith(f"mrm-evaluate: error: cannot load {bad}")
