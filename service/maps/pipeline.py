"""The one pipeline under every entry point: decode -> predict -> render, three separate steps.

`POST /v1/depth`, the v2 `infer` route, `mrm-predict` (images and video) and `service.api.DepthModel` only
translate their own request into a `MapRequest` and the answer back, so they agree on every byte, on the focal
rule (`resolve_focal`) and on the warnings. Why three steps (LitServe's decode / predict / encode, KServe's
pre-process / predict / post-process): each is a pure function of its inputs that a test can run alone, and each
reports its own seconds (`Timings`), so the metrics can tell a slow decoder from a slow model.

    decoded = decode(data, max_pixels=...)            # RGB + the focal the file's EXIF gives, if any
    prediction = predict(session, decoded, request)   # disparity (+ uncertainty), focal and its source, stretch
    rendered = render(prediction, request)            # the encoded map or point cloud

Focal length, in this order (`FocalSource`): the request's (`focal_px`; `fx` for a point cloud), else the
image's EXIF (`service.maps.exif`), else the model's training focal ratio x the image width (`assumed`).
Aspect: the graph resizes every image to the network size, so it stretches it by
`aspect_stretch = (net_width / W) / (net_height / H)`; away from 1 (by more than `MAX_ASPECT_DEVIATION`) the
network sees shapes it was not trained on and its metric depth is unreliable (`aspect_warning`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import TYPE_CHECKING

import numpy as np

from service.contract import ModelInfo
from service.errors import UnsupportedParameterError
from service.maps.codec import EncodedMap, OutputFormat, decode_image_and_tags, encode_map
from service.maps.exif import focal_px_from_tags
from service.maps.pointcloud import (
    DEFAULT_MAX_DEPTH_M,
    PLY_MEDIA_TYPE,
    Intrinsics,
    encode_ply,
    point_cloud,
    resolve_intrinsics,
)
from service.maps.quantity import Quantity, default_focal_px, to_quantity

if TYPE_CHECKING:  # the session is only passed through: this module stays importable without onnxruntime
    from service.engine.session import DepthSession

#: An aspect stretch further than this from 1 (10 %) makes depth and point clouds carry `aspect_warning`.
MAX_ASPECT_DEVIATION = 0.10
#: Network sides are multiples of this (`model.sizes.SIZE_MULTIPLE`: six stride-2 levels).
NET_SIZE_MULTIPLE = 64


class FocalSource(str, Enum):
    """Where the focal length of an answer came from."""

    REQUEST = "request"
    EXIF = "exif"
    ASSUMED = "assumed"


@dataclass(frozen=True)
class Camera:
    """What the client says about its camera, in pixels of the input image; None = not given (`resolve_focal`,
    `service.maps.pointcloud.resolve_intrinsics`). `focal_px` is for depth, fx..cy and max_depth_m for ply."""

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

    @property
    def metric(self) -> bool:
        """Whether the answer is in metres (depth, or a point cloud): what the focal and the aspect affect."""
        return self.quantity is Quantity.DEPTH or self.fmt is OutputFormat.PLY


@dataclass(frozen=True)
class Timings:
    """Seconds of each step of one request (0 for a step not run, e.g. decoding a raw tensor)."""

    decode_s: float = 0.0
    inference_s: float = 0.0
    encode_s: float = 0.0


@dataclass(frozen=True)
class Decoded:
    """A decoded image: (H, W, 3) uint8 RGB as shown (EXIF orientation applied), and what the file says about
    its camera (`exif_focal_px`: None when it says nothing usable)."""

    image: np.ndarray
    exif_focal_px: float | None = None
    decode_s: float = 0.0


@dataclass(frozen=True)
class Focal:
    """A focal length in pixels of the input image and where it came from."""

    px: float
    source: FocalSource


@dataclass(frozen=True)
class Prediction:
    """The model's maps of one image, all (H, W) float32 in pixels of `image`, and what depth needs from them."""

    image: np.ndarray
    disparity_px: np.ndarray
    #: None when the request did not need it (or the model has none)
    uncertainty_px: np.ndarray | None
    #: the focal for depth (fx for a point cloud)
    focal: Focal
    aspect_stretch: float
    info: ModelInfo
    timings: Timings = field(default_factory=Timings)


