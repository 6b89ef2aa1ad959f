"""The Open Inference Protocol (KServe v2 REST) codec: requests to an RGB image, maps to a response body.

HTTP-free and onnxruntime-free, like `service.maps.codec`. The model takes exactly one of two inputs:

- `image`: UINT8 [1, H, W, 3], raw RGB rows (the ONNX model's own input);
- `image_bytes`: BYTES [1], one encoded JPEG/PNG/WebP/BMP/TIFF file, decoded and checked as /v1 does. In
  JSON its element is the file in base64 (a JSON string cannot carry arbitrary bytes: the KServe convention);
  as binary data it is the extension's BYTES layout, a 4-byte little-endian length and the bytes.

Outputs, FP32 [1, H, W] in the input image's pixels: `disparity` (px), `depth` (m, from `focal_px`, else the
encoded image's EXIF focal, else the assumed one: `service.maps.pipeline.resolve_focal`) and, from models
exported with flip, `uncertainty` (px). The request's `outputs` pick them; without `outputs` the `quantity`
parameter does (default disparity). Tensor data
is JSON (`data`, flat or nested) or the binary tensor data extension: the JSON header is the first
`Inference-Header-Content-Length` bytes of the body, each binary tensor's bytes follow in order
(`binary_data_size`), little-endian, row-major. Outputs come back binary when asked (`binary_data` on an
output, `binary_data_output` on the request). Every input problem raises a `BadRequestError` subclass.
"""

from __future__ import annotations

import base64
import binascii
import json
import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
from pydantic import BaseModel, Field, ValidationError

from service.contract import package_version
from service.errors import (
    CLIENT_CLOSED_REQUEST,
    BadRequestError,
    BodyTimeoutError,
    BodyTooLargeError,
    ClientDisconnectedError,
    ImageTooLargeError,
    ImageTooSmallError,
    InferenceTimeoutError,
    ModelNotReadyError,
    OutputTooLargeError,
    QueueFullError,
    ServiceError,
)
from service.maps.codec import MIN_SIDE_PX, OutputFormat
from service.maps.pipeline import (
    Camera,
    Decoded,
    MapRequest,
    Prediction,
    answer_warning,
    check_uncertainty,
    decode,
    predict,
    quantity_map,
)
from service.maps.quantity import DISPARITY_QUANTITIES, Quantity
from service.params import FOCAL_PX

if TYPE_CHECKING:  # the session is only passed through: this module stays importable without onnxruntime
    from service.engine.session import DepthSession

MODEL_NAME = "monoresmatch"
PLATFORM = "onnxruntime_onnx"
EXTENSIONS = ("binary_tensor_data",)
IMAGE_INPUT = "image"
BYTES_INPUT = "image_bytes"
HEADER_LENGTH = "Inference-Header-Content-Length"
BINARY_SIZE = "binary_data_size"
#: The longest request `id` accepted (it is echoed in the response, inside `max_output_bytes`).
MAX_ID_CHARS = 256
_BYTES_LENGTH = struct.Struct("<I")
_DIGITS = re.compile(
    r"[0-9]+"
)  # a length is plain ASCII digits: no sign, no spaces, no "1_000"  # the BYTES element prefix of the binary extension

ParameterValue = str | bool | int | float


class UnknownModelError(ServiceError):
    """The URL names a model or version this server does not serve (404)."""


#: The version /v2 and gRPC report for the server (the package's).
SERVER_VERSION = package_version()
_STATUS: dict[type[ServiceError], int] = {
    UnknownModelError: 404,
    BodyTooLargeError: 413,
    OutputTooLargeError: 413,
    BodyTimeoutError: 408,
    ClientDisconnectedError: CLIENT_CLOSED_REQUEST,
    ModelNotReadyError: 503,
    QueueFullError: 503,
    InferenceTimeoutError: 504,
}


