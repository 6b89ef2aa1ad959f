"""`python -m benchmarks.int8`: the int8 model against the bf16 graph, timed interleaved in one process, with
the error of each on several real frames.

Sessions, each as the service runs it (`service.engine.session.load_session`, default settings but the provider and
precision): `bf16` is the fp32 export (`--model`) on the OpenVINO EP with the bf16 hint (the service's default
on AMX CPUs); `int8` is `mrm-export --quantize int8`'s model (`--model-int8`) on the OpenVINO EP, what NNCF left
float in bf16; `int8-f32`, the same with the f32 hint. The reference of every error is the fp32 export on
onnxruntime's CPU EP.

Timing: one frame (`--image`), `--warmup` untimed runs of each session, then `--runs` rounds in which every
session runs once in turn, so a load spike on a shared machine hits all of them alike; median and p95 (nearest
rank) per session and the ratio of each median to bf16's. Why interleaved: `mrm-bench` times configurations one
after the other, so a load change between them moves their ratio; this script is for the comparison.

Error per frame (`--images`, default: the packaged KITTI 2015 frame, `benchmarks.harness.DEFAULT_FRAME`, held
out from the int8 calibration frames; give more frames with `--images`): mean |d - d_fp32| / mean |d_fp32| and max |d - d_fp32|
in px, as `mrm-bench`'s.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from benchmarks.harness import DEFAULT_FRAME, percentile, read_frame, relative_error
from model.atomic import write_bytes_atomic
from model.cli_common import CliError, OneLineArgumentParser
from service.engine.session import SessionConfig, load_session

PROG = "benchmarks.int8"
DEFAULT_IMAGES = (DEFAULT_FRAME,)
#: session name -> (model role, provider setting, precision setting)
SESSIONS: Mapping[str, tuple[str, str, str]] = {
    "bf16": ("fp32", "openvino", "bf16"),
    "int8": ("int8", "openvino", "bf16"),
    "int8-f32": ("int8", "openvino", "f32"),
}
BASELINE = "bf16"


@dataclass(frozen=True)
class Row:
    """One session: its timing over the interleaved rounds, and its error on each frame."""

    session: str
    provider: str
    precision: str
    threads: int
    streams: int
    samples_s: tuple[float, ...]
    median_s: float
    p95_s: float
    ratio_to_baseline: float
    rel_err: dict[str, float]
    max_abs_err_px: dict[str, float]


def open_sessions(models: Mapping[str, Path], threads: int) -> dict[str, Any]:
    """The `SESSIONS` and the fp32 CPU reference (key "fp32-cpu"), as the service opens them."""
    opened: dict[str, Any] = {
        "fp32-cpu": load_session(models["fp32"], SessionConfig(provider="cpu", threads=threads))
    }
    for name, (role, provider, precision) in SESSIONS.items():
        config = SessionConfig(provider=provider, precision=precision, threads=threads)  # type: ignore[arg-type]
        opened[name] = load_session(models[role], config)
    return opened


def interleaved(
    sessions: Mapping[str, Any], image: np.ndarray, warmup: int, runs: int
) -> dict[str, list[float]]:
    """Seconds of each session's `predict(image)` over `runs` rounds (one run of each per round)."""
    for session in sessions.values():
        for _ in range(warmup):
            session.predict(image)
    samples: dict[str, list[float]] = {name: [] for name in sessions}
    for _ in tqdm(range(runs), desc=f"{PROG}: rounds", unit="round", file=sys.stderr, disable=None):
        for name, session in sessions.items():
            start = time.perf_counter()
            session.predict(image)
            samples[name].append(time.perf_counter() - start)
    return samples


def errors(
    sessions: Mapping[str, Any], frames: Mapping[str, np.ndarray]
) -> dict[str, dict[str, tuple[float, float]]]:
    """{session: {frame: (mean relative error, max |diff| px)}} against the "fp32-cpu" session."""
    references = {name: sessions["fp32-cpu"].predict(rgb) for name, rgb in frames.items()}
    return {
        session_name: {
            name: relative_error(session.predict(rgb), references[name]) for name, rgb in frames.items()
        }
        for session_name, session in sessions.items()
        if session_name != "fp32-cpu"
    }


