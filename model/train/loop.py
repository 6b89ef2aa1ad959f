"""`mrm-train`: train monoResMatch with SGM (or LiDAR) proxy labels (spec §6; MRM `main.py::train`).

The recipe is the paper's: Adam (TF defaults beta1 0.9, beta2 0.999, eps 1e-8), lr 1e-4 halved after the
listed steps, batch 6, 640x192 crops of the 1280x384 frame for KITTI (300k steps, halved at 180k and 240k),
512x256 crops of the 1024x512 frame for Cityscapes (150k steps, halved at 100k and 120k); CS->KITTI
fine-tuning starts from the Cityscapes weights with `--init-checkpoint` (step reset to 0).

Step numbering: row `step` = n of `log.csv` is the n-th update (TF's 0-based step n - 1), and a checkpoint
of step n holds the state after n updates. The learning rate of the update with 0-based index i is
lr / 2^k, k = the number of listed steps < i: as in MRM, the halving runs after the update of the listed
(0-based) step, so the new rate applies from the next one.

Output directory: `log.csv` (one row per step), `checkpoints/step_NNNNNNN.pt` (every `--save-every` steps
and the last, the newest `--keep` kept; see `model.checkpoint` for the format), `tensorboard/` when the
`tensorboard` package is installed. Only rank 0 writes.

Several GPUs: `torchrun --nproc_per_node=G -m model.train.loop ...` (or the `mrm-train` script). `--batch-size`
is the global batch, split evenly over the processes, so the data stream of a step does not depend on G.
With G > 1 berHu's threshold and the valid-pixel count are taken per process (over B/G samples), a small
deviation from the single-process batch statistics.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import logging
import math
import os
import random
import re
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any, TextIO

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import DataLoader
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from model.checkpoint import (
    CheckpointError,
    check_state_dict,
    model_config_from,
    read_checkpoint,
    save_checkpoint,
)
from model.cli_common import CliError, OneLineArgumentParser, setup_logging
from model.losses import LossConfig, MonoResMatchLoss
from model.network import SIZE_MULTIPLE, ModelConfig, MonoResMatch, NetworkOutput, build_model
from model.train.data import (
    DATASETS,
    DataConfig,
    DataError,
    DatasetName,
    ShardedStreamSampler,
    StereoProxyDataset,
)

PROG = "mrm-train"
LOG = logging.getLogger("model.train.loop")

#: The paper's schedule and sizes per dataset (MRM README and `main.py`).
DATASET_DEFAULTS: dict[str, dict[str, Any]] = {
    "kitti": {
        "steps": 300_000,
        "lr_halve_at": (180_000, 240_000),
        "frame_height": 384,
        "frame_width": 1280,
        "crop_height": 192,
        "crop_width": 640,
    },
    "cityscapes": {
        "steps": 150_000,
        "lr_halve_at": (100_000, 120_000),
        "frame_height": 512,
        "frame_width": 1024,
        "crop_height": 256,
        "crop_width": 512,
    },
}
LOSS_COLUMNS = ("image", "image_refined", "smoothness", "smoothness_refined", "proxy", "proxy_refined")
LOG_COLUMNS = ("step", "loss", *LOSS_COLUMNS, "lr", "images_per_s")
CHECKPOINT_DIR = "checkpoints"
CHECKPOINT_PATTERN = re.compile(r"^step_(\d{7,})\.pt$")
ADAM_BETAS = (0.9, 0.999)
ADAM_EPS = 1e-8
#: TensorBoard disparity images are written every this many `--log-every` intervals.
IMAGE_EVERY_LOGS = 10


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a run (stored in every checkpoint as `train_config`). Paths are strings."""

    filenames: str
    data_root: str
    proxy_root: str
    output_dir: str
    dataset: DatasetName = "kitti"
    steps: int = 300_000
    batch_size: int = 6  # global batch, split over the DDP processes
    crop_height: int = 192
    crop_width: int = 640
    frame_height: int = 384
    frame_width: int = 1280
    lr: float = 1e-4
    lr_halve_at: tuple[int, ...] = (180_000, 240_000)
    device: str = "auto"
    seed: int = 0
    workers: int = 4
    save_every: int = 5000
    keep: int = 5
    log_every: int = 100
    init_checkpoint: str | None = None

    def __post_init__(self) -> None:
        positive = ("steps", "batch_size", "save_every", "keep", "log_every")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"--{name.replace('_', '-')} must be positive, got {getattr(self, name)}")
        if self.workers < 0:
            raise ValueError(f"--workers must be >= 0, got {self.workers}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"--lr must be a positive number, got {self.lr}")
        if any(step < 0 for step in self.lr_halve_at):
            raise ValueError(f"--lr-halve-at steps must be >= 0, got {self.lr_halve_at}")
        for name in ("crop_height", "crop_width"):
            if getattr(self, name) % SIZE_MULTIPLE:
                option = f"--{name.replace('_', '-')}"
                raise ValueError(f"{option} must be a multiple of {SIZE_MULTIPLE}, got {getattr(self, name)}")
        self.data_config()  # validates the dataset and the frame/crop sizes

    def data_config(self) -> DataConfig:
        return DataConfig(
            dataset=self.dataset,
            frame_height=self.frame_height,
            frame_width=self.frame_width,
            crop_height=self.crop_height,
            crop_width=self.crop_width,
            augment=True,
            seed=self.seed,
        )


def learning_rate(config: TrainConfig, update_index: int) -> float:
    """Learning rate of the update with 0-based index `update_index` (log.csv step `update_index + 1`)."""
    halvings = sum(1 for step in config.lr_halve_at if step < update_index)
    return config.lr / 2.0**halvings


# ---------------------------------------------------------------------------------------------------------
# Command line


def _int_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def build_parser() -> OneLineArgumentParser:
    parser = OneLineArgumentParser(
        prog=PROG,
        description="Train monoResMatch on stereo pairs with proxy disparities (spec §6). Defaults are the "
        "paper's for the chosen --dataset; --resume continues a run exactly.",
    )
    data = parser.add_argument_group("data")
    data.add_argument("--filenames", help="list file: 'left right left_proxy right_proxy' per line")
    data.add_argument("--data-root", help="directory the image columns are relative to")
    data.add_argument("--proxy-root", help="directory the proxy columns are relative to")
    data.add_argument("--dataset", choices=DATASETS, help="kitti (default) or cityscapes (keeps the top 4/5)")
    data.add_argument("--frame-height", type=int, help="resized frame height (kitti 384, cityscapes 512)")
    data.add_argument("--frame-width", type=int, help="resized frame width (kitti 1280, cityscapes 1024)")
    data.add_argument("--crop-height", type=int, help="training crop height, multiple of 64 (192 / 256)")
    data.add_argument("--crop-width", type=int, help="training crop width, multiple of 64 (640 / 512)")
    data.add_argument("--workers", type=int, help="data loader worker processes per rank (default 4)")
    optim = parser.add_argument_group("optimisation")
    optim.add_argument("--steps", type=int, help="total number of updates (kitti 300000, cityscapes 150000)")
    optim.add_argument("--batch-size", type=int, help="global batch size (default 6)")
    optim.add_argument("--lr", type=float, help="initial Adam learning rate (default 1e-4)")
    optim.add_argument(
        "--lr-halve-at",
        type=_int_list,
        help="comma-separated steps after which the lr halves (kitti 180000,240000; "
        "cityscapes 100000,120000; '' for none)",
    )
    optim.add_argument(
        "--seed", type=int, help="seed of the initialisation and of the data stream (default 0)"
    )
    run = parser.add_argument_group("run")
    run.add_argument("--output-dir", help="run directory: log.csv, checkpoints/, tensorboard/")
    run.add_argument("--device", help="auto (cuda if available, else cpu), cpu, cuda or cuda:N")
    run.add_argument(
        "--resume",
        metavar="DIR_OR_CKPT",
        help="continue a run from its newest checkpoint (a run or checkpoints directory) or from a .pt file; "
        "options given again override the stored ones",
    )
    run.add_argument(
        "--init-checkpoint", metavar="CKPT", help="start from these weights only (step 0, fresh optimizer)"
    )
    run.add_argument("--save-every", type=int, help="checkpoint every N steps, and at the end (default 5000)")
    run.add_argument("--keep", type=int, help="number of newest checkpoints kept (default 5)")
    run.add_argument("--log-every", type=int, help="progress log / TensorBoard every N steps (default 100)")
    return parser


_CONFIG_FIELDS = {f.name for f in dataclasses.fields(TrainConfig)}


def find_checkpoint(path: Path) -> Path:
    """The checkpoint named by `--resume`: the file itself, or the newest `step_*.pt` in DIR/checkpoints
    or DIR."""
    if path.is_file():
        return path
    if not path.is_dir():
        raise CliError(f"--resume: no such file or directory: {path}", exit_code=2)
    for folder in (path / CHECKPOINT_DIR, path):
        found = list_checkpoints(folder)
        if found:
            return found[-1][1]
    raise CliError(f"--resume: no step_*.pt checkpoint in {path} or {path / CHECKPOINT_DIR}", exit_code=2)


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


@dataclass(frozen=True)
class Resume:
    """The checkpoint a run continues from."""

    path: Path
    payload: dict[str, Any]


def resolve_config(
    args: argparse.Namespace, parser: OneLineArgumentParser
) -> tuple[TrainConfig, Resume | None]:
    """The run's config and, with `--resume`, the checkpoint to continue from.

    Fresh run: dataset defaults, then the options given. Resume: the checkpoint's `train_config`, then the
    options given again (changing anything but steps/output/logging/workers/device makes the continuation
    differ from an uninterrupted run; that is logged).
    """
    given = {k: v for k, v in vars(args).items() if v is not None and k in _CONFIG_FIELDS}
    resume = None
    if args.resume is not None:
        if args.init_checkpoint is not None:
            parser.error("--resume and --init-checkpoint exclude each other")
        checkpoint = find_checkpoint(Path(args.resume))
        payload = read_checkpoint(checkpoint)
        stored = payload.get("train_config")
        if not isinstance(stored, dict):
            raise CliError(
                f"{checkpoint} holds no train_config (not written by {PROG}); use --init-checkpoint"
            )
        base = dict(stored)
        base["lr_halve_at"] = tuple(base.get("lr_halve_at", ()))
        base["init_checkpoint"] = None
        if "output_dir" not in given and checkpoint.parent.name == CHECKPOINT_DIR:
            base["output_dir"] = str(checkpoint.parent.parent)
        harmless = {"steps", "output_dir", "data_root", "proxy_root", "device", "workers"}
        harmless |= {"save_every", "keep", "log_every"}
        changed = sorted(k for k, v in given.items() if k not in harmless and base.get(k) != v)
        if changed:
            LOG.warning("resuming with changed %s: not an exact continuation", ", ".join(changed))
        base.update(given)
        resume = Resume(path=checkpoint, payload=payload)
    else:
        required = ("filenames", "data_root", "proxy_root", "output_dir")
        missing = [f"--{name.replace('_', '-')}" for name in required if name not in given]
        if missing:
            parser.error(f"the following arguments are required without --resume: {', '.join(missing)}")
        base = dict(DATASET_DEFAULTS[given.get("dataset", "kitti")])
        base.update(given)
    unknown = sorted(set(base) - _CONFIG_FIELDS)
    if unknown:
        raise CliError(f"the checkpoint's train_config has unknown keys: {', '.join(unknown)}")
    try:
        config = TrainConfig(**base)
    except (TypeError, ValueError) as exc:
        parser.error(str(exc))
    if not Path(config.filenames).is_file():
        parser.error(f"--filenames: no such file: {config.filenames}")
    for option, folder in (("--data-root", config.data_root), ("--proxy-root", config.proxy_root)):
        if not Path(folder).is_dir():
            parser.error(f"{option}: no such directory: {folder}")
    return config, resume


# ---------------------------------------------------------------------------------------------------------
# Processes, devices, signals


@dataclass(frozen=True)
class Distributed:
    """This process's place in a `torchrun` job (rank 0 of 1 without one)."""

    rank: int
    world_size: int
    local_rank: int

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device_option: str) -> tuple[Distributed, torch.device]:
    """Read RANK/WORLD_SIZE/LOCAL_RANK (set by torchrun), start the process group, choose the device."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    if device_option == "auto":
        device = torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    else:
        try:
            device = torch.device(device_option)
        except RuntimeError:
            raise CliError(f"--device: unknown device {device_option!r}", exit_code=2) from None
        if device.type == "cuda":
            if not torch.cuda.is_available():
                raise CliError("--device: CUDA requested but not available", exit_code=2)
            if device.index is None:
                device = torch.device(f"cuda:{local_rank}")
    if world_size > 1:
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return Distributed(rank=rank, world_size=world_size, local_rank=local_rank), device


class StopRequest:
    """SIGINT/SIGTERM set a flag that the loop reads between steps (a checkpoint is saved, the run exits
    with 128 + signal). A second Ctrl-C falls back to the default KeyboardInterrupt."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        del frame
        self.signum = signum
        signal.signal(signal.SIGINT, signal.default_int_handler)

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)


