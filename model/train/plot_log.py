"""Plot a training `log.csv` (written by `mrm-train`) as a PNG: `python -m model.train.plot_log LOG.csv OUT.png`.

Top: the total loss per step (and a running mean when there are enough steps), log scale. Bottom: the six
loss terms, each summed over its scales, unweighted (docs/network.md#loss-weights), with the learning rate on
a second axis.
"""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np

from model.atomic import atomic_path
from model.cli_common import CliError, OneLineArgumentParser
from model.train.run_dir import LOSS_COLUMNS

PROG = "python -m model.train.plot_log"


def read_log(path: Path) -> dict[str, np.ndarray]:
    """Columns of a log.csv as float64 arrays. Raises `CliError` for a missing, empty or foreign file."""
    try:
        with Path(path).open(newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except OSError as exc:
        raise CliError(f"cannot read {path}: {exc.strerror or exc}") from exc
    required = ("step", "loss", *LOSS_COLUMNS, "lr")
    if not rows:
        raise CliError(f"{path} holds no training steps")
    missing = [c for c in required if c not in rows[0]]
    if missing:
        raise CliError(f"{path} is not an mrm-train log.csv (no column {', '.join(missing)})")
    try:
        return {c: np.array([float(r[c]) for r in rows]) for c in rows[0] if c is not None}
    except (TypeError, ValueError) as exc:
        raise CliError(f"{path}: a value is not a number ({exc})") from exc


def running_mean(values: np.ndarray, window: int) -> np.ndarray:
    """Mean of the last `window` values at each position (fewer at the start). (N,) -> (N,)."""
    cumulative = np.cumsum(np.insert(values, 0, 0.0))
    index = np.arange(1, len(values) + 1)
    start = np.maximum(index - window, 0)
    return (cumulative[index] - cumulative[start]) / (index - start)


def plot_log(log: dict[str, np.ndarray], out: Path, title: str | None = None) -> None:
    """Write the figure to `out` (PNG, atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = log["step"]
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 7), sharex=True, constrained_layout=True)
    top.plot(steps, log["loss"], color="0.6", lw=1, marker="." if len(steps) <= 200 else None, label="loss")
    window = max(5, len(steps) // 20)
    if len(steps) >= 2 * window:
        top.plot(steps, running_mean(log["loss"], window), color="C3", lw=2, label=f"running mean ({window})")
    top.set_yscale("log")
    top.set_ylabel("total loss")
    top.grid(True, which="both", alpha=0.3)
    top.legend()
    k = max(1, min(5, len(steps) // 2))
    first, last = log["loss"][:k].mean(), log["loss"][-k:].mean()
    summary = f"mrm-train: {len(steps)} steps; mean of the first/last {k} steps {first:.3g} -> {last:.3g}"
    top.set_title(title or summary)
    for i, term in enumerate(LOSS_COLUMNS):
        bottom.plot(steps, log[term], color=f"C{i}", lw=1, label=term)
    bottom.set_yscale("log")
    bottom.set_xlabel("step")
    bottom.set_ylabel("loss term (summed over scales)")
    bottom.grid(True, which="both", alpha=0.3)
    bottom.legend(ncol=3, fontsize="small")
    lr_axis = bottom.twinx()
    lr_axis.plot(steps, log["lr"], color="k", ls="--", lw=1)
    lr_axis.set_ylim(0, 1.1 * float(log["lr"].max()))
    lr_axis.ticklabel_format(axis="y", style="sci", scilimits=(0, 0))
    lr_axis.set_ylabel("learning rate (dashed)")
    try:
        with atomic_path(out, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=110)
    finally:
        plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = OneLineArgumentParser(prog=PROG, description="Plot an mrm-train log.csv as a PNG loss curve.")
    parser.add_argument("log", type=Path, help="log.csv of a training run")
    parser.add_argument("out", type=Path, help="PNG to write")
    parser.add_argument("--title", help="figure title (default: steps and first/last losses)")
    args = parser.parse_args(argv)
    try:
        plot_log(read_log(args.log), args.out, args.title)
    except CliError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return exc.exit_code
    return 0


if __name__ == "__main__":
    sys.exit(main())
