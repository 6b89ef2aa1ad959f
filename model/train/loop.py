"""The training loop of `mrm-train` around one `train_step` (docs/network.md#training-recipe; MRM
`main.py::train`).

Step numbering: row `step` = n of `log.csv` is the n-th update (TF's 0-based step n - 1), and a checkpoint
of step n holds the state after n updates. The learning rate of the update with 0-based index i is
lr / 2^k, k = the number of listed steps < i: as in MRM, the halving runs after the update of the listed
(0-based) step, so the new rate applies from the next one.

Stopping: a non-finite loss or gradient stops the run before the step is applied (`NonFiniteError`, the
last good checkpoint is named); SIGINT/SIGTERM finish the step, save it and exit with 128 + signal.

Several processes: `--batch-size` is the global batch, split evenly over them, so the data stream of a step
does not depend on their number G. With G > 1 berHu's threshold and the valid-pixel count are taken per
process (over B/G samples), a small deviation from the single-process batch statistics.
"""

from __future__ import annotations

import logging
import math
import signal
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import FrameType
from typing import Any

import torch
from torch import Tensor, nn
from torch.utils.data import DataLoader
from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from model.checkpoint import check_state_dict, model_config_from, read_checkpoint
from model.cli_common import CliError, first_line
from model.losses import LOSS_TERMS, LossConfig, MonoResMatchLoss
from model.network import ModelConfig, MonoResMatch, NetworkOutput, build_model
from model.train.config import ADAM_BETAS, ADAM_EPS, TrainConfig
from model.train.data import ShardedStreamSampler, StereoProxyDataset
from model.train.distributed import (
    Distributed,
    any_process,
    distributed_runtime,
    mean_over_processes,
    world_size_from_env,
)
from model.train.run_dir import (
    Checkpoints,
    NonFiniteError,
    Resume,
    StepLog,
    TensorBoard,
    TrainingStopped,
    check_output_dir,
    restore_rng_states,
)

LOG = logging.getLogger(__name__)

#: TensorBoard disparity images are written every this many `--log-every` intervals.
IMAGE_EVERY_LOGS = 10


def learning_rate(config: TrainConfig, update_index: int) -> float:
    """Learning rate of the update with 0-based index `update_index` (log.csv step `update_index + 1`)."""
    halvings = sum(1 for step in config.lr_halve_at if step < update_index)
    return config.lr / 2.0**halvings


# ---------------------------------------------------------------------------------------------------------
# Signals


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
# One step


@dataclass(frozen=True)
class Trainee:
    """What one update needs: the network (`model` is `net` or its DDP wrapper), optimizer, loss, ranks."""

    net: MonoResMatch
    model: nn.Module
    optimizer: torch.optim.Optimizer
    loss_fn: MonoResMatchLoss
    ddp: Distributed


def train_step(
    trainee: Trainee, batch: dict[str, Tensor], lr: float, step: int
) -> tuple[dict[str, float], NetworkOutput]:
    """Apply the update numbered `step` (1-based) with learning rate `lr` to a batch on the device.

    `batch` holds `left`, `right` (B, 3, H, W) in [0, 1] and `proxy_left`, `proxy_right` (B, 1, H, W) in px.
    Returns the `LOSS_TERMS` as floats (averaged over the processes) and the network output. Raises
    `NonFiniteError` for a non-finite loss or gradient and `TrainingStopped` for a failed forward/backward
    (e.g. CUDA out of memory); in both cases the weights are left as they were.
    """
    for group in trainee.optimizer.param_groups:
        group["lr"] = lr
    try:
        losses, output = _forward_backward(trainee, batch, step)
    except RuntimeError as exc:  # e.g. CUDA out of memory, or a diverged state breaking a warp
        raise TrainingStopped(f"step {step} failed: {type(exc).__name__}: {first_line(exc)}") from exc
    trainee.optimizer.step()
    return losses, output


def _forward_backward(
    trainee: Trainee, batch: dict[str, Tensor], step: int
) -> tuple[dict[str, float], NetworkOutput]:
    """Forward (bf16 autocast on CUDA), loss (float32) and backward; a bad step never reaches the weights."""
    on_cuda = batch["left"].device.type == "cuda"
    with torch.autocast(device_type="cuda", dtype=torch.bfloat16, enabled=on_cuda):
        output = trainee.model(batch["left"])
    output = _as_float32(output)
    terms = trainee.loss_fn(output, batch["left"], batch["right"], batch["proxy_left"], batch["proxy_right"])
    stacked = torch.stack([terms[name].detach().float() for name in LOSS_TERMS])
    losses = dict(zip(LOSS_TERMS, mean_over_processes(stacked, trainee.ddp).tolist(), strict=True))
    if not all(math.isfinite(v) for v in losses.values()):
        bad = ", ".join(f"{k}={v}" for k, v in losses.items() if not math.isfinite(v))
        raise NonFiniteError(f"non-finite loss at step {step} ({bad})")
    trainee.net.zero_grad(set_to_none=True)
    terms["total"].backward()
    grads = [p.grad for p in trainee.net.parameters() if p.grad is not None]
    grad_norm = float(torch.nn.utils.get_total_norm(grads))
    if not math.isfinite(grad_norm):
        raise NonFiniteError(f"non-finite gradient at step {step} (norm {grad_norm})")
    return losses, output