def _worker_init(worker_id: int) -> None:
    """Loader workers leave Ctrl-C / SIGTERM (sent to the whole process group by a terminal or a scheduler)
    to the main process, which finishes the step, saves, and then shuts the workers down itself."""
    del worker_id
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)


# ---------------------------------------------------------------------------------------------------------
# Outputs: log.csv, checkpoints, TensorBoard


class StepLog:
    """`log.csv` with one row per step. Opening it for a run that starts after `start_step` updates drops
    the rows of later steps (left by a run that stopped after its last checkpoint), so every step appears
    exactly once."""

    def __init__(self, path: Path, start_step: int) -> None:
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        rows: list[list[str]] = []
        if path.exists():
            with path.open(newline="", encoding="utf-8") as f:
                reader = csv.reader(f)
                header = next(reader, None)
                if header is not None and tuple(header) != LOG_COLUMNS:
                    raise CliError(
                        f"{path} has unexpected columns {header}; move it away or use --output-dir"
                    )
                # A run killed mid-write can leave a partial last row: keep only complete rows.
                rows = [
                    row
                    for row in reader
                    if len(row) == len(LOG_COLUMNS) and row[0].isdigit() and int(row[0]) <= start_step
                ]
        tmp = path.with_name(f".{path.name}.tmp")
        with tmp.open("w", newline="", encoding="utf-8") as f:
            writer = csv.writer(f)
            writer.writerow(LOG_COLUMNS)
            writer.writerows(rows)
        os.replace(tmp, path)
        if rows and int(rows[-1][0]) != start_step:
            LOG.warning("%s ends at step %s, the run continues from step %d", path, rows[-1][0], start_step)
        self._file: TextIO = path.open("a", newline="", encoding="utf-8")
        self._writer = csv.writer(self._file)

    def write(self, step: int, losses: dict[str, float], lr: float, images_per_s: float) -> None:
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


