"""Service settings, read from the environment (prefix `MRM_`) and overridable by `mrm-serve` flags.

Every field is an environment variable: `model_path` is `MRM_MODEL_PATH`, `max_pixels` `MRM_MAX_PIXELS`...
Dict fields take JSON (`MRM_OPENVINO_OPTIONS='{"reshape_input": "image[1,375,1242,3]"}'`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

Provider = Literal["auto", "cpu", "openvino", "cuda", "tensorrt"]
#: The `provider` values, in the order `--provider` lists them.
PROVIDERS: tuple[Provider, ...] = ("auto", "cpu", "openvino", "cuda", "tensorrt")
Precision = Literal["auto", "bf16", "f32"]
LogFormat = Literal["text", "json"]

MIB = 1024 * 1024
#: Default of `release_after_pixels`: images below it (every image the network size covers) leave the CPU
#: arena at its working set, so the next run allocates nothing new.
RELEASE_AFTER_PIXELS = 4_000_000


class Settings(BaseSettings):
    """Everything the service is configured with; immutable once built."""

    model_config = SettingsConfigDict(env_prefix="MRM_", frozen=True, protected_namespaces=(), extra="ignore")

    model_path: Annotated[Path, Field(description="the exported ONNX model")] = Path(
        "/models/monoresmatch.onnx"
    )
    host: Annotated[str, Field(description="bind address (the Docker image sets 0.0.0.0)")] = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535, description="bind port")] = 8000
    grpc_port: Annotated[
        int,
        Field(
            ge=0,
            le=65535,
            description="Open Inference Protocol gRPC port on `host`, in the same process; 0 = no gRPC",
        ),
    ] = 0
    threads: Annotated[int, Field(ge=0, description="onnxruntime threads; 0 = the cores available")] = 0
    provider: Annotated[
        Provider,
        Field(
            description="auto = OpenVINO when it loads and runs, else the plain CPU provider; cuda / tensorrt "
            "(the serve-gpu extra) fall back to the CPU provider, with a warning, where they cannot run"
        ),
    ] = "auto"
    precision: Annotated[
        Precision,
        Field(
            description="OpenVINO inference precision: auto = bf16 where the CPU has AMX or AVX-512 BF16, else f32"
        ),
    ] = "auto"
    openvino_options: Annotated[
        dict[str, str],
        Field(
            description="OpenVINO plugin EP options overriding the service's (load_config: a JSON string of "
            "OpenVINO CPU properties; reshape_input)"
        ),
    ] = {}
    cache_dir: Annotated[
        Path | None,
        Field(
            description="compiled-model cache folder (OpenVINO's cache_dir, TensorRT's engine cache): a "
            "restart with the same model and settings loads the compiled graph instead of building it"
        ),
    ] = None
    session_config: Annotated[
        dict[str, str],
        Field(description="onnxruntime session config entries (session.intra_op.allow_spinning, ...)"),
    ] = {}
    max_upload_bytes: Annotated[int, Field(gt=0, description="largest accepted request body, bytes")] = (
        20 * MIB
    )
    max_pixels: Annotated[
        int, Field(gt=0, description="largest accepted image, width x height, read from its header")
    ] = 12_000_000
    release_after_pixels: Annotated[
        int,
        Field(
            ge=0,
            description="after an image of at least this many pixels, the CPU provider's arena is shrunk and the "
            "heap trimmed; 0 = after every image (the least idle memory, slower: docs/reliability.md)",
        ),
    ] = RELEASE_AFTER_PIXELS
    max_output_bytes: Annotated[
        int,
        Field(gt=0, description="largest npy or json answer, bytes (413 past it; PNG answers are smaller)"),
    ] = 64 * MIB
    max_concurrency: Annotated[
        int, Field(ge=1, description="images decoded, inferred and encoded at once on the one session")
    ] = 1
    queue_size: Annotated[int, Field(ge=0, description="requests admitted beyond those running")] = 8
    timeout_s: Annotated[float, Field(gt=0, description="slot wait + inference limit (504), s")] = 30.0
    warmup_runs: Annotated[int, Field(ge=0, description="inferences at the network size before ready")] = 1
    shutdown_timeout_s: Annotated[
        float, Field(gt=0, description="on SIGTERM, how long in-flight requests may take to finish, s")
    ] = 30.0
    max_connections: Annotated[
        int,
        Field(
            ge=1,
            description="open connections at most; past it a new one gets 503 and is closed "
            "(lowered to fit the open-file limit)",
        ),
    ] = 256
    keep_alive_timeout_s: Annotated[
        int, Field(ge=1, description="an idle keep-alive connection is closed after this long, s")
    ] = 5
    header_timeout_s: Annotated[
        float, Field(gt=0, description="a request's headers must arrive within this long (408), s")
    ] = 10.0
    body_timeout_s: Annotated[
        float,
        Field(gt=0, description="a request's body must arrive within this long of its headers (408), s"),
    ] = 60.0
    max_header_bytes: Annotated[
        int, Field(ge=1024, description="largest request head (h11's limit), bytes")
    ] = 16 * 1024
    docs: Annotated[
        bool,
        Field(
            description="serve the Swagger UI at /docs and ReDoc at /redoc (their scripts come from a CDN, "
            "pinned by Subresource Integrity); /openapi.json is served either way"
        ),
    ] = False
    log_level: Literal["debug", "info", "warning", "error"] = "info"
    log_format: Annotated[
        LogFormat, Field(description="text lines, or json: one JSON object per line (with request_id)")
    ] = "text"
