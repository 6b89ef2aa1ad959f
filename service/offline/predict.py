"""`mrm-predict`: run the ONNX model on image files, folders or globs, offline, with the service's codec.

Each input `DIR/name.ext` gives `OUTPUT_DIR/name_<quantity>.<png|npy|json>` (`..._colormap.png` for the
preview, `name_points.ply` for a point cloud), written atomically. A video input (`service.offline.video`, needs
opencv-python-headless) gives `name_<quantity>.mp4` with `--format mp4` (the input beside the colour-mapped map,
2W x H, same frame rate) or `name/000000.npy`, ... with `--format npy`. A file that cannot be read or decoded is reported on stderr and skipped; the
exit status is 1 if any input failed, 0 otherwise. The last line gives the images/s over the whole run;
`--jobs N` is the throughput mode (`service.offline.throughput`).
"""

from __future__ import annotations

import argparse
import glob
import logging
import os
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path

from tqdm import tqdm

from service.cli_common import OneLineArgumentParser, fail, setup_logging
from service.engine.session import DepthSession, SessionConfig, load_session
from service.errors import ImageError, ModelLoadError, UnsupportedParameterError
from service.maps.codec import OutputFormat
from service.maps.pipeline import Camera, MapRequest, Rendered, check_request, decode, predict, render
from service.maps.pointcloud import DEFAULT_MAX_DEPTH_M, Intrinsics, check_camera
from service.maps.quantity import Quantity
from service.offline.throughput import ordered_map
from service.offline.video import VIDEO_SUFFIXES, VideoSummary, is_video, video_to_mp4, video_to_npy
from service.settings import PROVIDERS, Settings