class TrainingStopped(CliError):
    """A step could not be completed; it was not applied and nothing was saved for it."""


class NonFiniteError(TrainingStopped):
    """The loss or the gradient is not finite."""


class Checkpoints:
    """`checkpoints/step_NNNNNNN.pt`, keeping the newest `keep`."""

    def __init__(self, output_dir: Path, keep: int) -> None:
        self.folder = output_dir / CHECKPOINT_DIR
        self.keep = keep
        self.last_saved: Path | None = None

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
        """Write the state after `step` updates; refuses a state with a non-finite weight."""
        for name, tensor in net.state_dict().items():
            if not bool(torch.isfinite(tensor).all()):
                raise NonFiniteError(f"refusing to save a non-finite state at step {step} ({name})")
        path = self.path(step)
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


# ---------------------------------------------------------------------------------------------------------
# Training


def _forward_backward(
    model: nn.Module,
    net: MonoResMatch,
    loss_fn: MonoResMatchLoss,
    batch: dict[str, Tensor],
    ddp: Distributed,
    step: int,
) -> tuple[dict[str, float], NetworkOutput]:
    """Forward (bf16 autocast on CUDA), loss (float32) and backward of the update numbered `step`.

    Raises `NonFiniteError` before the backward for a non-finite loss and after it for a non-finite
    gradient, so that a bad step is never applied. Returns the loss terms (averaged over the processes).
    """
    on_cuda = batch["left"].device.type == "cuda"
    with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=on_cuda):
        output = model(batch["left"])
    output = _as_float32(output)
    terms = loss_fn(output, batch["left"], batch["right"], batch["proxy_left"], batch["proxy_right"])
    losses = _loss_values(terms, ddp)
    if not all(math.isfinite(v) for v in losses.values()):
        bad = ", ".join(f"{k}={v}" for k, v in losses.items() if not math.isfinite(v))
        raise NonFiniteError(f"non-finite loss at step {step} ({bad})")
    net.zero_grad(set_to_none=True)
    terms["total"].backward()
    grads = [p.grad for p in net.parameters() if p.grad is not None]
    grad_norm = float(torch.nn.utils.get_total_norm(grads))
    if not math.isfinite(grad_norm):
        raise NonFiniteError(f"non-finite gradient at step {step} (norm {grad_norm})")
    return losses, output


