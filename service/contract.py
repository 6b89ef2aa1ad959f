"""The ONNX model contract between `export` (which writes the model) and `service` (which runs it); stdlib only.

Graph: exactly one input `image` uint8 (N, H, W, 3) RGB and an output `disparity` float32 (N, H, W) in pixels of
the input image; optionally a second output `uncertainty` float32 (N, H, W), also in pixels of the input image
(an export with flip has it, a `--no-flip` export has none: it is the disagreement of the two passes, see
`export.wrapper`); N, H and W are dynamic (`DYNAMIC_AXES`); every pre- and post-processing step is in the graph.
Metadata: the string `metadata_props` of `REQUIRED_METADATA` (`mrm.*`), read by `parse_metadata` into
`ModelInfo`; `mrm.source` and `mrm.quantization` are optional free text.

Why one module: the exporter runs the very `check_io` and `parse_metadata` that the service loads a model with,
before the file is written, so it cannot write a model the service refuses.
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any

INPUT_NAME = "image"
OUTPUT_NAME = "disparity"
UNCERTAINTY_NAME = "uncertainty"
#: onnxruntime's type strings (`NodeArg.type`) of the input and the output.
INPUT_TYPE = "tensor(uint8)"
OUTPUT_TYPE = "tensor(float)"
#: The dynamic axes of both tensors and their symbols; the input's last axis is the 3 RGB channels.
DYNAMIC_AXES: Mapping[str, Mapping[int, str]] = MappingProxyType(
    {
        INPUT_NAME: {0: "N", 1: "H", 2: "W"},
        OUTPUT_NAME: {0: "N", 1: "H", 2: "W"},
        UNCERTAINTY_NAME: {0: "N", 1: "H", 2: "W"},
    }
)
CHANNELS = 3

CPU_EP = "CPUExecutionProvider"
OPENVINO_EP = "OpenVINOExecutionProvider"
CUDA_EP = "CUDAExecutionProvider"
TENSORRT_EP = "TensorrtExecutionProvider"

META_VERSION = "mrm.version"
META_TRAINED = "mrm.trained"
META_CHECKPOINT_SHA256 = "mrm.checkpoint_sha256"  # "" for an untrained network
META_NET_HEIGHT = "mrm.net_height"
META_NET_WIDTH = "mrm.net_width"
META_FLIP = "mrm.flip"
META_TRAIN_BASELINE_M = "mrm.train_baseline_m"  # stereo baseline of the training data, metres
META_TRAIN_FOCAL_RATIO = "mrm.train_focal_ratio"  # focal length / image width of the training data
META_OPSET = "mrm.opset"
META_SOURCE = "mrm.source"
META_DECONV = "mrm.deconv"  # how the export wrote the deconvolutions: transposed, subpixel, polyphase
META_QUANTIZATION = "mrm.quantization"
# int8 only (`export.quantize`): how it was quantized and where its error against fp32 was measured
META_INT8_CPU_CLASS = "mrm.int8_cpu_class"  # `service.engine.cpu.cpu_class` of the exporting machine
META_INT8_MEAN_REL_ERROR = "mrm.int8_mean_rel_error"  # mean per-pixel relative error, all held-out frames
META_INT8_WORST_FRAME_REL_ERROR = "mrm.int8_worst_frame_rel_error"  # the worst frame's mean
META_INT8_OVERFLOW_FIX = "mrm.int8_overflow_fix"  # NNCF overflow_fix: enable, first_layer, disable
META_INT8_PRESET = "mrm.int8_preset"  # NNCF preset, e.g. performance
REQUIRED_METADATA = (
    META_VERSION,
    META_TRAINED,
    META_CHECKPOINT_SHA256,
    META_NET_HEIGHT,
    META_NET_WIDTH,
    META_FLIP,
    META_TRAIN_BASELINE_M,
    META_TRAIN_FOCAL_RATIO,
    META_OPSET,
)
UNTRAINED_WARNING = "untrained model (mrm.trained=false): random weights, the depth it returns is meaningless"


class ContractError(ValueError):
    """A model that breaks the contract (one-line reason)."""


@dataclass(frozen=True)
class TensorSpec:
    """A graph input or output as onnxruntime reports it: `type` like "tensor(uint8)", dims int or symbolic."""

    name: str
    type: str
    shape: tuple[int | str | None, ...]


@dataclass(frozen=True)
class ModelInfo:
    """What the ONNX file says about itself (its `mrm.*` metadata); `metadata` holds every prop as read."""

    version: str
    trained: bool
    checkpoint_sha256: str
    net_height: int
    net_width: int
    flip: bool
    train_baseline_m: float
    train_focal_ratio: float
    opset: int
    metadata: Mapping[str, str] = field(default_factory=dict)

    @property
    def warning(self) -> str | None:
        """What clients are told about an untrained model (None for a trained one)."""
        return None if self.trained else UNTRAINED_WARNING

    @property
    def model_id(self) -> str:
        """`monoresmatch-<version>-<first 12 hex digits of the checkpoint sha256, or 'untrained'>`."""
        digest = self.checkpoint_sha256[:12] if self.checkpoint_sha256 else "untrained"
        return f"monoresmatch-{self.version}-{digest}"


def tensor_specs(node_args: Iterable[Any]) -> list[TensorSpec]:
    """onnxruntime `NodeArg`s (`session.get_inputs()`, `session.get_outputs()`) as `TensorSpec`s."""
    return [TensorSpec(arg.name, arg.type, tuple(arg.shape)) for arg in node_args]


#: name -> (type, rank, layout in words) of the tensors of the contract.
_LAYOUTS = {
    INPUT_NAME: (INPUT_TYPE, 4, "uint8 (N, H, W, 3)"),
    OUTPUT_NAME: (OUTPUT_TYPE, 3, "float32 (N, H, W)"),
    UNCERTAINTY_NAME: (OUTPUT_TYPE, 3, "float32 (N, H, W)"),
}


def _check_tensor(kind: str, spec: TensorSpec) -> None:
    type_, rank, layout = _LAYOUTS[spec.name]
    shape = spec.shape
    if spec.type != type_ or len(shape) != rank or (spec.name == INPUT_NAME and shape[3] != CHANNELS):
        raise ContractError(f"{kind} {spec.name!r} is {spec.type} {list(shape)}; expected {layout}")
    for axis, symbol in DYNAMIC_AXES[spec.name].items():
        if isinstance(shape[axis], int):
            raise ContractError(f"{kind} {spec.name!r} has {symbol} fixed to {shape[axis]}; expected dynamic")


def check_io(inputs: Sequence[TensorSpec], outputs: Sequence[TensorSpec]) -> None:
    """ContractError unless there is exactly the one `image` input and a `disparity` output of the contract,
    and the `uncertainty` output, where there is one, has the contract's layout too."""
    by_name = {spec.name: spec for spec in outputs}
    if len(inputs) != 1 or inputs[0].name != INPUT_NAME:
        raise ContractError(
            f"model inputs are {sorted(s.name for s in inputs)}; expected exactly [{INPUT_NAME!r}]"
        )
    if OUTPUT_NAME not in by_name:
        raise ContractError(f"model outputs are {sorted(by_name)}; expected {OUTPUT_NAME!r}")
    _check_tensor("input", inputs[0])
    _check_tensor("output", by_name[OUTPUT_NAME])
    if UNCERTAINTY_NAME in by_name:
        _check_tensor("output", by_name[UNCERTAINTY_NAME])