@dataclass(frozen=True)
class Rendered:
    """The encoded answer and what every entry point reports beside it: the focal used (fx for ply) and its
    source, the aspect stretch, the warning (None if none), the number of points (ply) and the step timings."""

    encoded: EncodedMap
    focal_px: float
    focal_source: FocalSource
    aspect_stretch: float
    warning: str | None
    timings: Timings
    points: int | None = None


def decode(data: bytes, *, max_pixels: int) -> Decoded:
    """Decode JPEG/PNG/WebP/BMP/TIFF bytes (`service.maps.codec.decode_image`: its checks and ImageErrors) and
    read the camera's focal from the EXIF (never an error: a broken tag is ignored with a logged warning)."""
    start = time.perf_counter()
    image, tags = decode_image_and_tags(data, max_pixels=max_pixels)
    height, width = image.shape[:2]
    return Decoded(image, focal_px_from_tags(tags, width, height), time.perf_counter() - start)


def resolve_focal(requested_px: float | None, exif_px: float | None, info: ModelInfo, width: int) -> Focal:
    """The one focal rule: the request's, else the EXIF's, else the training focal ratio x `width` (pixels)."""
    if requested_px is not None:
        return Focal(requested_px, FocalSource.REQUEST)
    if exif_px is not None:
        return Focal(exif_px, FocalSource.EXIF)
    return Focal(default_focal_px(info.train_focal_ratio, width), FocalSource.ASSUMED)


def requested_focal_px(request: MapRequest) -> float | None:
    """The focal the request gives: `fx` for a point cloud (where it is given), else `focal_px`."""
    camera = request.camera
    if request.fmt is OutputFormat.PLY and camera.fx is not None:
        return camera.fx
    return camera.focal_px


def aspect_stretch(info: ModelInfo, width: int, height: int) -> float:
    """(net_width / W) / (net_height / H): how much wider than tall the graph's resize makes the image."""
    return (info.net_width / width) / (info.net_height / height)


def suggested_net_size(info: ModelInfo, width: int, height: int) -> tuple[int, int]:
    """(height, width) of a network at the image's aspect: the model's network width, the height to match,
    both multiples of NET_SIZE_MULTIPLE (what `mrm-export --net-size` takes)."""
    net_height = max(1, round(info.net_width * height / width / NET_SIZE_MULTIPLE)) * NET_SIZE_MULTIPLE
    return net_height, info.net_width


def aspect_warning(info: ModelInfo, width: int, height: int) -> str | None:
    """The warning for metric answers of a (W, H) image the graph stretches by more than MAX_ASPECT_DEVIATION."""
    stretch = aspect_stretch(info, width, height)
    if abs(stretch - 1) <= MAX_ASPECT_DEVIATION:
        return None
    net_h, net_w = suggested_net_size(info, width, height)
    return (
        f"metric depth is unreliable at this aspect: the {info.net_width}x{info.net_height} network stretches "
        f"this {width}x{height} image by {stretch:.3g} (width vs height); export the model at the camera's "
        f"aspect (mrm-export --net-size {net_h}x{net_w}) or send images of {info.net_width}:{info.net_height}"
    )


def answer_warning(prediction: Prediction, metric: bool) -> str | None:
    """The model's own warning (e.g. untrained) and, for a metric answer, the aspect's, joined by "; "."""
    height, width = prediction.disparity_px.shape
    warnings = [prediction.info.warning, aspect_warning(prediction.info, width, height) if metric else None]
    joined = "; ".join(w for w in warnings if w is not None)
    return joined or None


def check_request(request: MapRequest, session: DepthSession) -> None:
    """UnsupportedParameterError (one line) for a request this model cannot answer."""
    if request.fmt is OutputFormat.PLY and request.quantity is Quantity.UNCERTAINTY:
        raise UnsupportedParameterError(
            "format=ply takes quantity=disparity or depth (the same points): the uncertainty has no point cloud"
        )
    if request.quantity is Quantity.UNCERTAINTY:
        check_uncertainty(session)


def check_uncertainty(session: DepthSession) -> None:
    """UnsupportedParameterError (one line) if the model has no uncertainty output, with the reason."""
    if session.has_uncertainty:
        return
    reason = (
        "it was exported with --no-flip: the uncertainty is the disagreement between the image's and "
        "its mirror's disparity, so it needs the flip pass"
        if not session.info.flip
        else "it was exported before the uncertainty output existed: export it again"
    )
    raise UnsupportedParameterError(f"quantity=uncertainty: this model has no uncertainty output ({reason})")