def _loss_values(terms: dict[str, Tensor], ddp: Distributed) -> dict[str, float]:
    """The seven loss terms as floats, averaged over the processes (the same on every rank)."""
    names = ("total", *LOSS_COLUMNS)
    stacked = torch.stack([terms[name].detach().float() for name in names])
    if ddp.world_size > 1:
        dist.all_reduce(stacked, op=dist.ReduceOp.SUM)  # gloo has no AVG
        stacked /= ddp.world_size
    return dict(zip(names, stacked.tolist(), strict=True))


def _stop_agreed(stop: StopRequest, ddp: Distributed, device: torch.device) -> bool:
    """True on every rank once any rank got a stop signal."""
    flag = torch.tensor([1.0 if stop.signum is not None else 0.0], device=device)
    if ddp.world_size > 1:
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    return bool(flag.item() > 0)


def _as_float32(output: NetworkOutput) -> NetworkOutput:
    """The losses run in float32 (warps and berHu on bf16 disparities would lose sub-pixel precision)."""
    return NetworkOutput(
        initial=tuple(t.float() for t in output.initial), refined=tuple(t.float() for t in output.refined)
    )


def build_network(config: TrainConfig, resume: Resume | None) -> tuple[MonoResMatch, int]:
    """The network (seeded init, or the weights of the resumed checkpoint / `--init-checkpoint`) and the
    number of updates already done (0 unless resuming)."""
    torch.manual_seed(config.seed)
    if resume is not None:
        source, payload = resume.path, resume.payload
    elif config.init_checkpoint is not None:
        source = Path(config.init_checkpoint)
        payload = read_checkpoint(source)
        LOG.info("initial weights from %s (step %s there; this run starts at 0)", source, payload["step"])
    else:
        return build_model(ModelConfig()), 0
    net = build_model(model_config_from(payload))
    check_state_dict(net, payload["model"], str(source))
    net.load_state_dict(payload["model"])
    return net, int(payload["step"]) if resume is not None else 0


