"""From a decoded image to the encoded answer: what to ask the model, and how to encode what it gave.

Shared by `POST /v1/depth` and `mrm-predict`, so the two write the same bytes for the same request.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.contract import ModelInfo
from service.engine.session import DepthSession
from service.errors import UnsupportedParameterError
from service.maps.codec import EncodedMap, OutputFormat, encode_map
from service.maps.pointcloud import (
    DEFAULT_MAX_DEPTH_M,
    PLY_MEDIA_TYPE,
    encode_ply,
    point_cloud,
    resolve_intrinsics,
)
from service.maps.quantity import Quantity, default_focal_px, to_quantity


@dataclass(frozen=True)
class Camera:
    """What the client says about its camera, in pixels of the input image; None = the default
    (`service.maps.pointcloud.resolve_intrinsics`). `focal_px` is for depth, fx..cy and max_depth_m for ply."""

    focal_px: float | None = None
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    max_depth_m: float = DEFAULT_MAX_DEPTH_M


@dataclass(frozen=True)
class MapRequest:
    """One answer to compute: the quantity, its format and the camera."""

    quantity: Quantity
    fmt: OutputFormat
    camera: Camera = Camera()


@dataclass(frozen=True)
class Rendered:
    """The encoded answer, the focal length it used (fx for ply) and, for ply, the number of points."""

    encoded: EncodedMap
    focal_px: float
    points: int | None = None


def check_request(request: MapRequest, session: DepthSession) -> None:
    """UnsupportedParameterError (one line) for a request this model cannot answer."""
    if request.fmt is OutputFormat.PLY and request.quantity is Quantity.UNCERTAINTY:
        raise UnsupportedParameterError(
            "format=ply takes quantity=disparity or depth (the same points): the uncertainty has no point cloud"
        )
    if request.quantity is Quantity.UNCERTAINTY and not session.has_uncertainty:
        reason = (
            "it was exported with --no-flip: the uncertainty is the disagreement between the image's and "
            "its mirror's disparity, so it needs the flip pass"
            if not session.info.flip
            else "it was exported before the uncertainty output existed: export it again"
        )
        raise UnsupportedParameterError(
            f"quantity=uncertainty: this model has no uncertainty output ({reason})"
        )


def wants_uncertainty(request: MapRequest, session: DepthSession) -> bool:
    """Whether to ask the model for its uncertainty: to serve it, or for the JSON summary where there is one."""
    return request.quantity is Quantity.UNCERTAINTY or (
        request.fmt is OutputFormat.JSON and session.has_uncertainty
    )


def predict_maps(
    session: DepthSession, image_rgb: np.ndarray, request: MapRequest
) -> tuple[np.ndarray, np.ndarray | None]:
    """(disparity, uncertainty or None when the request does not need it), from one model run."""
    if wants_uncertainty(request, session):
        return session.predict_with_uncertainty(image_rgb)
    return session.predict(image_rgb), None


def uncertainty_summary(uncertainty_px: np.ndarray) -> dict[str, float | None]:
    """`uncertainty_px_mean`: the mean over finite pixels (zero included: full agreement), None if none."""
    finite = uncertainty_px[np.isfinite(uncertainty_px)]
    return {"uncertainty_px_mean": float(finite.mean(dtype=np.float64)) if finite.size else None}


def quantity_map(
    disp_px: np.ndarray,
    uncertainty_px: np.ndarray | None,
    quantity: Quantity,
    focal_px: float,
    info: ModelInfo,
) -> np.ndarray:
    """The (H, W) float32 map of `quantity`; ValueError for uncertainty when `uncertainty_px` is None."""
    if quantity is Quantity.UNCERTAINTY:
        if uncertainty_px is None:
            raise ValueError("quantity=uncertainty needs the model's uncertainty map")
        return uncertainty_px
    return to_quantity(disp_px, quantity, focal_px, info.train_baseline_m)


def default_focal(request: MapRequest, info: ModelInfo, width: int) -> float:
    """The client's focal_px, or the training focal ratio x `width`."""
    focal_px = request.camera.focal_px
    return focal_px if focal_px is not None else default_focal_px(info.train_focal_ratio, width)


def render(
    image_rgb: np.ndarray,
    disp_px: np.ndarray,
    uncertainty_px: np.ndarray | None,
    request: MapRequest,
    info: ModelInfo,
) -> Rendered:
    """Encode the answer to `request` from the model's maps of `image_rgb` (all (H, W), pixels of the image).

    `uncertainty_px` must be given when `request.quantity` is uncertainty (ValueError otherwise).
    """
    height, width = disp_px.shape
    camera = request.camera
    focal = (
        camera.focal_px if camera.focal_px is not None else default_focal_px(info.train_focal_ratio, width)
    )
    if request.fmt is OutputFormat.PLY:
        intrinsics = resolve_intrinsics(width, height, focal, camera.fx, camera.fy, camera.cx, camera.cy)
        vertices = point_cloud(disp_px, image_rgb, intrinsics, info.train_baseline_m, camera.max_depth_m)
        body = encode_ply(vertices, intrinsics, info.train_baseline_m)
        return Rendered(EncodedMap(body, PLY_MEDIA_TYPE, ".ply"), intrinsics.fx, len(vertices))
    values = quantity_map(disp_px, uncertainty_px, request.quantity, focal, info)
    summary = uncertainty_summary(uncertainty_px) if uncertainty_px is not None else None
    return Rendered(encode_map(values, request.fmt, request.quantity, summary), focal)
