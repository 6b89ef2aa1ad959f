"""The DDP runtime of `mrm-train`: this process's rank and world size, the device, the process group.

Several GPUs: `torchrun --nproc_per_node=G -m model.train ...`. torchrun sets RANK, WORLD_SIZE and
LOCAL_RANK; without it the process is rank 0 of 1 and no process group is started. Why the reductions live
here: every rank must take the same decisions (log the same losses, stop at the same step), so the values
they depend on are reduced over the processes first.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import Tensor

from model.cli_common import CliError


@dataclass(frozen=True)
class Distributed:
    """This process's place in a `torchrun` job (rank 0 of 1 without one)."""

    rank: int
    world_size: int
    local_rank: int

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def world_size_from_env() -> int:
    """The number of processes of the job (WORLD_SIZE, 1 without torchrun)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def choose_device(device_option: str, local_rank: int) -> torch.device:
    """`--device`: auto (cuda:LOCAL_RANK if available, else cpu), cpu, cuda or cuda:N.

    Raises `CliError` (exit status 2) for an unknown device or CUDA without CUDA.
    """
    if device_option == "auto":
        return torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(device_option)
    except RuntimeError:
        raise CliError(f"--device: unknown device {device_option!r}", exit_code=2) from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise CliError("--device: CUDA requested but not available", exit_code=2)
        if device.index is None:
            device = torch.device(f"cuda:{local_rank}")
    return device


def init_distributed(device_option: str) -> tuple[Distributed, torch.device]:
    """Read RANK/WORLD_SIZE/LOCAL_RANK (set by torchrun), choose the device, start the process group."""
    world_size = world_size_from_env()
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = choose_device(device_option, local_rank)
    if world_size > 1:
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return Distributed(rank=rank, world_size=world_size, local_rank=local_rank), device


@contextmanager
def distributed_runtime(device_option: str) -> Iterator[tuple[Distributed, torch.device]]:
    """`init_distributed`, and the process group destroyed again on every exit path."""
    ddp, device = init_distributed(device_option)
    try:
        yield ddp, device
    finally:
        if ddp.world_size > 1 and dist.is_initialized():
            dist.destroy_process_group()


def mean_over_processes(values: Tensor, ddp: Distributed) -> Tensor:
    """`values` averaged over the processes (in place; unchanged with one process)."""
    if ddp.world_size > 1:
        dist.all_reduce(values, op=dist.ReduceOp.SUM)  # gloo has no AVG
        values /= ddp.world_size
    return values


def any_process(flag: bool, ddp: Distributed, device: torch.device) -> bool:
    """True on every rank once `flag` is true on any rank."""
    value = torch.tensor([1.0 if flag else 0.0], device=device)
    if ddp.world_size > 1:
        dist.all_reduce(value, op=dist.ReduceOp.MAX)
    return bool(value.item() > 0)
