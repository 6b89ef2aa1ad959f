"""Write an UNTRAINED checkpoint with the golden recipe's weights: `python -m benchmarks.recipe OUT.pt`.

The recipe is the one of tests/data/golden/README.md: the network's 110 variables as (TF name, TF shape)
in the reference checkpoint's order (`model.tf_import.names.tf_variable_rows`), row k (0-based) drawn from
`np.random.default_rng(seed + k)`; kernels He-normal, N(0, 1) * sqrt(2 / fan_in) in float64 then float32
(fan_in = kh * kw * cin, the last TF axis for a deconv); biases 0.01 * N(0, 1); the biases of the 10
disparity heads the constant `head_bias`. TF kernels map to torch by `permute(3, 2, 0, 1)`.

Why: benchmarks and reduced-precision checks need a reproducible network whose disparities are several
pixels (the default initialisation gives ~0.01 px) until trained weights exist; the rows come from the
network itself, so nothing under tests/ is read.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from model.checkpoint import save_checkpoint
from model.cli_common import OneLineArgumentParser
from model.network import ModelConfig, MonoResMatch, build_model
from model.tf_import.names import TF_TO_TORCH_PERMUTATION, tf_variable_name, tf_variable_rows

PROG = "python -m benchmarks.recipe"
#: The golden case A's seed and head bias (tests/data/golden/README.md).
SEED = 1000
HEAD_BIAS = 4.0
#: TF scopes of the disparity heads, whose biases are `head_bias`.
HEADS = frozenset({f"disp{k}_loss{k}" for k in range(7)} | {"r_res0", "r_res1", "r_res2"})


def network_rows(config: ModelConfig | None = None) -> list[tuple[str, tuple[int, ...]]]:
    """(TF name, TF shape) of every variable of the network, in the reference checkpoint's order."""
    net = build_model(config or ModelConfig())
    return tf_variable_rows((key, tuple(value.shape)) for key, value in net.state_dict().items())


def recipe_weights(seed: int = SEED, head_bias: float = HEAD_BIAS) -> dict[str, np.ndarray]:
    """{TF name: float32 array in TF layout} for every row of `network_rows()`, in row order."""
    out: dict[str, np.ndarray] = {}
    for i, (name, shape) in enumerate(network_rows()):
        rng = np.random.default_rng(seed + i)
        layer, kind = name.split("/")[-2:]
        if len(shape) == 4:  # conv [kh, kw, cin, cout]; deconv [kh, kw, cout, cin]
            fan_in = shape[0] * shape[1] * (shape[2] if kind == "weights" else shape[3])
            out[name] = (rng.standard_normal(shape) * np.sqrt(2.0 / fan_in)).astype(np.float32)
        elif kind == "biases" and layer in HEADS:
            out[name] = np.full(shape, head_bias, dtype=np.float32)
        else:
            out[name] = (0.01 * rng.standard_normal(shape)).astype(np.float32)
    return out


def load_recipe(net: MonoResMatch, seed: int = SEED, head_bias: float = HEAD_BIAS) -> None:
    """Load the recipe's weights into `net` (TF kernels permuted to torch's layout)."""
    weights = recipe_weights(seed, head_bias)
    state = {}
    for key in net.state_dict():
        tf_value = torch.from_numpy(weights[tf_variable_name(key)])
        state[key] = tf_value.permute(*TF_TO_TORCH_PERMUTATION) if tf_value.ndim == 4 else tf_value
    net.load_state_dict(state)


def write_recipe_checkpoint(path: Path, seed: int = SEED, head_bias: float = HEAD_BIAS) -> None:
    """Write the recipe network to `path` as a checkpoint (`trained=False`), atomically."""
    network = build_model().eval()
    load_recipe(network, seed, head_bias)
    source = f"golden recipe, SEED={seed}" + ("" if head_bias == HEAD_BIAS else f", HEAD_BIAS={head_bias}")
    save_checkpoint(path, network, ModelConfig(), trained=False, source=source)


def main(argv: Sequence[str] | None = None) -> int:
    parser = OneLineArgumentParser(
        prog=PROG,
        description="Write an UNTRAINED monoResMatch checkpoint with the golden recipe's weights "
        "(He-normal, disparity heads biased to a few px) for benchmarks and reduced-precision checks.",
    )
    parser.add_argument("out", type=Path, metavar="OUT.pt", help="checkpoint to write")
    parser.add_argument("--seed", type=int, default=SEED, help=f"seed of row 1 (default {SEED})")
    parser.add_argument(
        "--head-bias",
        type=float,
        default=HEAD_BIAS,
        help=f"bias of the 10 disparity heads (default {HEAD_BIAS})",
    )
    args = parser.parse_args(argv)
    if args.seed < 0:
        parser.error(f"--seed must be >= 0, got {args.seed}")
    try:
        write_recipe_checkpoint(args.out, args.seed, args.head_bias)
    except OSError as exc:
        sys.stderr.write(f"{PROG}: error: cannot write {args.out}: {exc.strerror or exc}\n")
        return 1
    sys.stdout.write(f"wrote {args.out} (UNTRAINED: golden recipe weights, seed {args.seed})\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
