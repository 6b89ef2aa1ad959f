"""gRPC messages of the Open Inference Protocol to and from what the REST v2 codec speaks.

An inference request becomes the REST v2 body that says the same thing (a JSON header, the tensor bytes as its
binary part), so `service.protocols.v2.parse_request` checks and decodes both transports with the same rules
and the same one-line errors. `raw_input_contents` is already the binary extension's layout (UINT8 rows; BYTES
elements as a 4-byte little-endian length and the bytes); typed `contents` become JSON `data`. The messages are
the protocol's published ones as `tritonclient[grpc]` ships them, not a copy.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from tritonclient.grpc import service_pb2 as pb

from service.protocols import v2

#: What the inputs' `contents` are read from, by datatype (others are rejected by the codec's checks).
_CONTENTS_FIELD = {"UINT8": "uint_contents", "BYTES": "bytes_contents"}


def _parameter(value: pb.InferParameter) -> v2.ParameterValue:
    choice = value.WhichOneof("parameter_choice")
    if choice is None:
        raise v2.TensorError("a parameter has no value")
    result: v2.ParameterValue = getattr(value, choice)
    return result


def _parameters(parameters: Mapping[str, pb.InferParameter]) -> dict[str, v2.ParameterValue]:
    return {name: _parameter(value) for name, value in parameters.items()}


def _contents_data(tensor: pb.ModelInferRequest.InferInputTensor) -> list[Any] | None:
    """The input's typed `contents` as REST JSON `data` (BYTES in base64), None when it has none."""
    if not tensor.HasField("contents"):
        return None
    values = list(getattr(tensor.contents, _CONTENTS_FIELD.get(tensor.datatype, "uint_contents")))
    if tensor.datatype == "BYTES":
        return [base64.b64encode(value).decode("ascii") for value in values]
    return values


def _input_header(tensor: pb.ModelInferRequest.InferInputTensor, raw: bytes | None) -> dict[str, Any]:
    parameters: dict[str, Any] = _parameters(tensor.parameters)
    header: dict[str, Any] = {"name": tensor.name, "shape": list(tensor.shape), "datatype": tensor.datatype}
    if raw is not None:
        parameters[v2.BINARY_SIZE] = len(raw)
    else:
        header["data"] = _contents_data(tensor)
    header["parameters"] = parameters
    return header


def _raw_inputs(request: pb.ModelInferRequest) -> Sequence[bytes | None]:
    raws = list(request.raw_input_contents)
    if not raws:
        return [None] * len(request.inputs)
    if len(raws) != len(request.inputs):
        raise v2.TensorError(
            f"{len(raws)} raw_input_contents for {len(request.inputs)} inputs: send one per input, in order"
        )
    return raws


def rest_body(request: pb.ModelInferRequest) -> tuple[bytes, str]:
    """The REST v2 inference body equivalent to `request` and its header length (as a header value).

    Raises `v2.TensorError` where the gRPC message itself is inconsistent (raw contents that do not match the
    inputs one to one); everything else is the codec's to check.
    """
    raws = _raw_inputs(request)
    document: dict[str, Any] = {
        "parameters": _parameters(request.parameters),
        "inputs": [_input_header(tensor, raw) for tensor, raw in zip(request.inputs, raws, strict=True)],
    }
    if request.id:
        document["id"] = request.id
    if request.outputs:
        document["outputs"] = [
            {"name": output.name, "parameters": _parameters(output.parameters)} for output in request.outputs
        ]
    header = json.dumps(document).encode("utf-8")
    return b"".join([header, *(raw for raw in raws if raw is not None)]), str(len(header))


def _set_parameter(target: pb.InferParameter, value: v2.ParameterValue) -> None:
    if isinstance(value, bool):
        target.bool_param = value
    elif isinstance(value, int):
        target.int64_param = value
    elif isinstance(value, float):
        target.double_param = value
    else:
        target.string_param = value


def _fill_parameters(
    target: Mapping[str, pb.InferParameter], parameters: Mapping[str, v2.ParameterValue]
) -> None:
    for name, value in parameters.items():
        _set_parameter(target[name], value)


def infer_response(
    maps: Sequence[tuple[v2.OutputRequest, np.ndarray]],
    *,
    model_version: str,
    request_id: str | None,
    parameters: Mapping[str, v2.ParameterValue],
) -> pb.ModelInferResponse:
    """The gRPC answer: each (output, (H, W) float32 map) as FP32 [1, H, W] in `raw_output_contents`, in order."""
    response = pb.ModelInferResponse(
        model_name=v2.MODEL_NAME, model_version=model_version, id=request_id or ""
    )
    _fill_parameters(response.parameters, parameters)
    for output, values in maps:
        tensor = response.outputs.add(name=output.quantity.value, datatype="FP32", shape=[1, *values.shape])
        _fill_parameters(tensor.parameters, {"unit": output.quantity.unit})
        response.raw_output_contents.append(np.ascontiguousarray(values, dtype="<f4").tobytes())
    return response


def tensor_metadata(tensors: Sequence[v2.MetadataTensor]) -> list[pb.ModelMetadataResponse.TensorMetadata]:
    return [
        pb.ModelMetadataResponse.TensorMetadata(name=t.name, datatype=t.datatype, shape=t.shape)
        for t in tensors
    ]
