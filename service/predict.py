"""`mrm-predict`: run the ONNX model on image files, folders or globs, offline, with the service's codec.

Each input `DIR/name.ext` gives `OUTPUT_DIR/name_<quantity>.<png|npy|json>` (`..._colormap.png` for the
preview), written atomically. A file that cannot be read or decoded is reported on stderr and skipped; the
exit status is 1 if any input failed, 0 otherwise. The last line gives the images/s over the whole run;
`--jobs N` is the throughput mode (`service.throughput`).
"""

from __future__ import annotations

import argparse
import glob
import logging
import os
import sys
import tempfile
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from tqdm import tqdm

from service.cli_common import OneLineArgumentParser, fail, setup_logging
from service.codec import OutputFormat, decode_image, encode_map
from service.errors import ImageError, ModelLoadError
from service.quantity import Quantity, default_focal_px, to_quantity
from service.session import DepthSession, SessionConfig, load_session
from service.settings import PROVIDERS, Settings
from service.throughput import ordered_map

PROG = "mrm-predict"
IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff"})

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PredictOptions:
    """What to compute for every image and how to store it."""

    quantity: Quantity
    output_format: OutputFormat
    focal_px: float | None
    max_pixels: int


def build_parser() -> argparse.ArgumentParser:
    defaults = Settings.model_fields
    parser = OneLineArgumentParser(prog=PROG, description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument(
        "inputs", nargs="+", metavar="INPUT", help="image files, folders (not recursive) or globs"
    )
    parser.add_argument("--model", type=Path, required=True, help="exported ONNX model")
    parser.add_argument("--output-dir", type=Path, required=True, help="where the maps are written")
    parser.add_argument(
        "--quantity",
        choices=[q.value for q in Quantity],
        default=Quantity.DISPARITY.value,
        help="disparity (px of the input image, default) or depth (m)",
    )
    parser.add_argument(
        "--format",
        dest="output_format",
        choices=[f.value for f in OutputFormat],
        default=OutputFormat.PNG.value,
        help="png: 16-bit, value x 256 (default); npy: float32; json; colormap: magma preview",
    )
    parser.add_argument(
        "--focal-px", type=float, help="focal length for depth (default: training ratio x width)"
    )
    parser.add_argument(
        "--provider",
        choices=PROVIDERS,
        default="auto",
        help="execution provider (default auto); cuda/tensorrt fall back to the CPU provider with a warning",
    )
    parser.add_argument("--threads", type=int, default=0, help="onnxruntime threads, 0 = all available cores")
    parser.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="images in flight at once (default 1: latency mode); N > 1 also runs N OpenVINO streams "
        "sharing the threads: more images/s, the same outputs",
    )
    parser.add_argument(
        "--max-pixels",
        type=int,
        default=defaults["max_pixels"].default,
        help="skip larger images (width x height)",
    )
    return parser


def expand_inputs(patterns: Iterable[str]) -> tuple[list[Path], list[str]]:
    """(image paths in order, without duplicates; patterns that matched nothing)."""
    found: dict[Path, None] = {}
    unmatched: list[str] = []
    for pattern in patterns:
        path = Path(pattern)
        if path.is_dir():
            matches = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        elif path.is_file():
            matches = [path]
        elif glob.has_magic(pattern):
            matches = sorted(Path(p) for p in glob.glob(pattern, recursive=True) if Path(p).is_file())
        else:
            matches = []
        if not matches:
            unmatched.append(pattern)
        found.update(dict.fromkeys(matches))
    return list(found), unmatched


def output_name(source: Path, options: PredictOptions, extension: str) -> str:
    suffix = "_colormap" if options.output_format is OutputFormat.COLORMAP else ""
    return f"{source.stem}_{options.quantity.value}{suffix}{extension}"


def write_atomically(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file in the same folder and os.replace."""
    handle, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as tmp:
            tmp.write(data)
        os.replace(tmp_name, path)
    except BaseException:
        Path(tmp_name).unlink(missing_ok=True)
        raise


def predict_file(session: DepthSession, source: Path, options: PredictOptions) -> tuple[bytes, str]:
    """Decode -> predict -> encode one file: (encoded bytes, extension). Raises ImageError, OSError."""
    image = decode_image(source.read_bytes(), max_pixels=options.max_pixels)
    disp_px = session.predict(image)
    width = image.shape[1]
    focal = options.focal_px or default_focal_px(session.info.train_focal_ratio, width)
    values = to_quantity(disp_px, options.quantity, focal, session.info.train_baseline_m)
    encoded = encode_map(values, options.output_format, options.quantity)
    return encoded.body, encoded.extension


def run(
    session: DepthSession, sources: Sequence[Path], output_dir: Path, options: PredictOptions, jobs: int = 1
) -> int:
    """Predict every source into output_dir, `jobs` files at once (`service.throughput`); returns the number
    of failures (each reported on stderr)."""
    failures = 0
    written: dict[str, Path] = {}
    outcomes = ordered_map(
        partial(predict_file, session, options=options), sources, jobs, (ImageError, OSError)
    )
    for source, outcome in tqdm(outcomes, desc=PROG, unit="image", total=len(sources), file=sys.stderr):
        if isinstance(outcome, Exception):
            failures += 1
            tqdm.write(f"{PROG}: skipped {source}: {getattr(outcome, 'detail', outcome)}", file=sys.stderr)
            continue
        body, extension = outcome
        name = output_name(source, options, extension)
        if name in written:
            failures += 1
            tqdm.write(
                f"{PROG}: skipped {source}: output {name} already written for {written[name]}",
                file=sys.stderr,
            )
            continue
        write_atomically(output_dir / name, body)
        written[name] = source
    return failures


def throughput_note(images: int, seconds: float) -> str:
    """`in 2.5 s (3.2 images/s)`, with a leading space: the rate over every input, failed ones included."""
    rate = images / seconds if seconds > 0 else float("inf")
    return f" in {seconds:.1f} s ({rate:.2f} images/s)"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `mrm-predict`; returns 1 if any input failed (bad arguments exit 2, a bad model 1)."""
    args = build_parser().parse_args(argv)
    setup_logging()
    if args.jobs < 1:
        fail(PROG, f"--jobs must be at least 1, got {args.jobs}", exit_code=2)
    if args.focal_px is not None and args.focal_px <= 0:
        fail(PROG, f"--focal-px must be positive, got {args.focal_px}", exit_code=2)
    sources, unmatched = expand_inputs(args.inputs)
    for pattern in unmatched:
        sys.stderr.write(f"{PROG}: no image matches {pattern}\n")
    if not sources:
        fail(PROG, "no input images", exit_code=2)
    options = PredictOptions(
        Quantity(args.quantity), OutputFormat(args.output_format), args.focal_px, args.max_pixels
    )
    try:
        config = SessionConfig(provider=args.provider, threads=args.threads, streams=args.jobs)
        session = load_session(args.model, config)
        args.output_dir.mkdir(parents=True, exist_ok=True)
    except ModelLoadError as exc:
        fail(PROG, exc.detail)
    except OSError as exc:
        fail(PROG, f"cannot create {args.output_dir}: {exc}")
    start = time.perf_counter()
    failed = run(session, sources, args.output_dir, options, args.jobs)
    sys.stderr.write(
        f"{PROG}: wrote {len(sources) - failed} of {len(sources)} maps to {args.output_dir}"
        f"{throughput_note(len(sources), time.perf_counter() - start)}\n"
    )
    return 1 if failed or unmatched else 0