def status_of(exc: ServiceError) -> int:
    """The v2 status of `exc`: its class's (or nearest base's) entry in _STATUS, else 400 (a bad request)."""
    return next((_STATUS[cls] for cls in type(exc).__mro__ if cls in _STATUS), 400)


class TensorError(BadRequestError):
    """An inference request whose tensors, parameters or header cannot be used (400)."""


class MetadataTensor(BaseModel):
    name: str
    datatype: str
    shape: list[int]


class ServerMetadata(BaseModel):
    name: str
    version: str
    extensions: list[str]


class ModelMetadata(BaseModel):
    name: str
    versions: list[str]
    platform: str
    inputs: list[MetadataTensor]
    outputs: list[MetadataTensor]


class ErrorResponse(BaseModel):
    error: str


class RequestInput(BaseModel):
    name: str
    shape: list[Annotated[int, Field(ge=0)]]
    datatype: str
    parameters: dict[str, ParameterValue] = {}
    data: list[Any] | None = None


class RequestOutput(BaseModel):
    name: str
    parameters: dict[str, ParameterValue] = {}


class InferenceRequest(BaseModel):
    id: str | None = None
    parameters: dict[str, ParameterValue] = {}
    inputs: list[RequestInput]
    outputs: list[RequestOutput] | None = None


class ResponseOutput(BaseModel):
    name: str
    shape: list[int]
    datatype: str
    parameters: dict[str, ParameterValue] = {}
    data: list[float] | None = None


class InferenceResponse(BaseModel):
    model_name: str
    model_version: str
    id: str | None = None
    parameters: dict[str, ParameterValue] = {}
    outputs: list[ResponseOutput]


INPUTS = (
    MetadataTensor(name=IMAGE_INPUT, datatype="UINT8", shape=[1, -1, -1, 3]),
    MetadataTensor(name=BYTES_INPUT, datatype="BYTES", shape=[1]),
)
OUTPUTS = tuple(
    MetadataTensor(name=q.value, datatype="FP32", shape=[1, -1, -1]) for q in DISPARITY_QUANTITIES
)
#: The third output, of models exported with flip only.
UNCERTAINTY_OUTPUT = MetadataTensor(name=Quantity.UNCERTAINTY.value, datatype="FP32", shape=[1, -1, -1])
#: What the `outputs` and the `quantity` parameter may name.
OUTPUT_QUANTITIES = tuple(Quantity)


@dataclass(frozen=True)
class OutputRequest:
    """One output to return: which quantity, and whether as binary data."""

    quantity: Quantity
    binary: bool


@dataclass(frozen=True)
class ParsedRequest:
    """What an inference request asks for: the (H, W, 3) uint8 RGB image, outputs, focal length, its id, and
    the focal an encoded image's EXIF gives (None: none usable, or a raw tensor)."""

    image: np.ndarray
    outputs: tuple[OutputRequest, ...]
    focal_px: float | None
    request_id: str | None
    exif_focal_px: float | None = None


def _one_line(exc: ValidationError) -> str:
    return "; ".join(f"{'.'.join(str(p) for p in e['loc']) or 'body'}: {e['msg']}" for e in exc.errors())


def split_body(body: bytes, header_length: str | None) -> tuple[InferenceRequest, bytes]:
    """The request's JSON header (the whole body, or its first `header_length` bytes) and the binary rest."""
    if header_length is None:
        header, rest = body, b""
    else:
        size = int(header_length) if _DIGITS.fullmatch(header_length) else -1
        if not 0 <= size <= len(body):
            raise TensorError(
                f"{HEADER_LENGTH}={header_length!r} is not a length within the {len(body)}-byte body"
            )
        header, rest = body[:size], body[size:]
    try:
        return InferenceRequest.model_validate_json(header), rest
    except ValidationError as exc:
        raise TensorError(f"not an inference request: {_one_line(exc)}") from exc


