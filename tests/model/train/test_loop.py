"""`mrm-train`'s loop on the real KITTI 2015 pair with OpenCV SGBM proxies (docs/network.md#training-recipe),
on CPU at a small crop.

The slow tests train the full network for a few dozen steps: the loss falls, `--resume` continues exactly
(same losses as an uninterrupted run, every step once in log.csv), a diverging or non-finite run stops with
a one-line message and keeps its last good checkpoint, and an interrupt saves a checkpoint.
"""

from __future__ import annotations

import multiprocessing
import os
import shutil
import signal
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

import model.train.loop as train_module
from model.checkpoint import load_checkpoint, read_checkpoint
from model.train.cli import main
from model.train.config import TrainConfig
from model.train.loop import learning_rate
from model.train.run_dir import LOG_COLUMNS
from tests.conftest import ModuleDir, file_size_limit
from tests.model.train.conftest import (
    PAIR,
    SMALL,
    TINY,
    args_for,
    checkpoint_steps,
    one_line,
    read_log,
)

# ---------------------------------------------------------------------------------------------------------
# fast


def test_learning_rate_follows_the_reference_loop() -> None:
    """MRM: `for step in range(N): run(lr); if step in schedule: lr /= 2` (the new lr applies from step+1)."""
    config = TrainConfig(
        filenames="f", data_root=".", proxy_root=".", output_dir="o", lr=1e-4, lr_halve_at=(3, 5)
    )
    lr, expected = 1e-4, []
    for step in range(9):
        expected.append(lr)
        if step in config.lr_halve_at:
            lr /= 2
    assert [learning_rate(config, i) for i in range(9)] == expected
    assert expected[3:7] == [1e-4, 5e-5, 5e-5, 2.5e-5]


