"""The Open Inference Protocol (KServe v2 REST) beside /v1: health, metadata and inference of `monoresmatch`.

Same session, queue and limits as /v1 (the body limit, `max_pixels`, the bounded queue and its timeout).
Errors are `{"error": "..."}`: 400 for any unusable request or image, 404 for another model or version, 413
for a body over `max_upload_bytes`, 503 (+ Retry-After when the queue is full) while not ready or busy, 504
past `timeout_s`. `V2ErrorBodyMiddleware` gives the same shape to answers no v2 route wrote (an unknown
path, the body limit's early 413, a validation error).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np
from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.contract import package_version
from service.engine.session import DepthSession, ModelInfo
from service.errors import (
    BodyTimeoutError,
    BodyTooLargeError,
    ClientDisconnectedError,
    InferenceTimeoutError,
    ModelNotReadyError,
    OutputTooLargeError,
    QueueFullError,
    ServiceError,
)
from service.http.deps import ServiceState, get_session, get_state
from service.http.handlers import CLIENT_CLOSED_REQUEST
from service.maps.quantity import default_focal_px, to_quantity
from service.protocols import v2

PREFIX = "/v2"
SERVER_VERSION = package_version()
_STATUS: dict[type[ServiceError], int] = {
    v2.UnknownModelError: 404,
    BodyTooLargeError: 413,
    OutputTooLargeError: 413,
    BodyTimeoutError: 408,
    ClientDisconnectedError: CLIENT_CLOSED_REQUEST,
    ModelNotReadyError: 503,
    QueueFullError: 503,
    InferenceTimeoutError: 504,
}


def status_of(exc: ServiceError) -> int:
    """The v2 status of `exc`: its class's (or nearest base's) entry in _STATUS, else 400 (a bad request)."""
    return next((_STATUS[cls] for cls in type(exc).__mro__ if cls in _STATUS), 400)


def error_response(exc: ServiceError) -> JSONResponse:
    headers = {"Retry-After": str(exc.retry_after_s)} if isinstance(exc, QueueFullError) else None
    return JSONResponse({"error": exc.detail}, status_code=status_of(exc), headers=headers)


class _V2Route(APIRoute):
    """A route whose ServiceErrors (its dependencies' included) become v2 error responses."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def v2_handler(request: Request) -> Response:
            try:
                return await handler(request)
            except ServiceError as exc:
                return error_response(exc)

        return v2_handler


router = APIRouter(prefix=PREFIX, tags=["v2: Open Inference Protocol"], route_class=_V2Route)
_ERRORS: dict[int | str, dict[str, Any]] = {
    status: {"model": v2.ErrorResponse, "description": description}
    for status, description in {
        400: "malformed request, wrong input name, datatype or shape, unusable or oversized image",
        404: "not this server's model or version",
        413: "body over max_upload_bytes, or outputs over max_output_bytes",
        422: "request validation failed (the path or query parameters)",
        503: "model not ready, or queue full (see Retry-After)",
        504: "inference took longer than timeout_s",
    }.items()
}
#: 422 replaces FastAPI's own validation schema: under /v2 every error body is {"error": "..."}.
_NOT_READY: dict[int | str, dict[str, Any]] = {503: _ERRORS[503], 404: _ERRORS[404], 422: _ERRORS[422]}


def _served(state: ServiceState, model_name: str, model_version: str | None) -> DepthSession:
    """The ready session when the URL names the served model (and version), else 404 / 503."""
    if model_name != v2.MODEL_NAME:
        raise v2.UnknownModelError(f"unknown model {model_name!r}: this server serves {v2.MODEL_NAME!r}")
    session = get_session(state)
    if model_version is not None and model_version != session.info.version:
        raise v2.UnknownModelError(
            f"unknown version {model_version!r} of {v2.MODEL_NAME!r}: it serves {session.info.version!r}"
        )
    return session


@router.get("", summary="Server metadata", response_model=v2.ServerMetadata)
async def server_metadata() -> v2.ServerMetadata:
    return v2.ServerMetadata(name=v2.MODEL_NAME, version=SERVER_VERSION, extensions=list(v2.EXTENSIONS))


@router.get("/health/live", summary="Server live: 200, empty body", response_class=Response)
async def server_live() -> Response:
    return Response()


@router.get(
    "/health/ready",
    summary="Server ready: 200 (empty body) once the model is loaded and warmed up",
    response_class=Response,
    responses={503: _ERRORS[503]},
)
async def server_ready(request: Request) -> Response:
    get_session(get_state(request))
    return Response()


@router.get(
    "/models/{model_name}/ready",
    summary="Model ready: 200, empty body",
    response_class=Response,
    responses=_NOT_READY,
)
async def model_ready(request: Request, model_name: str) -> Response:
    _served(get_state(request), model_name, None)
    return Response()


@router.get(
    "/models/{model_name}/versions/{model_version}/ready",
    summary="Model version ready: 200, empty body",
    response_class=Response,
    responses=_NOT_READY,
)
async def model_version_ready(request: Request, model_name: str, model_version: str) -> Response:
    _served(get_state(request), model_name, model_version)
    return Response()


def _metadata(session: DepthSession) -> v2.ModelMetadata:
    return v2.ModelMetadata(
        name=v2.MODEL_NAME,
        versions=[session.info.version],
        platform=v2.PLATFORM,
        inputs=list(v2.INPUTS),
        outputs=list(v2.OUTPUTS),
    )


@router.get(
    "/models/{model_name}", summary="Model metadata", response_model=v2.ModelMetadata, responses=_NOT_READY
)
async def model_metadata(request: Request, model_name: str) -> v2.ModelMetadata:
    return _metadata(_served(get_state(request), model_name, None))


@router.get(
    "/models/{model_name}/versions/{model_version}",
    summary="Model version metadata",
    response_model=v2.ModelMetadata,
    responses=_NOT_READY,
)
async def model_version_metadata(request: Request, model_name: str, model_version: str) -> v2.ModelMetadata:
    return _metadata(_served(get_state(request), model_name, model_version))


def _inline_refs(schema: dict[str, Any]) -> dict[str, Any]:
    """A pydantic JSON schema with its `$defs` references inlined (OpenAPI resolves `#/...` from its root)."""
    definitions = schema.pop("$defs", {})

    def resolve(node: Any) -> Any:
        if isinstance(node, dict):
            ref = node.get("$ref")
            if isinstance(ref, str) and ref.startswith("#/$defs/"):
                return resolve(definitions[ref.removeprefix("#/$defs/")])
            return {key: resolve(value) for key, value in node.items()}
        if isinstance(node, list):
            return [resolve(item) for item in node]
        return node

    return dict(resolve(schema))


_INFER_BODY = {
    "requestBody": {
        "required": True,
        "description": (
            f"an inference request: JSON, or JSON followed by binary tensors ({v2.HEADER_LENGTH} = the JSON's "
            f"length). Exactly one input: {v2.IMAGE_INPUT!r} UINT8 [1,H,W,3] RGB, or {v2.BYTES_INPUT!r} BYTES [1] "
            "(an encoded image; base64 in JSON). Parameters: quantity (disparity|depth), focal_px."
        ),
        "content": {
            "application/json": {"schema": _inline_refs(v2.InferenceRequest.model_json_schema())},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
    }
}
_INFER_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "model": v2.InferenceResponse,
        "description": f"the outputs; JSON, or JSON then binary tensors when asked ({v2.HEADER_LENGTH})",
        "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
    },
    **_ERRORS,
}


