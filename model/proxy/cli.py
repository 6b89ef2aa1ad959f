"""``mrm-proxy``: SGM proxy disparity labels (paper §4) for one stereo pair or a whole dataset.

One pair::

    mrm-proxy LEFT RIGHT --out-left OUT_L.png [--out-right OUT_R.png] [--max-disp N] [--matcher sgm|sgbm]

A dataset (each line of LIST is ``LEFT RIGHT``, relative to ROOT; outputs go to
``OUT/<image path with its extension replaced by .png>`` for both views)::

    mrm-proxy --filenames LIST --data-root ROOT --output-root OUT [--workers N] [--shard K/N]
              [--write-train-list TRAIN_LIST] [--overwrite]

Dataset runs are resumable (pairs whose two outputs exist are skipped), every PNG is written to a
temporary file and renamed, a pair that fails (unreadable image, size mismatch, ...) is reported on
stderr and skipped, and the exit status is the number of failed pairs (capped to 1..125; 0 = all done).
``--shard K/N`` (0-based K) keeps the pairs whose 0-based line index ``i`` satisfies ``i % N == K``, so N
jobs of a cluster array split the list with no coordination.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import sys
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

from model.cli_common import OneLineArgumentParser, fail
from model.proxy.filelists import (
    StereoPair,
    pairs_with_proxies,
    proxy_relpath,
    read_pair_list,
    write_train_list,
)
from model.proxy.sgm import MATCHERS, SGMConfig

PROG = "mrm-proxy"
#: Largest exit status used for "this many pairs failed" (126+ mean other things to shells).
MAX_EXIT_FAILED = 125


class Shard(NamedTuple):
    """Shard ``k`` (0-based) of ``n``."""

    k: int
    n: int


def parse_shard(text: str) -> Shard:
    """``"K/N"`` → ``Shard(K, N)`` with ``0 <= K < N``; raises ``argparse.ArgumentTypeError`` otherwise."""
    try:
        k_text, n_text = text.split("/")
        shard = Shard(int(k_text), int(n_text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected K/N (e.g. 0/4), got {text!r}") from None
    if shard.n < 1 or not 0 <= shard.k < shard.n:
        raise argparse.ArgumentTypeError(f"need 0 <= K < N in K/N, got {text!r}")
    return shard


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def build_parser() -> OneLineArgumentParser:
    """The ``mrm-proxy`` argument parser (see the module docstring)."""
    parser = OneLineArgumentParser(
        prog=PROG,
        description="SGM proxy disparity labels (16-bit PNG, value = disparity*256, 0 = invalid) "
        "for one rectified stereo pair or a list of pairs.",
    )
    parser.add_argument("left", nargs="?", help="left image (single-pair mode)")
    parser.add_argument("right", nargs="?", help="right image (single-pair mode)")
    pair = parser.add_argument_group("single pair")
    pair.add_argument("--out-left", type=Path, help="output PNG for the left-view disparity")
    pair.add_argument("--out-right", type=Path, help="output PNG for the right-view disparity (optional)")
    data = parser.add_argument_group("dataset")
    data.add_argument("--filenames", type=Path, help="list file, one 'LEFT RIGHT' pair per line")
    data.add_argument("--data-root", type=Path, help="folder the list's image paths are relative to")
    data.add_argument("--output-root", type=Path, help="folder for the proxies (same relative layout)")
    data.add_argument("--workers", type=_positive_int, default=1, help="worker processes (default 1)")
    data.add_argument("--shard", type=parse_shard, help="process only shard K (0-based) of N, e.g. 0/4")
    data.add_argument("--overwrite", action="store_true", help="recompute pairs whose outputs exist")
    data.add_argument(
        "--write-train-list",
        type=Path,
        metavar="TRAIN_LIST",
        help="afterwards, write the 4-column training list 'left right left_proxy right_proxy' "
        "for every pair of the list whose two proxies exist",
    )
    algo = parser.add_argument_group("matcher")
    algo.add_argument(
        "--matcher", choices=MATCHERS, default="sgm", help="census SGM (default) or OpenCV SGBM"
    )
    algo.add_argument(
        "--max-disp",
        type=_positive_int,
        default=SGMConfig.max_disp,
        help="disparity candidates (default 192)",
    )
    return parser


def _validate(parser: OneLineArgumentParser, args: argparse.Namespace) -> None:
    dataset_flags = [args.filenames, args.data_root, args.output_root, args.shard, args.write_train_list]
    pair_mode = args.left is not None or args.right is not None or args.out_left is not None
    if pair_mode:
        if any(v is not None for v in dataset_flags) or args.workers != 1 or args.overwrite:
            parser.error(
                "give either LEFT RIGHT --out-left or --filenames/--data-root/--output-root, not both"
            )
        if args.left is None or args.right is None or args.out_left is None:
            parser.error("single-pair mode needs LEFT, RIGHT and --out-left")
        for out in (args.out_left, args.out_right):
            if out is not None and out.suffix.lower() != ".png":
                parser.error(f"outputs are PNG files, got {str(out)!r}")
    else:
        if args.out_right is not None:
            parser.error("--out-right belongs to single-pair mode (LEFT RIGHT --out-left ...)")
        missing = [
            flag
            for flag, value in (
                ("--filenames", args.filenames),
                ("--data-root", args.data_root),
                ("--output-root", args.output_root),
            )
            if value is None
        ]
        if missing:
            parser.error(f"dataset mode needs {', '.join(missing)} (or give LEFT RIGHT --out-left)")
    if args.max_disp < 2:
        parser.error(f"--max-disp must be >= 2, got {args.max_disp}")


def _say(message: str) -> None:
    from tqdm import tqdm

    tqdm.write(f"{PROG}: {message}", file=sys.stderr)


def _compute_and_write(
    left: Path, right: Path, out_left: Path, out_right: Path | None, config: SGMConfig
) -> None:
    """Read a pair, compute both proxies, write them atomically. Raises on any failure."""
    from model.disp_io import read_stereo_image, write_disparity_png
    from model.proxy.sgm import compute_disparity_pair

    img_l = read_stereo_image(left)
    img_r = read_stereo_image(right)
    if img_l.shape != img_r.shape:
        raise ValueError(f"left and right images differ in shape: {img_l.shape} vs {img_r.shape}")
    disp_l, disp_r = compute_disparity_pair(img_l, img_r, config)
    write_disparity_png(out_left, disp_l)
    if out_right is not None:
        write_disparity_png(out_right, disp_r)


class _Job(NamedTuple):
    pair: StereoPair
    data_root: Path
    output_root: Path
    config: SGMConfig


def _run_job(job: _Job) -> tuple[StereoPair, str | None]:
    """Process one dataset pair; returns ``(pair, None)`` or ``(pair, one-line reason)``, never raises."""
    try:
        _compute_and_write(
            job.data_root / job.pair.left,
            job.data_root / job.pair.right,
            job.output_root / proxy_relpath(job.pair.left),
            job.output_root / proxy_relpath(job.pair.right),
            job.config,
        )
    except Exception as exc:  # report and go on with the other pairs
        reason = " ".join(str(exc).split()) or type(exc).__name__
        return job.pair, f"{type(exc).__name__}: {reason}"
    return job.pair, None


def _outputs_exist(pair: StereoPair, output_root: Path) -> bool:
    return (output_root / proxy_relpath(pair.left)).is_file() and (
        output_root / proxy_relpath(pair.right)
    ).is_file()


def _results(jobs: Sequence[_Job], workers: int) -> Iterator[tuple[StereoPair, str | None]]:
    """Results of ``jobs`` as they finish. Raises ``BrokenProcessPool`` if a worker process dies."""
    if workers == 1 or len(jobs) <= 1:
        yield from map(_run_job, jobs)
        return
    # spawn: no fork of a process that may hold threads; each worker loads the cached numba kernels
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        for future in as_completed([pool.submit(_run_job, job) for job in jobs]):
            yield future.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _run_pair(args: argparse.Namespace, config: SGMConfig) -> int:
    try:
        _compute_and_write(Path(args.left), Path(args.right), args.out_left, args.out_right, config)
    except Exception as exc:
        fail(PROG, f"{args.left} {args.right}: {type(exc).__name__}: {' '.join(str(exc).split())}")
    return 0


def _run_dataset(args: argparse.Namespace, config: SGMConfig) -> int:
    from tqdm import tqdm

    if not args.data_root.is_dir():
        fail(PROG, f"--data-root {str(args.data_root)!r} is not a folder", 2)
    try:
        pairs = read_pair_list(args.filenames)
    except (OSError, ValueError, UnicodeDecodeError) as exc:
        fail(PROG, f"cannot read --filenames: {exc}", 2)
    shard = args.shard or Shard(0, 1)
    selected = [p for i, p in enumerate(pairs) if i % shard.n == shard.k]
    todo = selected if args.overwrite else [p for p in selected if not _outputs_exist(p, args.output_root)]
    _say(
        f"{len(selected)} pairs in shard {shard.k}/{shard.n} of {len(pairs)}; "
        f"{len(selected) - len(todo)} already done, {len(todo)} to compute ({config.matcher}, "
        f"max_disp {config.max_disp}, {args.workers} worker(s))"
    )
    cpu = os.cpu_count() or 1
    # several workers share the cores: each then runs its SGM sweeps on fewer threads
    worker_config = config if args.workers == 1 else replace(config, threads=max(1, cpu // args.workers))
    jobs = [_Job(p, args.data_root, args.output_root, worker_config) for p in todo]
    if args.workers > 1 and len(jobs) > 1:
        from model.proxy.sgm import warm_up

        warm_up(config)  # compile / cache the kernels once, before the workers load them
    failed = finished = 0
    try:
        with tqdm(total=len(jobs), unit="pair", file=sys.stderr, dynamic_ncols=True, desc=PROG) as bar:
            for pair, error in _results(jobs, args.workers):
                finished += 1
                if error is not None:
                    failed += 1
                    _say(f"failed: {pair.left} {pair.right}: {error}")
                bar.update(1)
    except KeyboardInterrupt:
        _say("interrupted; finished pairs are kept, run the same command again to resume")
        return 130
    except BrokenProcessPool:
        left = len(jobs) - finished
        _say(f"a worker process died (killed, out of memory?); {left} pairs not done, run again to resume")
        return min(failed + left, MAX_EXIT_FAILED)
    _say(f"done: {len(jobs) - failed} computed, {len(selected) - len(todo)} skipped, {failed} failed")
    if args.write_train_list is not None:
        ready = pairs_with_proxies(pairs, args.output_root)
        write_train_list(args.write_train_list, ready)
        _say(
            f"wrote {args.write_train_list} with {len(ready)} of {len(pairs)} pairs"
            + (
                f"; {len(pairs) - len(ready)} without both proxies left out"
                if len(ready) < len(pairs)
                else ""
            )
        )
    return min(failed, MAX_EXIT_FAILED)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``mrm-proxy``; returns the exit status (see the module docstring)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _validate(parser, args)
    config = SGMConfig(matcher=args.matcher, max_disp=args.max_disp)
    if args.left is not None:
        return _run_pair(args, config)
    return _run_dataset(args, config)


if __name__ == "__main__":
    sys.exit(main())
