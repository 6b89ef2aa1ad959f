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
from dataclasses import dataclass, replace
from functools import partial
from typing import Any

from fastapi import APIRouter, Request, Response
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.engine.session import DepthSession
from service.engine.state import ServiceState, get_session
from service.errors import (
    OutputTooLargeError,
    ServiceError,
)
from service.http.deps import get_state
from service.maps.pipeline import Timings
from service.protocols import v2

PREFIX = "/v2"


def error_response(exc: ServiceError) -> JSONResponse:
    retry_after_s = getattr(exc, "retry_after_s", None)  # queue full, not ready, or past the deadline
    headers = {"Retry-After": str(retry_after_s)} if retry_after_s is not None else None
    return JSONResponse({"error": exc.detail}, status_code=v2.status_of(exc), headers=headers)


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
    return v2.ServerMetadata(name=v2.MODEL_NAME, version=v2.SERVER_VERSION, extensions=list(v2.EXTENSIONS))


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
        outputs=[*v2.OUTPUTS, *([v2.UNCERTAINTY_OUTPUT] if session.has_uncertainty else [])],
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
            "(an encoded image; base64 in JSON). Parameters: quantity (disparity|depth|uncertainty), focal_px. "
            "The response's parameters: focal_px, focal_source (request|exif|assumed), aspect_stretch, baseline_m, "
            "model_id, trained, inference_ms, warning."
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


#: The fewest bytes a JSON-encoded output value takes ("0.0, "): what the cap is checked on before inference,
#: so that only an answer that cannot fit is refused early; the encoded answer itself is measured after.
JSON_MIN_BYTES_PER_VALUE = 5


@dataclass(frozen=True)
class _Job:
    body: bytes
    header_length: str | None
    max_pixels: int
    max_output_bytes: int


def _check_output_size(parsed: v2.ParsedRequest, max_output_bytes: int) -> None:
    """Refuse (413) before inference an answer that cannot fit `max_output_bytes`: its values alone need
    more (4 bytes each as binary data, at least JSON_MIN_BYTES_PER_VALUE as JSON)."""
    pixels = parsed.image.shape[0] * parsed.image.shape[1]
    size = sum(pixels * (4 if out.binary else JSON_MIN_BYTES_PER_VALUE) for out in parsed.outputs)
    if size > max_output_bytes:
        raise _too_large(parsed, f"at least {size}", max_output_bytes)


def _too_large(parsed: v2.ParsedRequest, size: str, max_output_bytes: int) -> OutputTooLargeError:
    height, width = parsed.image.shape[:2]
    return OutputTooLargeError(
        f"the outputs for a {width}x{height} image are {size} bytes, over max_output_bytes={max_output_bytes}: "
        "ask for binary_data outputs, or send a smaller image"
    )


def _process(job: _Job, session: DepthSession) -> tuple[v2.EncodedResponse, Timings]:
    """Parse and decode, infer, encode (blocking; runs in the inference slot, as /v1's decode-infer-encode)."""
    start = time.perf_counter()
    parsed = v2.parse_request(job.body, job.header_length, max_pixels=job.max_pixels)
    decode_s = time.perf_counter() - start
    _check_output_size(parsed, job.max_output_bytes)
    outputs = v2.predict_outputs(parsed, decode_s, session)
    start = time.perf_counter()
    encoded = v2.encode_response(
        outputs.maps,
        model_version=outputs.prediction.info.version,
        request_id=parsed.request_id,
        parameters=outputs.parameters,
    )
    if len(encoded.body) > job.max_output_bytes:  # the real size, id and parameters included
        raise _too_large(parsed, str(len(encoded.body)), job.max_output_bytes)
    return encoded, replace(outputs.prediction.timings, encode_s=time.perf_counter() - start)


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
        # the image is parsed in the slot: the deadline rule assumes the network size (the warm-up's)
        net_pixels = session.info.net_height * session.info.net_width
        result = await state.limiter.run(
            partial(_process, job, session), request.is_disconnected, pixels=net_pixels
        )
    encoded, timings = result.value
    state.metrics.inference_latency.observe(timings.inference_s)
    state.metrics.observe_stages(timings.decode_s, timings.inference_s, timings.encode_s)
    return Response(encoded.body, media_type=encoded.media_type, headers=encoded.headers)


@router.post(
    "/models/{model_name}/infer",
    summary="Inference: disparity (px), depth (m) or uncertainty (px) from one image",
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
