"""MRM_CACHE_DIR / --cache-dir: the setting reaches the session, and OpenVINO writes its compiled model there
(a real session on tests/tiny_onnx.py's graph); a second session with the same cache gives the same answers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.cli import build_parser, settings_from
from service.contract import OPENVINO_EP
from service.engine.openvino import available_providers
from service.http.app import load_configured_session
from service.settings import Settings
from tests.openvino_ep import requires_openvino


def test_cache_dir_from_the_environment_and_the_flag(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MRM_CACHE_DIR", str(tmp_path / "env"))
    assert Settings().cache_dir == tmp_path / "env"
    args = build_parser().parse_args(["--cache-dir", str(tmp_path / "flag")])
    assert settings_from(args).cache_dir == tmp_path / "flag"


@requires_openvino
def test_openvino_fills_the_cache_and_answers_alike_from_it(model_path: Path, tmp_path: Path) -> None:
    assert OPENVINO_EP in available_providers(), "install the serve extra (onnxruntime-ep-openvino)"
    settings = Settings(model_path=model_path, cache_dir=tmp_path, provider="openvino", warmup_runs=0)
    image = np.random.default_rng(0).integers(0, 256, size=(64, 96, 3), dtype=np.uint8)
    first = load_configured_session(settings).predict(image)
    assert [p for p in tmp_path.iterdir() if p.suffix == ".blob"]
    np.testing.assert_array_equal(load_configured_session(settings).predict(image), first)