def _maps(
    disp_px: np.ndarray, parsed: v2.ParsedRequest, focal_px: float, baseline_m: float
) -> list[tuple[v2.OutputRequest, np.ndarray]]:
    return [(out, to_quantity(disp_px, out.quantity, focal_px, baseline_m)) for out in parsed.outputs]


def _response_parameters(info: ModelInfo, focal_px: float, run_s: float) -> dict[str, v2.ParameterValue]:
    """What /v1 says in its X-MRM-* headers: focal length and baseline used, the model, the inference time."""
    parameters: dict[str, v2.ParameterValue] = {
        "focal_px": focal_px,
        "baseline_m": info.train_baseline_m,
        "model_id": info.model_id,
        "trained": info.trained,
        "inference_ms": round(run_s * 1000, 1),
    }
    if info.warning is not None:
        parameters["warning"] = info.warning
    return parameters


#: Bytes per value of a JSON-encoded float32 output ("-12.345678, "): the estimate the output cap is checked on.
JSON_BYTES_PER_VALUE = 16


@dataclass(frozen=True)
class _Job:
    body: bytes
    header_length: str | None
    max_pixels: int
    max_output_bytes: int


def _check_output_size(parsed: v2.ParsedRequest, max_output_bytes: int) -> None:
    """Refuse (413) before inference what the encoded answer would make larger than `max_output_bytes`."""
    pixels = parsed.image.shape[0] * parsed.image.shape[1]
    size = sum(pixels * (4 if out.binary else JSON_BYTES_PER_VALUE) for out in parsed.outputs)
    if size > max_output_bytes:
        raise OutputTooLargeError(
            f"the outputs for a {parsed.image.shape[1]}x{parsed.image.shape[0]} image are about {size} bytes, "
            f"over max_output_bytes={max_output_bytes}: ask for binary_data outputs, or send a smaller image"
        )