def _the_input(inputs: Sequence[RequestInput]) -> RequestInput:
    names = [tensor.name for tensor in inputs]
    unknown = sorted(set(names) - {IMAGE_INPUT, BYTES_INPUT})
    if unknown:
        raise TensorError(f"unknown input {unknown[0]!r}: the model takes {IMAGE_INPUT!r} or {BYTES_INPUT!r}")
    if len(names) != 1:
        found = "none" if not names else " and ".join(repr(name) for name in names)
        raise TensorError(
            f"send exactly one input, {IMAGE_INPUT!r} (UINT8 [1,H,W,3]) or {BYTES_INPUT!r} (BYTES [1]); got {found}"
        )
    return inputs[0]


def _binary_part(tensor: RequestInput, rest: bytes) -> bytes | None:
    """The tensor's bytes from the binary part of the body (None: it is given as JSON `data`)."""
    size = tensor.parameters.get(BINARY_SIZE)
    if size is None:
        if rest:
            raise TensorError(f"{len(rest)} bytes follow the JSON header but no input has {BINARY_SIZE}")
        return None
    if isinstance(size, bool) or not isinstance(size, int) or size != len(rest):
        raise TensorError(
            f"input {tensor.name!r}: {BINARY_SIZE}={size!r} but {len(rest)} binary bytes were sent"
        )
    return rest


def _check_shape(tensor: RequestInput, datatype: str, expected: str, ok: bool) -> None:
    if tensor.datatype != datatype:
        raise TensorError(f"input {tensor.name!r} must be {datatype}, got {tensor.datatype}")
    if not ok:
        raise TensorError(f"input {tensor.name!r} must have shape {expected}, got {tensor.shape}")


def _raw_image(tensor: RequestInput, raw: bytes | None, max_pixels: int) -> np.ndarray:
    shape = tensor.shape
    _check_shape(tensor, "UINT8", "[1, H, W, 3]", len(shape) == 4 and shape[0] == 1 and shape[3] == 3)
    height, width = shape[1], shape[2]
    if height * width > max_pixels:
        raise ImageTooLargeError(
            f"image of {width}x{height} = {height * width} pixels exceeds max_pixels={max_pixels}"
        )
    if min(height, width) < MIN_SIDE_PX:
        raise ImageTooSmallError(f"image of {width}x{height}: each side must be at least {MIN_SIDE_PX} px")
    count = height * width * 3
    if raw is not None:
        if len(raw) != count:
            raise TensorError(f"input {tensor.name!r} of shape {shape} needs {count} bytes, got {len(raw)}")
        return np.frombuffer(raw, dtype=np.uint8).reshape(height, width, 3)
    return _json_uint8(tensor, count).reshape(height, width, 3)


def _json_uint8(tensor: RequestInput, count: int) -> np.ndarray:
    if tensor.data is None:
        raise TensorError(f"input {tensor.name!r} has neither data nor {BINARY_SIZE}")
    try:
        values = np.asarray(tensor.data)
    except ValueError as exc:  # ragged nesting
        raise TensorError(f"input {tensor.name!r}: data is not a regular array ({exc})") from exc
    if values.size != count:
        raise TensorError(
            f"input {tensor.name!r} of shape {tensor.shape} needs {count} values, got {values.size}"
        )
    if values.dtype.kind not in "iu" or values.min() < 0 or values.max() > 255 or _holds_bool(tensor.data):
        raise TensorError(f"input {tensor.name!r}: data must be integers in 0..255 (UINT8)")
    return values.astype(np.uint8).reshape(-1)


def _holds_bool(data: list[Any]) -> bool:
    """Whether nested lists hold a JSON true/false (numpy reads it as 1/0: not a UINT8 value)."""
    stack: list[Any] = [data]
    while stack:
        item = stack.pop()
        if isinstance(item, list):
            stack.extend(item)
        elif isinstance(item, bool):
            return True
    return False


