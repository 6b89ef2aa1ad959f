"""`mrm-serve`: run the depth service with uvicorn. Flags override `MRM_*` environment variables.

On SIGTERM/SIGINT the server stops accepting connections and lets in-flight requests finish (at most
`--shutdown-timeout-s`); then uvicorn re-raises the signal, so the process ends with that signal's status
(143 in a shell for SIGTERM), as an orchestrator expects of a service that honoured it. Connection limits
and timeouts (MRM_MAX_CONNECTIONS, MRM_HEADER_TIMEOUT_S, MRM_BODY_TIMEOUT_S, ...) are `service.http.server`'s.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path

import uvicorn
from pydantic import ValidationError
from uvicorn.config import STARTUP_FAILURE

from service.cli_common import OneLineArgumentParser, fail, setup_logging
from service.grpc.server import check_port_free
from service.http.app import create_app
from service.http.server import install_resource_error_filter, uvicorn_config
from service.logs import configure_logging
from service.settings import PROVIDERS, Settings

PROG = "mrm-serve"

# flag -> Settings field; every flag defaults to None so that only the flags given override the environment.
_FLAGS: dict[str, tuple[str, type, str]] = {
    "--model": ("model_path", Path, "ONNX model (MRM_MODEL_PATH; default /models/monoresmatch.onnx)"),
    "--host": ("host", str, "bind address (MRM_HOST; default 127.0.0.1)"),
    "--port": ("port", int, "bind port (MRM_PORT; default 8000)"),
    "--grpc-port": ("grpc_port", int, "Open Inference Protocol gRPC port, 0 = none (MRM_GRPC_PORT; 0)"),
    "--threads": ("threads", int, "onnxruntime threads, 0 = all available cores (MRM_THREADS)"),
    "--max-upload-bytes": ("max_upload_bytes", int, "largest request body (MRM_MAX_UPLOAD_BYTES; 20 MiB)"),
    "--max-pixels": ("max_pixels", int, "largest image, width x height (MRM_MAX_PIXELS; 12000000)"),
    "--max-concurrency": ("max_concurrency", int, "inferences at once (MRM_MAX_CONCURRENCY; 1)"),
    "--queue-size": ("queue_size", int, "requests waiting beyond those running (MRM_QUEUE_SIZE; 8)"),
    "--timeout-s": ("timeout_s", float, "queue wait + inference limit, seconds (MRM_TIMEOUT_S; 30)"),
    "--cache-dir": ("cache_dir", Path, "compiled-model cache folder (MRM_CACHE_DIR; none)"),
    "--warmup-runs": ("warmup_runs", int, "inferences before ready (MRM_WARMUP_RUNS; 1)"),
    "--shutdown-timeout-s": (
        "shutdown_timeout_s",
        float,
        "grace for in-flight requests (MRM_SHUTDOWN_TIMEOUT_S)",
    ),
}


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(prog=PROG, description=__doc__.splitlines()[0] if __doc__ else None)
    for flag, (field, kind, help_text) in _FLAGS.items():
        parser.add_argument(flag, dest=field, type=kind, default=None, help=help_text)
    parser.add_argument(
        "--provider",
        choices=PROVIDERS,
        default=None,
        help="execution provider (MRM_PROVIDER); cuda/tensorrt need the serve-gpu extra and fall back to "
        "the CPU provider with a warning",
    )
    parser.add_argument(
        "--precision",
        choices=("auto", "bf16", "f32"),
        default=None,
        help="OpenVINO inference precision, auto = bf16 where the CPU runs it natively (MRM_PRECISION)",
    )
    parser.add_argument(
        "--log-level", choices=("debug", "info", "warning", "error"), default=None, help="(MRM_LOG_LEVEL)"
    )
    return parser


def settings_from(args: argparse.Namespace) -> Settings:
    """Settings from the environment, overridden by the flags that were given."""
    overrides = {name: value for name, value in vars(args).items() if value is not None}
    return Settings(**overrides)


def _one_line(exc: ValidationError) -> str:
    return "; ".join(
        f"{'.'.join(str(part) for part in error['loc'])}: {error['msg']}" for error in exc.errors()
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Serve until SIGTERM/SIGINT (see the module docstring for the exit status); exits 1 with a one-line
    reason if the server cannot start (port in use, bad bind address). Returns 0 when the server stops
    without a signal."""
    args = build_parser().parse_args(argv)
    try:
        settings = settings_from(args)
    except ValidationError as exc:
        fail(PROG, f"bad settings: {_one_line(exc)}", exit_code=2)
    setup_logging(verbose=settings.log_level == "debug")
    logging.getLogger().setLevel(settings.log_level.upper())
    configure_logging(settings.log_format)
    install_resource_error_filter()
    if settings.grpc_port:
        try:
            check_port_free(settings.host, settings.grpc_port)
        except OSError as exc:
            fail(
                PROG,
                f"cannot serve gRPC on {settings.host}:{settings.grpc_port}: {exc.strerror}",
                exit_code=1,
            )
    server = uvicorn.Server(uvicorn_config(create_app(settings), settings))
    try:
        server.run()
    except SystemExit as exc:  # uvicorn exits 3 when it cannot bind; its log says why
        if exc.code == STARTUP_FAILURE:
            fail(PROG, f"could not start on {settings.host}:{settings.port} (see the log above)", exit_code=1)
        raise
    return 0
