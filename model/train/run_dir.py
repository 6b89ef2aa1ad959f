"""The run directory of `mrm-train`: `log.csv`, `checkpoints/`, `tensorboard/` (only rank 0 writes).

- `log.csv`: one row per step, columns `LOG_COLUMNS`; row `step` = n is the n-th update (TF's 0-based step
  n - 1). `loss` is the total, the other loss columns are `model.losses.LOSS_TERMS`' terms.
- `checkpoints/step_NNNNNNN.pt`: the state after n updates (format: `model.checkpoint`, plus `optimizer`,
  `rng` and `train_config`), every `--save-every` steps and the last; the newest `--keep` are kept.
- `tensorboard/`: scalars and disparity images, when the optional `tensorboard` package is installed.

Why the log is rewritten on open: a run that continues from step n drops the rows of later steps (left by
a run that stopped after its last checkpoint), so every step appears exactly once.
"""

from __future__ import annotations

import csv
import dataclasses
import logging
import random
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import torch
from torch import Tensor

from model.atomic import atomic_path
from model.checkpoint import save_checkpoint
from model.cli_common import CliError
from model.losses import LOSS_TERMS
from model.network import MonoResMatch, NetworkOutput
from model.train.config import PROG, TrainConfig

LOG = logging.getLogger(__name__)

#: The loss terms of a log row after the total (`loss`), in `LOSS_TERMS` order.
LOSS_COLUMNS = tuple(term for term in LOSS_TERMS if term != "total")
LOG_COLUMNS = ("step", "loss", *LOSS_COLUMNS, "lr", "images_per_s")
CHECKPOINT_DIR = "checkpoints"
CHECKPOINT_PATTERN = re.compile(r"^step_(\d{7,})\.pt$")


class TrainingStopped(CliError):
    """A step could not be completed; it was not applied and nothing was saved for it."""


class NonFiniteError(TrainingStopped):
    """The loss, the gradient or a weight to be saved is not finite."""


@dataclass(frozen=True)
class Resume:
    """The checkpoint a run continues from."""

    path: Path
    payload: dict[str, Any]


def list_checkpoints(folder: Path) -> list[tuple[int, Path]]:
    """(step, path) of the `step_NNNNNNN.pt` files in `folder`, oldest first."""
    if not folder.is_dir():
        return []
    found = []
    for child in folder.iterdir():
        match = CHECKPOINT_PATTERN.match(child.name)
        if match and child.is_file():
            found.append((int(match.group(1)), child))
    return sorted(found)


def find_checkpoint(path: Path) -> Path:
    """The checkpoint named by `--resume`: the file itself, or the newest `step_*.pt` in DIR/checkpoints
    or DIR. Raises `CliError` (exit status 2) when there is none."""
    if path.is_file():
        return path
    if not path.is_dir():
        raise CliError(f"--resume: no such file or directory: {path}", exit_code=2)
    for folder in (path / CHECKPOINT_DIR, path):
        found = list_checkpoints(folder)
        if found:
            return found[-1][1]
    raise CliError(f"--resume: no step_*.pt checkpoint in {path} or {path / CHECKPOINT_DIR}", exit_code=2)


def check_output_dir(config: TrainConfig, resume: Resume | None) -> None:
    """A fresh run refuses a directory that already holds one (continue it with --resume instead)."""
    output_dir = Path(config.output_dir)
    if resume is None and (
        (output_dir / "log.csv").exists() or list_checkpoints(output_dir / CHECKPOINT_DIR)
    ):
        raise CliError(
            f"{output_dir} already holds a run; continue it with --resume {output_dir}", exit_code=2
        )


