"""POST /v1/depth: image in, disparity or depth out. Decode -> predict -> encode, each its own step."""

from __future__ import annotations

from functools import partial
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Query, Request, Response
from starlette.concurrency import run_in_threadpool

from service.codec import PNG_SCALE, EncodedMap, OutputFormat, decode_image, encode_map
from service.contract import ModelInfo
from service.deps import LimiterDep, MetricsDep, SessionDep, SettingsDep
from service.quantity import Quantity, default_focal_px, to_quantity
from service.routes_ops import DetailResponse
from service.upload import IMAGE_FIELD, read_image_bytes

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
        413: "body over max_upload_bytes, or image over max_pixels",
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


def _encode(
    disp_px: np.ndarray, quantity: Quantity, fmt: OutputFormat, focal_px: float, baseline_m: float
) -> EncodedMap:
    return encode_map(to_quantity(disp_px, quantity, focal_px, baseline_m), fmt, quantity)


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
        Query(gt=0, description="focal length in pixels for depth; default: training focal ratio x width"),
    ] = None,
) -> Response:
    data = await read_image_bytes(request)
    async with limiter.admit():
        image = await run_in_threadpool(partial(decode_image, data, max_pixels=settings.max_pixels))
        height, width = image.shape[:2]
        result = await limiter.run(partial(session.predict, image))
        metrics.inference_latency.observe(result.run_s)
        focal = focal_px if focal_px is not None else default_focal_px(session.info.train_focal_ratio, width)
        encoded = await run_in_threadpool(
            _encode, result.value, quantity, output_format, focal, session.info.train_baseline_m
        )
    headers = _response_headers(session.info, quantity, focal, result.run_s * 1000, height, width)
    return Response(encoded.body, media_type=encoded.media_type, headers=headers)
