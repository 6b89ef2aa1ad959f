"""Hypothesis properties of the codec (encode/decode, sizes, fuzzed bytes) and of the query parameters."""

from __future__ import annotations

import base64
import io
import json
import math
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from PIL import Image

from service.errors import ImageError
from service.http.app import create_app
from service.http.handlers import validation_detail
from service.maps.codec import (
    OutputFormat,
    decode_image,
    encode_json,
    encode_npy,
    encode_png16,
    encoded_size,
    peek_size,
)
from service.maps.quantity import Quantity
from service.settings import Settings
from tests.service.live import live_app, model_settings, png_bytes, wait_for

MAPS = arrays(
    np.float32,
    st.tuples(st.integers(1, 24), st.integers(1, 24)),
    elements=st.floats(-10, 300, width=32) | st.sampled_from([np.nan, np.inf, -np.inf, 0.0]),
)


@given(MAPS)
def test_png16_keeps_valid_values_to_1_256(values: np.ndarray) -> None:
    decoded = np.asarray(Image.open(io.BytesIO(encode_png16(values)))).astype(np.float64) / 256
    valid = np.isfinite(values) & (values > 0)
    assert decoded.shape == values.shape
    assert np.all(decoded[~valid] == 0)
    np.testing.assert_allclose(decoded[valid], np.minimum(values[valid], 65535 / 256), atol=1 / 512 + 1e-6)


@given(MAPS)
def test_npy_is_exact_and_its_size_is_known(values: np.ndarray) -> None:
    body = encode_npy(values)
    np.testing.assert_array_equal(np.load(io.BytesIO(body)), values)
    assert len(body) == encoded_size(OutputFormat.NPY, *values.shape)


@given(MAPS, st.sampled_from(list(Quantity)))
def test_json_is_strict_json_exact_and_within_its_bound(values: np.ndarray, quantity: Quantity) -> None:
    body = encode_json(values, quantity)
    document = json.loads(body, parse_constant=lambda name: pytest.fail(f"non-standard JSON {name}"))
    data = np.frombuffer(base64.b64decode(document["data_base64"]), "<f4").reshape(values.shape)
    np.testing.assert_array_equal(data, values)
    assert len(body) <= encoded_size(OutputFormat.JSON, *values.shape)  # type: ignore[operator]
    for value in document["stats"].values():
        assert value is None or math.isfinite(value)


@given(st.binary(max_size=2048))
def test_any_bytes_decode_or_raise_an_image_error(data: bytes) -> None:
    try:
        image = decode_image(data, max_pixels=10**6)
    except ImageError:
        return
    assert image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3


_PNG = png_bytes(40, 30, value=7)


@given(st.integers(0, len(_PNG) - 1), st.integers(0, 255), st.integers(1, len(_PNG)))
def test_damaged_pngs_decode_or_raise_an_image_error(position: int, byte: int, keep: int) -> None:
    data = bytearray(_PNG[:keep])
    if position < len(data):
        data[position] = byte
    try:
        image = decode_image(bytes(data), max_pixels=10**6)
    except ImageError:
        return
    assert image.shape[2] == 3


@given(st.integers(16, 80), st.integers(16, 80), st.sampled_from(["PNG", "JPEG", "BMP", "WEBP", "TIFF"]))
def test_peek_size_is_the_decoded_size(width: int, height: int, fmt: str) -> None:
    buffer = io.BytesIO()
    Image.fromarray(np.zeros((height, width, 3), np.uint8)).save(buffer, format=fmt)
    assert peek_size(buffer.getvalue(), max_pixels=10**6) == (width, height)
    assert decode_image(buffer.getvalue(), max_pixels=10**6).shape[:2] == (height, width)


@given(
    st.lists(
        st.fixed_dictionaries(
            {"loc": st.lists(st.text(max_size=30) | st.integers(), max_size=4), "msg": st.text(max_size=200)}
        ),
        max_size=40,
    )
)
def test_validation_details_are_one_bounded_string(errors: list[dict[str, object]]) -> None:
    detail = validation_detail(errors)
    assert isinstance(detail, str) and detail and len(detail) <= 500


@pytest.fixture(scope="module")
def client(model_path: Path) -> Iterator[TestClient]:
    app = create_app(Settings(model_path=model_path, provider="cpu", threads=1, warmup_runs=0))
    with TestClient(app) as test_client:
        assert wait_for(lambda: test_client.get("/readyz").status_code == 200, 60)
        yield test_client


_SMALL = png_bytes(24, 16, value=120)
_FOCAL_TEXT = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["1e400", "-1e400", "inf", "nan", "0x10", "1_000", " 5", "", "1e9", "1e-320"]),
    st.text(alphabet="0123456789.eE+-", max_size=12),
)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(focal=_FOCAL_TEXT, quantity=st.sampled_from(["depth", "disparity", "x", ""]))
def test_query_parameters_are_200_or_422_with_a_string_detail(
    client: TestClient, focal: str, quantity: str
) -> None:
    response = client.post("/v1/depth", params={"focal_px": focal, "quantity": quantity}, content=_SMALL)
    assert response.status_code in (200, 422), response.text
    if response.status_code == 422:
        assert isinstance(response.json()["detail"], str)
        return
    focal_px = float(response.headers["x-mrm-focal-px"])
    assert math.isfinite(focal_px) and 0 < focal_px <= 1e9


