"""`mrm-predict`: run the ONNX model on image files, folders or globs, offline, with the service's codec.

Each input `DIR/name.ext` gives `OUTPUT_DIR/name_<quantity>.<png|npy|json>` (`..._colormap.png` for the
preview, `name_points.ply` for a point cloud), written atomically. A video input (`service.offline.video`, needs
opencv-python-headless) gives `name_<quantity>.mp4` with `--format mp4` (the input beside the colour-mapped map,
2W x H, same frame rate) or `name/000000.npy`, ... with `--format npy`.

A batch that finishes: an input that fails (unreadable, over --max-bytes, not an image, a truncated video, an
output that cannot be written) is one line on stderr and the run goes on. The exit status is 0 when every
input was written (or already there), 1 when any failed or a pattern matched nothing, 2 for a usage error;
after failures the last line on stderr says "N of M inputs failed" and stdout lists them, one a line (names
escaped by `service.offline.inputs.shown`, as everywhere mrm-predict prints one). Outputs that exist are
complete (atomic writes) and are skipped, so a re-run resumes; `--overwrite` recomputes them. `--shard K/N`
(0-based K) keeps the inputs whose 0-based index i in the sorted listing satisfies i % N == K, so N jobs of a
cluster array split the inputs with no coordination. `--jobs N` is the throughput mode
(`service.offline.throughput`), `--engine ray` runs on a Ray cluster (`service.offline.ray_engine`).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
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
from service.offline.atomic import write_atomically
from service.offline.inputs import ALL, Shard, expand_inputs, parse_shard, shown
from service.offline.throughput import ordered_map
from service.offline.video import VIDEO_SUFFIXES, VideoSummary, is_video, video_to_mp4, video_to_npy
from service.params import FOCAL_PX
from service.settings import PROVIDERS, Settings

PROG = "mrm-predict"
IMAGE_SUFFIXES = frozenset({".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff"})
#: The --format of video inputs only: a side-by-side video (`service.offline.video`).
MP4 = "mp4"
#: The file extension of each image output format (what `render` encodes).
EXTENSIONS = {
    OutputFormat.PNG: ".png",
    OutputFormat.NPY: ".npy",
    OutputFormat.JSON: ".json",
    OutputFormat.COLORMAP: ".png",
    OutputFormat.PLY: ".ply",
}
ENGINES = ("local", "ray")
#: Exit status when any input failed or a pattern matched nothing (2 is a usage error).
EXIT_FAILED = 1
#: Per-input errors: reported, counted, and the run goes on.
INPUT_ERRORS = (ImageError, OSError)

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class PredictOptions:
    """What to compute for every image and how to store it."""

    request: MapRequest
    max_pixels: int
    #: `--format mp4`: videos become side-by-side videos (request.fmt is then COLORMAP)
    mp4: bool = False
    #: images larger than this on disk are refused before they are read (videos are streamed)
    max_bytes: int = Settings.model_fields["max_upload_bytes"].default


@dataclass(frozen=True)
class Item:
    """One input and the file (or, for a video's frames, the folder) it is written to."""

    source: Path
    output: Path
    #: the output is a folder (a video's `.npy` frames), not a file
    folder: bool = False
    #: why the item cannot be computed (another input already takes its output), or None
    clash: str | None = None


def build_parser() -> argparse.ArgumentParser:
    defaults = Settings.model_fields
    parser = OneLineArgumentParser(prog=PROG, description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument(
        "inputs",
        nargs="+",
        metavar="INPUT",
        help="image or video files, folders (not recursive) or globs (** is recursive, without entering "
        "directory symlinks)",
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
    parser.add_argument(
        "--max-bytes",
        type=int,
        default=defaults["max_upload_bytes"].default,
        help="skip larger image files, checked before reading, bytes (default %(default)s: the service's "
        "max_upload_bytes; videos are streamed)",
    )
    parser.add_argument("--shard", type=parse_shard, help="process only shard K (0-based) of N, e.g. 0/4")
    parser.add_argument("--overwrite", action="store_true", help="recompute inputs whose outputs exist")
    parser.add_argument(
        "--engine", choices=ENGINES, default="local", help="local (default) or ray (Ray Data)"
    )
    parser.add_argument(
        "--ray-address", help="ray: the cluster to join (default: RAY_ADDRESS, or a new local instance)"
    )
    parser.add_argument(
        "--actors", type=int, default=1, help="ray: actors, one model session each (default 1)"
    )
    return parser


def read_input(source: Path, max_bytes: int) -> bytes:
    """The bytes of `source`; ImageError if its size (from stat, before reading) exceeds `max_bytes`.

    Reads at most max_bytes + 1 bytes, so a file that grows after the stat is refused too, never read
    whole. Raises OSError for an unreadable file."""
    size = source.stat().st_size
    if size > max_bytes:
        raise ImageError(f"{size} bytes exceeds --max-bytes={max_bytes}")
    with source.open("rb") as stream:
        data = stream.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise ImageError(f"more than --max-bytes={max_bytes} bytes")
    return data


def output_name(source: Path, options: PredictOptions, extension: str) -> str:
    request = options.request
    if request.fmt is OutputFormat.PLY:
        return f"{source.stem}_points{extension}"
    suffix = "_colormap" if request.fmt is OutputFormat.COLORMAP else ""
    return f"{source.stem}_{request.quantity.value}{suffix}{extension}"


def output_path(source: Path, output_dir: Path, options: PredictOptions) -> Path:
    """Where `source` is written: a file, or the folder of a video's `.npy` frames."""
    if not is_video(source):
        return output_dir / output_name(source, options, EXTENSIONS[options.request.fmt])
    if options.mp4:
        return output_dir / f"{source.stem}_{options.request.quantity.value}.mp4"
    return output_dir / source.stem


def predict_file(session: DepthSession, source: Path, options: PredictOptions) -> Rendered:
    """Decode -> predict -> encode one file (`service.maps.pipeline`). Raises ImageError, OSError."""
    decoded = decode(read_input(source, options.max_bytes), max_pixels=options.max_pixels)
    return render(predict(session, decoded, options.request), options.request)


def predict_video(session: DepthSession, source: Path, output: Path, options: PredictOptions) -> VideoSummary:
    """A video to `output` (`service.offline.video`): what it gave. Raises ImageError, OSError."""
    request = options.request
    if options.mp4:
        return video_to_mp4(session, source, output, request, options.max_pixels)
    if request.fmt is not OutputFormat.NPY:
        raise ImageError(f"a video takes --format {MP4} or npy, not {request.fmt.value}")
    return video_to_npy(session, source, output, request, options.max_pixels)


@dataclass(frozen=True)
class Written:
    """What one input gave: where its focal came from, and for a video its line (`VideoSummary.note`)."""

    focal_source: str
    note: str | None = None


def process(session: DepthSession, options: PredictOptions, item: Item) -> Written:
    """The whole work of one input, shared by the local and the Ray engine: predict, write atomically.

    Raises ImageError or OSError (a per-input failure); nothing is left at `item.output` then."""
    if is_video(item.source):
        summary = predict_video(session, item.source, item.output, options)
        return Written(summary.focal_source.value, summary.note())
    if options.mp4:
        raise ImageError(f"--format {MP4} takes videos, not images")
    rendered = predict_file(session, item.source, options)
    write_atomically(item.output, rendered.encoded.body)
    return Written(rendered.focal_source.value)


def describe(exc: Exception) -> str:
    """A per-input error as one line: the service's detail (one line already, names in it escaped by `shown` where
    it was raised: `service.errors.ServiceError` would fold a raw newline into a space), or an OSError's reason
    and the names it concerns, escaped here."""
    if isinstance(exc, ImageError):
        return exc.detail
    if isinstance(exc, OSError) and exc.strerror:
        names = [shown(f) for f in (exc.filename, exc.filename2) if f is not None]
        return ": ".join([exc.strerror, *names])
    return shown(exc)


@dataclass
class Outcome:
    """What a run did: the items written, the inputs that failed (with why), the items skipped as done, and
    where the focal of each written map came from."""

    written: int = 0
    done: int = 0
    failures: list[tuple[Path, str]] = field(default_factory=list)
    focal_sources: Counter[str] = field(default_factory=Counter)

    def fail(self, source: Path, reason: str) -> None:
        self.failures.append((source, reason))
        tqdm.write(f"{PROG}: skipped {shown(source)}: {reason}", file=sys.stderr)

    def wrote(self, item: Item, written: Written) -> None:
        self.written += 1
        self.focal_sources[written.focal_source] += 1
        if written.note is not None:
            tqdm.write(
                f"{PROG}: {shown(item.source)} -> {shown(item.output.name)}: {written.note}", file=sys.stderr
            )


def plan(sources: Sequence[Path], output_dir: Path, options: PredictOptions) -> list[Item]:
    """One item per source, in order; a source whose output an earlier one takes gets a `clash`."""
    owners: dict[Path, Path] = {}
    items = []
    for source in sources:
        output = output_path(source, output_dir, options)
        owner = owners.setdefault(output, source)
        clash = None if owner == source else f"output {shown(output.name)} already written for {shown(owner)}"
        items.append(Item(source, output, is_video(source) and not options.mp4, clash))
    return items


def run_items(
    session: DepthSession, items: Sequence[Item], options: PredictOptions, outcome: Outcome, jobs: int = 1
) -> None:
    """Process every item, `jobs` at once (`service.offline.throughput`), into `outcome`."""
    results = ordered_map(partial(process, session, options), items, jobs, INPUT_ERRORS)
    for item, result in tqdm(results, desc=PROG, unit="input", total=len(items), file=sys.stderr):
        if isinstance(result, Exception):
            outcome.fail(item.source, describe(result))
        else:
            outcome.wrote(item, result)


def run(
    session: DepthSession, sources: Sequence[Path], output_dir: Path, options: PredictOptions, jobs: int = 1
) -> int:
    """Predict every source into output_dir (outputs there are recomputed), `jobs` at once; returns the number
    of failures (each reported on stderr)."""
    outcome = Outcome()
    items = select(plan(sources, output_dir, options), ALL, True, outcome)
    run_items(session, items, options, outcome, jobs)
    return len(outcome.failures)


def _map_request(args: argparse.Namespace) -> MapRequest:
    """The request of the command line; exits 2 with a one-line reason for bad camera values."""
    try:
        if args.focal_px is not None:
            FOCAL_PX.check("--focal-px", args.focal_px)
    except ValueError as exc:
        fail(PROG, str(exc), exit_code=2)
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


def _check_counts(args: argparse.Namespace) -> None:
    for flag, value in (("--jobs", args.jobs), ("--actors", args.actors), ("--max-bytes", args.max_bytes)):
        if value < 1:
            fail(PROG, f"{flag} must be at least 1, got {value}", exit_code=2)


def is_done(item: Item) -> bool:
    """The item's output is there: complete, since it is only ever renamed into place whole. Something else
    in its place (a directory where a file goes) is not done: writing it fails, and says why."""
    return item.output.is_dir() if item.folder else item.output.is_file()


def select(items: Sequence[Item], shard: Shard, overwrite: bool, outcome: Outcome) -> list[Item]:
    """The items of `shard` still to compute (all of them with `overwrite`); counts the rest as done."""
    selected = [item for i, item in enumerate(items) if i % shard.n == shard.k]
    for item in selected:
        if item.clash is not None:
            outcome.fail(item.source, item.clash)
    todo = [item for item in selected if item.clash is None and (overwrite or not is_done(item))]
    outcome.done = len(selected) - len(todo) - len(outcome.failures)
    if shard != ALL or outcome.done:
        sys.stderr.write(
            f"{PROG}: {len(selected)} inputs in shard {shard} of {len(items)}; "
            f"{outcome.done} already done, {len(todo)} to compute\n"
        )
    return todo


def _load(model: Path, config: SessionConfig, options: PredictOptions) -> DepthSession:
    """The model's session, checked against the request; exits 1 with one line for a bad model."""
    try:
        session = load_session(model, config)
        check_request(options.request, session)
    except (ModelLoadError, UnsupportedParameterError) as exc:
        fail(PROG, exc.detail)
    return session


def _local(args: argparse.Namespace, todo: Sequence[Item], options: PredictOptions, outcome: Outcome) -> None:
    """Load the session here and run the items on it, `--jobs` at once."""
    config = SessionConfig(provider=args.provider, threads=args.threads, streams=args.jobs)
    run_items(_load(args.model, config, options), todo, options, outcome, args.jobs)


def _ray(args: argparse.Namespace, todo: Sequence[Item], options: PredictOptions, outcome: Outcome) -> None:
    """Run the items on Ray actors (`service.offline.ray_engine`); exits 1 with one line if Ray cannot."""
    from service.offline.ray_engine import RayEngineError, reach, run_ray

    config = SessionConfig(provider=args.provider, threads=args.threads)
    try:
        reach(args.ray_address)  # an unreachable cluster fails at once, before the model loads
        # the model is checked here first: an actor that cannot load it dies inside Ray, with pages of traces
        _load(args.model, replace(config, threads=1), options)
        failures, focal_sources = run_ray(todo, options, args.model, config, args.ray_address, args.actors)
    except RayEngineError as exc:
        fail(PROG, exc.detail)
    for source, reason in failures:
        outcome.fail(source, reason)
    outcome.written = len(todo) - len(failures)
    outcome.focal_sources.update(focal_sources)


def report(outcome: Outcome, total: int, unmatched: Sequence[str]) -> int:
    """The closing line on stderr, and the failed inputs on stdout, one a line (escaped by `shown`), for a
    retry list; returns the exit status (0, or EXIT_FAILED)."""
    failures = outcome.failures
    if failures:
        sys.stderr.write(f"{PROG}: {len(failures)} of {total} inputs failed (listed on stdout)\n")
        sys.stdout.writelines(
            f"{shown(source)}\n" for source, _ in sorted(failures, key=lambda f: os.fsencode(f[0]))
        )
    return EXIT_FAILED if failures or unmatched else 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of `mrm-predict`; returns 1 if any input failed (bad arguments exit 2, a bad model 1)."""
    args = build_parser().parse_args(argv)
    setup_logging()
    _check_counts(args)
    options = PredictOptions(_map_request(args), args.max_pixels, args.output_format == MP4, args.max_bytes)
    sources, unmatched = expand_inputs(args.inputs, IMAGE_SUFFIXES | VIDEO_SUFFIXES)
    for pattern in unmatched:
        sys.stderr.write(f"{PROG}: no image matches {shown(pattern)}\n")
    if not sources:
        fail(PROG, "no input images", exit_code=2)
    try:
        args.output_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        fail(PROG, f"cannot create {shown(args.output_dir)}: {describe(exc)}")
    outcome = Outcome()
    todo = select(plan(sources, args.output_dir, options), args.shard or ALL, args.overwrite, outcome)
    total = len(todo) + len(outcome.failures)
    start = time.perf_counter()
    if todo:
        (_ray if args.engine == "ray" else _local)(args, todo, options, outcome)
    sys.stderr.write(
        f"{PROG}: wrote {outcome.written} of {total} maps to {shown(args.output_dir)}"
        f"{focal_note(outcome.focal_sources)}{throughput_note(len(todo), time.perf_counter() - start)}\n"
    )
    return report(outcome, total, unmatched)