PROG = "mrm-predict"
IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff"})
#: The --format of video inputs only: a side-by-side video (`service.offline.video`).
MP4 = "mp4"

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PredictOptions:
    """What to compute for every image and how to store it."""

    request: MapRequest
    max_pixels: int
    #: `--format mp4`: videos become side-by-side videos (request.fmt is then COLORMAP)
    mp4: bool = False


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
        help="disparity (px of the input image, default), depth (m) or uncertainty (px)",
    )
    parser.add_argument(
        "--format",
        dest="output_format",
        choices=[*(f.value for f in OutputFormat), MP4],
        default=OutputFormat.PNG.value,
        help="png: 16-bit, value x 256 (default); npy: float32; json; colormap: magma preview; "
        "ply: point cloud; mp4 (videos only): the input beside the colour-mapped map, 2W x H",
    )
    parser.add_argument(
        "--focal-px",
        type=float,
        help="focal length for depth (default: the EXIF focal, else training ratio x width)",
    )
    for name, default in (("fx", "--focal-px"), ("fy", "fx"), ("cx", "W / 2"), ("cy", "H / 2")):
        parser.add_argument(f"--{name}", type=float, help=f"ply: {name} in px (default {default})")
    parser.add_argument(
        "--max-depth",
        type=float,
        default=DEFAULT_MAX_DEPTH_M,
        help=f"ply: leave out points farther than this, metres (default {DEFAULT_MAX_DEPTH_M:g})",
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
            suffixes = IMAGE_SUFFIXES | VIDEO_SUFFIXES
            matches = sorted(p for p in path.iterdir() if p.is_file() and p.suffix.lower() in suffixes)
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
    request = options.request
    if request.fmt is OutputFormat.PLY:
        return f"{source.stem}_points{extension}"
    suffix = "_colormap" if request.fmt is OutputFormat.COLORMAP else ""
    return f"{source.stem}_{request.quantity.value}{suffix}{extension}"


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


def predict_file(session: DepthSession, source: Path, options: PredictOptions) -> Rendered:
    """Decode -> predict -> encode one file (`service.maps.pipeline`). Raises ImageError, OSError."""
    decoded = decode(source.read_bytes(), max_pixels=options.max_pixels)
    return render(predict(session, decoded, options.request), options.request)


def predict_video(
    session: DepthSession, source: Path, output_dir: Path, options: PredictOptions
) -> tuple[str, VideoSummary]:
    """A video into output_dir (`service.offline.video`): (the name written, what it gave). Raises ImageError,
    OSError."""
    request = options.request
    if options.mp4:
        name = f"{source.stem}_{request.quantity.value}.mp4"
        return name, video_to_mp4(session, source, output_dir / name, request, options.max_pixels)
    if request.fmt is not OutputFormat.NPY:
        raise ImageError(f"a video takes --format {MP4} or npy, not {request.fmt.value}")
    return source.stem, video_to_npy(session, source, output_dir / source.stem, request, options.max_pixels)


def _predict_source(
    session: DepthSession, options: PredictOptions, output_dir: Path, source: Path
) -> Rendered | tuple[str, VideoSummary]:
    """An image's rendered answer, or the name a video was written under and its summary. Raises ImageError,
    OSError."""
    if is_video(source):
        return predict_video(session, source, output_dir, options)
    if options.mp4:
        raise ImageError(f"--format {MP4} takes videos, not images")
    return predict_file(session, source, options)


def run(
    session: DepthSession,
    sources: Sequence[Path],
    output_dir: Path,
    options: PredictOptions,
    jobs: int = 1,
    focal_sources: Counter[str] | None = None,
) -> int:
    """Predict every source into output_dir, `jobs` files at once (`service.offline.throughput`); returns the number
    of failures (each reported on stderr). `focal_sources` counts where each written map's focal came from."""
    failures = 0
    focal_sources = Counter() if focal_sources is None else focal_sources
    written: dict[str, Path] = {}
    outcomes = ordered_map(
        partial(_predict_source, session, options, output_dir), sources, jobs, (ImageError, OSError)
    )
    for source, outcome in tqdm(outcomes, desc=PROG, unit="input", total=len(sources), file=sys.stderr):
        if isinstance(outcome, Exception):
            failures += 1
            tqdm.write(f"{PROG}: skipped {source}: {getattr(outcome, 'detail', outcome)}", file=sys.stderr)
            continue
        if isinstance(outcome, tuple):  # a video, already written
            video_name, summary = outcome
            written[video_name] = source
            focal_sources[summary.focal_source.value] += 1
            tqdm.write(f"{PROG}: {source} -> {video_name}: {summary.note()}", file=sys.stderr)
            continue
        name = output_name(source, options, outcome.encoded.extension)
        if name in written:
            failures += 1
            tqdm.write(
                f"{PROG}: skipped {source}: output {name} already written for {written[name]}",
                file=sys.stderr,
            )
            continue
        write_atomically(output_dir / name, outcome.encoded.body)
        written[name] = source
        focal_sources[outcome.focal_source.value] += 1
    return failures


def _map_request(args: argparse.Namespace) -> MapRequest:
    """The request of the command line; exits 2 with a one-line reason for bad camera values."""
    if args.focal_px is not None and not (0 < args.focal_px < float("inf")):
        fail(PROG, f"--focal-px must be positive, got {args.focal_px}", exit_code=2)
    camera = Camera(args.focal_px, args.fx, args.fy, args.cx, args.cy, args.max_depth)
    given = Intrinsics(*(1.0 if v is None else v for v in (camera.fx, camera.fy, camera.cx, camera.cy)))
    try:
        check_camera(given, camera.max_depth_m)
    except ValueError as exc:
        fail(PROG, str(exc), exit_code=2)
    quantity = Quantity(args.quantity)
    fmt = OutputFormat.COLORMAP if args.output_format == MP4 else OutputFormat(args.output_format)
    if fmt is OutputFormat.PLY and quantity is Quantity.UNCERTAINTY:
        fail(PROG, "--format ply takes --quantity disparity or depth, not uncertainty", exit_code=2)
    return MapRequest(quantity, fmt, camera)


def focal_note(focal_sources: Counter[str]) -> str:
    """` (focal: 2 exif, 1 assumed)`, with a leading space: where the focal of the written maps came from."""
    if not focal_sources:
        return ""
    counts = ", ".join(f"{count} {source}" for source, count in sorted(focal_sources.items()))
    return f" (focal: {counts})"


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
    options = PredictOptions(_map_request(args), args.max_pixels, mp4=args.output_format == MP4)
    sources, unmatched = expand_inputs(args.inputs)
    for pattern in unmatched:
        sys.stderr.write(f"{PROG}: no image matches {pattern}\n")
    if not sources:
        fail(PROG, "no input images", exit_code=2)
    try:
        config = SessionConfig(provider=args.provider, threads=args.threads, streams=args.jobs)
        session = load_session(args.model, config)
        check_request(options.request, session)
        args.output_dir.mkdir(parents=True, exist_ok=True)
    except (ModelLoadError, UnsupportedParameterError) as exc:
        fail(PROG, exc.detail)
    except OSError as exc:
        fail(PROG, f"cannot create {args.output_dir}: {exc}")
    start = time.perf_counter()
    focal_sources: Counter[str] = Counter()
    failed = run(session, sources, args.output_dir, options, args.jobs, focal_sources)
    sys.stderr.write(
        f"{PROG}: wrote {len(sources) - failed} of {len(sources)} maps to {args.output_dir}"
        f"{focal_note(focal_sources)}{throughput_note(len(sources), time.perf_counter() - start)}\n"
    )
    return 1 if failed or unmatched else 0
