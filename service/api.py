"""The Python API: the service's model, pipeline and focal rules without HTTP.

    from service import DepthModel
    model = DepthModel.open("models/cs_kitti.onnx")       # provider=, threads= as mrm-serve's settings
    result = model.predict("photo.jpg", focal_px=None)   # a path, a PIL image, or RGB uint8 (H, W, 3)
    result.depth, result.focal_px, result.focal_source, result.points()

The same steps as `POST /v1/depth` (`service.maps.pipeline`), the same session factory
(`service.engine.session.load_session`), the same errors (`service.errors`, one-line `detail`): a path that
cannot be read or decoded raises an `ImageError`, a bad focal an `UnsupportedParameterError`, a model that
cannot be loaded a `ModelLoadError`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from service.contract import ModelInfo
from service.engine.session import DepthSession, SessionConfig, load_session
from service.errors import ImageError, UnsupportedImageError, UnsupportedParameterError
from service.maps.codec import OutputFormat, check_size
from service.maps.pipeline import (
    Camera,
    Decoded,
    FocalSource,
    MapRequest,
    Prediction,
    answer_warning,
    decode,
    decode_pillow,
    point_vertices,
    predict,
    quantity_map,
)
from service.maps.pointcloud import DEFAULT_MAX_DEPTH_M, Intrinsics, check_camera
from service.maps.quantity import Quantity
from service.settings import Provider, Settings

#: What `DepthModel.predict` takes: an image file's path, a Pillow image, or an (H, W, 3) uint8 RGB array.
ImageInput = str | os.PathLike[str] | Image.Image | np.ndarray


@dataclass(frozen=True)
class DepthResult:
    """The maps of one image, all (H, W) float32 in pixels of that image (as shown: EXIF orientation applied).

    `disparity` in px, `depth` in metres (0 = invalid), `uncertainty` in px (None for a model exported without
    flip); `focal_px` and `focal_source` say which focal the depth used, `aspect_stretch` how much the network's
    resize stretched the image, `warning` what the service would say in `X-MRM-Warning` for depth.
    """

    disparity: np.ndarray
    depth: np.ndarray
    uncertainty: np.ndarray | None
    focal_px: float
    focal_source: FocalSource
    aspect_stretch: float
    warning: str | None
    prediction: Prediction

    def points(
        self,
        *,
        fy: float | None = None,
        cx: float | None = None,
        cy: float | None = None,
        max_depth_m: float = DEFAULT_MAX_DEPTH_M,
    ) -> np.ndarray:
        """The point cloud, (N,) `service.maps.pointcloud.PLY_VERTEX_DTYPE` (x, y, z metres; red, green, blue):
        the vertices `format=ply` writes, with fx = `focal_px`. UnsupportedParameterError for bad values."""
        camera = Camera(fy=fy, cx=cx, cy=cy, max_depth_m=max_depth_m)
        given = Intrinsics(self.focal_px, *(1.0 if v is None else v for v in (fy, cx, cy)))
        try:
            check_camera(given, max_depth_m)
        except ValueError as exc:
            raise UnsupportedParameterError(str(exc)) from exc
        return point_vertices(self.prediction, camera)


class DepthModel:
    """One exported model, opened once; `predict` may be called from several threads."""

    def __init__(self, session: DepthSession, max_pixels: int) -> None:
        self.session = session
        self.max_pixels = max_pixels

    @classmethod
    def open(
        cls,
        path: str | os.PathLike[str],
        *,
        provider: Provider = "auto",
        threads: int = 0,
        max_pixels: int | None = None,
    ) -> DepthModel:
        """Load `path` as `mrm-serve` would (`provider`, `threads` as its settings; `max_pixels` default its
        own). ModelLoadError (one line) for a missing, broken or non-conforming model."""
        limit = Settings.model_fields["max_pixels"].default if max_pixels is None else max_pixels
        return cls(load_session(Path(path), SessionConfig(provider=provider, threads=threads)), limit)

    @property
    def info(self) -> ModelInfo:
        """The model's metadata (training baseline and focal ratio, network size, trained or not)."""
        return self.session.info

    def predict(self, image: ImageInput, focal_px: float | None = None) -> DepthResult:
        """Disparity, depth (at `focal_px`, else the image's EXIF focal, else the assumed one) and, where the
        model has it, the uncertainty of one image."""
        if focal_px is not None and not (math.isfinite(focal_px) and focal_px > 0):
            raise UnsupportedParameterError(f"focal_px must be positive and finite, got {focal_px}")
        request = MapRequest(Quantity.DEPTH, OutputFormat.NPY, Camera(focal_px=focal_px))
        prediction = predict(
            self.session, self._decoded(image), request, with_uncertainty=self.session.has_uncertainty
        )
        return DepthResult(
            disparity=prediction.disparity_px,
            depth=quantity_map(prediction, Quantity.DEPTH),
            uncertainty=prediction.uncertainty_px,
            focal_px=prediction.focal.px,
            focal_source=prediction.focal.source,
            aspect_stretch=prediction.aspect_stretch,
            warning=answer_warning(prediction, metric=True),
            prediction=prediction,
        )

    def _decoded(self, image: ImageInput) -> Decoded:
        if isinstance(image, Image.Image):
            return decode_pillow(image, max_pixels=self.max_pixels)
        if isinstance(image, np.ndarray):
            if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
                raise UnsupportedImageError(
                    f"an array image must be uint8 (H, W, 3) RGB, got {image.dtype} {image.shape}"
                )
            check_size(image.shape[1], image.shape[0], max_pixels=self.max_pixels)
            return Decoded(np.ascontiguousarray(image))
        if not isinstance(image, str | os.PathLike):
            raise UnsupportedImageError(
                f"an image is a path, a PIL image or a uint8 (H, W, 3) array, not {type(image).__name__}"
            )
        try:
            data = Path(image).read_bytes()
        except OSError as exc:
            raise ImageError(f"cannot read {image}: {exc.strerror or type(exc).__name__}") from exc
        return decode(data, max_pixels=self.max_pixels)
