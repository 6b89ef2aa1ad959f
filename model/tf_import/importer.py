"""`mrm-import-tf`: turn one of the authors' TensorFlow checkpoints into a checkpoint of ours
(docs/training.md#authors-checkpoints-mrm-import-tf).

The reference (`main.py`) saves TF1 checkpoints `model-<step>`: a `.index` + `.data-*` pair (the `.meta`
graph is not needed) and a text file `checkpoint` naming the latest one. A training checkpoint holds 332
entries (tests/data/golden/tf_checkpoint_variables.md): the 110 model variables, an Adam slot pair
`<var>/Adam`, `<var>/Adam_1` per variable, and `beta1_power`, `beta2_power`; no global step.

The import maps each model variable onto the parameter that `model.tf_import.names.tf_variable_name` names (weights
`permute(3, 2, 0, 1)` for convs and deconvs alike, biases copied), skips the optimizer state (and a scalar
`global_step`/`Variable`, should a re-saved checkpoint hold one), and refuses a checkpoint with a missing, an
extra, a mis-shaped or a non-float32 variable, listing them. It is exact, not approximate: `ConvReLU` and
`DeconvReLU` reproduce TF 'SAME' padding and the warps reproduce the reference sampler, so the imported
network gives the TF network's outputs (tests/model/tf_import/test_importer.py).

TensorFlow (`tensorflow-cpu`, the `tf-import` extra) is imported only when a checkpoint is read.
"""

from __future__ import annotations

import argparse
import logging
import os
import re
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from tqdm import tqdm

from model.checkpoint import CheckpointError, save_checkpoint
from model.cli_common import OneLineArgumentParser, fail, setup_logging
from model.network import ModelConfig, build_model
from model.sizes import DEFAULT_NET_SIZE
from model.tf_import.names import TF_TO_TORCH_PERMUTATION, tf_variable_name

PROG = "mrm-import-tf"
TF_INSTALL_HINT = "pip install 'monoresmatch[tf-import]'"
#: Adam's slots (first and second moment) of every trainable variable.
OPTIMIZER_SLOT_SUFFIXES = ("/Adam", "/Adam_1")
#: Root-level scalars that are not model weights: Adam's power accumulators and a global step.
NON_MODEL_SCALARS = frozenset({"beta1_power", "beta2_power", "global_step", "Variable"})
#: Frame (height, width) the network sees per training dataset (docs/network.md#training-recipe; as
#: `model.train.config.DATASET_DEFAULTS`). All eight released models end on KITTI, and the reference tests
#: them at `DEFAULT_NET_SIZE` (docs/network.md#output-resize).
FRAME_HW = {"kitti": DEFAULT_NET_SIZE, "cityscapes": (512, 1024)}
_SHARD_SUFFIX = re.compile(r"\.(index|meta|data-\d+-of-\d+)$")
_LISTED = 10  # names listed per kind of problem in an error message

log = logging.getLogger(__name__)


class ExpectedVariable(NamedTuple):
    """One model variable of the reference checkpoint and the parameter of ours it becomes."""

    torch_key: str
    tf_shape: tuple[int, ...]


def expected_variables(config: ModelConfig | None = None) -> dict[str, ExpectedVariable]:
    """TF variable name -> (our state_dict key, TF shape), in our state_dict order (110 entries by default).

    TF shapes follow from ours: a torch weight is the TF weight permuted by `TF_TO_TORCH_PERMUTATION`.
    """
    with torch.device("meta"):  # shapes only: no memory, no initialisation
        state = build_model(config).state_dict()
    inverse = [TF_TO_TORCH_PERMUTATION.index(axis) for axis in range(4)]
    out = {}
    for key, value in state.items():
        shape = tuple(value.shape)
        tf_shape = tuple(shape[i] for i in inverse) if len(shape) == 4 else shape
        out[tf_variable_name(key)] = ExpectedVariable(key, tf_shape)
    return out


def is_non_model_state(name: str, shape: Sequence[int]) -> bool:
    """True for the optimizer state and a global step, which the import skips."""
    return name.endswith(OPTIMIZER_SLOT_SUFFIXES) or (name in NON_MODEL_SCALARS and len(shape) == 0)


def _listing(items: Sequence[str]) -> str:
    shown = ", ".join(items[:_LISTED])
    return f"{shown}, ... ({len(items) - _LISTED} more)" if len(items) > _LISTED else shown


