"""Hypothesis properties of the codec (encode/decode, sizes, fuzzed bytes) and of the query parameters."""

from __future__ import annotations

import base64
import io
import json
import math
from collections.abc import Iterator
from pathlib import Path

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
from tests.service.live import png_bytes, wait_for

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
