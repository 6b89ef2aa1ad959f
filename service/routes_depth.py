"""POST /v1/depth: image in, disparity or depth out.

Admission (a place, or 503) -> read the body -> check its header (size, output size) -> in one inference
slot: decode -> predict -> encode. Everything that holds a decoded image runs in the slot, so memory is
bounded by `max_concurrency` images (see `service.inference`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from functools import partial
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response

from service.codec import (
    PNG_SCALE,
    EncodedMap,
    OutputFormat,
    decode_image,
    encode_map,
    encoded_size,
    peek_size,
)
from service.contract import ModelInfo
from service.deps import LimiterDep, MetricsDep, SessionDep, SettingsDep
from service.errors import OutputTooLargeError
from service.memory import release_freed_memory
from service.quantity import Quantity, default_focal_px, to_quantity
from service.routes_ops import DetailResponse
from service.session import DepthSession
from service.upload import IMAGE_FIELD, read_image_bytes

#: Focal lengths up to this are accepted: beyond any camera, and depth stays finite in float32.
MAX_FOCAL_PX = 1e9
#: After an image of at least this many pixels, freed memory is handed back to the system (`service.memory`).
RELEASE_AFTER_PIXELS = 4_000_000

router = APIRouter(tags=["depth"])

_BINARY = {"schema": {"type": "string", "format": "binary"}}
_REQUEST_BODY = {
    "required": True,
    "description": f"the image as multipart field `{IMAGE_FIELD}`, or as the raw body with an image/* type",
    "content": {
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "properties": {IMAGE_FIELD: _BINARY["schema"]},
                "required": [IMAGE_FIELD],
            }
        },
        "image/*": _BINARY,
    },
}
_ERRORS: dict[int | str, dict[str, Any]] = {
    status: {"model": DetailResponse, "description": description}
    for status, description in {
        400: "empty, corrupt or truncated image; malformed multipart body",
        408: "request body not received within body_timeout_s",
        413: "body over max_upload_bytes, image over max_pixels, or npy/json answer over max_output_bytes",
        415: "not an image in a supported format, or an unsupported Content-Type",
        422: "a side under 16 px, or bad query parameters",
        503: "model not ready, or queue full (see Retry-After)",
        504: "inference took longer than timeout_s",
    }.items()
}
_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "the map: 16-bit PNG (value = quantity x 256), float32 .npy, JSON or a magma preview",
        "content": {"image/png": _BINARY, "application/x-npy": _BINARY, "application/json": {}},
    },
    **_ERRORS,
}


@dataclass(frozen=True)
class _Job:
    """What one request asks of the slot."""

    quantity: Quantity
    fmt: OutputFormat
    focal_px: float | None
    max_pixels: int


@dataclass(frozen=True)
class _Answer:
    """The encoded map, the focal length used, the image size and the seconds the model ran."""

    encoded: EncodedMap
    focal_px: float
    height: int
    width: int
    inference_s: float


def _check_output_size(fmt: OutputFormat, width: int, height: int, max_output_bytes: int) -> None:
    size = encoded_size(fmt, height, width)
    if size is not None and size > max_output_bytes:
        raise OutputTooLargeError(
            f"format={fmt.value} for a {width}x{height} image is {size} bytes, over "
            f"max_output_bytes={max_output_bytes}: ask for format=png, or send a smaller image"
        )


def _process(data: bytes, job: _Job, session: DepthSession) -> _Answer:
    """Decode, infer, encode (blocking; runs in the inference slot)."""
    image = decode_image(data, max_pixels=job.max_pixels)
    height, width = image.shape[:2]
    start = time.perf_counter()
    disp_px = session.predict(image)
    inference_s = time.perf_counter() - start
    del image
    info = session.info
    focal = job.focal_px if job.focal_px is not None else default_focal_px(info.train_focal_ratio, width)
    values = to_quantity(disp_px, job.quantity, focal, info.train_baseline_m)
    del disp_px
    encoded = encode_map(values, job.fmt, job.quantity)
    del values
    if height * width >= RELEASE_AFTER_PIXELS:
        release_freed_memory()
    return _Answer(encoded, focal, height, width, inference_s)


def _response_headers(
    info: ModelInfo, quantity: Quantity, focal_px: float, inference_ms: float, height: int, width: int
) -> dict[str, str]:
    headers = {
        "X-MRM-Quantity": quantity.value,
        "X-MRM-Unit": quantity.unit,
        "X-MRM-PNG-Scale": str(PNG_SCALE),
        "X-MRM-Focal-Px": f"{focal_px:.6g}",
        "X-MRM-Baseline-M": f"{info.train_baseline_m:.6g}",
        "X-MRM-Image-Size": f"{width}x{height}",
        "X-MRM-Model-Id": info.model_id,
        "X-MRM-Model-Trained": str(info.trained).lower(),
        "X-MRM-Inference-Ms": f"{inference_ms:.1f}",
    }
    if info.warning is not None:
        headers["X-MRM-Warning"] = info.warning
    return headers


@router.post(
    "/v1/depth",
    summary="Estimate disparity (pixels of the input image) or depth (metres) from one image",
    response_class=Response,
    responses=_RESPONSES,
    openapi_extra={"requestBody": _REQUEST_BODY},
)
async def estimate_depth(
    request: Request,
    session: SessionDep,
    settings: SettingsDep,
    limiter: LimiterDep,
    metrics: MetricsDep,
    quantity: Annotated[Quantity, Query(description="disparity (px) or depth (m)")] = Quantity.DISPARITY,
    output_format: Annotated[
        OutputFormat, Query(alias="format", description="png (x256, 16-bit), npy, json or colormap")
    ] = OutputFormat.PNG,
    focal_px: Annotated[
        float | None,
        Query(
            gt=0,
            le=MAX_FOCAL_PX,
            allow_inf_nan=False,
            description="focal length in pixels for depth; default: training focal ratio x width",
        ),
    ] = None,
) -> Response:
    async with limiter.admit():
        data = await read_image_bytes(request)
        width, height = peek_size(data, max_pixels=settings.max_pixels)
        _check_output_size(output_format, width, height, settings.max_output_bytes)
        job = _Job(quantity, output_format, focal_px, settings.max_pixels)
        result = await limiter.run(partial(_process, data, job, session), request.is_disconnected)
    answer = result.value
    metrics.inference_latency.observe(answer.inference_s)
    headers = _response_headers(
        session.info, quantity, answer.focal_px, answer.inference_s * 1000, answer.height, answer.width
    )
    return Response(answer.encoded.body, media_type=answer.encoded.media_type, headers=headers)