# the v2 request parser, over real HTTP: whatever the body, a 200 or a 4xx with a strict-JSON body


def _strict_json(text: str) -> object:
    def refuse(name: str) -> None:
        raise AssertionError(f"non-standard JSON constant {name}")

    return json.loads(text, parse_constant=refuse)


@pytest.fixture(scope="module")
def v2_live(model_path: Path) -> Iterator[str]:
    settings = model_settings(model_path, warmup_runs=0, max_pixels=4096, queue_size=4)
    with live_app(settings) as live:
        assert wait_for(lambda: httpx.get(f"{live.base_url}/readyz").status_code == 200, 60)
        yield live.base_url


_SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
)
_VALUES = st.recursive(_SCALARS, lambda inner: st.lists(inner, max_size=4), max_leaves=20)
_SHAPES = st.lists(st.integers(-2, 40), max_size=5) | st.just([1, 16, 16, 3]) | st.just([1])
_DATA = st.one_of(
    _VALUES,
    st.lists(st.integers(-1, 256), min_size=768, max_size=768),  # a 16x16 RGB image, some values off range
    st.lists(st.binary(max_size=64).map(lambda b: base64.b64encode(b).decode()), max_size=2),
)
_PARAMETERS = st.dictionaries(
    st.sampled_from(["quantity", "focal_px", "binary_data_output", "binary_data_size", "x"]),
    _SCALARS,
    max_size=3,
)
_INPUTS = st.fixed_dictionaries(
    {
        "name": st.sampled_from(["image", "image_bytes", "other"]),
        "datatype": st.sampled_from(["UINT8", "BYTES", "FP32", ""]),
        "shape": _SHAPES,
    },
    optional={"data": _DATA, "parameters": _PARAMETERS},
)
_ANY_DOCUMENTS = st.fixed_dictionaries(
    {"inputs": st.lists(_INPUTS, max_size=2)},
    optional={
        "id": st.text(max_size=300),
        "parameters": _PARAMETERS,
        "outputs": st.lists(
            st.fixed_dictionaries(
                {"name": st.sampled_from(["disparity", "depth", "x"])}, optional={"parameters": _PARAMETERS}
            ),
            max_size=3,
        ),
    },
)
_VALID_IMAGE = {"name": "image", "datatype": "UINT8", "shape": [1, 16, 16, 3], "data": [7] * 768}
#: A valid image with fuzzed parameters and outputs: what reaches inference and the encoder.
_IMAGE_DOCUMENTS = st.fixed_dictionaries(
    {"inputs": st.just([_VALID_IMAGE]), "parameters": _PARAMETERS},
    optional={
        "id": st.text(max_size=300),
        "outputs": st.lists(
            st.fixed_dictionaries({"name": st.sampled_from(["disparity", "depth"])}), max_size=2
        ),
    },
)
_DOCUMENTS = _ANY_DOCUMENTS | _IMAGE_DOCUMENTS


def _check_v2_answer(response: httpx.Response) -> None:
    assert response.status_code == 200 or 400 <= response.status_code < 500, response.text
    if response.headers.get("content-type", "").startswith("application/json"):
        document = _strict_json(response.text)
        if response.status_code >= 400:
            assert isinstance(document, dict) and isinstance(document["error"], str)
            assert len(document["error"]) <= 500 and "\n" not in document["error"]


@settings(max_examples=60, deadline=None, suppress_health_check=list(HealthCheck))
@given(document=_DOCUMENTS)
def test_v2_json_requests_are_200_or_4xx_with_strict_json(v2_live: str, document: dict[str, object]) -> None:
    body = json.dumps(document).encode()  # Python writes NaN / Infinity: the server must refuse them itself
    _check_v2_answer(httpx.post(f"{v2_live}/v2/models/monoresmatch/infer", content=body, timeout=60))


@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
@given(
    document=_DOCUMENTS,
    binary=st.binary(max_size=1024) | st.just(bytes(768)),
    length=st.one_of(st.none(), st.integers(-5, 5000).map(str), st.text(max_size=8)),
)
def test_v2_binary_requests_are_200_or_4xx_with_strict_json(
    v2_live: str, document: dict[str, object], binary: bytes, length: str | None
) -> None:
    header = json.dumps(document).encode()
    headers = {"Inference-Header-Content-Length": str(len(header)) if length is None else length}
    if (
        not headers["Inference-Header-Content-Length"].isascii()
        or not headers["Inference-Header-Content-Length"].isprintable()
    ):
        headers["Inference-Header-Content-Length"] = str(len(header))
    response = httpx.post(
        f"{v2_live}/v2/models/monoresmatch/infer",
        content=header + binary,
        headers={**headers, "Content-Type": "application/octet-stream"},
        timeout=60,
    )
    _check_v2_answer(response)
