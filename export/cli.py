"""`mrm-export`: write the verified ONNX graph of a monoResMatch checkpoint (optionally int8-quantized).

    mrm-export --checkpoint CKPT --output model.onnx [--net-size 384x1280] [--no-flip] [--opset 17]
    mrm-export --random-init [--seed 0] --output model.onnx ...      (untrained: smoke tests and demos)
    ... --quantize int8 [--calibration-dir DIR] [--max-int8-error 0.01] [--int8-backend auto]
                                  (int8 NNCF model at --output, its OpenVINO IR beside it: .xml + .bin;
                                   where the OpenVINO EP cannot run, onnxruntime's QDQ model: one file)

Every export is verified (onnx.checker; the service's contract; onnxruntime vs PyTorch on real images); on a
mismatch the figures are printed, nothing is written and the exit status is 1. Bad arguments exit 2, other
failures 1 (one line each). The verification table and the int8 figures go to stdout; progress and warnings to
stderr.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
from pathlib import Path

from export.options import DECONV_FORMS, resolve_deconv
from model.cli_common import CliError, OneLineArgumentParser, setup_logging
from model.sizes import DEFAULT_NET_SIZE, check_net_size

PROG = "mrm-export"
log = logging.getLogger(PROG)


def net_size(text: str) -> tuple[int, int]:
    """'384x1280' -> (384, 1280); both positive multiples of SIZE_MULTIPLE."""
    parts = text.lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        raise argparse.ArgumentTypeError(f"net size must be HxW, e.g. 384x1280 (got {text!r})")
    try:
        return check_net_size((int(parts[0]), int(parts[1])))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> OneLineArgumentParser:
    parser = OneLineArgumentParser(
        prog=PROG,
        description="Export monoResMatch to ONNX: image uint8 (N,H,W,3) RGB -> disparity float32 (N,H,W) px, "
        "with resize, flip averaging, post-processing and the W/net-width rescale inside the graph; "
        "verified against PyTorch before anything is written.",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", type=Path, help="monoResMatch checkpoint (.pt) to export")
    source.add_argument(
        "--random-init", action="store_true", help="export an UNTRAINED, seeded network (mrm.trained=false)"
    )
    parser.add_argument("--output", type=Path, required=True, help="ONNX file to write")
    parser.add_argument("--seed", type=int, default=None, help="seed of --random-init (default 0)")
    parser.add_argument(
        "--net-size",
        type=net_size,
        default=DEFAULT_NET_SIZE,
        metavar="HxW",
        help=f"network input size (default {DEFAULT_NET_SIZE[0]}x{DEFAULT_NET_SIZE[1]})",
    )
    parser.add_argument(
        "--no-flip", action="store_true", help="single pass, no flip post-processing (half the work)"
    )
    parser.add_argument(
        "--opset", type=int, default=17, help="ONNX opset, 17..20 (default 17; TorchScript exporter)"
    )
    parser.add_argument(
        "--deconv",
        choices=["auto", *DECONV_FORMS],
        default="auto",
        help="deconvolutions as ConvTranspose (transposed), one 3x3 conv + DepthToSpace (subpixel) or s*s "
        "2x2 convs interleaved (polyphase), the same function; auto (default): polyphase for a model that "
        "runs on onnxruntime's CPU EP (int8 of --int8-backend onnxruntime; fp32 where the OpenVINO EP cannot "
        "run), else transposed",
    )
    parser.add_argument(
        "--verify-images",
        type=Path,
        metavar="DIR",
        help="verify on the images in DIR at their own sizes (default: the KITTI frame shipped with the package, "
        "at 1242x375 and resized to 640x480 and 1920x1080)",
    )
    parser.add_argument(
        "--quantize",
        choices=["int8"],
        help="write an int8 model instead of fp32 (who quantizes: --int8-backend)",
    )
    parser.add_argument(
        "--calibration-dir",
        type=Path,
        metavar="DIR",
        help="real images to calibrate int8 on (default: the three KITTI frames shipped with the package)",
    )
    parser.add_argument(
        "--max-int8-error",
        type=float,
        default=None,
        metavar="FRACTION",
        help="largest mean relative error of int8 against fp32 on the verification images that is written "
        "(default 0.01)",
    )
    parser.add_argument(
        "--int8-overflow-fix",
        choices=["auto", "enable", "first_layer", "disable"],
        default=None,
        help="7-bit weights (for CPUs without VNNI) on every layer, the first (nncf only), none; auto "
        "(default): where this CPU has VNNI or AMX first_layer (nncf) or disable (onnxruntime), else enable",
    )
    parser.add_argument(
        "--int8-backend",
        choices=["auto", "nncf", "onnxruntime"],
        default=None,
        help="who quantizes: nncf (an OpenVINO IR; needs the OpenVINO EP, i.e. an Intel CPU) or onnxruntime "
        "(QDQ, one file for the CPU EP); auto (default): nncf where the OpenVINO EP runs, else onnxruntime",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return parser


def _run(args: argparse.Namespace) -> int:
    from export.onnx_export import ExportError, VerificationError, export_model, format_cases, images_in
    from model.checkpoint import CheckpointError

    if args.random_init:
        sys.stderr.write(
            f"{PROG}: WARNING: exporting an UNTRAINED network (--random-init, seed {args.seed or 0}); "
            "its disparities are meaningless (mrm.trained=false)\n"
        )
    output: Path = args.output
    try:
        if args.quantize:  # before any work: NNCF where the OpenVINO EP cannot run fails here
            from export.quantize import resolve_backend

            args.int8_backend = resolve_backend(args.int8_backend or "auto")
        deconv = resolve_deconv(args.deconv, args.int8_backend if args.quantize else None)
        verify_images = images_in(args.verify_images) if args.verify_images is not None else None
        with tempfile.TemporaryDirectory(prefix=".mrm-export-", dir=_parent(output)) as work:
            fp32_path = Path(work) / "fp32.onnx" if args.quantize else output
            report = export_model(
                fp32_path,
                checkpoint=args.checkpoint,
                net_size=args.net_size,
                flip=not args.no_flip,
                opset=args.opset,
                seed=args.seed or 0,
                verify_images=verify_images,
                deconv=deconv,
            )
            sys.stdout.write(format_cases(report.cases) + "\n")
            if args.quantize:
                _quantize(args, fp32_path, verify_images)
    except VerificationError as exc:
        sys.stdout.write(format_cases(exc.cases) + "\n")
        raise CliError(str(exc)) from exc
    except (CheckpointError, ExportError) as exc:
        raise CliError(str(exc)) from exc
    trained = "trained" if report.trained else "UNTRAINED"
    sys.stdout.write(
        f"wrote {output} ({trained}, net {report.net_size[0]}x{report.net_size[1]}, flip {report.flip}, "
        f"opset {report.opset})\n"
    )
    return 0


def _quantize(args: argparse.Namespace, fp32_path: Path, verify_images: list[Path] | None) -> None:
    """int8 of the verified fp32 export at `fp32_path` into --output (evaluated on the verification images),
    its report to stdout."""
    from export.onnx_export import images_in
    from export.quantize import DEFAULT_OVERFLOW_FIX, MAX_REL_ERROR, format_report, quantize_int8

    calibration = images_in(args.calibration_dir) if args.calibration_dir else None
    limit = MAX_REL_ERROR if args.max_int8_error is None else args.max_int8_error
    fix = args.int8_overflow_fix or DEFAULT_OVERFLOW_FIX
    report = quantize_int8(
        fp32_path,
        args.output,
        calibration,
        verify_images,
        max_rel_error=limit,
        overflow_fix=fix,
        backend=args.int8_backend,
    )
    sys.stdout.write(format_report(report) + "\n")


def _parent(output: Path) -> Path:
    parent = output.resolve().parent
    parent.mkdir(parents=True, exist_ok=True)
    return parent


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.seed is not None and not args.random_init:
        parser.error("--seed only applies to --random-init")
    int8_only = (args.calibration_dir, args.max_int8_error, args.int8_overflow_fix, args.int8_backend)
    if not args.quantize and any(value is not None for value in int8_only):
        parser.error(
            "--calibration-dir, --max-int8-error, --int8-overflow-fix and --int8-backend only apply to "
            "--quantize int8"
        )
    if args.max_int8_error is not None and not args.max_int8_error >= 0:
        parser.error(f"--max-int8-error must be a fraction >= 0 (got {args.max_int8_error})")
    from export.onnx_export import MAX_OPSET, MIN_OPSET

    if not MIN_OPSET <= args.opset <= MAX_OPSET:
        parser.error(f"--opset must be in {MIN_OPSET}..{MAX_OPSET} (got {args.opset})")
    setup_logging(args.verbose)
    try:
        return _run(args)
    except CliError as exc:
        sys.stderr.write(f"{PROG}: error: {exc}\n")
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