def _as_float32(output: NetworkOutput) -> NetworkOutput:
    """The losses run in float32 (warps and berHu on bf16 disparities would lose sub-pixel precision)."""
    return NetworkOutput(
        initial=tuple(t.float() for t in output.initial), refined=tuple(t.float() for t in output.refined)
    )


# ---------------------------------------------------------------------------------------------------------
# Setting a run up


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


def _configure_backends(device: torch.device) -> None:
    if device.type == "cuda":
        # TF32 matmuls/convolutions are fine for training (only the parity tests need exact float32).
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
        torch.backends.cudnn.benchmark = True


def _optimizer(net: MonoResMatch, config: TrainConfig, resume: Resume | None) -> torch.optim.Optimizer:
    """Adam, with the resumed checkpoint's state when it has one."""
    optimizer = torch.optim.Adam(net.parameters(), lr=config.lr, betas=ADAM_BETAS, eps=ADAM_EPS)
    if resume is not None:
        if "optimizer" in resume.payload:
            optimizer.load_state_dict(resume.payload["optimizer"])
        else:
            LOG.warning("%s holds no optimizer state: Adam restarts", resume.path)
    return optimizer


def _loader(
    dataset: StereoProxyDataset, config: TrainConfig, ddp: Distributed, device: torch.device, start_step: int
) -> DataLoader[dict[str, Tensor]]:
    """This rank's share of the global batches of steps `start_step + 1 ..`."""
    sampler = ShardedStreamSampler(
        len(dataset),
        config.batch_size,
        config.seed,
        rank=ddp.rank,
        world_size=ddp.world_size,
        start_step=start_step,
    )
    return DataLoader(
        dataset,
        batch_size=config.batch_size // ddp.world_size,
        sampler=sampler,
        num_workers=config.workers,
        pin_memory=device.type == "cuda",
        worker_init_fn=_worker_init,
    )


def _log_start(
    config: TrainConfig, samples: int, start_step: int, ddp: Distributed, device: torch.device
) -> None:
    LOG.info(
        "%d samples; steps %d..%d; global batch %d on %d process(es), %s; crop %dx%d of %dx%d; output %s",
        samples,
        start_step + 1,
        config.steps,
        config.batch_size,
        ddp.world_size,
        device,
        config.crop_height,
        config.crop_width,
        config.frame_height,
        config.frame_width,
        config.output_dir,
    )


# ---------------------------------------------------------------------------------------------------------
# The loop


class Progress:
    """Rank 0's per-step outputs: the log.csv row, the progress bar, the periodic log line and TensorBoard
    (other ranks only keep a disabled bar)."""

    def __init__(self, config: TrainConfig, start_step: int, ddp: Distributed) -> None:
        output_dir = Path(config.output_dir)
        self.config = config
        self.log = StepLog(output_dir / "log.csv", start_step) if ddp.is_main else None
        self.board = TensorBoard(output_dir / "tensorboard") if ddp.is_main else None
        self.bar = tqdm(
            total=config.steps,
            initial=start_step,
            disable=not ddp.is_main,
            unit="step",
            file=sys.stderr,
            dynamic_ncols=True,
        )

    def record(
        self,
        step: int,
        losses: dict[str, float],
        lr: float,
        images_per_s: float,
        left: Tensor,
        output: NetworkOutput,
    ) -> None:
        if self.log is None or self.board is None:
            return
        self.log.write(step, losses, lr, images_per_s)
        postfix = {"loss": f"{losses['total']:.4f}", "lr": f"{lr:.2g}", "img/s": f"{images_per_s:.2f}"}
        self.bar.set_postfix(postfix, refresh=False)
        self.bar.update(1)
        every = self.config.log_every
        if step % every == 0:
            LOG.info(
                "step %d/%d loss %.5f lr %.3g %.2f images/s",
                step,
                self.config.steps,
                losses["total"],
                lr,
                images_per_s,
            )
            self.board.scalars(step, losses, lr, images_per_s)
            if step % (every * IMAGE_EVERY_LOGS) == 0:
                self.board.images(step, left, output)

    def close(self) -> None:
        self.bar.close()
        if self.log is not None:
            self.log.close()
        if self.board is not None:
            self.board.close()