def _kept_rows(path: Path, start_step: int) -> list[list[str]]:
    """The complete rows of an existing log.csv up to `start_step` (a kill can cut the last row)."""
    if not path.exists():
        return []
    with path.open(newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is not None and tuple(header) != LOG_COLUMNS:
            raise CliError(f"{path} has unexpected columns {header}; move it away or use --output-dir")
        return [
            row
            for row in reader
            if len(row) == len(LOG_COLUMNS) and row[0].isdigit() and int(row[0]) <= start_step
        ]


class StepLog:
    """`log.csv` with one row per step, for a run that starts after `start_step` updates."""

    def __init__(self, path: Path, start_step: int) -> None:
        self.path = path
        rows = _kept_rows(path, start_step)
        with atomic_path(path) as tmp, tmp.open("w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f)
            writer.writerow(LOG_COLUMNS)
            writer.writerows(rows)
        if rows and int(rows[-1][0]) != start_step:
            LOG.warning("%s ends at step %s, the run continues from step %d", path, rows[-1][0], start_step)
        self._file: TextIO = path.open("a", newline="", encoding="utf-8")
        self._writer = csv.writer(self._file)

    def write(self, step: int, losses: dict[str, float], lr: float, images_per_s: float) -> None:
        """Append the row of `step`; `losses` holds `LOSS_TERMS` as floats."""
        row = [str(step), repr(losses["total"]), *(repr(losses[k]) for k in LOSS_COLUMNS)]
        self._writer.writerow([*row, repr(lr), f"{images_per_s:.4f}"])
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def rng_states(device: torch.device) -> dict[str, Any]:
    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if device.type == "cuda" else None,
    }


def restore_rng_states(states: dict[str, Any], device: torch.device) -> None:
    random.setstate(states["python"])
    np.random.set_state(states["numpy"])
    torch.set_rng_state(states["torch"])
    if device.type == "cuda" and states.get("cuda") is not None:
        torch.cuda.set_rng_state_all(states["cuda"])


class Checkpoints:
    """`checkpoints/step_NNNNNNN.pt`, keeping the newest `keep`."""

    def __init__(self, output_dir: Path, keep: int, last_saved: Path | None = None) -> None:
        self.folder = output_dir / CHECKPOINT_DIR
        self.keep = keep
        self.last_saved = last_saved

    def path(self, step: int) -> Path:
        return self.folder / f"step_{step:07d}.pt"

    def save(
        self,
        net: MonoResMatch,
        optimizer: torch.optim.Optimizer,
        step: int,
        config: TrainConfig,
        device: torch.device,
    ) -> Path:
        """Write the state after `step` updates; raises `NonFiniteError` for a non-finite weight and
        `TrainingStopped` for a checkpoint that cannot be written (a full disk)."""
        for name, tensor in net.state_dict().items():
            if not bool(torch.isfinite(tensor).all()):
                raise NonFiniteError(f"refusing to save a non-finite state at step {step} ({name})")
        path = self.path(step)
        try:
            save_checkpoint(
                path,
                net,
                net.config,
                step=step,
                optimizer=optimizer.state_dict(),
                rng=rng_states(device),
                train_config=dataclasses.asdict(config),
                source=f"{PROG} step {step}",
                trained=True,
            )
        except OSError as exc:
            raise TrainingStopped(f"step {step} not saved: {exc}") from exc
        self.last_saved = path
        for _, old in list_checkpoints(self.folder)[: -self.keep]:
            old.unlink(missing_ok=True)
        return path


class TensorBoard:
    """Scalars and disparity images, when the `tensorboard` package is importable (it is optional)."""

    def __init__(self, folder: Path) -> None:
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            self.writer = None
            LOG.info("tensorboard is not installed: no TensorBoard summaries (log.csv has every step)")
        else:
            self.writer = SummaryWriter(str(folder))

    def scalars(self, step: int, losses: dict[str, float], lr: float, images_per_s: float) -> None:
        if self.writer is None:
            return
        for name, value in losses.items():
            self.writer.add_scalar(f"loss/{name}", value, step)
        self.writer.add_scalar("lr", lr, step)
        self.writer.add_scalar("images_per_s", images_per_s, step)

    def images(self, step: int, left: Tensor, output: NetworkOutput) -> None:
        if self.writer is None:
            return
        disp_px = output.refined[0][0].detach().float().cpu()  # (1, h, w)
        self.writer.add_image("left", left[0].detach().float().cpu(), step)
        self.writer.add_image("disp_refined", disp_px / disp_px.max().clamp_min(1e-6), step)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