def run(
    models: Mapping[str, Path], image_path: Path, frames: Sequence[Path], threads: int, warmup: int, runs: int
) -> list[Row]:
    """Open the sessions, time them interleaved on `image_path`, measure their errors on `frames`."""
    sessions = open_sessions(models, threads)
    timed = {name: sessions[name] for name in SESSIONS}
    samples = interleaved(timed, read_frame(image_path), warmup, runs)
    errs = errors(sessions, {path.name: read_frame(path) for path in frames})
    baseline = statistics.median(samples[BASELINE])
    return [
        Row(
            session=name,
            provider=session.provider,
            precision=session.precision,
            threads=session.threads,
            streams=SessionConfig().streams,
            samples_s=tuple(samples[name]),
            median_s=statistics.median(samples[name]),
            p95_s=percentile(samples[name], 95.0),
            ratio_to_baseline=statistics.median(samples[name]) / baseline,
            rel_err={frame: value[0] for frame, value in errs[name].items()},
            max_abs_err_px={frame: value[1] for frame, value in errs[name].items()},
        )
        for name, session in timed.items()
    ]


def format_table(rows: Sequence[Row], image: Path, runs: int) -> str:
    """The timing table, then the per-frame errors."""
    lines = [
        f"image {image.name}, {runs} interleaved rounds; ratio = median / median of {BASELINE}",
        f"{'session':10s} {'provider':26s} {'precision':10s} {'thr':>4s} {'str':>4s} {'p50 s':>7s} {'p95 s':>7s} "
        f"{'ratio':>6s}",
    ]
    for row in rows:
        lines.append(
            f"{row.session:10s} {row.provider:26s} {row.precision:10s} {row.threads:4d} {row.streams:4d} "
            f"{row.median_s:7.3f} {row.p95_s:7.3f} "
            f"{row.ratio_to_baseline:6.2f}"
        )
    lines.append("error vs fp32 (CPU EP): mean relative / max |diff| px")
    for frame in rows[0].rel_err:
        cells = [f"{row.session} {row.rel_err[frame]:.2e} / {row.max_abs_err_px[frame]:.2e}" for row in rows]
        lines.append(f"  {frame:22s} " + "   ".join(cells))
    return "\n".join(lines)


def build_parser() -> OneLineArgumentParser:
    parser = OneLineArgumentParser(prog=PROG, description="int8 vs bf16, interleaved, with per-frame errors.")
    parser.add_argument("--model", type=Path, required=True, help="fp32 export (mrm-export)")
    parser.add_argument(
        "--model-int8", type=Path, required=True, help="int8 export (mrm-export --quantize int8)"
    )
    parser.add_argument(
        "--image",
        type=Path,
        default=DEFAULT_FRAME,
        help="frame to time (default: the packaged KITTI 1242x375)",
    )
    parser.add_argument(
        "--images",
        type=Path,
        nargs="+",
        default=list(DEFAULT_IMAGES),
        help="frames for the errors (default: the packaged KITTI frame)",
    )
    parser.add_argument("--threads", type=int, default=0, help="threads per session (0 = the cores)")
    parser.add_argument("--runs", type=int, default=15, help="interleaved rounds (15)")
    parser.add_argument("--warmup", type=int, default=2, help="untimed runs of each session first (2)")
    parser.add_argument("--json-out", type=Path, help="also write the rows as JSON to this file")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """0 when it ran; 1 (one line) when a model is missing or a session did not load; 2 for bad arguments."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.runs < 1 or args.warmup < 1:
        parser.error("--runs and --warmup must be at least 1")
    from service.errors import ModelLoadError

    try:
        for path in (args.model, args.model_int8, args.image, *args.images):
            if not path.is_file():
                raise CliError(f"not found: {path}")
        models = {"fp32": args.model, "int8": args.model_int8}
        rows = run(models, args.image, args.images, args.threads, args.warmup, args.runs)
    except (CliError, ModelLoadError) as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 1
    sys.stdout.write(format_table(rows, args.image, args.runs) + "\n")
    if args.json_out is not None:
        write_bytes_atomic(args.json_out, (json.dumps([asdict(r) for r in rows], indent=2) + "\n").encode())
    return 0


if __name__ == "__main__":
    sys.exit(main())