def check_tf_variables(
    shapes: Mapping[str, Sequence[int]],
    dtypes: Mapping[str, str],
    expected: Mapping[str, ExpectedVariable],
    source: str,
) -> list[str]:
    """Validate a checkpoint's variable table; return the names the import skips.

    `shapes`/`dtypes` map every checkpoint entry to its TF shape and dtype name. Raises `CheckpointError`
    listing the missing, extra, mis-shaped and non-float32 model variables.
    """
    skipped = sorted(name for name, shape in shapes.items() if is_non_model_state(name, shape))
    present = set(shapes) - set(skipped)
    missing = sorted(set(expected) - present)
    extra = sorted(present - set(expected))
    misshaped = sorted(
        f"{name} {list(shapes[name])} (expected {list(var.tf_shape)})"
        for name, var in expected.items()
        if name in shapes and tuple(shapes[name]) != var.tf_shape
    )
    wrong_dtype = sorted(
        f"{name} {dtypes[name]}" for name in expected if name in dtypes and dtypes[name] != "float32"
    )
    problems = [
        f"{label} {len(items)}: {_listing(items)}"
        for label, items in (
            ("missing", missing),
            ("extra", extra),
            ("mis-shaped", misshaped),
            ("not float32", wrong_dtype),
        )
        if items
    ]
    if problems:
        raise CheckpointError(f"{source} is not a monoResMatch checkpoint: " + "; ".join(problems))
    return skipped


def resolve_prefix(path: Path) -> Path:
    """The checkpoint prefix for `path`: a prefix (`.../model-300000`), one of its files (`.index`, `.data-*`,
    `.meta`), or a directory whose `checkpoint` file names the latest prefix. Raises `CheckpointError`."""
    path = Path(path)
    if path.is_dir():
        state_file = path / "checkpoint"
        indexes = sorted(p.name[: -len(".index")] for p in path.glob("*.index"))
        if not state_file.is_file():
            found = f" (prefixes here: {', '.join(indexes)})" if indexes else " and no *.index files"
            raise CheckpointError(f"{path} has no `checkpoint` file{found}; pass a prefix like model-300000")
        match = re.search(r'^model_checkpoint_path:\s*"(.*)"\s*$', state_file.read_text(), re.MULTILINE)
        if match is None:
            raise CheckpointError(f"{state_file} names no model_checkpoint_path")
        # The file may hold the path on the machine that trained the model: use its name inside `path`.
        path = path / Path(match[1]).name
    else:
        path = path.with_name(_SHARD_SUFFIX.sub("", path.name))
    index = path.with_name(path.name + ".index")
    if not index.is_file():
        raise CheckpointError(f"no TensorFlow checkpoint at {path}: {index} not found")
    return path


def _import_tensorflow() -> Any:
    try:
        import tensorflow as tf
    except ImportError as exc:
        raise ImportError(f"reading a TensorFlow checkpoint needs TensorFlow: {TF_INSTALL_HINT}") from exc
    return tf


def import_tf_checkpoint(prefix: Path, config: ModelConfig | None = None) -> dict[str, torch.Tensor]:
    """Read the reference TF1 checkpoint at `prefix` (see `resolve_prefix`) and return our state_dict.

    Weights are `permute(3, 2, 0, 1)` of the TF kernels, biases are copied; float32, contiguous, CPU.
    Raises `CheckpointError` (unreadable file; missing/extra/mis-shaped variables) and `ImportError`
    (TensorFlow not installed).
    """
    prefix = resolve_prefix(prefix)
    tf = _import_tensorflow()
    try:
        reader = tf.train.load_checkpoint(str(prefix))
        shapes = reader.get_variable_to_shape_map()
        dtypes = {name: dtype.name for name, dtype in reader.get_variable_to_dtype_map().items()}
    except (tf.errors.OpError, ValueError) as exc:
        raise CheckpointError(f"cannot read TensorFlow checkpoint {prefix}: {exc}".splitlines()[0]) from exc
    expected = expected_variables(config)
    skipped = check_tf_variables(shapes, dtypes, expected, str(prefix))
    log.info(
        "%s: %d entries, %d model variables, skipping %d (%d Adam slots, %s)",
        prefix,
        len(shapes),
        len(expected),
        len(skipped),
        sum(name.endswith(OPTIMIZER_SLOT_SUFFIXES) for name in skipped),
        ", ".join(name for name in skipped if "/" not in name) or "no scalars",
    )
    state: dict[str, torch.Tensor] = {}
    for name, var in tqdm(expected.items(), desc="import", unit="var", file=sys.stderr):
        try:
            array = reader.get_tensor(name)
        except (tf.errors.OpError, IndexError, RuntimeError) as exc:  # a truncated .data: IndexError
            raise CheckpointError(f"cannot read {name} from {prefix}: {exc}".splitlines()[0]) from exc
        value = torch.from_numpy(np.asarray(array, dtype=np.float32))
        # conv [kh,kw,cin,cout] -> [cout,cin,kh,kw]; deconv [kh,kw,cout,cin] -> [cin,cout,kh,kw]
        if value.ndim == 4:
            value = value.permute(*TF_TO_TORCH_PERMUTATION)
        state[var.torch_key] = value.contiguous()
    return state


