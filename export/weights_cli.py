"""`mrm-weights`: the authors' released monoResMatch models, from Google Drive to a verified ONNX.

    mrm-weights list [--json]
    mrm-weights fetch NAME [--output-dir models/] [--source URL|FILE] [--no-flip] [--net-size HxW]
                           [--quantize int8]
                           [--verify-images DIR] [--force]

`fetch` writes `OUTPUT_DIR/NAME.onnx` (serve it with `mrm-serve --model ...`) and `OUTPUT_DIR/NAME.pt` (for
mrm-evaluate). It needs the `weights` extra: gdown, TensorFlow (to read the TF1 checkpoint), torch and onnx.
Bad arguments exit 2, failures 1, each with one line on stderr; the verification table goes to stdout.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from export.cli import net_size
from export.weights import MAX_DOWNLOAD_BYTES, MAX_FILES, MAX_UNPACKED_BYTES
from export.weights_registry import BY_NAME, LICENCE_NOTE, MODELS, format_listing
from model.cli_common import CliError, OneLineArgumentParser, setup_logging
from model.sizes import DEFAULT_NET_SIZE

PROG = "mrm-weights"
log = logging.getLogger(PROG)


def build_parser() -> OneLineArgumentParser:
    parser = OneLineArgumentParser(
        prog=PROG,
        description="Download one of the monoResMatch models the authors released (TF1 checkpoints on Google "
        "Drive), import it exactly and export the verified ONNX the service serves.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="{list,fetch}")
    listing = commands.add_parser("list", help="the eight released models, their paper scores and licence")
    listing.add_argument("--json", action="store_true", help="machine-readable")
    fetch = commands.add_parser("fetch", help="download, import and export one model")
    fetch.add_argument("name", choices=sorted(BY_NAME), metavar="NAME", help="a name from `mrm-weights list`")
    fetch.add_argument(
        "--output-dir",
        type=Path,
        default=Path("models"),
        help="where NAME.onnx and NAME.pt go (default models/)",
    )
    fetch.add_argument(
        "--source",
        metavar="URL|FILE",
        help="a mirror URL (http/https) or a local zip / tar / folder instead of the model's Google Drive id",
    )
    fetch.add_argument(
        "--net-size",
        type=net_size,
        default=DEFAULT_NET_SIZE,
        metavar="HxW",
        help=f"network input size (default {DEFAULT_NET_SIZE[0]}x{DEFAULT_NET_SIZE[1]}, the reference's KITTI test size)",
    )
    fetch.add_argument(
        "--no-flip", action="store_true", help="single pass, no flip post-processing (the paper's 'no-pp')"
    )
    fetch.add_argument(
        "--verify-images",
        type=Path,
        metavar="DIR",
        help="verify the export on the images in DIR (see mrm-export)",
    )
    fetch.add_argument(
        "--quantize",
        choices=["int8"],
        help="export the int8 model (NNCF; NAME.xml + NAME.bin beside NAME.onnx; OpenVINO EP only)",
    )
    fetch.add_argument(
        "--max-download-bytes",
        type=_positive_int,
        default=MAX_DOWNLOAD_BYTES,
        metavar="N",
        help=f"refuse an archive (downloaded or --source FILE) larger than N bytes (default {MAX_DOWNLOAD_BYTES})",
    )
    fetch.add_argument(
        "--max-unpacked-bytes",
        type=_positive_int,
        default=MAX_UNPACKED_BYTES,
        metavar="N",
        help=f"refuse an archive that unpacks to more than N bytes (default {MAX_UNPACKED_BYTES}) "
        f"or more than {MAX_FILES} files",
    )
    fetch.add_argument("--force", action="store_true", help="import and export again even when up to date")
    for sub in (listing, fetch):
        sub.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive integer")
    return value


def _list(as_json: bool) -> int:
    if as_json:
        payload = {"models": [m.as_json() for m in MODELS], "licence": LICENCE_NOTE}
        sys.stdout.write(json.dumps(payload, indent=2) + "\n")
    else:
        sys.stdout.write(format_listing() + "\n")
    return 0


def _fetch(args: argparse.Namespace) -> int:
    from export.onnx_export import ExportError, VerificationError, format_cases, images_in
    from export.weights import Limits, WeightsError, fetch_model
    from model.checkpoint import CheckpointError

    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")  # TF C++ INFO/WARNING lines
    model = BY_NAME[args.name]
    try:
        verify_images = images_in(args.verify_images) if args.verify_images is not None else None
        result = fetch_model(
            model,
            args.output_dir,
            source=args.source,
            net_size=args.net_size,
            flip=not args.no_flip,
            verify_images=verify_images,
            force=args.force,
            int8=args.quantize == "int8",
            limits=Limits(args.max_download_bytes, args.max_unpacked_bytes),
        )
    except VerificationError as exc:
        sys.stdout.write(format_cases(exc.cases) + "\n")
        raise CliError(str(exc)) from exc
    except (WeightsError, CheckpointError, ExportError) as exc:
        raise CliError(str(exc)) from exc
    except ImportError as exc:
        raise CliError(
            f"{exc} (mrm-weights needs the `weights` extra: pip install 'monoresmatch[weights]')"
        ) from exc
    except OSError as exc:
        raise CliError(f"{type(exc).__name__}: {exc}") from exc
    if result.report is not None:
        sys.stdout.write(format_cases(result.report.cases) + "\n")
        done = "wrote"
    else:
        done = "up to date (--force exports again):"
    sys.stdout.write(
        f"{done} {result.onnx} and {result.checkpoint} ({model.name} from {result.origin}, "
        f"sha256 {result.source_sha256})\n"
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    try:
        return _list(args.json) if args.command == "list" else _fetch(args)
    except CliError as exc:
        reason = " ".join(str(exc).split())  # one line, whatever the library wrote
        sys.stderr.write(f"{PROG}: error: {reason}\n")
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