def _encoded_image(tensor: RequestInput, raw: bytes | None) -> bytes:
    _check_shape(tensor, "BYTES", "[1]", tensor.shape == [1])
    if raw is not None:
        if (
            len(raw) < _BYTES_LENGTH.size
            or _BYTES_LENGTH.unpack_from(raw)[0] != len(raw) - _BYTES_LENGTH.size
        ):
            raise TensorError(f"input {tensor.name!r}: binary data is not one length-prefixed BYTES element")
        return raw[_BYTES_LENGTH.size :]
    data = tensor.data
    while isinstance(data, list) and len(data) == 1 and isinstance(data[0], list):
        data = data[0]  # [["..."]]: the nested form of a [1] tensor
    if not isinstance(data, list) or len(data) != 1 or not isinstance(data[0], str):
        raise TensorError(f"input {tensor.name!r}: data must be one base64 string")
    try:
        return base64.b64decode(data[0], validate=True)
    except binascii.Error as exc:
        raise TensorError(f"input {tensor.name!r}: data is not base64 ({exc})") from exc


def _quantity(parameters: dict[str, ParameterValue]) -> Quantity:
    value = parameters.get("quantity", Quantity.DISPARITY.value)
    if isinstance(value, str) and value in {q.value for q in OUTPUT_QUANTITIES}:
        return Quantity(value)
    choices = ", ".join(q.value for q in OUTPUT_QUANTITIES)
    raise TensorError(f"parameter quantity={value!r} is not one of {choices}")


def _focal_px(parameters: dict[str, ParameterValue]) -> float | None:
    value = parameters.get("focal_px")
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float) or not FOCAL_PX.contains(value):
        raise TensorError(f"parameter focal_px={value!r} must be {FOCAL_PX.describe()}")
    return float(value)


def _request_id(value: str | None) -> str | None:
    """The request's `id`, echoed in the response: at most MAX_ID_CHARS characters of encodable text."""
    if value is None:
        return None
    if len(value) > MAX_ID_CHARS:
        raise TensorError(f"id of {len(value)} characters: at most {MAX_ID_CHARS}")
    try:
        value.encode("utf-8")
    except UnicodeEncodeError as exc:  # a lone surrogate escape in the JSON
        raise TensorError("id is not valid Unicode text (a lone surrogate)") from exc
    return value


def _outputs(request: InferenceRequest) -> tuple[OutputRequest, ...]:
    default_binary = request.parameters.get("binary_data_output", False) is True
    if not request.outputs:
        return (OutputRequest(_quantity(request.parameters), default_binary),)
    chosen = []
    for output in request.outputs:
        if output.name not in {q.value for q in OUTPUT_QUANTITIES}:
            names = ", ".join(repr(q.value) for q in OUTPUT_QUANTITIES)
            raise TensorError(f"unknown output {output.name!r}: the model gives {names}")
        chosen.append(
            OutputRequest(Quantity(output.name), output.parameters.get("binary_data", default_binary) is True)
        )
    return tuple(chosen)


def parse_request(body: bytes, header_length: str | None, *, max_pixels: int) -> ParsedRequest:
    """Parse and check an inference request body and decode its image (blocking: run it off the event loop).

    Raises TensorError for a malformed request, ImageTooLargeError / ImageTooSmallError for an image over
    `max_pixels` or with a side under 16 px, and the `decode_image` errors for an unusable encoded file.
    """
    request, rest = split_body(body, header_length)
    tensor = _the_input(request.inputs)
    raw = _binary_part(tensor, rest)
    outputs = _outputs(request)
    focal_px = _focal_px(request.parameters)
    if tensor.name == IMAGE_INPUT:
        return ParsedRequest(_raw_image(tensor, raw, max_pixels), outputs, focal_px, _request_id(request.id))
    decoded = decode(_encoded_image(tensor, raw), max_pixels=max_pixels)
    return ParsedRequest(decoded.image, outputs, focal_px, _request_id(request.id), decoded.exif_focal_px)