def has_uncertainty(outputs: Sequence[TensorSpec]) -> bool:
    """Whether a graph (that passed `check_io`) has the optional `uncertainty` output."""
    return any(spec.name == UNCERTAINTY_NAME for spec in outputs)


def format_bool(value: bool) -> str:
    """The metadata spelling of a flag ("true" / "false"), as `parse_metadata` reads it."""
    return "true" if value else "false"


def _parse_bool(props: Mapping[str, str], key: str) -> bool:
    value = props[key]
    if value.lower() not in ("true", "false"):
        raise ContractError(f"metadata {key}={value!r} is not 'true' or 'false'")
    return value.lower() == "true"


def _parse_positive(props: Mapping[str, str], key: str, kind: type[int] | type[float]) -> Any:
    value = props[key]
    try:
        number = kind(value)
    except ValueError:
        expected = "an integer" if kind is int else "a number"
        raise ContractError(f"metadata {key}={value!r} is not {expected}") from None
    if not number > 0 or number == float("inf"):
        raise ContractError(f"metadata {key}={value!r} must be positive")
    return number


def parse_metadata(props: Mapping[str, str]) -> ModelInfo:
    """`mrm.*` metadata_props -> ModelInfo; ContractError naming every missing key or the first bad value."""
    missing = [key for key in REQUIRED_METADATA if key not in props]
    if missing:
        raise ContractError(f"model metadata lacks {', '.join(missing)} (not a monoResMatch export?)")
    return ModelInfo(
        version=props[META_VERSION],
        trained=_parse_bool(props, META_TRAINED),
        checkpoint_sha256=props[META_CHECKPOINT_SHA256],
        net_height=_parse_positive(props, META_NET_HEIGHT, int),
        net_width=_parse_positive(props, META_NET_WIDTH, int),
        flip=_parse_bool(props, META_FLIP),
        train_baseline_m=_parse_positive(props, META_TRAIN_BASELINE_M, float),
        train_focal_ratio=_parse_positive(props, META_TRAIN_FOCAL_RATIO, float),
        opset=_parse_positive(props, META_OPSET, int),
        metadata=MappingProxyType(dict(props)),
    )


def package_version() -> str:
    """The installed `monoresmatch` distribution's version (pyproject.toml is its one source); "0+unknown" when
    the code runs from a source tree that was never installed."""
    try:
        return importlib.metadata.version("monoresmatch")
    except importlib.metadata.PackageNotFoundError:
        return "0+unknown"
