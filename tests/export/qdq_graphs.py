"""Small modules quantized as `export.quantize_qdq` quantizes the network, for the tests of its graph rewrites."""

from __future__ import annotations

import io
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnx
import torch


class _Feeds:
    """onnxruntime's `CalibrationDataReader` protocol over a list of feeds."""

    def __init__(self, feeds: Sequence[dict[str, np.ndarray]]) -> None:
        self._feeds = iter(feeds)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self._feeds, None)


def quantized_module(
    module: torch.nn.Module,
    feeds: Sequence[dict[str, np.ndarray]],
    folder: Path,
    op_types: Sequence[str],
    reduce_range: bool = False,
) -> onnx.ModelProto:
    """`module` traced on `feeds[0]` (its inputs, named and ordered as that dict), exported to ONNX (opset 17) in
    `folder`, and quantized by onnxruntime in QDQ format on `op_types` (uint8 activations, int8 weights, 7-bit
    ones with `reduce_range`, MinMax over all of `feeds`)."""
    from onnxruntime.quantization import QuantFormat, QuantType, quantize_static

    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            module.eval(),
            tuple(torch.from_numpy(value) for value in feeds[0].values()),
            buffer,
            input_names=list(feeds[0]),
            opset_version=17,
            dynamo=False,
        )
    (folder / "fp32.onnx").write_bytes(buffer.getvalue())
    quantize_static(
        str(folder / "fp32.onnx"),
        str(folder / "qdq.onnx"),
        _Feeds(feeds),
        quant_format=QuantFormat.QDQ,
        op_types_to_quantize=list(op_types),
        activation_type=QuantType.QUInt8,
        weight_type=QuantType.QInt8,
        reduce_range=reduce_range,
    )
    return onnx.load(str(folder / "qdq.onnx"))