def _shut_down_workers(batches: Iterator[dict[str, Tensor]]) -> None:
    """Shut the loader's workers down now: they ignore SIGTERM, so one left running (its iterator kept
    alive by the traceback of a worker error, until a garbage collection that may never come) makes the
    interpreter's exit wait for it forever. torch has no public close(); `_shutdown_workers` is what the
    iterator's own __del__ calls (absent for num_workers=0)."""
    shutdown = getattr(batches, "_shutdown_workers", None)
    if shutdown is not None:
        shutdown()


def _stopped_by_signal(stop: StopRequest, step: int, checkpoints: Checkpoints, output_dir: str) -> int:
    signum = stop.signum or int(signal.SIGTERM)
    LOG.warning(
        "stopped by %s after step %d; checkpoint %s; continue with --resume %s",
        signal.Signals(signum).name,
        step,
        checkpoints.last_saved,
        output_dir,
    )
    return 128 + signum


def run_steps(
    config: TrainConfig,
    trainee: Trainee,
    loader: DataLoader[dict[str, Tensor]],
    checkpoints: Checkpoints,
    start_step: int,
    device: torch.device,
) -> int:
    """Steps `start_step + 1 .. config.steps`; returns the exit status (0, or 128 + signal when stopped).

    Raises `TrainingStopped` naming the last good checkpoint. The loader's workers are shut down and the
    outputs closed on every exit path.
    """
    ddp = trainee.ddp
    progress = Progress(config, start_step, ddp)
    step = start_step
    batches = iter(loader)
    try:
        with StopRequest() as stop, logging_redirect_tqdm():
            while step < config.steps:
                started = time.perf_counter()
                batch = {k: v.to(device, non_blocking=True) for k, v in next(batches).items()}
                lr = learning_rate(config, step)
                losses, output = train_step(trainee, batch, lr, step + 1)
                step += 1
                images_per_s = config.batch_size / (time.perf_counter() - started)
                progress.record(step, losses, lr, images_per_s, batch["left"], output)
                stopping = any_process(stop.signum is not None, ddp, device)
                if ddp.is_main and (step % config.save_every == 0 or step == config.steps or stopping):
                    checkpoints.save(trainee.net, trainee.optimizer, step, config, device)
                if stopping:
                    return _stopped_by_signal(stop, step, checkpoints, config.output_dir)
    except TrainingStopped as exc:
        kept = checkpoints.last_saved or "none (no checkpoint was written yet)"
        raise type(exc)(f"{exc}; training stopped, last good checkpoint: {kept}") from None
    except KeyboardInterrupt:
        LOG.warning("interrupted during step %d; last checkpoint: %s", step + 1, checkpoints.last_saved)
        return 130
    finally:
        _shut_down_workers(batches)
        del batches
        progress.close()
    if ddp.is_main:
        LOG.info("done: %d steps; last checkpoint %s", step, checkpoints.last_saved)
    return 0


def train(config: TrainConfig, resume: Resume | None) -> int:
    """Run (or continue) training; returns the exit status (0 done, 128 + signal when interrupted).

    Raises `CliError` (`NonFiniteError` for a non-finite loss or gradient), `DataError`, `CheckpointError`.
    """
    # Checked by every rank before the rendezvous of init_process_group, so before rank 0 writes anything.
    check_output_dir(config, resume)
    world_size = world_size_from_env()
    if config.batch_size % world_size:
        raise CliError(f"--batch-size {config.batch_size} must be divisible by the {world_size} processes", 2)
    with distributed_runtime(config.device) as (ddp, device):
        return _train(config, resume, ddp, device)


def _train(config: TrainConfig, resume: Resume | None, ddp: Distributed, device: torch.device) -> int:
    _configure_backends(device)
    dataset = StereoProxyDataset(
        Path(config.filenames), Path(config.data_root), Path(config.proxy_root), config.data_config()
    )
    net, start_step = build_network(config, resume)
    net.to(device).train()
    optimizer = _optimizer(net, config, resume)
    if resume is not None and isinstance(resume.payload.get("rng"), dict):
        restore_rng_states(resume.payload["rng"], device)
    if start_step >= config.steps:
        LOG.info("nothing to do: the checkpoint is at step %d and --steps is %d", start_step, config.steps)
        return 0
    model: nn.Module = net
    if ddp.world_size > 1:
        device_ids = [device.index] if device.type == "cuda" else None
        model = nn.parallel.DistributedDataParallel(net, device_ids=device_ids)
    trainee = Trainee(net, model, optimizer, MonoResMatchLoss(LossConfig()), ddp)
    loader = _loader(dataset, config, ddp, device, start_step)
    checkpoints = Checkpoints(
        Path(config.output_dir), config.keep, resume.path if resume is not None else None
    )
    if ddp.is_main:
        _log_start(config, len(dataset), start_step, ddp, device)
    return run_steps(config, trainee, loader, checkpoints, start_step, device)
