"""POST /v1/depth: image in, disparity, depth, uncertainty or a point cloud out.

Admission (a place, or 503) -> read the body -> check its header (size, output size) -> in one inference
slot: decode -> predict -> encode. Everything that holds a decoded image runs in the slot, so memory is
bounded by `max_concurrency` images (see `service.engine.limiter`).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response

from service.contract import ModelInfo
from service.engine.memory import release_freed_memory
from service.engine.session import DepthSession
from service.errors import OutputTooLargeError
from service.http.deps import LimiterDep, MetricsDep, SessionDep, SettingsDep
from service.http.routes.ops import DetailResponse
from service.http.upload import IMAGE_FIELD, read_image_bytes
from service.maps.codec import PNG_SCALE, OutputFormat, encoded_size, peek_size
from service.maps.pipeline import Camera, MapRequest, Rendered, check_request, decode, predict, render
from service.maps.pointcloud import DEFAULT_MAX_DEPTH_M, PLY_MEDIA_TYPE
from service.maps.quantity import Quantity
from service.params import FOCAL_PX, MAX_DEPTH_M, PRINCIPAL_POINT_PX, Range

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
        413: "body over max_upload_bytes, image over max_pixels, or npy/json/ply answer over max_output_bytes",
        415: "not an image in a supported format, or an unsupported Content-Type",
        422: "a side under 16 px, bad query parameters, format=ply with quantity=uncertainty, or "
        "quantity=uncertainty from a model without the uncertainty output (exported with --no-flip)",
        503: "model not ready, or queue full (see Retry-After)",
        504: "inference took longer than timeout_s",
    }.items()
}
_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {
        "description": "the map: 16-bit PNG (value = quantity x 256), float32 .npy, JSON or a magma preview; "
        "or a binary little-endian PLY point cloud (format=ply)",
        "content": {
            "image/png": _BINARY,
            "application/x-npy": _BINARY,
            "application/json": {},
            PLY_MEDIA_TYPE: _BINARY,
        },
    },
    **_ERRORS,
}


_DESCRIPTION = """\
The image's disparity in pixels of the input image (`quantity=disparity`), the metric depth
`depth = focal_px * baseline / disparity` (`quantity=depth`, metres), or the model's uncertainty
(`quantity=uncertainty`, pixels): |d - flip(d_flip)|, how much the disparity of the image and the un-mirrored
disparity of its mirror image disagree (the "Post" baseline of Poggi et al., CVPR 2020); only models exported
with flip have it.

`format=ply`: a binary little-endian PLY point cloud, `element vertex N` with `float x, y, z` (metres, camera
frame of OpenCV: x right, y down, z forward) and `uchar red, green, blue` (the input pixel). For the pixel in
column u, row v (integer indices) with disparity d > 0:

    z = fx * baseline / d,   x = (u - cx) * z / fx,   y = (v - cy) * z / fy

`baseline` is the model's training baseline (header `X-MRM-Baseline-M`). Defaults: fx = `focal_px` (itself
the EXIF focal, else the training focal ratio x width, by default), fy = fx, cx = W / 2, cy = H / 2. Pixels
with zero disparity or z > `max_depth` are left out; `X-MRM-Points` gives the number of points.

