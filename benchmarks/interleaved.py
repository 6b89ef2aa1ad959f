"""`python -m benchmarks.interleaved --models A.onnx B.onnx [...]`: latency of exports of one network, interleaved.

Each model is loaded as the service loads it (`service.engine.session.load_session`: the provider `--provider`,
default `auto` as served (OpenVINO on Intel CPUs, else the CPU EP), the precision hint `--precision`, the cores
available); after `--warmup` untimed runs of each, `--runs` rounds run every model once in turn on one frame
(`--image`, default the packaged KITTI frame), so a load spike on a shared machine hits all of them alike.
Printed per model: its provider and precision, median, min, max, the ratio of its median to the first model's,
and the mean relative error of its disparity against the first model's (mean |d - d_first| / mean |d_first|);
with `--json-out` the samples too. Why a script of its own: it compares formulations of the same graph
(`mrm-export --deconv subpixel`, `--int8-overflow-fix`), which `benchmarks.int8` (one int8 model against the
bf16 graph) does not.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from tqdm import tqdm

from benchmarks.harness import DEFAULT_FRAME, read_frame, relative_error
from model.cli_common import CliError, OneLineArgumentParser
from service.errors import ModelLoadError

PROG = "python -m benchmarks.interleaved"


@dataclass(frozen=True)
class Timing:
    """One model's samples (seconds) over the rounds, and its median's ratio to the first model's."""

    model: str
    provider: str
    precision: str
    samples_s: tuple[float, ...]
    median_s: float
    ratio_to_first: float
    rel_err_to_first: float


def time_models(
    models: list[Path], image_path: Path, precision: str, runs: int, warmup: int, provider: str = "auto"
) -> list[Timing]:
    """Interleaved timings of `models` on the image at `image_path` (module docstring)."""
    from service.engine.session import SessionConfig, load_session

    config = SessionConfig(provider=provider, precision=precision)  # type: ignore[arg-type]
    sessions = [load_session(path, config, warmup_runs=warmup) for path in models]
    image = read_frame(image_path)
    disparities = [session.predict(image) for session in sessions]
    samples: list[list[float]] = [[] for _ in sessions]
    for _ in tqdm(range(runs), desc="rounds", unit="round", file=sys.stderr, disable=None):
        for session, times in zip(sessions, samples, strict=True):
            start = time.perf_counter()
            session.predict(image)
            times.append(time.perf_counter() - start)
    first = statistics.median(samples[0])
    return [
        Timing(
            str(path),
            session.provider,
            session.precision,
            tuple(times),
            statistics.median(times),
            statistics.median(times) / first,
            relative_error(disparity, disparities[0])[0],
        )
        for path, session, times, disparity in zip(models, sessions, samples, disparities, strict=True)
    ]


def format_timings(timings: list[Timing]) -> str:
    """One line per model: median, min, max (s), ratio to the first."""
    lines = [
        f"{'model':<34} {'provider':<27} {'precision':<10} {'median s':>9} {'min':>7} {'max':>7} {'ratio':>6} "
        f"{'rel err':>9}"
    ]
    for row in timings:
        lines.append(
            f"{Path(row.model).name:<34} {row.provider:<27} {row.precision:<10} {row.median_s:9.3f} "
            f"{min(row.samples_s):7.3f} {max(row.samples_s):7.3f} {row.ratio_to_first:6.3f} "
            f"{row.rel_err_to_first:9.2e}"
        )
    lines.append(
        f"{len(timings[0].samples_s)} interleaved rounds; ratio = median / median of the first model; rel err = "
        "mean |d - d_first| / mean |d_first|"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = OneLineArgumentParser(prog=PROG, description="Interleaved latency of several exports.")
    parser.add_argument(
        "--models", type=Path, nargs="+", required=True, help="ONNX exports, the first the base"
    )
    parser.add_argument("--image", type=Path, default=DEFAULT_FRAME, help="frame to time (default: KITTI)")
    parser.add_argument("--precision", default="auto", choices=["auto", "bf16", "f32"], help="OpenVINO hint")
    parser.add_argument(
        "--provider",
        default="auto",
        choices=["auto", "openvino", "cpu"],
        help="as MRM_PROVIDER (default auto: OpenVINO on Intel CPUs, else the CPU EP)",
    )
    parser.add_argument("--runs", type=int, default=9, help="interleaved rounds (default 9)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed runs of each model (default 2)")
    parser.add_argument("--json-out", type=Path, help="also write the timings as JSON")
    args = parser.parse_args(argv)
    try:
        missing = [path for path in (*args.models, args.image) if not path.is_file()]
        if missing:
            raise CliError(f"not found: {missing[0]}")
        if args.runs < 1 or args.warmup < 0:
            raise CliError("--runs must be >= 1 and --warmup >= 0")
        timings = time_models(args.models, args.image, args.precision, args.runs, args.warmup, args.provider)
    except ModelLoadError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 1
    except CliError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return exc.exit_code
    sys.stdout.write(format_timings(timings) + "\n")
    if args.json_out is not None:
        args.json_out.write_text(json.dumps([asdict(row) for row in timings], indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
