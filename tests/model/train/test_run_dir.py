"""The run directory of `mrm-train`: log.csv rows, checkpoint discovery, and the log's plot."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import model.train.plot_log as plot_log
from model.losses import LOSS_TERMS
from model.train.run_dir import LOG_COLUMNS, LOSS_COLUMNS, StepLog, find_checkpoint
from tests.model.train.conftest import read_log


def test_log_columns_are_the_loss_terms() -> None:
    """The log.csv header is a file format: derived from `LOSS_TERMS`, and pinned here."""
    assert ("total", *LOSS_COLUMNS) == LOSS_TERMS
    header = "step,loss,image,image_refined,smoothness,smoothness_refined,proxy,proxy_refined,lr,images_per_s"
    assert header.split(",") == list(LOG_COLUMNS)


def test_step_log_drops_rows_after_the_checkpoint(tmp_path: Path) -> None:
    """Rows written after the last checkpoint (and a row cut by a kill) go; earlier rows stay, once."""
    path = tmp_path / "log.csv"
    rows = [",".join([str(s), *["1.5"] * (len(LOG_COLUMNS) - 1)]) for s in range(1, 6)]
    path.write_text("\n".join([",".join(LOG_COLUMNS), *rows, "6,2.0,1."]) + "\n")
    log = StepLog(path, start_step=3)
    log.write(4, dict.fromkeys(LOSS_TERMS, 0.25), 1e-4, 2.0)
    log.close()
    steps = [int(r["step"]) for r in read_log(tmp_path)]
    assert steps == [1, 2, 3, 4] and read_log(tmp_path)[-1]["loss"] == 0.25


def test_resume_picks_the_newest_checkpoint(tmp_path: Path) -> None:
    folder = tmp_path / "run" / "checkpoints"
    folder.mkdir(parents=True)
    for name in ("step_0000002.pt", "step_0000010.pt", "step_0000009.pt", "notes.pt"):
        (folder / name).write_bytes(b"")
    assert find_checkpoint(tmp_path / "run") == folder / "step_0000010.pt"
    assert find_checkpoint(folder) == folder / "step_0000010.pt"
    assert find_checkpoint(folder / "step_0000002.pt") == folder / "step_0000002.pt"


def test_plot_log_draws_a_log(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = StepLog(tmp_path / "log.csv", start_step=0)
    for step in range(1, 31):
        log.write(step, dict.fromkeys(LOSS_TERMS, 100.0 / step), 1e-4, 1.0)
    log.close()
    assert plot_log.main([str(tmp_path / "log.csv"), str(tmp_path / "curve.png")]) == 0
    with Image.open(tmp_path / "curve.png") as image:
        assert image.format == "PNG" and image.width > 400
    values = np.arange(1.0, 11.0)
    expected = [np.mean(values[max(0, i - 2) : i + 1]) for i in range(10)]
    np.testing.assert_allclose(plot_log.running_mean(values, 3), expected)
    assert plot_log.main([str(tmp_path / "none.csv"), str(tmp_path / "x.png")]) == 1
    assert "cannot read" in capsys.readouterr().err
