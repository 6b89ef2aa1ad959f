"""decode -> predict -> render (`service.maps.pipeline`) on a real onnxruntime session of tests/tiny_onnx.py's
graph (known disparity) and real KITTI frames with EXIF: the focal rule, exact depth and points, the aspect
stretch and its warning."""

from __future__ import annotations

import io

import numpy as np
import pytest

from service.contract import UNTRAINED_WARNING
from service.engine.session import DepthSession, SessionConfig, load_session
from service.maps.codec import OutputFormat
from service.maps.pipeline import (
    Camera,
    FocalSource,
    MapRequest,
    Rendered,
    decode,
    point_vertices,
    predict,
    render,
)
from service.maps.pointcloud import PLY_VERTEX_DTYPE
from service.maps.quantity import Quantity
from tests.conftest import ModuleDir
from tests.service.exif import F35, PLANE_CM, PLANE_PX, f35_px, jpeg_with_exif, kitti_rgb, shown_rgb
from tests.tiny_onnx import tiny_disparity, write_tiny_model

MAX_PIXELS = 10_000_000
BASELINE_M = 0.54  # tests/tiny_onnx.py's metadata
FOCAL_RATIO = 0.58
KITTI_NET = (384, 1280)  # the default export: KITTI's aspect
DEPTH_NPY = MapRequest(Quantity.DEPTH, OutputFormat.NPY)


@pytest.fixture(scope="module")
def kitti_session(module_dir: ModuleDir) -> DepthSession:
    path = write_tiny_model(module_dir("model") / "tiny.onnx", KITTI_NET)
    return load_session(path, SessionConfig(provider="cpu", threads=1))


def _render(session: DepthSession, data: bytes, request: MapRequest = DEPTH_NPY) -> Rendered:
    return render(predict(session, decode(data, max_pixels=MAX_PIXELS), request), request)


def _depth(
    session: DepthSession, data: bytes, request: MapRequest = DEPTH_NPY
) -> tuple[np.ndarray, Rendered]:
    rendered = _render(session, data, request)
    return np.load(io.BytesIO(rendered.encoded.body)), rendered


@pytest.mark.parametrize("orientation", [None, 6])
def test_exif_focal_gives_exact_depth(kitti_session: DepthSession, orientation: int | None) -> None:
    data = jpeg_with_exif(kitti_rgb(), F35, orientation)
    shown = shown_rgb(data)
    height, width = shown.shape[:2]
    depth, rendered = _depth(kitti_session, data)
    focal = f35_px(28, width, height)
    assert rendered.focal_source is FocalSource.EXIF and rendered.focal_px == pytest.approx(focal)
    expected = np.float32(focal * BASELINE_M) / tiny_disparity(shown[None])[0]
    np.testing.assert_allclose(depth, expected, rtol=1e-6)


def test_the_request_wins_over_exif_and_exif_over_the_default(kitti_session: DepthSession) -> None:
    data = jpeg_with_exif(kitti_rgb(), PLANE_CM)
    _, by_request = _depth(
        kitti_session, data, MapRequest(Quantity.DEPTH, OutputFormat.NPY, Camera(focal_px=700))
    )
    _, by_exif = _depth(kitti_session, data)
    _, assumed = _depth(kitti_session, jpeg_with_exif(kitti_rgb(), {}))
    assert (by_request.focal_source, by_request.focal_px) == (FocalSource.REQUEST, 700)
    assert (by_exif.focal_source, by_exif.focal_px) == (FocalSource.EXIF, pytest.approx(PLANE_PX))
    assert (assumed.focal_source, assumed.focal_px) == (
        FocalSource.ASSUMED,
        pytest.approx(FOCAL_RATIO * 1242),
    )


def test_points_use_the_exif_focal_unless_fx_is_given(kitti_session: DepthSession) -> None:
    data = jpeg_with_exif(kitti_rgb(), PLANE_CM)
    decoded = decode(data, max_pixels=MAX_PIXELS)
    ply = MapRequest(Quantity.DEPTH, OutputFormat.PLY)
    prediction = predict(kitti_session, decoded, ply)
    rendered = render(prediction, ply)
    vertices = np.frombuffer(rendered.encoded.body.split(b"end_header\n", 1)[1], PLY_VERTEX_DTYPE)
    np.testing.assert_array_equal(vertices, point_vertices(prediction))
    disp = tiny_disparity(decoded.image[None])[0]
    z = np.float32(PLANE_PX * BASELINE_M) / disp
    keep = z <= 80
    np.testing.assert_allclose(vertices["z"], z[keep], rtol=1e-6)
    cols = np.nonzero(keep)[1].astype(np.float32)
    np.testing.assert_allclose(
        vertices["x"], (cols - 621) * z[keep] / np.float32(PLANE_PX), rtol=1e-5, atol=1e-6
    )
    assert rendered.focal_source is FocalSource.EXIF and rendered.points == keep.sum()
    with_fx = MapRequest(Quantity.DEPTH, OutputFormat.PLY, Camera(focal_px=500, fx=650))
    fx_rendered = render(predict(kitti_session, decoded, with_fx), with_fx)
    assert (fx_rendered.focal_source, fx_rendered.focal_px) == (FocalSource.REQUEST, 650)


def test_a_kitti_frame_is_barely_stretched_and_carries_only_the_model_warning(
    kitti_session: DepthSession,
) -> None:
    _, rendered = _depth(kitti_session, jpeg_with_exif(kitti_rgb(), {}))
    assert rendered.aspect_stretch == pytest.approx((1280 / 1242) / (384 / 375))
    assert abs(rendered.aspect_stretch - 1) < 0.01
    assert rendered.warning == UNTRAINED_WARNING


def test_a_4_3_frame_warns_for_depth_and_points_but_not_for_disparity(kitti_session: DepthSession) -> None:
    data = jpeg_with_exif(kitti_rgb((100, 0, 600, 375)), F35)  # 500 x 375: 4:3
    _, depth = _depth(kitti_session, data)
    assert depth.aspect_stretch == pytest.approx((1280 / 500) / (384 / 375))
    assert depth.warning is not None and depth.warning.startswith(UNTRAINED_WARNING + "; ")
    assert "metric depth is unreliable at this aspect" in depth.warning
    assert "mrm-export --net-size 960x1280" in depth.warning  # 1280 * 375 / 500 = 960
    points = _render(kitti_session, data, MapRequest(Quantity.DISPARITY, OutputFormat.PLY))
    assert points.warning == depth.warning
    _, disparity = _depth(kitti_session, data, MapRequest(Quantity.DISPARITY, OutputFormat.NPY))
    assert disparity.warning == UNTRAINED_WARNING and disparity.aspect_stretch == depth.aspect_stretch


def test_steps_report_their_seconds(kitti_session: DepthSession) -> None:
    _, rendered = _depth(kitti_session, jpeg_with_exif(kitti_rgb(), {}))
    timings = rendered.timings
    assert timings.decode_s > 0 and timings.inference_s > 0 and timings.encode_s > 0


def test_an_array_has_no_exif_and_gets_the_assumed_focal(kitti_session: DepthSession) -> None:
    rgb = kitti_rgb()
    prediction = predict(kitti_session, rgb, DEPTH_NPY)
    assert prediction.focal.source is FocalSource.ASSUMED and prediction.timings.decode_s == 0
    np.testing.assert_array_equal(prediction.disparity_px, tiny_disparity(rgb[None])[0])