def _process(job: _Job, session: DepthSession) -> tuple[v2.EncodedResponse, float]:
    """Parse and decode, infer, encode (blocking; runs in the inference slot, as /v1's decode-infer-encode)."""
    parsed = v2.parse_request(job.body, job.header_length, max_pixels=job.max_pixels)
    _check_output_size(parsed, job.max_output_bytes)
    start = time.perf_counter()
    disp_px = session.predict(parsed.image)
    run_s = time.perf_counter() - start
    info = session.info
    width = parsed.image.shape[1]
    focal = (
        parsed.focal_px if parsed.focal_px is not None else default_focal_px(info.train_focal_ratio, width)
    )
    encoded = v2.encode_response(
        _maps(disp_px, parsed, focal, info.train_baseline_m),
        model_version=info.version,
        request_id=parsed.request_id,
        parameters=_response_parameters(info, focal, run_s),
    )
    return encoded, run_s


async def _infer(request: Request, model_name: str, model_version: str | None) -> Response:
    state = get_state(request)
    session = _served(state, model_name, model_version)
    settings = state.settings
    async with state.limiter.admit():
        job = _Job(
            await request.body(),
            request.headers.get(v2.HEADER_LENGTH),
            settings.max_pixels,
            settings.max_output_bytes,
        )
        result = await state.limiter.run(partial(_process, job, session), request.is_disconnected)
    encoded, run_s = result.value
    state.metrics.inference_latency.observe(run_s)
    return Response(encoded.body, media_type=encoded.media_type, headers=encoded.headers)


@router.post(
    "/models/{model_name}/infer",
    summary="Inference: disparity (px) or depth (m) from one image",
    response_class=Response,
    responses=_INFER_RESPONSES,
    openapi_extra=_INFER_BODY,
)
async def infer(request: Request, model_name: str) -> Response:
    return await _infer(request, model_name, None)


@router.post(
    "/models/{model_name}/versions/{model_version}/infer",
    summary="Inference on a model version",
    response_class=Response,
    responses=_INFER_RESPONSES,
    openapi_extra=_INFER_BODY,
)
async def infer_version(request: Request, model_name: str, model_version: str) -> Response:
    return await _infer(request, model_name, model_version)


def _error_text(document: Any) -> str | None:
    """The message of a non-v2 JSON error body (`detail`, a string or FastAPI's validation list), else None."""
    if not isinstance(document, dict) or "error" in document or "detail" not in document:
        return None
    detail = document["detail"]
    if isinstance(detail, list):
        return "; ".join(
            f"{'.'.join(str(p) for p in item.get('loc', []))}: {item.get('msg', '')}"
            if isinstance(item, dict)
            else str(item)
            for item in detail
        )
    return str(detail)


def _v2_error_body(body: bytes) -> bytes:
    try:
        text = _error_text(json.loads(body))
    except (UnicodeDecodeError, json.JSONDecodeError):
        return body
    return body if text is None else json.dumps({"error": text}).encode("utf-8")


class V2ErrorBodyMiddleware:
    """Pure ASGI: under /v2, JSON error bodies that are not v2's (`{"detail": ...}`) become `{"error": ...}`."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = scope.get("path", "") if scope["type"] == "http" else ""
        if path != PREFIX and not path.startswith(PREFIX + "/"):
            await self.app(scope, receive, send)
            return
        held: Message | None = None  # the start of an error response, sent once its body is rewritten
        chunks: list[bytes] = []

        async def rewrite(message: Message) -> None:
            nonlocal held
            if message["type"] == "http.response.start" and message["status"] >= 400 and _is_json(message):
                held = message
                return
            if held is None or message["type"] != "http.response.body":
                await send(message)
                return
            chunks.append(message.get("body", b""))
            if message.get("more_body", False):
                return
            body = _v2_error_body(b"".join(chunks))
            headers = [item for item in held.get("headers", []) if item[0].lower() != b"content-length"]
            headers.append((b"content-length", str(len(body)).encode("ascii")))
            await send({**held, "headers": headers})
            await send({"type": "http.response.body", "body": body})

        await self.app(scope, receive, rewrite)


def _is_json(start: Message) -> bool:
    return any(
        name.lower() == b"content-type" and value.split(b";")[0].strip() == b"application/json"
        for name, value in start.get("headers", [])
    )