Focal length: `focal_px` (`fx` for ply) when given, else the image's EXIF (`FocalLengthIn35mmFilm`, or
`FocalLength` with `FocalPlaneXResolution`), else the training focal ratio x width; `X-MRM-Focal-Source` says
which (`request`, `exif`, `assumed`) and JSON answers carry `focal_px` and `focal_source`. `X-MRM-Aspect-Stretch`
(JSON: `aspect_stretch`) is (net_width / W) / (net_height / H), the stretch of the graph's resize; more than 10 %
away from 1, depth and point clouds carry an `X-MRM-Warning` (beside the model's own, joined by "; "): export
the model at the camera's aspect (`mrm-export --net-size`). See docs/camera.md.
"""


@dataclass(frozen=True)
class _Job:
    """What one request asks of the slot."""

    request: MapRequest
    max_pixels: int


@dataclass(frozen=True)
class _Answer:
    """The encoded answer (with its step timings) and the image size."""

    rendered: Rendered
    height: int
    width: int


def _check_output_size(fmt: OutputFormat, width: int, height: int, max_output_bytes: int) -> None:
    size = encoded_size(fmt, height, width)
    if size is not None and size > max_output_bytes:
        raise OutputTooLargeError(
            f"format={fmt.value} for a {width}x{height} image is {size} bytes, over "
            f"max_output_bytes={max_output_bytes}: ask for format=png, or send a smaller image"
        )


def _process(data: bytes, job: _Job, session: DepthSession) -> _Answer:
    """Decode, infer, encode (blocking; runs in the inference slot)."""
    prediction = predict(session, decode(data, max_pixels=job.max_pixels), job.request)
    height, width = prediction.disparity_px.shape
    rendered = render(prediction, job.request)
    del prediction
    if height * width >= session.release_after_pixels:  # as the session shrinks its arena
        release_freed_memory()
    return _Answer(rendered, height, width)


def _response_headers(info: ModelInfo, quantity: Quantity, answer: _Answer) -> dict[str, str]:
    rendered = answer.rendered
    inference_ms = rendered.timings.inference_s * 1000
    headers = {
        "X-MRM-Quantity": quantity.value,
        "X-MRM-Unit": quantity.unit,
        "X-MRM-PNG-Scale": str(PNG_SCALE),
        "X-MRM-Focal-Px": f"{rendered.focal_px:.6g}",
        "X-MRM-Focal-Source": rendered.focal_source.value,
        "X-MRM-Aspect-Stretch": f"{rendered.aspect_stretch:.6g}",
        "X-MRM-Baseline-M": f"{info.train_baseline_m:.6g}",
        "X-MRM-Image-Size": f"{answer.width}x{answer.height}",
        "X-MRM-Model-Id": info.model_id,
        "X-MRM-Model-Trained": str(info.trained).lower(),
        "X-MRM-Inference-Ms": f"{inference_ms:.1f}",
    }
    if rendered.points is not None:
        headers["X-MRM-Points"] = str(rendered.points)
    if rendered.warning is not None:
        headers["X-MRM-Warning"] = rendered.warning
    return headers


def _within(bounds: Range, description: str) -> Any:
    """The Query of a float parameter inside `bounds` (`service.params`: 422 outside, or not finite)."""
    return Query(
        ge=bounds.low, le=bounds.high, allow_inf_nan=False, description=f"{description}; {bounds.describe()}"
    )


@router.post(
    "/v1/depth",
    summary="Estimate disparity (pixels of the input image), depth (metres), uncertainty (pixels) or a point "
    "cloud from one image",
    description=_DESCRIPTION,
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
    quantity: Annotated[
        Quantity, Query(description="disparity (px), depth (m) or uncertainty (px)")
    ] = Quantity.DISPARITY,
    output_format: Annotated[
        OutputFormat,
        Query(alias="format", description="png (x256, 16-bit), npy, json, colormap or ply (point cloud)"),
    ] = OutputFormat.PNG,
    focal_px: Annotated[
        float | None,
        _within(
            FOCAL_PX, "focal length in pixels for depth; default: the EXIF focal, else training ratio x width"
        ),
    ] = None,
    fx: Annotated[float | None, _within(FOCAL_PX, "ply: focal length x, px; default focal_px")] = None,
    fy: Annotated[float | None, _within(FOCAL_PX, "ply: focal length y, px; default fx")] = None,
    cx: Annotated[
        float | None, _within(PRINCIPAL_POINT_PX, "ply: principal point x, px; default W / 2")
    ] = None,
    cy: Annotated[
        float | None, _within(PRINCIPAL_POINT_PX, "ply: principal point y, px; default H / 2")
    ] = None,
    max_depth: Annotated[
        float, _within(MAX_DEPTH_M, "ply: points farther than this (metres) are left out")
    ] = DEFAULT_MAX_DEPTH_M,
) -> Response:
    camera = Camera(focal_px, fx, fy, cx, cy, max_depth)
    map_request = MapRequest(quantity, output_format, camera)
    check_request(map_request, session)
    async with limiter.admit():
        data = await read_image_bytes(request)
        width, height = peek_size(data, max_pixels=settings.max_pixels)
        _check_output_size(output_format, width, height, settings.max_output_bytes)
        job = _Job(map_request, settings.max_pixels)
        result = await limiter.run(
            partial(_process, data, job, session), request.is_disconnected, pixels=width * height
        )
    answer = result.value
    timings = answer.rendered.timings
    metrics.inference_latency.observe(timings.inference_s)
    metrics.observe_stages(timings.decode_s, timings.inference_s, timings.encode_s)
    headers = _response_headers(session.info, quantity, answer)
    encoded = answer.rendered.encoded
    return Response(encoded.body, media_type=encoded.media_type, headers=headers)
