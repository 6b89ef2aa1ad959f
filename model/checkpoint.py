"""Checkpoint format shared by training, evaluation, export and the TF importer.

A checkpoint is a `torch.save`d dict:

- `format`: "monoresmatch-checkpoint", `format_version`: 1
- `model_config`: `dataclasses.asdict(ModelConfig)`, so the network can be rebuilt from the file alone
- `model`: the network's `state_dict()`
- `step`: the number of optimisation steps done (0 for imported weights)
- optional: `optimizer` (state_dict), `rng` (RNG states), `train_config` (dict), `source` (free text,
  e.g. "tf-import:model-300000"), `trained` (bool; False for a seeded random initialisation)

Writes are atomic (`model.atomic.atomic_path`), so an interrupted save never leaves a truncated checkpoint.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Any

import torch
from torch import nn

from model.atomic import atomic_path
from model.cli_common import first_line
from model.network import ModelConfig, MonoResMatch, build_model

FORMAT = "monoresmatch-checkpoint"
FORMAT_VERSION = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: missing, unreadable, or not matching the network (one-line reason)."""


def save_checkpoint(
    path: Path, model: nn.Module, config: ModelConfig, *, step: int = 0, **extra: Any
) -> None:
    """Atomically write `model`'s weights, its config, the step and any `extra` entries to `path`.

    Raises `OSError` when the file cannot be written; `path` is then left as it was. A failed write (e.g. a
    full disk), which torch reports as a `RuntimeError`, becomes an `OSError` with one line that names the
    free space there, so callers handle every write failure alike.
    """
    payload: dict[str, Any] = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "model_config": dataclasses.asdict(config),
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "step": int(step),
        **extra,
    }
    try:
        with atomic_path(path) as tmp:
            torch.save(payload, tmp)
    except RuntimeError as exc:  # how torch's zip writer reports a failed write
        free_gib = shutil.disk_usage(Path(path).parent).free / 2**30
        raise OSError(
            f"cannot write checkpoint {path}: the write failed with {free_gib:.1f} GiB free there "
            f"({first_line(exc)})"
        ) from exc


def read_checkpoint(path: Path) -> dict[str, Any]:
    """Load and validate the checkpoint dict (on CPU). Raises `CheckpointError` with a one-line reason."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as exc:  # torch raises many types for corrupt files
        raise CheckpointError(f"cannot read checkpoint {path}: {type(exc).__name__}: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a monoResMatch checkpoint (no format={FORMAT!r} entry)")
    if not isinstance(payload.get("model"), dict):
        raise CheckpointError(f"{path} holds no model state_dict")
    return payload


def model_config_from(payload: dict[str, Any]) -> ModelConfig:
    """The `ModelConfig` stored in a checkpoint dict (unknown keys are an error, missing ones default)."""
    raw = payload.get("model_config") or {}
    known = {f.name for f in dataclasses.fields(ModelConfig)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise CheckpointError(f"checkpoint model_config has unknown keys: {', '.join(unknown)}")
    return ModelConfig(**raw)


def check_state_dict(model: nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """Raise `CheckpointError` listing missing, unexpected and mis-shaped tensors."""
    expected = model.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    misshaped = sorted(
        f"{k} {tuple(state[k].shape)} != {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state and tuple(state[k].shape) != tuple(v.shape)
    )
    problems = []
    if missing:
        problems.append(
            f"missing {len(missing)} ({', '.join(missing[:5])}{', ...' if len(missing) > 5 else ''})"
        )
    if unexpected:
        problems.append(
            f"unexpected {len(unexpected)} ({', '.join(unexpected[:5])}{', ...' if len(unexpected) > 5 else ''})"
        )
    if misshaped:
        problems.append(
            f"mis-shaped {len(misshaped)} ({'; '.join(misshaped[:3])}{'; ...' if len(misshaped) > 3 else ''})"
        )
    if problems:
        raise CheckpointError(f"{source} does not match the network: " + "; ".join(problems))


def load_checkpoint(path: Path, map_location: str | torch.device = "cpu") -> MonoResMatch:
    """Rebuild the network from a checkpoint alone (config + weights), in eval mode on `map_location`."""
    payload = read_checkpoint(path)
    net = build_model(model_config_from(payload))
    check_state_dict(net, payload["model"], str(path))
    net.load_state_dict(payload["model"])
    return net.to(map_location).eval()
