"""`mrm-train` on the real KITTI 2015 pair with OpenCV SGBM proxies (spec §6), on CPU at a small crop.

The slow tests train the full network for a few dozen steps: the loss falls, `--resume` continues exactly
(same losses as an uninterrupted run, every step once in log.csv), a diverging or non-finite run stops with
a one-line message and keeps its last good checkpoint, and an interrupt saves a checkpoint.
"""

from __future__ import annotations

import csv
import multiprocessing
import os
import shutil
import signal
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

import model.train.loop as train_module
import model.train.plot_log as plot_log
from model.checkpoint import load_checkpoint, read_checkpoint
from model.train.loop import (
    LOG_COLUMNS,
    LOSS_COLUMNS,
    StepLog,
    TrainConfig,
    find_checkpoint,
    learning_rate,
    main,
)
from tests.conftest import DATA

KITTI = DATA / "kitti2015_stereo_sample" / "training"
PAIR = ("image_2/000046_10.png", "image_3/000046_10.png")
# A 64x320 frame and 64x256 crops: every crop spans the full height, so the per-step loss varies little with
# the crop position and its fall is visible within a few dozen steps of the paper's lr.
SMALL = ["--frame-height", "64", "--frame-width", "320", "--crop-height", "64", "--crop-width", "256"]


def sgbm_disparity_px(left_bgr: np.ndarray, right_bgr: np.ndarray) -> np.ndarray:
    """MRM issue #9's cheap proxy: SGBM(0, 192, 1), /16, filterSpeckles(0, 1000, 16); invalid -> 0."""
    matcher = cv2.StereoSGBM.create(0, 192, 1)
    grey = [cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) for img in (left_bgr, right_bgr)]
    disp16 = matcher.compute(*grey)
    cv2.filterSpeckles(disp16, 0, 1000, 16)
    disp_px = disp16.astype(np.float32) / 16.0
    disp_px[disp_px <= 0] = 0
    return disp_px


def imread(path: Path, flags: int) -> np.ndarray:
    image = cv2.imread(str(path), flags)
    assert image is not None, path
    return np.asarray(image)


