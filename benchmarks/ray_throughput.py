"""`python -m benchmarks.ray_throughput --model M.onnx`: images/s of `mrm-predict --engine ray` with 1 and with
N actors, against the local engine (`--jobs 1`), in one process on a local Ray instance.

Frames: the real KITTI frames packaged with the export (`benchmarks.throughput.FRAMES`), `--copies` times each. A round runs every engine once over all of them, the engines
alternating so a load spike hits each alike, and writes 16-bit PNGs (`service.offline.predict.process`, the
work both engines share); each Ray run starts its actor pool, so an actor's session load is in its time,
as it is in a `mrm-predict --engine ray` run. images/s per engine is the median over `--rounds` rounds; the
ratio is over the local engine's. It needs the `ray` extra.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from benchmarks.throughput import copy_frames

PROG = "benchmarks.ray_throughput"
LOCAL = "local --jobs 1"


def engines(model: Path, actors: Sequence[int]) -> dict[str, Callable[[Sequence[Path], Path], int]]:
    """{name: run(frames, output folder) -> failures}: the local engine, then Ray with each actor count."""
    from service.engine.session import SessionConfig, load_session
    from service.maps.codec import OutputFormat
    from service.maps.pipeline import Camera, MapRequest
    from service.maps.quantity import Quantity
    from service.offline.predict import Outcome, PredictOptions, plan, run_items
    from service.offline.ray_engine import run_ray

    options = PredictOptions(
        MapRequest(Quantity.DISPARITY, OutputFormat.PNG, Camera()), max_pixels=40_000_000
    )
    config = SessionConfig()
    session = load_session(model, config)

    def local(frames: Sequence[Path], out: Path) -> int:
        outcome = Outcome()
        run_items(session, plan(frames, out, options), options, outcome)
        return len(outcome.failures)

    def on_ray(count: int) -> Callable[[Sequence[Path], Path], int]:
        def run(frames: Sequence[Path], out: Path) -> int:
            return len(run_ray(plan(frames, out, options), options, model, config, None, count))

        return run

    return {LOCAL: local, **{f"ray --actors {n}": on_ray(n) for n in actors}}


def images_per_s(
    model: Path, frames: Sequence[Path], actors: Sequence[int], rounds: int
) -> dict[str, list[float]]:
    """{engine: images/s of each round}, the engines interleaved round by round, after one untimed pass each."""
    runs = engines(model, actors)
    rates: dict[str, list[float]] = {name: [] for name in runs}
    with tempfile.TemporaryDirectory(prefix="mrm-ray-bench-out-") as scratch:
        for timed in (False, *([True] * rounds)):
            for name, run in runs.items():
                out = Path(scratch) / name.replace(" ", "_")
                shutil.rmtree(out, ignore_errors=True)
                out.mkdir()
                start = time.perf_counter()
                if run(frames, out):
                    raise RuntimeError(f"{name} failed on some frames")
                if timed:
                    rates[name].append(len(frames) / (time.perf_counter() - start))
    return rates


def format_table(rates: dict[str, list[float]], frames: int) -> str:
    baseline = statistics.median(rates[LOCAL])
    lines = [
        f"{frames} frames per round, {len(rates[LOCAL])} rounds, {os.cpu_count()} CPUs; ratio over {LOCAL}"
    ]
    lines.append(f"{'engine':16s} {'images/s':>9s} {'ratio':>6s}  per round")
    for name, values in rates.items():
        median = statistics.median(values)
        per_round = " ".join(f"{v:.2f}" for v in values)
        lines.append(f"{name:16s} {median:9.2f} {median / baseline:6.2f}  {per_round}")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    from service.cli_common import OneLineArgumentParser

    parser = OneLineArgumentParser(
        prog=PROG, description="mrm-predict images/s: the local engine vs Ray actors."
    )
    parser.add_argument("--model", type=Path, required=True, help="the export to run")
    parser.add_argument("--actors", type=int, nargs="+", default=[1, 2], help="Ray actor counts (1 2)")
    parser.add_argument("--copies", type=int, default=2, help="copies of each of the 6 frames (2)")
    parser.add_argument("--rounds", type=int, default=3, help="rounds per engine (3)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """0 when it ran, 1 (one line) when Ray or the model is missing or a frame fails, 2 for bad arguments."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if min(args.copies, args.rounds, *args.actors) < 1:
        parser.error("--copies, --rounds and --actors must be at least 1")
    from service.errors import ModelLoadError
    from service.offline.ray_engine import RayEngineError

    try:
        with tempfile.TemporaryDirectory(prefix="mrm-ray-bench-in-") as folder:
            frames = copy_frames(Path(folder), args.copies)
            rates = images_per_s(args.model, frames, args.actors, args.rounds)
    except (ModelLoadError, RayEngineError) as exc:
        sys.stderr.write(f"{PROG}: error: {exc.detail}\n")
        return 1
    except RuntimeError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 1
    sys.stdout.write(format_table(rates, len(frames)) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