def _tf_step(prefix: Path) -> int | None:
    """The reference's step from the file name (`main.py`: `basename(path).split("-")[1]`)."""
    match = re.fullmatch(r".*-(\d+)", prefix.name)
    return int(match[1]) if match else None


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(
        prog=PROG,
        description="Convert a monoResMatch TensorFlow checkpoint of the authors (TF1 .index/.data-* pair) "
        "into a checkpoint for mrm-evaluate / mrm-export. Needs TensorFlow: " + TF_INSTALL_HINT,
    )
    parser.add_argument(
        "prefix",
        type=Path,
        help="checkpoint prefix such as log/CS_K/model-300000, or a folder whose `checkpoint` file names it",
    )
    parser.add_argument("--output", "-o", required=True, type=Path, help="our checkpoint to write (.pt)")
    parser.add_argument(
        "--dataset",
        choices=sorted(FRAME_HW),
        default="kitti",
        help="dataset the weights were last trained on; sets the frame mrm-evaluate feeds the network "
        "(kitti: 384x1280, the default and right for all eight released models; cityscapes: 512x1024)",
    )
    parser.add_argument(
        "--trained-on", help="free-text note recorded in the checkpoint, e.g. 'CS->K 200-acrt + 500-raw'"
    )
    parser.add_argument("--verbose", action="store_true", help="debug logging")
    return parser


def write_imported_checkpoint(
    prefix: Path,
    output: Path,
    *,
    dataset: str = "kitti",
    trained_on: str | None = None,
    source: str | None = None,
    train_config: Mapping[str, Any] | None = None,
) -> dict[str, torch.Tensor]:
    """Import the TF1 checkpoint at `prefix` (see `resolve_prefix`) and write it to `output` (atomically).

    The checkpoint records `trained=True`, `source` (default `tf-import:<prefix name>`) and a `train_config`
    with the TF checkpoint's name and step, the `dataset` and its frame size (`FRAME_HW`), `trained_on` when
    given, and the entries of `train_config` (e.g. the training camera, `baseline_m` / `focal_ratio`).
    Returns the imported state_dict. Raises as `import_tf_checkpoint`, `OSError` when `output` cannot be written.
    """
    prefix = resolve_prefix(prefix)
    config = ModelConfig()
    state = import_tf_checkpoint(prefix, config)
    with torch.device("meta"):  # no random initialisation of 42.6 M weights that are replaced anyway
        net = build_model(config)
    net.load_state_dict(state, assign=True)  # strict: every key, every shape
    recorded: dict[str, Any] = {
        "tf_checkpoint": prefix.name,
        "tf_step": _tf_step(prefix),
        "dataset": dataset,
        "frame_height": FRAME_HW[dataset][0],
        "frame_width": FRAME_HW[dataset][1],
    }
    if trained_on:
        recorded["trained_on"] = trained_on
    recorded.update(train_config or {})
    save_checkpoint(
        output,
        net,
        config,
        step=0,
        source=source or f"tf-import:{prefix.name}",
        trained=True,
        train_config=recorded,
    )
    return state


def main(argv: list[str] | None = None) -> int:
    """Entry point of `mrm-import-tf`; returns the exit status (bad arguments exit 2 from the parser)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.output.suffix != ".pt":
        parser.error(f"--output must end in .pt, got {args.output}")
    setup_logging(args.verbose)
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")  # TF C++ INFO/WARNING lines (not the pre-init notice)
    try:
        state = write_imported_checkpoint(
            args.prefix, args.output, dataset=args.dataset, trained_on=args.trained_on
        )
    except (CheckpointError, ImportError) as exc:
        fail(PROG, str(exc))
    except OSError as exc:
        fail(PROG, f"{type(exc).__name__}: {exc}")
    n_params = sum(v.numel() for v in state.values())
    log.info("wrote %s: %d tensors, %d parameters, from %s", args.output, len(state), n_params, args.prefix)
    return 0


if __name__ == "__main__":
    sys.exit(main())
