"""`mrm-train`'s command line: one-line errors for bad arguments and files, and `python -m model.train`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from model.train.cli import main
from tests.conftest import REPO
from tests.model.train.conftest import args_for, one_line


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--crop-height", "100"], "--crop-height must be a multiple of 64, got 100"),
        (["--crop-width", "1344"], "does not fit in the frame"),
        (["--lr-halve-at", "10,x"], "expected comma-separated integers"),
        (["--lr", "-1"], "--lr must be a positive number"),
        (["--steps", "0"], "--steps must be positive"),
        (["--dataset", "nyu"], "invalid choice: 'nyu'"),
        (["--resume", "/nonexistent/run"], "no such file or directory: /nonexistent/run"),
        (["--init-checkpoint", "x.pt", "--resume", "y"], "exclude each other"),
        (["--device", "tpu"], "unknown device"),
    ],
)
def test_bad_arguments_give_one_line_errors(
    proxies: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        status = main(args_for(proxies, tmp_path / "run", *extra))
        raise SystemExit(status)
    assert exit_info.value.code == 2
    assert message in one_line(capsys.readouterr().err)
    assert not (tmp_path / "run" / "log.csv").exists()


def test_missing_arguments_and_files(
    proxies: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["--filenames", str(proxies / "list.txt")])
    assert exit_info.value.code == 2
    assert "required without --resume: --data-root, --proxy-root, --output-dir" in one_line(
        capsys.readouterr().err
    )
    with pytest.raises(SystemExit):
        main(args_for(proxies, tmp_path / "run", "--filenames", str(tmp_path / "none.txt")))
    assert f"--filenames: no such file: {tmp_path / 'none.txt'}" in one_line(capsys.readouterr().err)


def test_module_entry_point_shows_help() -> None:
    """`python -m model.train` (and so `torchrun -m model.train`) runs the same command as `mrm-train`."""
    done = subprocess.run(
        [sys.executable, "-m", "model.train", "--help"], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("usage: mrm-train") and "--resume DIR_OR_CKPT" in done.stdout