def test_data_errors_name_the_file_and_line(
    proxies: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    lines = [f"{PAIR[0]} {PAIR[1]} left.png right.png", f"{PAIR[0]} {PAIR[1]} left.png missing.png"]
    (tmp_path / "list.txt").write_text("\n".join(lines) + "\n")
    status = main(args_for(proxies, tmp_path / "run", "--filenames", str(tmp_path / "list.txt")))
    assert status == 1
    line = one_line(capsys.readouterr().err)
    assert f"{tmp_path / 'list.txt'}:2: right proxy not found: {proxies / 'missing.png'}" in line
    # a file that exists but cannot be decoded, read in a loader worker process
    (tmp_path / "broken.png").write_bytes(b"\x89PNG but not really")
    shutil.copy(proxies / "left.png", tmp_path / "left.png")
    (tmp_path / "list2.txt").write_text(f"{PAIR[0]} {PAIR[1]} left.png broken.png\n")
    argv = args_for(proxies, tmp_path / "run2", "--filenames", str(tmp_path / "list2.txt"), "--workers", "1")
    argv[argv.index("--proxy-root") + 1] = str(tmp_path)
    assert main([*argv, *SMALL, "--batch-size", "1"]) == 1
    line = one_line(capsys.readouterr().err)
    assert f"{tmp_path / 'list2.txt'}:1: cannot use the right proxy {tmp_path / 'broken.png'}" in line
    # the failed run's loader worker is gone (a live one ignores SIGTERM and hangs the interpreter's exit)
    assert multiprocessing.active_children() == []


# ---------------------------------------------------------------------------------------------------------
# slow: real training steps of the full network on CPU

STEPS, SAVE_EVERY = 24, 8


@pytest.fixture(scope="module")
def trained_run(proxies: Path, module_dir: ModuleDir) -> Path:
    """24 steps, batch 1, lr 1e-4 halved after step 12, checkpoints every 8 steps, 2 kept."""
    torch.set_num_threads(max(1, min(4, os.cpu_count() or 1)))
    run = module_dir("train") / "run"
    argv = args_for(proxies, run, *SMALL, "--batch-size", "1", "--steps", str(STEPS), "--lr-halve-at", "12")
    assert main([*argv, "--save-every", str(SAVE_EVERY), "--keep", "2", "--log-every", "4"]) == 0
    return run


@pytest.mark.slow
def test_loss_falls_and_run_outputs(trained_run: Path) -> None:
    rows = read_log(trained_run)
    assert [int(r["step"]) for r in rows] == list(range(1, STEPS + 1))
    first, last = np.mean([r["loss"] for r in rows[:5]]), np.mean([r["loss"] for r in rows[-5:]])
    assert last < 0.8 * first, (first, last)
    for row in rows:  # the total is the weighted sum of the logged terms (docs/network.md#loss-weights)
        terms = row["proxy"] + row["proxy_refined"] + row["image"] + row["image_refined"]
        assert row["loss"] == pytest.approx(
            terms + 0.1 * (row["smoothness"] + row["smoothness_refined"]), rel=1e-5
        )
        assert row["images_per_s"] > 0
    assert [r["lr"] for r in rows[12:14]] == [1e-4, 5e-5]  # halved after (0-based) step 12: from row 14
    assert checkpoint_steps(trained_run) == [16, 24]  # every 8 steps, the newest 2 kept
    payload = read_checkpoint(trained_run / "checkpoints" / "step_0000024.pt")
    assert payload["step"] == STEPS and payload["trained"] is True
    assert {"optimizer", "rng", "train_config"} <= set(payload)
    assert set(payload["rng"]) == {"python", "numpy", "torch", "cuda"}
    assert payload["train_config"]["crop_width"] == 256 and payload["train_config"]["lr_halve_at"] == (12,)
    net = load_checkpoint(trained_run / "checkpoints" / "step_0000024.pt")  # rebuilt from the file alone
    assert not net.training
    out = net(torch.zeros(1, 3, 64, 256))
    assert out.refined[0].shape == (1, 1, 64, 256) and bool(torch.isfinite(out.refined[0]).all())


@pytest.mark.slow
def test_resume_continues_exactly(trained_run: Path, tmp_path: Path) -> None:
    """Resume a copy from step 16 (rows 17..24 already in its log.csv): the rows are replaced, not repeated,
    and the recomputed losses equal the uninterrupted run's."""
    run = tmp_path / "copy"
    shutil.copytree(trained_run, run)
    assert main(["--resume", str(run / "checkpoints" / "step_0000016.pt")]) == 0
    original, resumed = read_log(trained_run), read_log(run)
    assert [int(r["step"]) for r in resumed] == list(range(1, STEPS + 1))
    for a, b in zip(original, resumed, strict=True):
        for key in LOG_COLUMNS[:-1]:
            assert b[key] == pytest.approx(a[key], rel=1e-4, abs=1e-7), (int(a["step"]), key)
    a_state = read_checkpoint(trained_run / "checkpoints" / "step_0000024.pt")["model"]
    b_state = read_checkpoint(run / "checkpoints" / "step_0000024.pt")["model"]
    for key, tensor in a_state.items():
        torch.testing.assert_close(b_state[key], tensor, rtol=1e-3, atol=1e-6)
    # a finished run has nothing left to do; more steps extend it from the newest checkpoint
    assert main(["--resume", str(run)]) == 0
    assert len(read_log(run)) == STEPS


@pytest.mark.slow
def test_init_checkpoint_loads_weights_only(trained_run: Path, proxies: Path, tmp_path: Path) -> None:
    ckpt = trained_run / "checkpoints" / "step_0000024.pt"
    argv = args_for(
        proxies, tmp_path / "ft", *SMALL, "--batch-size", "1", "--steps", "1", "--init-checkpoint", str(ckpt)
    )
    assert main(argv) == 0
    rows = read_log(tmp_path / "ft")
    assert [int(r["step"]) for r in rows] == [1]
    assert rows[0]["lr"] == 1e-4  # fresh schedule and optimizer
    # the same first batch (same seed) as the trained run's step 1, now with trained weights
    assert rows[0]["loss"] < 0.8 * read_log(trained_run)[0]["loss"]
    assert read_checkpoint(tmp_path / "ft" / "checkpoints" / "step_0000001.pt")["step"] == 1


@pytest.mark.slow
def test_diverging_run_stops_and_keeps_last_good_checkpoint(
    proxies: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """lr 1e30: after one Adam step every weight is ~1e30, the next forward overflows."""
    run = tmp_path / "run"
    argv = args_for(
        proxies, run, *TINY, "--batch-size", "1", "--steps", "5", "--save-every", "1", "--lr", "1e30"
    )
    status = main(argv)
    line = one_line(capsys.readouterr().err)
    assert status == 1
    assert "step 2" in line and f"last good checkpoint: {run / 'checkpoints' / 'step_0000001.pt'}" in line
    assert checkpoint_steps(run) == [1] and [int(r["step"]) for r in read_log(run)] == [1]
    state = read_checkpoint(run / "checkpoints" / "step_0000001.pt")["model"]
    assert all(bool(torch.isfinite(t).all()) for t in state.values())


@pytest.mark.slow
def test_non_finite_loss_stops_without_applying_the_step(
    proxies: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The loss of step 3 is made NaN (a wrapped loss module): the run stops before applying it."""
    real = train_module.MonoResMatchLoss
    calls = {"n": 0}

    class NaNAtThirdCall(real):  # type: ignore[misc, valid-type]
        def forward(self, *args: Any) -> dict[str, torch.Tensor]:
            terms = super().forward(*args)
            calls["n"] += 1
            if calls["n"] == 3:
                terms["proxy"] = terms["proxy"] * float("nan")
                terms["total"] = terms["total"] + terms["proxy"]
            return terms

    monkeypatch.setattr(train_module, "MonoResMatchLoss", NaNAtThirdCall)
    run = tmp_path / "run"
    status = main(args_for(proxies, run, *TINY, "--batch-size", "1", "--steps", "5", "--save-every", "1"))
    line = one_line(capsys.readouterr().err)
    assert status == 1
    assert "non-finite loss at step 3 (total=nan, proxy=nan)" in line
    assert f"last good checkpoint: {run / 'checkpoints' / 'step_0000002.pt'}" in line
    assert checkpoint_steps(run) == [1, 2] and [int(r["step"]) for r in read_log(run)] == [1, 2]


@pytest.mark.slow
def test_a_checkpoint_that_cannot_be_written_stops_the_run_in_one_line(
    proxies: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The disk fills at the first save (a 64 MiB file size limit; a checkpoint is ~0.5 GB): exit 1 with one
    line naming the step and the free space, and no checkpoint or temporary file left behind."""
    run = tmp_path / "run"
    argv = args_for(proxies, run, *TINY, "--batch-size", "1", "--steps", "3", "--save-every", "1")
    with file_size_limit(64 << 20):
        status = main(argv)
    line = one_line(capsys.readouterr().err)
    assert status == 1
    assert "step 1 not saved: cannot write checkpoint" in line and "GiB free there" in line
    assert "last good checkpoint: none" in line
    assert list((run / "checkpoints").iterdir()) == []


@pytest.mark.slow
def test_interrupt_saves_a_checkpoint_and_resume_continues(proxies: Path, tmp_path: Path) -> None:
    """Ctrl-C (SIGINT) after two logged steps: the step in progress completes, is saved, exit 130; --resume
    DIR continues; log.csv has every step once. A loader worker runs, and must not die of the signal."""
    run = tmp_path / "run"
    argv = args_for(proxies, run, *TINY, "--batch-size", "1", "--steps", "1000", "--save-every", "500")
    argv[argv.index("--workers") + 1] = "1"

    def interrupt_after_two_rows() -> None:
        deadline = time.monotonic() + 600
        while time.monotonic() < deadline:
            if (run / "log.csv").exists() and len((run / "log.csv").read_text().splitlines()) >= 3:
                # as a terminal (Ctrl-C to the process group) and a scheduler (SIGTERM to every process) would
                for worker in multiprocessing.active_children():
                    assert worker.pid is not None
                    os.kill(worker.pid, signal.SIGINT)
                    os.kill(worker.pid, signal.SIGTERM)
                os.kill(os.getpid(), signal.SIGINT)
                return
            time.sleep(0.05)

    sender = threading.Thread(target=interrupt_after_two_rows, daemon=True)
    sender.start()
    assert main(argv) == 128 + signal.SIGINT
    sender.join(timeout=5)
    done = checkpoint_steps(run)
    assert len(done) == 1 and [int(r["step"]) for r in read_log(run)] == list(range(1, done[0] + 1))
    assert main(["--resume", str(run), "--steps", str(done[0] + 1)]) == 0
    assert [int(r["step"]) for r in read_log(run)] == list(range(1, done[0] + 2))
