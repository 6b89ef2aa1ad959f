"""`python -m benchmarks.throughput --model M.onnx`: images/s of `mrm-predict` over a folder, latency mode
(`--jobs 1`: one image at a time, one OpenVINO stream) against throughput mode (`--jobs N`: N images in flight on
N streams), in one process.

Frames: the frames the package ships (`benchmarks.harness.packaged_frames`: KITTI 2015 and three KITTI object
frames), `--copies` times each, written as PNG files. Each round runs `service.offline.predict.run` (decode, inference, 16-bit
PNG encode and write, as `mrm-predict` does) over all of them once per mode, the modes alternating round by
round so a load spike hits both alike; images/s per mode is the median over `--rounds` rounds, and the ratio is
throughput mode over latency mode. Each mode has its own session (streams are fixed when it is compiled),
warmed up by one untimed pass. Each row names its session: provider, precision, threads and streams.
"""

from __future__ import annotations

import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from benchmarks.harness import EngineConfig, packaged_frames
from model.cli_common import CliError, OneLineArgumentParser

PROG = "benchmarks.throughput"
FRAMES = tuple(packaged_frames())


def copy_frames(folder: Path, copies: int) -> list[Path]:
    """`copies` copies of each of FRAMES in `folder`."""
    paths = []
    for copy in range(copies):
        for index, frame in enumerate(FRAMES):
            path = folder / f"{copy:02d}_{index}_{frame.name}"
            shutil.copyfile(frame, path)
            paths.append(path)
    return paths


def images_per_s(
    model: Path, frames: Sequence[Path], jobs_list: Sequence[int], rounds: int
) -> tuple[dict[int, list[float]], dict[int, EngineConfig]]:
    """({jobs: images/s of each round}, {jobs: the session it ran}), the modes interleaved round by round."""
    from service.engine.session import SessionConfig, load_session
    from service.maps.codec import OutputFormat
    from service.maps.pipeline import Camera, MapRequest
    from service.maps.quantity import Quantity
    from service.offline.predict import PredictOptions, run

    options = PredictOptions(
        MapRequest(Quantity.DISPARITY, OutputFormat.PNG, Camera()), max_pixels=40_000_000
    )
    sessions = {jobs: load_session(model, SessionConfig(streams=jobs)) for jobs in jobs_list}
    rates: dict[int, list[float]] = {jobs: [] for jobs in jobs_list}
    with tempfile.TemporaryDirectory(prefix="mrm-throughput-out-") as out:
        for jobs, session in sessions.items():
            run(session, frames, Path(out), options, jobs)
        for _ in range(rounds):
            for jobs, session in sessions.items():
                start = time.perf_counter()
                if run(session, frames, Path(out), options, jobs):
                    raise CliError(f"mrm-predict failed on some frames with --jobs {jobs}")
                rates[jobs].append(len(frames) / (time.perf_counter() - start))
    configs = {
        jobs: EngineConfig(session.provider, session.precision, session.threads, jobs)  # type: ignore[arg-type]
        for jobs, session in sessions.items()
    }
    return rates, configs


def format_table(rates: dict[int, list[float]], frames: int, configs: dict[int, EngineConfig]) -> str:
    """One row per mode: its session (`EngineConfig.describe`), median images/s, ratio, each round's."""
    baseline = statistics.median(rates[1])
    lines = [f"{frames} frames per round, {len(rates[1])} rounds; ratio = images/s over --jobs 1's"]
    lines.append(f"{'mode':10s} {'session':44s} {'images/s':>9s} {'ratio':>6s}  per round")
    for jobs, values in rates.items():
        median = statistics.median(values)
        per_round = " ".join(f"{v:.2f}" for v in values)
        lines.append(
            f"{'--jobs ' + str(jobs):10s} {configs[jobs].describe():44s} {median:9.2f} {median / baseline:6.2f}  "
            f"{per_round}"
        )
    return "\n".join(lines)


def build_parser() -> OneLineArgumentParser:
    parser = OneLineArgumentParser(prog=PROG, description="mrm-predict images/s: --jobs 1 vs --jobs N.")
    parser.add_argument("--model", type=Path, required=True, help="the export to run")
    parser.add_argument("--jobs", type=int, default=2, help="throughput mode's --jobs (2)")
    parser.add_argument(
        "--copies", type=int, default=2, help=f"copies of each of the {len(FRAMES)} frames (2)"
    )
    parser.add_argument("--rounds", type=int, default=5, help="rounds per mode (5)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """0 when it ran, 1 (one line) when the model does not load or a frame fails, 2 for bad arguments."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if min(args.jobs, args.copies, args.rounds) < 1 or args.jobs == 1:
        parser.error("--copies and --rounds must be at least 1, --jobs at least 2")
    from service.errors import ModelLoadError

    try:
        with tempfile.TemporaryDirectory(prefix="mrm-throughput-in-") as folder:
            frames = copy_frames(Path(folder), args.copies)
            rates, configs = images_per_s(args.model, frames, (1, args.jobs), args.rounds)
    except (CliError, ModelLoadError) as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 1
    sys.stdout.write(format_table(rates, len(frames), configs) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
