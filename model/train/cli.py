"""`mrm-train`: train monoResMatch with SGM (or LiDAR) proxy labels (docs/network.md#training-recipe).

    mrm-train --filenames LIST --data-root DIR --proxy-root DIR --output-dir RUN [options]
    mrm-train --resume RUN                              # continue exactly where it stopped
    torchrun --nproc_per_node=G -m model.train ...      # G processes; --batch-size stays the global batch

Defaults are the paper's for the chosen `--dataset` (`model.train.config`). Exit status: 0 done, 1 a data,
checkpoint or training failure, 2 bad arguments, 128 + signal when stopped by SIGINT/SIGTERM; every
failure is one line on stderr.
"""

from __future__ import annotations

import argparse
import logging
import re
import sys
from pathlib import Path
from typing import Any

from model.checkpoint import CheckpointError, read_checkpoint
from model.cli_common import CliError, OneLineArgumentParser, setup_logging
from model.train.config import CONFIG_FIELDS, DATASET_DEFAULTS, PROG, TrainConfig
from model.train.data import DATASETS, DataError
from model.train.loop import train
from model.train.run_dir import CHECKPOINT_DIR, Resume, find_checkpoint

LOG = logging.getLogger(__name__)

#: Options that may change on --resume without making the continuation differ from an uninterrupted run.
_HARMLESS_ON_RESUME = frozenset(
    {"steps", "output_dir", "data_root", "proxy_root", "device", "workers", "save_every", "keep", "log_every"}
)


def _int_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(part) for part in text.split(",") if part.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None


def build_parser() -> OneLineArgumentParser:
    parser = OneLineArgumentParser(
        prog=PROG,
        description="Train monoResMatch on stereo pairs with proxy disparities (paper §5.2). Defaults are the "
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


def _resumed_base(checkpoint: Path, given: dict[str, Any]) -> tuple[dict[str, Any], Resume]:
    """The checkpoint's `train_config` with the options given again (a change that makes the continuation
    differ from an uninterrupted run is logged)."""
    payload = read_checkpoint(checkpoint)
    stored = payload.get("train_config")
    if not isinstance(stored, dict):
        raise CliError(f"{checkpoint} holds no train_config (not written by {PROG}); use --init-checkpoint")
    base = dict(stored)
    base["lr_halve_at"] = tuple(base.get("lr_halve_at", ()))
    base["init_checkpoint"] = None
    if "output_dir" not in given and checkpoint.parent.name == CHECKPOINT_DIR:
        base["output_dir"] = str(checkpoint.parent.parent)
    changed = sorted(k for k, v in given.items() if k not in _HARMLESS_ON_RESUME and base.get(k) != v)
    if changed:
        LOG.warning("resuming with changed %s: not an exact continuation", ", ".join(changed))
    base.update(given)
    return base, Resume(path=checkpoint, payload=payload)


def _fresh_base(given: dict[str, Any], parser: OneLineArgumentParser) -> dict[str, Any]:
    """The dataset's defaults with the options given; the data and output options are required."""
    required = ("filenames", "data_root", "proxy_root", "output_dir")
    missing = [f"--{name.replace('_', '-')}" for name in required if name not in given]
    if missing:
        parser.error(f"the following arguments are required without --resume: {', '.join(missing)}")
    return {**DATASET_DEFAULTS[given.get("dataset", "kitti")], **given}


def _check_paths(config: TrainConfig, parser: OneLineArgumentParser) -> None:
    if not Path(config.filenames).is_file():
        parser.error(f"--filenames: no such file: {config.filenames}")
    for option, folder in (("--data-root", config.data_root), ("--proxy-root", config.proxy_root)):
        if not Path(folder).is_dir():
            parser.error(f"{option}: no such directory: {folder}")


def resolve_config(
    args: argparse.Namespace, parser: OneLineArgumentParser
) -> tuple[TrainConfig, Resume | None]:
    """The run's config and, with `--resume`, the checkpoint to continue from.

    Fresh run: dataset defaults, then the options given. Resume: the checkpoint's `train_config`, then the
    options given again. Bad options exit with status 2 (`parser.error`); raises `CliError` and
    `CheckpointError` for an unusable checkpoint.
    """
    given = {k: v for k, v in vars(args).items() if v is not None and k in CONFIG_FIELDS}
    resume = None
    if args.resume is not None:
        if args.init_checkpoint is not None:
            parser.error("--resume and --init-checkpoint exclude each other")
        base, resume = _resumed_base(find_checkpoint(Path(args.resume)), given)
    else:
        base = _fresh_base(given, parser)
    unknown = sorted(set(base) - CONFIG_FIELDS)
    if unknown:
        raise CliError(f"the checkpoint's train_config has unknown keys: {', '.join(unknown)}")
    try:
        config = TrainConfig(**base)
    except (TypeError, ValueError) as exc:
        parser.error(str(exc))
    _check_paths(config, parser)
    return config, resume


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