@dataclass(frozen=True)
class EncodedResponse:
    """An inference response body, its media type, and the extension header when it holds binary data."""

    body: bytes
    media_type: str
    headers: dict[str, str]


def encode_response(
    maps: Sequence[tuple[OutputRequest, np.ndarray]],
    *,
    model_version: str,
    request_id: str | None,
    parameters: dict[str, ParameterValue],
) -> EncodedResponse:
    """The response to one request: each (output, (H, W) float32 map) as JSON data or binary data, in order."""
    outputs: list[dict[str, Any]] = []
    binary: list[bytes] = []
    for output, values in maps:
        tensor: dict[str, Any] = {
            "name": output.quantity.value,
            "datatype": "FP32",
            "shape": [1, *values.shape],
            "parameters": {"unit": output.quantity.unit},
        }
        if output.binary:
            binary.append(np.ascontiguousarray(values, dtype="<f4").tobytes())
            tensor["parameters"][BINARY_SIZE] = len(binary[-1])
        else:  # JSON has no NaN or Infinity: a non-finite value is sent as 0, the service's "invalid"
            finite = np.asarray(values, dtype=np.float32)
            tensor["data"] = np.where(np.isfinite(finite), finite, 0.0).astype(np.float32).ravel().tolist()
        outputs.append(tensor)
    document: dict[str, Any] = {"model_name": MODEL_NAME, "model_version": model_version}
    if request_id is not None:
        document["id"] = request_id
    document.update(parameters=parameters, outputs=outputs)
    header = json.dumps(document, ensure_ascii=False, allow_nan=False).encode("utf-8")
    if not binary:
        return EncodedResponse(header, "application/json", {})
    return EncodedResponse(
        b"".join([header, *binary]), "application/octet-stream", {HEADER_LENGTH: str(len(header))}
    )


def response_parameters(prediction: Prediction, metric: bool) -> dict[str, ParameterValue]:
    """What /v1 says in its X-MRM-* headers: focal length (and its source) and baseline used, the aspect
    stretch, the model, the inference time, the warning."""
    info = prediction.info
    parameters: dict[str, ParameterValue] = {
        "focal_px": prediction.focal.px,
        "focal_source": prediction.focal.source.value,
        "aspect_stretch": prediction.aspect_stretch,
        "baseline_m": info.train_baseline_m,
        "model_id": info.model_id,
        "trained": info.trained,
        "inference_ms": round(prediction.timings.inference_s * 1000, 1),
    }
    warning = answer_warning(prediction, metric)
    if warning is not None:
        parameters["warning"] = warning
    return parameters


@dataclass(frozen=True)
class Outputs:
    """The answer to a parsed request, for any transport to encode: each requested (output, (H, W) float32 map)
    in request order, the response parameters, and the prediction (its `timings`: decode and inference)."""

    maps: list[tuple[OutputRequest, np.ndarray]]
    parameters: dict[str, ParameterValue]
    prediction: Prediction


def predict_outputs(parsed: ParsedRequest, decode_s: float, session: DepthSession) -> Outputs:
    """Run the pipeline's predict step on a parsed request (blocking) and compute the outputs it names.

    `decode_s`: the seconds parsing and decoding took. Raises UnsupportedParameterError for `uncertainty` from
    a model without it.
    """
    quantities = [out.quantity for out in parsed.outputs]
    if Quantity.UNCERTAINTY in quantities:
        check_uncertainty(session)
    decoded = Decoded(parsed.image, parsed.exif_focal_px, decode_s)
    request = MapRequest(Quantity.DISPARITY, OutputFormat.NPY, Camera(focal_px=parsed.focal_px))
    prediction = predict(session, decoded, request, with_uncertainty=Quantity.UNCERTAINTY in quantities)
    maps = [(out, quantity_map(prediction, out.quantity)) for out in parsed.outputs]
    return Outputs(maps, response_parameters(prediction, Quantity.DEPTH in quantities), prediction)
