"""`python -m benchmarks.codec --model M.onnx`: the service's own work around the model for one request, on the
KITTI frame: decoding the upload and encoding the 16-bit PNG answer, per encoder.

Rows (each the median of `--runs` runs after one untimed run, all interleaved round by round):
- `decode`: `service.maps.codec.decode_image` of the upload as served (`service.maps.png_rgb` for a plain
  8-bit RGB PNG: ISA-L and numpy, or libspng);
- `decode pillow`: Pillow's decode of the same bytes to RGB (what every other upload gets, and the baseline of
  the decode rows);
- `png16 isal`: `service.maps.codec.encode_png16` as served (scale to x256 uint16, Sub filter, ISA-L level 1);
- `png16 zlib`: the same writer with the standard library's zlib at level 1 (the fallback without `isal`);
- `pillow png`: Pillow's own 16-bit PNG encoder at compress_level 1 on the same uint16 map (the baseline of
  the encode rows: it tries every row filter).

The map is the model's real disparity of the frame (`--model`, run once on the CPU EP): compression time and
size depend on the map's smoothness, so a synthetic map would mislead.
"""

from __future__ import annotations

import io
import statistics
import sys
import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

from benchmarks.harness import DEFAULT_FRAME
from model.cli_common import CliError, OneLineArgumentParser

PROG = "benchmarks.codec"
BASELINE = "pillow png"
DECODE_BASELINE = "decode pillow"


def baseline_of(row: str) -> str:
    """The row a step's ratio is taken against: Pillow's decoder for a decode, its encoder for an encode."""
    return DECODE_BASELINE if row.startswith("decode") else BASELINE


def _pillow_rgb(upload: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(upload)).convert("RGB"))


def _pillow_png16(values: np.ndarray) -> bytes:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(values).save(buffer, format="PNG", compress_level=1)
    return buffer.getvalue()


def steps(upload: bytes, disp_px: np.ndarray) -> dict[str, Callable[[], bytes | np.ndarray]]:
    """The timed steps, by row name."""
    from service.maps.codec import PNG_SCALE, decode_image, encode_png16
    from service.maps.png16 import png16_bytes

    scaled = np.rint(np.clip(disp_px * PNG_SCALE, 0, 65535)).astype(np.uint16)
    return {
        "decode": lambda: decode_image(upload, max_pixels=100_000_000),
        DECODE_BASELINE: lambda: _pillow_rgb(upload),
        "png16 isal": lambda: encode_png16(disp_px),
        "png16 zlib": lambda: png16_bytes(scaled, compress=zlib.compress),
        BASELINE: lambda: _pillow_png16(scaled),
    }


def measure(work: Mapping[str, Callable[[], bytes | np.ndarray]], runs: int) -> dict[str, tuple[float, int]]:
    """{row: (median seconds, output bytes or 0 for the decode)} over `runs` interleaved rounds."""
    sizes = {name: len(out) if isinstance(out := step(), bytes) else 0 for name, step in work.items()}
    samples: dict[str, list[float]] = {name: [] for name in work}
    for _ in range(runs):
        for name, step in work.items():
            start = time.perf_counter()
            step()
            samples[name].append(time.perf_counter() - start)
    return {name: (statistics.median(samples[name]), sizes[name]) for name in work}


def format_table(figures: Mapping[str, tuple[float, int]], runs: int) -> str:
    lines = [f"{'step':13s} {'median ms':>10s} {'bytes':>9s} {'ratio':>7s}  baseline   ({runs} runs each)"]
    for name, (seconds, size) in figures.items():
        shown = f"{size:9d}" if size else f"{'-':>9s}"
        ratio = seconds / figures[baseline_of(name)][0]
        lines.append(f"{name:13s} {seconds * 1e3:10.2f} {shown} {ratio:6.2f}x  {baseline_of(name)}")
    return "\n".join(lines)


def build_parser() -> OneLineArgumentParser:
    parser = OneLineArgumentParser(prog=PROG, description="Decode and 16-bit PNG encode costs per request.")
    parser.add_argument("--model", type=Path, required=True, help="an export whose disparity is encoded")
    parser.add_argument(
        "--image", type=Path, default=DEFAULT_FRAME, help="the upload (default: the packaged KITTI PNG)"
    )
    parser.add_argument("--runs", type=int, default=30, help="timed runs per step (30)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """0 when it ran, 1 (one line) for a missing file or a model that does not load, 2 for bad arguments."""
    args = build_parser().parse_args(argv)
    from service.engine.session import SessionConfig, load_session
    from service.errors import ModelLoadError

    try:
        if not args.image.is_file():
            raise CliError(f"image not found: {args.image}")
        upload = args.image.read_bytes()
        session = load_session(args.model, SessionConfig(provider="cpu"))
        from service.maps.codec import decode_image

        disp_px = session.predict(decode_image(upload, max_pixels=100_000_000))
    except (CliError, ModelLoadError) as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return 1
    sys.stdout.write(format_table(measure(steps(upload, disp_px), max(args.runs, 1)), args.runs) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