@pytest.fixture(scope="module")
def proxies(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Left and right SGBM proxies of the pair (the right one on the flipped, swapped pair) and a list."""
    root = tmp_path_factory.mktemp("proxies")
    left, right = (imread(KITTI / p, cv2.IMREAD_COLOR) for p in PAIR)
    disp_left = sgbm_disparity_px(left, right)
    disp_right = sgbm_disparity_px(right[:, ::-1].copy(), left[:, ::-1].copy())[:, ::-1]
    for name, disp_px in (("left.png", disp_left), ("right.png", disp_right)):
        cv2.imwrite(str(root / name), np.round(disp_px * 256).astype(np.uint16))
    gt = imread(KITTI / "disp_occ_0/000046_10.png", cv2.IMREAD_UNCHANGED) / 256.0
    both = (gt > 0) & (disp_left > 0)
    assert np.mean(np.abs(gt[both] - disp_left[both]) < 3) > 0.95  # real, usable proxies
    (root / "list.txt").write_text(f"{PAIR[0]} {PAIR[1]} left.png right.png\n")
    return root


def args_for(proxies: Path, out: Path, *extra: str) -> list[str]:
    return [
        "--filenames",
        str(proxies / "list.txt"),
        "--data-root",
        str(KITTI),
        "--proxy-root",
        str(proxies),
        "--output-dir",
        str(out),
        "--workers",
        "0",
        *extra,
    ]


def read_log(run: Path) -> list[dict[str, float]]:
    with (run / "log.csv").open(newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames or ()) == LOG_COLUMNS
        return [{k: float(v) for k, v in row.items()} for row in reader]


def checkpoint_steps(run: Path) -> list[int]:
    return sorted(int(p.stem.split("_")[1]) for p in (run / "checkpoints").glob("step_*.pt"))


def one_line(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if "mrm-train: error:" in line]
    assert len(lines) == 1, err
    return lines[0]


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


def test_step_log_drops_rows_after_the_checkpoint(tmp_path: Path) -> None:
    """Rows written after the last checkpoint (and a row cut by a kill) go; earlier rows stay, once."""
    path = tmp_path / "log.csv"
    rows = [",".join([str(s), *["1.5"] * (len(LOG_COLUMNS) - 1)]) for s in range(1, 6)]
    path.write_text("\n".join([",".join(LOG_COLUMNS), *rows, "6,2.0,1."]) + "\n")
    log = StepLog(path, start_step=3)
    log.write(4, dict.fromkeys(("total", *LOSS_COLUMNS), 0.25), 1e-4, 2.0)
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
        log.write(step, dict.fromkeys(("total", *LOSS_COLUMNS), 100.0 / step), 1e-4, 1.0)
    log.close()
    assert plot_log.main([str(tmp_path / "log.csv"), str(tmp_path / "curve.png")]) == 0
    with Image.open(tmp_path / "curve.png") as image:
        assert image.format == "PNG" and image.width > 400
    values = np.arange(1.0, 11.0)
    expected = [np.mean(values[max(0, i - 2) : i + 1]) for i in range(10)]
    np.testing.assert_allclose(plot_log.running_mean(values, 3), expected)
    assert plot_log.main([str(tmp_path / "none.csv"), str(tmp_path / "x.png")]) == 1
    assert "cannot read" in capsys.readouterr().err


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
def trained_run(proxies: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """24 steps, batch 1, lr 1e-4 halved after step 12, checkpoints every 8 steps, 2 kept."""
    torch.set_num_threads(max(1, min(4, os.cpu_count() or 1)))
    run = tmp_path_factory.mktemp("train") / "run"
    argv = args_for(proxies, run, *SMALL, "--batch-size", "1", "--steps", str(STEPS), "--lr-halve-at", "12")
    assert main([*argv, "--save-every", str(SAVE_EVERY), "--keep", "2", "--log-every", "4"]) == 0
    return run


@pytest.mark.slow
def test_loss_falls_and_run_outputs(trained_run: Path) -> None:
    rows = read_log(trained_run)
    assert [int(r["step"]) for r in rows] == list(range(1, STEPS + 1))
    first, last = np.mean([r["loss"] for r in rows[:5]]), np.mean([r["loss"] for r in rows[-5:]])
    assert last < 0.8 * first, (first, last)  # measured here: 120.9 -> 91.6 (0.76)
    for row in rows:  # the total is the weighted sum of the logged terms (spec §3)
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
    tiny = ["--frame-height", "128", "--frame-width", "384", "--crop-height", "64", "--crop-width", "64"]
    argv = args_for(
        proxies, run, *tiny, "--batch-size", "1", "--steps", "5", "--save-every", "1", "--lr", "1e30"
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
    tiny = ["--frame-height", "128", "--frame-width", "384", "--crop-height", "64", "--crop-width", "64"]
    status = main(args_for(proxies, run, *tiny, "--batch-size", "1", "--steps", "5", "--save-every", "1"))
    line = one_line(capsys.readouterr().err)
    assert status == 1
    assert "non-finite loss at step 3 (total=nan, proxy=nan)" in line
    assert f"last good checkpoint: {run / 'checkpoints' / 'step_0000002.pt'}" in line
    assert checkpoint_steps(run) == [1, 2] and [int(r["step"]) for r in read_log(run)] == [1, 2]


@pytest.mark.slow
def test_interrupt_saves_a_checkpoint_and_resume_continues(proxies: Path, tmp_path: Path) -> None:
    """Ctrl-C (SIGINT) after two logged steps: the step in progress completes, is saved, exit 130; --resume
    DIR continues; log.csv has every step once. A loader worker runs, and must not die of the signal."""
    run = tmp_path / "run"
    tiny = ["--frame-height", "128", "--frame-width", "384", "--crop-height", "64", "--crop-width", "64"]
    argv = args_for(proxies, run, *tiny, "--batch-size", "1", "--steps", "1000", "--save-every", "500")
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
