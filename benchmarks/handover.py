"""`python -m benchmarks.handover --model M.onnx`: how long one session's run takes by what ran just before it.

Two sessions of `--model`, each as the service loads it (`service.engine.session.load_session`, default
settings), A and B. Each of `--runs` rounds times A's `predict` on one frame (`--image`, default the packaged
KITTI frame) four ways in turn: right after a run of A (as in a stream of requests), right after a run of B (as
in a loop that alternates two sessions or processes), and both again with `--pause-s` idle seconds between.
Printed: the median of each case, its ratio to the first, and this process's CPU seconds during the pauses
(onnxruntime keeps a session's intra-op threads spinning for a while after a run). Why a script: it decides how
`benchmarks.harness.time_interleaved` orders the calls it times (docs/benchmarks.md#method).
"""

from __future__ import annotations

import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from tqdm import tqdm

from benchmarks.harness import DEFAULT_FRAME, read_frame
from model.cli_common import CliError, OneLineArgumentParser
from service.errors import ModelLoadError

PROG = "python -m benchmarks.handover"
CASES = ("right after A", "right after B", "after A, then a pause", "after B, then a pause")


def time_cases(
    model: Path, image_path: Path, runs: int, pause_s: float
) -> tuple[dict[str, list[float]], float]:
    """({case: seconds of A's run in each round}, median CPU seconds of this process in a pause after a run)."""
    from service.engine.session import SessionConfig, load_session

    first, second = (load_session(model, SessionConfig()) for _ in range(2))
    image = read_frame(image_path)
    before = dict(zip(CASES, (first, second, first, second), strict=True))
    pauses = dict(zip(CASES, (0.0, 0.0, pause_s, pause_s), strict=True))
    samples: dict[str, list[float]] = {case: [] for case in CASES}
    pause_cpu: list[float] = []
    for _ in tqdm(range(runs), desc=f"{PROG}: rounds", unit="round", file=sys.stderr, disable=None):
        for case in CASES:
            before[case].predict(image)
            cpu0 = time.process_time()
            time.sleep(pauses[case])
            if pauses[case]:
                pause_cpu.append(time.process_time() - cpu0)
            start = time.perf_counter()
            first.predict(image)
            samples[case].append(time.perf_counter() - start)
    return samples, statistics.median(pause_cpu) if pause_cpu else 0.0


def format_cases(samples: dict[str, list[float]], pause_s: float, pause_cpu_s: float) -> str:
    """One line per case: median ms and ratio to the first case's median; then the pauses' CPU."""
    base = statistics.median(samples[CASES[0]])
    lines = [f"{'run of A':24s} {'median ms':>10s} {'ratio':>6s}"]
    for case, values in samples.items():
        median = statistics.median(values)
        lines.append(f"{case:24s} {median * 1e3:10.1f} {median / base:6.3f}")
    lines.append(
        f"{len(samples[CASES[0]])} rounds; pause {pause_s:.3f} s; this process's CPU in a pause after a run: "
        f"{pause_cpu_s * 1e3:.1f} ms (median)"
    )
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """0 when it ran; 1 (one line) when the model or the frame is missing or does not load; 2 for bad
    arguments."""
    parser = OneLineArgumentParser(prog=PROG, description="A session's run timed by what ran before it.")
    parser.add_argument("--model", type=Path, required=True, help="the ONNX export to run")
    parser.add_argument("--image", type=Path, default=DEFAULT_FRAME, help="frame to time (default: KITTI)")
    parser.add_argument("--runs", type=int, default=9, help="rounds (default 9)")
    parser.add_argument("--pause-s", type=float, default=0.15, help="idle seconds of the paused cases (0.15)")
    args = parser.parse_args(argv)
    if args.runs < 1 or args.pause_s <= 0:
        parser.error("--runs must be >= 1 and --pause-s > 0")
    try:
        missing = [path for path in (args.model, args.image) if not path.is_file()]
        if missing:
            raise CliError(f"not found: {missing[0]}")
        samples, pause_cpu_s = time_cases(args.model, args.image, args.runs, args.pause_s)
    except (CliError, ModelLoadError) as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 1
    sys.stdout.write(format_cases(samples, args.pause_s, pause_cpu_s) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