def wants_uncertainty(request: MapRequest, session: DepthSession) -> bool:
    """Whether to ask the model for its uncertainty: to serve it, or for the JSON summary where there is one."""
    return request.quantity is Quantity.UNCERTAINTY or (
        request.fmt is OutputFormat.JSON and session.has_uncertainty
    )


def predict(
    session: DepthSession,
    source: Decoded | np.ndarray,
    request: MapRequest,
    *,
    with_uncertainty: bool | None = None,
) -> Prediction:
    """One model run on a decoded image (or an (H, W, 3) uint8 RGB array: no EXIF), with the focal resolved.

    `with_uncertainty`: ask for the uncertainty map (None: when `wants_uncertainty`); True needs a model with
    it (ValueError otherwise: `check_uncertainty` first).
    """
    decoded = source if isinstance(source, Decoded) else Decoded(source)
    image = decoded.image
    height, width = image.shape[:2]
    uncertain = wants_uncertainty(request, session) if with_uncertainty is None else with_uncertainty
    start = time.perf_counter()
    if uncertain:
        disp_px, uncertainty_px = session.predict_with_uncertainty(image)
    else:
        disp_px, uncertainty_px = session.predict(image), None
    inference_s = time.perf_counter() - start
    info = session.info
    return Prediction(
        image=image,
        disparity_px=disp_px,
        uncertainty_px=uncertainty_px,
        focal=resolve_focal(requested_focal_px(request), decoded.exif_focal_px, info, width),
        aspect_stretch=aspect_stretch(info, width, height),
        info=info,
        timings=Timings(decode_s=decoded.decode_s, inference_s=inference_s),
    )


def uncertainty_summary(uncertainty_px: np.ndarray) -> dict[str, float | None]:
    """`uncertainty_px_mean`: the mean over finite pixels (zero included: full agreement), None if none."""
    finite = uncertainty_px[np.isfinite(uncertainty_px)]
    return {"uncertainty_px_mean": float(finite.mean(dtype=np.float64)) if finite.size else None}


def quantity_map(prediction: Prediction, quantity: Quantity) -> np.ndarray:
    """The (H, W) float32 map of `quantity`, depth at the prediction's focal; ValueError for uncertainty when
    the prediction has none."""
    if quantity is Quantity.UNCERTAINTY:
        if prediction.uncertainty_px is None:
            raise ValueError("quantity=uncertainty needs the model's uncertainty map")
        return prediction.uncertainty_px
    return to_quantity(
        prediction.disparity_px, quantity, prediction.focal.px, prediction.info.train_baseline_m
    )


def render(prediction: Prediction, request: MapRequest) -> Rendered:
    """Encode the answer to `request` (the prediction must hold the uncertainty when it asks for it:
    ValueError otherwise)."""
    start = time.perf_counter()
    camera, info, focal = request.camera, prediction.info, prediction.focal
    points = None
    if request.fmt is OutputFormat.PLY:
        intrinsics = _intrinsics(prediction, camera)
        vertices = point_vertices(prediction, camera)
        encoded = EncodedMap(encode_ply(vertices, intrinsics, info.train_baseline_m), PLY_MEDIA_TYPE, ".ply")
        points = len(vertices)
    else:
        values = quantity_map(prediction, request.quantity)
        summary = (
            uncertainty_summary(prediction.uncertainty_px) if prediction.uncertainty_px is not None else None
        )
        encoded = encode_map(values, request.fmt, request.quantity, summary)
    timings = replace(prediction.timings, encode_s=time.perf_counter() - start)
    warning = answer_warning(prediction, request.metric)
    return Rendered(encoded, focal.px, focal.source, prediction.aspect_stretch, warning, timings, points)


def _intrinsics(prediction: Prediction, camera: Camera) -> Intrinsics:
    """fx = the prediction's focal (the request's fx where given: `requested_focal_px`), the rest defaulted."""
    height, width = prediction.disparity_px.shape
    return resolve_intrinsics(width, height, prediction.focal.px, None, camera.fy, camera.cx, camera.cy)


def point_vertices(prediction: Prediction, camera: Camera = Camera()) -> np.ndarray:
    """The (N,) `service.maps.pointcloud.PLY_VERTEX_DTYPE` vertices `render` writes for format=ply."""
    return point_cloud(
        prediction.disparity_px,
        prediction.image,
        _intrinsics(prediction, camera),
        prediction.info.train_baseline_m,
        camera.max_depth_m,
    )