def check_output_dir(config: TrainConfig, resume: Resume | None) -> None:
    """A fresh run refuses a directory that already holds one (continue it with --resume instead)."""
    output_dir = Path(config.output_dir)
    if resume is None and (
        (output_dir / "log.csv").exists() or list_checkpoints(output_dir / CHECKPOINT_DIR)
    ):
        raise CliError(
            f"{output_dir} already holds a run; continue it with --resume {output_dir}", exit_code=2
        )


def train(config: TrainConfig, resume: Resume | None) -> int:
    """Run (or continue) training; returns the exit status (0 done, 128 + signal when interrupted).

    Raises `CliError` (`NonFiniteError` for a non-finite loss or gradient), `DataError`, `CheckpointError`.
    """
    # Checked by every rank before the rendezvous of init_process_group, so before rank 0 writes anything.
    check_output_dir(config, resume)
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if config.batch_size % world_size:
        raise CliError(f"--batch-size {config.batch_size} must be divisible by the {world_size} processes", 2)
    ddp, device = init_distributed(config.device)
    try:
        return _train(config, resume, ddp, device)
    finally:
        if ddp.world_size > 1 and dist.is_initialized():
            dist.destroy_process_group()


def _train(config: TrainConfig, resume: Resume | None, ddp: Distributed, device: torch.device) -> int:
    output_dir = Path(config.output_dir)
    if device.type == "cuda":
        # TF32 matmuls/convolutions are fine for training (only the parity tests need exact float32).
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
        torch.backends.cudnn.benchmark = True
    dataset = StereoProxyDataset(
        Path(config.filenames), Path(config.data_root), Path(config.proxy_root), config.data_config()
    )
    net, start_step = build_network(config, resume)
    net.to(device).train()
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr, betas=ADAM_BETAS, eps=ADAM_EPS)
    if resume is not None:
        if "optimizer" in resume.payload:
            optimizer.load_state_dict(resume.payload["optimizer"])
        else:
            LOG.warning("%s holds no optimizer state: Adam restarts", resume.path)
        if isinstance(resume.payload.get("rng"), dict):
            restore_rng_states(resume.payload["rng"], device)
    if start_step >= config.steps:
        LOG.info("nothing to do: the checkpoint is at step %d and --steps is %d", start_step, config.steps)
        return 0
    model: nn.Module = net
    if ddp.world_size > 1:
        device_ids = [device.index] if device.type == "cuda" else None
        model = nn.parallel.DistributedDataParallel(net, device_ids=device_ids)
    loss_fn = MonoResMatchLoss(LossConfig())
    sampler = ShardedStreamSampler(
        len(dataset),
        config.batch_size,
        config.seed,
        rank=ddp.rank,
        world_size=ddp.world_size,
        start_step=start_step,
    )
    loader: DataLoader[dict[str, Tensor]] = DataLoader(
        dataset,
        batch_size=config.batch_size // ddp.world_size,
        sampler=sampler,
        num_workers=config.workers,
        pin_memory=device.type == "cuda",
        worker_init_fn=_worker_init,
    )
    checkpoints = Checkpoints(output_dir, config.keep)
    checkpoints.last_saved = resume.path if resume is not None else None
    log = StepLog(output_dir / "log.csv", start_step) if ddp.is_main else None
    board = TensorBoard(output_dir / "tensorboard") if ddp.is_main else None
    if ddp.is_main:
        LOG.info(
            "%d samples; steps %d..%d; global batch %d on %d process(es), %s; crop %dx%d of %dx%d; output %s",
            len(dataset),
            start_step + 1,
            config.steps,
            config.batch_size,
            ddp.world_size,
            device,
            config.crop_height,
            config.crop_width,
            config.frame_height,
            config.frame_width,
            output_dir,
        )
    step = start_step
    bar = tqdm(
        total=config.steps,
        initial=start_step,
        disable=not ddp.is_main,
        unit="step",
        file=sys.stderr,
        dynamic_ncols=True,
    )
    batches = iter(loader)
    try:
        with StopRequest() as stop, logging_redirect_tqdm():
            while step < config.steps:
                started = time.perf_counter()
                batch = {k: v.to(device, non_blocking=True) for k, v in next(batches).items()}
                lr = learning_rate(config, step)
                for group in optimizer.param_groups:
                    group["lr"] = lr
                try:
                    losses, output = _forward_backward(model, net, loss_fn, batch, ddp, step + 1)
                except RuntimeError as exc:  # e.g. CUDA out of memory, or a diverged state breaking a warp
                    reason = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
                    raise TrainingStopped(f"step {step + 1} failed: {type(exc).__name__}: {reason}") from exc
                optimizer.step()
                step += 1
                images_per_s = config.batch_size / (time.perf_counter() - started)
                if log is not None and board is not None:
                    log.write(step, losses, lr, images_per_s)
                    postfix = {
                        "loss": f"{losses['total']:.4f}",
                        "lr": f"{lr:.2g}",
                        "img/s": f"{images_per_s:.2f}",
                    }
                    bar.set_postfix(postfix, refresh=False)
                    bar.update(1)
                    if step % config.log_every == 0:
                        LOG.info(
                            "step %d/%d loss %.5f lr %.3g %.2f images/s",
                            step,
                            config.steps,
                            losses["total"],
                            lr,
                            images_per_s,
                        )
                        board.scalars(step, losses, lr, images_per_s)
                        if step % (config.log_every * IMAGE_EVERY_LOGS) == 0:
                            board.images(step, batch["left"], output)
                stopping = _stop_agreed(stop, ddp, device)
                if ddp.is_main and (step % config.save_every == 0 or step == config.steps or stopping):
                    checkpoints.save(net, optimizer, step, config, device)
                if stopping:
                    signum = stop.signum or int(signal.SIGTERM)
                    LOG.warning(
                        "stopped by %s after step %d; checkpoint %s; continue with --resume %s",
                        signal.Signals(signum).name,
                        step,
                        checkpoints.last_saved,
                        output_dir,
                    )
                    return 128 + signum
    except TrainingStopped as exc:
        kept = checkpoints.last_saved or "none (no checkpoint was written yet)"
        raise type(exc)(f"{exc}; training stopped, last good checkpoint: {kept}") from None
    except KeyboardInterrupt:
        LOG.warning("interrupted during step %d; last checkpoint: %s", step + 1, checkpoints.last_saved)
        return 130
    finally:
        # Shut the loader's workers down now: they ignore SIGTERM, so one left running (its iterator kept
        # alive by the traceback of a worker error, until a garbage collection that may never come) makes
        # the interpreter's exit wait for it forever. torch has no public close(); `_shutdown_workers` is
        # what the iterator's own __del__ calls (absent for num_workers=0).
        shutdown = getattr(batches, "_shutdown_workers", None)
        if shutdown is not None:
            shutdown()
        del batches
        bar.close()
        if log is not None:
            log.close()
        if board is not None:
            board.close()
    if ddp.is_main:
        LOG.info("done: %d steps; last checkpoint %s", step, checkpoints.last_saved)
    return 0


def _one_line(exc: BaseException) -> str:
    """A one-line reason. Errors raised in a DataLoader worker arrive with the worker's traceback in the
    message; its last line holds the original `Type: message`."""
    lines = [line for line in str(exc).splitlines() if line.strip()]
    if not lines:
        return type(exc).__name__
    last = lines[-1].strip()
    return re.sub(r"^[\w.]*(DataError|CheckpointError): ", "", last)


def main(argv: list[str] | None = None) -> int:
    """Console entry point of `mrm-train`; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    setup_logging()
    try:
        config, resume = resolve_config(args, parser)
        return train(config, resume)
    except CliError as exc:
        sys.stderr.write(f"{PROG}: error: {_one_line(exc)}\n")
        return exc.exit_code
    except (DataError, CheckpointError, OSError) as exc:
        sys.stderr.write(f"{PROG}: error: {_one_line(exc)}\n")
        return 1


if __name__ == "__main__":
    sys.exit(main())
