"""Export monoResMatch to ONNX with its pre- and post-processing inside the graph, and prove it matches PyTorch.

`export_model(output, checkpoint=...)` builds `export.wrapper.DisparityGraph` around the network, exports it with
the **TorchScript exporter** (`torch.onnx.export(..., dynamo=False)`, pinned), tidies the graph, writes the
`mrm.*` metadata, runs the ONNX checker, checks the file with the service's own contract (`service.contract`:
`check_io`, `parse_metadata`) and verifies onnxruntime against the PyTorch module on real images at three sizes.
The file only appears at `output` (atomic rename) once all of that passed.

Graph contract (`service.contract`): input `image` uint8 (N, H, W, 3) RGB, output `disparity` float32 (N, H, W)
in pixels of the input image and, with flip, a second output `uncertainty` float32 (N, H, W), also in pixels
(`export.wrapper`); N, H and W are dynamic (`service.contract.DYNAMIC_AXES`). Both outputs are verified, each
with the same tolerances; the uncertainty's relative difference is taken against the disparity's largest value
(it is a difference of two disparities, so their scale is what its float error grows with).

Default verification images: the one real KITTI frame shipped as package data (`export/verify_data`, source and
licence in its README) at its recorded 1242x375 and resized to 640x480 and 1920x1080, so that an installed
`mrm-export` verifies in any directory without a data folder.

Why the TorchScript exporter: it emits the requested opset exactly (17 by default; the dynamo exporter only emits
opset >= 18, and its down-conversion to 17 failed and silently left the model at 18), and its node names are the
module paths (`/network/initial/disp0/Conv`), which is how int8 quantization picks what stays float. It is
deprecated upstream; torch is pinned (2.13.0), and `dynamo=False` is explicit.

Graph tidy (`_tidy_graph`): the TorchScript exporter writes `Pad(x, pads, "")` with an explicit empty optional
input, which stops onnxruntime's PadFusion from folding the TF-'SAME' pads into the following Conv (38
full-resolution copies); trailing empty optional inputs are dropped, which ONNX defines as the same node.
Identity aliases of deduplicated initializers are replaced by copies (quantization needs them).
"""

from __future__ import annotations

import hashlib
import logging
import math
import sys
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tqdm import tqdm

from export.errors import ExportError
from export.frames import packaged_verify_frame, read_rgb
from export.options import Deconv
from export.wrapper import DisparityGraph, UncertaintyGraph
from model.atomic import atomic_path
from model.checkpoint import CheckpointError, load_checkpoint, read_checkpoint
from model.eval.kitti import KITTI_BASELINE_M, KITTI_FOCAL_RATIO
from model.network import MonoResMatch, build_model
from model.sizes import DEFAULT_NET_SIZE, check_net_size
from service import contract
from service.contract import (
    CPU_EP,
    DYNAMIC_AXES,
    INPUT_NAME,
    OPENVINO_EP,
    OUTPUT_NAME,
    ModelInfo,
)

if TYPE_CHECKING:
    from service.settings import Precision

log = logging.getLogger(__name__)

DEFAULT_OPSET = 17
MIN_OPSET = 17
MAX_OPSET = 20  # the TorchScript exporter's highest opset in torch 2.13
EXPORTER = "torch.onnx.export(dynamo=False) (TorchScript)"

#: Verification tolerances: max |onnx - torch| in px, and that divided by max |disparity|.
ABS_TOL_PX = 1e-3
REL_TOL = 1e-4

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".tif", ".tiff")


class VerificationError(ExportError):
    """onnxruntime disagrees with PyTorch beyond the tolerances; `cases` holds every figure measured."""

    def __init__(self, message: str, cases: tuple[VerificationCase, ...]) -> None:
        super().__init__(message)
        self.cases = cases


@dataclass(frozen=True)
class VerificationCase:
    """One image through the exported graph (on `provider`) and through the PyTorch module."""

    name: str
    provider: str
    height: int
    width: int
    max_abs_diff_px: float
    max_abs_disp_px: float
    onnx_seconds: float
    torch_seconds: float
    #: which graph output was compared (`disparity`, or `uncertainty`, whose max_abs_disp_px is the disparity's)
    output: str = OUTPUT_NAME

    @property
    def rel_diff(self) -> float:
        """max |onnx - torch| / max |disparity| (0 when both are identically 0)."""
        if self.max_abs_diff_px == 0.0:
            return 0.0
        return self.max_abs_diff_px / max(self.max_abs_disp_px, float(np.finfo(np.float32).tiny))

    @property
    def passed(self) -> bool:
        return self.max_abs_diff_px <= ABS_TOL_PX and self.rel_diff <= REL_TOL


@dataclass(frozen=True)
class ExportReport:
    """What `export_model` wrote and measured."""

    output: Path
    net_size: tuple[int, int]
    flip: bool
    opset: int
    trained: bool
    checkpoint_sha256: str
    metadata: Mapping[str, str]
    cases: tuple[VerificationCase, ...]
    export_seconds: float
    verify_seconds: float

    @property
    def max_abs_diff_px(self) -> float:
        return max((c.max_abs_diff_px for c in self.cases), default=0.0)

    @property
    def max_rel_diff(self) -> float:
        return max((c.rel_diff for c in self.cases), default=0.0)


@dataclass(frozen=True)
class NetworkSource:
    """Where the weights came from, for the metadata."""

    trained: bool
    checkpoint_sha256: str  # "" for a random initialisation
    description: str
    train_baseline_m: float
    train_focal_ratio: float


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _positive_float(config: Mapping[str, Any], key: str, default: float) -> float:
    value = config.get(key, default)
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise CheckpointError(f"checkpoint train_config {key}={value!r} is not a number") from None
    if not math.isfinite(number) or number <= 0:
        raise CheckpointError(f"checkpoint train_config {key}={value!r} must be positive")
    return number


def random_network(seed: int) -> tuple[MonoResMatch, NetworkSource]:
    """The seeded reference initialisation (untrained) in eval mode; the camera is KITTI's."""
    torch.manual_seed(seed)
    source = NetworkSource(
        trained=False,
        checkpoint_sha256="",
        description=f"random-init (seed={seed})",
        train_baseline_m=KITTI_BASELINE_M,
        train_focal_ratio=KITTI_FOCAL_RATIO,
    )
    return build_model().eval(), source


def checkpoint_network(checkpoint: Path) -> tuple[MonoResMatch, NetworkSource]:
    """The network of `checkpoint` (`model.checkpoint.load_checkpoint`, eval mode) and where it came from.

    `trained` is the checkpoint's `trained` entry (default true); the camera of the training data is
    `train_config["baseline_m"]` and `train_config["focal_ratio"]` (focal length / image width) when present,
    else KITTI (0.54 m, 721.5377/1242). Raises `CheckpointError` (one line) for a missing, unreadable or
    mismatching checkpoint or a bad camera entry.
    """
    checkpoint = Path(checkpoint)
    net = load_checkpoint(checkpoint)
    payload = read_checkpoint(checkpoint)  # the entries beside the weights, for the metadata
    train_config = payload.get("train_config") or {}
    if not isinstance(train_config, Mapping):
        raise CheckpointError(f"{checkpoint}: train_config is not a mapping")
    source = NetworkSource(
        trained=bool(payload.get("trained", True)),
        checkpoint_sha256=file_sha256(checkpoint),
        description=str(payload.get("source") or f"checkpoint step {payload.get('step', 0)}"),
        train_baseline_m=_positive_float(train_config, "baseline_m", KITTI_BASELINE_M),
        train_focal_ratio=_positive_float(train_config, "focal_ratio", KITTI_FOCAL_RATIO),
    )
    return net, source


def build_metadata(
    source: NetworkSource, net_size: tuple[int, int], flip: bool, opset: int, deconv: Deconv = "transposed"
) -> dict[str, str]:
    """The `mrm.*` metadata_props (all strings) of `service.contract`."""
    return {
        contract.META_VERSION: contract.package_version(),
        contract.META_TRAINED: contract.format_bool(source.trained),
        contract.META_CHECKPOINT_SHA256: source.checkpoint_sha256,
        contract.META_NET_HEIGHT: str(net_size[0]),
        contract.META_NET_WIDTH: str(net_size[1]),
        contract.META_FLIP: contract.format_bool(flip),
        contract.META_TRAIN_BASELINE_M: repr(source.train_baseline_m),
        contract.META_TRAIN_FOCAL_RATIO: repr(source.train_focal_ratio),
        contract.META_OPSET: str(opset),
        contract.META_SOURCE: source.description,
        contract.META_DECONV: deconv,
    }


def _checked_extra_metadata(extra: Mapping[str, str], built: Mapping[str, str]) -> dict[str, str]:
    """A copy of `extra`; ExportError for a key outside `mrm.*` or one that `built` already has."""
    for key in extra:
        if not key.startswith("mrm.") or key in built:
            raise ExportError(f"extra metadata key {key!r} must be a new mrm.* key")
    return dict(extra)


Graph = DisparityGraph | UncertaintyGraph


def output_names(graph: Graph) -> list[str]:
    """The graph outputs `graph` is exported with, in the order its forward returns them."""
    return list(graph.outputs)


def export_onnx(graph: Graph, path: Path, opset: int) -> None:
    """Trace `graph` to `path` with the TorchScript exporter (input/output names, `DYNAMIC_AXES`)."""
    example = torch.zeros(1, 375, 1242, 3, dtype=torch.uint8)
    names = [INPUT_NAME, *output_names(graph)]
    with warnings.catch_warnings():
        # Deprecation notice of the TorchScript exporter and TracerWarnings for the (static) network size checks.
        warnings.simplefilter("ignore")
        with torch.no_grad():
            torch.onnx.export(
                graph,
                (example,),
                str(path),
                input_names=[INPUT_NAME],
                output_names=output_names(graph),
                dynamic_axes={name: dict(DYNAMIC_AXES[name]) for name in names},
                opset_version=opset,
                do_constant_folding=True,
                dynamo=False,
            )


def finalize_model(path: Path, metadata: Mapping[str, str]) -> None:
    """`_tidy_graph`, write `metadata` and a doc string, run the ONNX checker."""
    import onnx

    model = onnx.load(str(path))
    _tidy_graph(model)
    del model.metadata_props[:]
    for key, value in metadata.items():
        model.metadata_props.add(key=key, value=value)
    model.doc_string = (
        "monoResMatch: image uint8 (N, H, W, 3) RGB -> disparity float32 (N, H, W) in pixels of the input image"
        " [, uncertainty float32 (N, H, W): |d - fliplr(d_flip)| in pixels, with flip]"
    )
    onnx.save(model, str(path))
    onnx.checker.check_model(str(path), full_check=True)


def _tidy_graph(model: Any) -> None:
    """In place: drop trailing empty optional inputs, fold the TF-'SAME' Pads into their Convs
    (`export.fold_pads`), and replace `Identity(initializer)` nodes by a copy of the initializer. The exporter
    deduplicates equal initializers through Identity nodes (all the zero biases of a fresh network share one);
    quantization needs each Conv's bias to be an initializer of its own."""
    from export.fold_pads import fold_pads_into_convs

    graph = model.graph
    for node in graph.node:
        while node.input and node.input[-1] == "":
            node.input.pop()
    fold_pads_into_convs(graph)
    initializers = {tensor.name: tensor for tensor in graph.initializer}
    aliases = [n for n in graph.node if n.op_type == "Identity" and n.input[0] in initializers]
    outputs = {value.name for value in graph.output}
    for node in aliases:
        if node.output[0] in outputs:
            continue
        copy = graph.initializer.add()
        copy.CopyFrom(initializers[node.input[0]])
        copy.name = node.output[0]
        graph.node.remove(node)


def check_contract(path: Path, provider: str = CPU_EP) -> ModelInfo:
    """The service's own load checks on the model at `path` (`service.contract.check_io` on its inputs and
    outputs as onnxruntime sees them on `provider`, `parse_metadata` on its metadata); `ExportError` (one
    line) if it fails. An int8 model loads on the OpenVINO EP only."""
    from service.engine.session import inspect_model, open_exact
    from service.errors import ModelLoadError

    try:
        return inspect_model(path) if provider == CPU_EP else open_exact(path, provider).info
    except ModelLoadError as exc:
        raise ExportError(f"the model breaks the service's contract: {exc}; nothing written") from exc


def default_verification_images() -> list[tuple[str, np.ndarray]]:
    """The shipped KITTI frame (`export.frames.VERIFY_FRAME`) at the three verification sizes (W x H): 1242x375 as recorded,
    640x480 (INTER_AREA) and 1920x1080 (INTER_LINEAR) resized from it."""
    import cv2

    frame = read_rgb(packaged_verify_frame())
    return [
        ("kitti 1242x375", frame),
        ("kitti 640x480", cv2.resize(frame, (640, 480), interpolation=cv2.INTER_AREA)),
        ("kitti 1920x1080", cv2.resize(frame, (1920, 1080), interpolation=cv2.INTER_LINEAR)),
    ]


def images_in(folder: Path) -> list[Path]:
    """The image files directly in `folder`, sorted by name."""
    if not folder.is_dir():
        raise ExportError(f"not a folder: {folder}")
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise ExportError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {folder}")
    return files


def _providers_to_verify() -> list[str]:
    from service.engine.openvino import available_providers

    return [CPU_EP] + ([OPENVINO_EP] if OPENVINO_EP in available_providers() else [])


def make_session(path: Path, provider: str, precision: Precision = "f32") -> Any:
    """The raw onnxruntime session of the service's factory (`service.engine.session.open_exact`) on exactly
    `provider`, all cores, OpenVINO's precision hint `precision`; ExportError (one line) if it does not start."""
    from service.engine.session import SessionConfig, one_line, open_exact

    try:
        return open_exact(path, provider, SessionConfig(precision=precision)).ort_session
    except Exception as exc:  # onnxruntime raises its own exception types (Fail, InvalidProtobuf, ...)
        raise ExportError(f"onnxruntime did not start {provider}: {one_line(exc)}") from exc


def _torch_outputs(graph: Graph, batch: np.ndarray) -> list[np.ndarray]:
    """The PyTorch module's outputs for a batch, in `output_names` order."""
    with torch.no_grad():
        result = graph(torch.from_numpy(batch))
    return [t.numpy() for t in ((result,) if isinstance(result, torch.Tensor) else result)]


def _max_abs_diff(name: str, provider: str, got: np.ndarray, expected: np.ndarray) -> float:
    """max |got - expected| (inf for a NaN); ExportError for a wrong shape or dtype."""
    if got.shape != expected.shape or got.dtype != np.float32:
        raise ExportError(
            f"{provider} returned {got.dtype} {got.shape} for {name}, expected float32 {expected.shape}"
        )
    diff = np.abs(got.astype(np.float64) - expected.astype(np.float64))
    return float(np.nan_to_num(diff, nan=np.inf).max())


def verify(
    path: Path, graph: Graph, images: Sequence[tuple[str, np.ndarray]], providers: Sequence[str]
) -> tuple[VerificationCase, ...]:
    """Run every image through `graph` and through `path` on each provider; the figures, nothing raised.

    One case per image, provider and output (`output_names`). One provider session at a time: at 384x1280
    each holds GBs."""
    names = output_names(graph)
    references = []
    for name, rgb in tqdm(images, desc="verify: torch", unit="image", file=sys.stderr, disable=None):
        batch = np.ascontiguousarray(rgb[None])
        start = time.perf_counter()
        expected = _torch_outputs(graph, batch)
        references.append((name, batch, expected, time.perf_counter() - start))
    cases: list[VerificationCase] = []
    for provider in providers:
        session = make_session(path, provider)
        short = provider.replace("ExecutionProvider", "")
        for name, batch, expected, torch_seconds in tqdm(
            references, desc=f"verify: {short}", unit="image", file=sys.stderr, disable=None
        ):
            start = time.perf_counter()
            got = session.run(names, {INPUT_NAME: batch})
            onnx_seconds = time.perf_counter() - start
            disparity_scale = float(np.abs(expected[0]).max())
            for output, got_map, expected_map in zip(names, got, expected, strict=True):
                cases.append(
                    VerificationCase(
                        name=name,
                        provider=short,
                        height=int(batch.shape[1]),
                        width=int(batch.shape[2]),
                        max_abs_diff_px=_max_abs_diff(name, provider, got_map, expected_map),
                        max_abs_disp_px=disparity_scale,
                        onnx_seconds=onnx_seconds,
                        torch_seconds=torch_seconds,
                        output=output,
                    )
                )
        del session
    return tuple(cases)


def format_cases(cases: Sequence[VerificationCase]) -> str:
    """The verification figures as a text table."""
    header = (
        f"{'image':<18} {'output':<11} {'provider':<9} {'max|diff| px':>12} {'max|disp| px':>12} "
        f"{'rel':>9} {'ok':>3}"
    )
    lines = [header, "-" * len(header)]
    for c in cases:
        lines.append(
            f"{c.name:<18} {c.output:<11} {c.provider:<9} {c.max_abs_diff_px:>12.3e} {c.max_abs_disp_px:>12.4g} "
            f"{c.rel_diff:>9.2e} {'yes' if c.passed else 'NO':>3}"
        )
    lines.append(f"tolerance: max|diff| <= {ABS_TOL_PX:g} px and rel <= {REL_TOL:g}")
    return "\n".join(lines)


def check_options(net_size: tuple[int, int], opset: int) -> None:
    try:
        check_net_size(net_size)
    except ValueError as exc:
        raise ExportError(str(exc)) from None
    if not MIN_OPSET <= opset <= MAX_OPSET:
        raise ExportError(f"opset must be in [{MIN_OPSET}, {MAX_OPSET}] (TorchScript exporter), got {opset}")


def _verification_images(verify_images: Sequence[Path] | None) -> list[tuple[str, np.ndarray]]:
    if verify_images is None:
        return default_verification_images()
    if not verify_images:
        raise ExportError("no verification images given")
    return [(Path(p).name, read_rgb(Path(p))) for p in verify_images]


def _check_cases(cases: tuple[VerificationCase, ...]) -> None:
    """VerificationError naming the worst case unless every case passed."""
    failed = [c for c in cases if not c.passed]
    if failed:
        worst = max(failed, key=lambda c: c.max_abs_diff_px)
        raise VerificationError(
            f"ONNX output differs from PyTorch on {len(failed)} of {len(cases)} checks "
            f"(worst: {worst.name} {worst.output} on {worst.provider}, max |diff| {worst.max_abs_diff_px:.3e} px, "
            f"rel {worst.rel_diff:.2e}; tolerance {ABS_TOL_PX:g} px / {REL_TOL:g}); nothing written",
            cases,
        )


def _exported_graph(
    graph: DisparityGraph | UncertaintyGraph, deconv: Deconv
) -> DisparityGraph | UncertaintyGraph:
    """The module that is exported: `graph` itself (`transposed`), or the same graph around a copy of its
    network with sub-pixel or polyphase deconvolutions."""
    if deconv == "transposed":
        return graph
    from export.polyphase import polyphase_network
    from export.subpixel import subpixel_network

    network = (subpixel_network if deconv == "subpixel" else polyphase_network)(graph.network)
    if isinstance(graph, UncertaintyGraph):
        return UncertaintyGraph(network, graph.net_size).eval()
    return DisparityGraph(network, graph.net_size, graph.flip).eval()


def export_model(
    output: Path,
    *,
    checkpoint: Path | None,
    net_size: tuple[int, int] = DEFAULT_NET_SIZE,
    flip: bool = True,
    opset: int = DEFAULT_OPSET,
    seed: int = 0,
    verify_images: Sequence[Path] | None = None,
    extra_metadata: Mapping[str, str] | None = None,
    deconv: Deconv = "transposed",
) -> ExportReport:
    """Export, check and verify; the model appears at `output` only if everything passed.

    `checkpoint=None` exports the seeded random initialisation (`mrm.trained=false`, logged as a warning).
    Verification: onnxruntime (CPU EP, and the OpenVINO EP when it is installed) against the PyTorch module on
    `verify_images` (each at its own size) or, by default, `default_verification_images` (three sizes);
    every case must have max |diff| <= ABS_TOL_PX and max |diff| / max |disparity| <= REL_TOL.
    `extra_metadata` adds `mrm.*` keys of the caller's (e.g. `mrm.source_sha256`, the archive the weights came
    from); it may not replace a key the export writes itself. `deconv` (`export.options.DECONV_FORMS`) is how the deconvolutions
    are written: `ConvTranspose`, sub-pixel (`export.subpixel`) or polyphase (`export.polyphase`)
    convolutions, each verified against the unconverted network.
    Raises `CheckpointError` (bad checkpoint), `VerificationError` (mismatch, with the figures) or `ExportError`.
    """
    output = Path(output)
    net_size = (int(net_size[0]), int(net_size[1]))
    check_options(net_size, opset)
    start = time.perf_counter()
    log.info(
        "[1/4] loading the network (%s)", checkpoint if checkpoint is not None else f"random-init seed={seed}"
    )
    network, source = random_network(seed) if checkpoint is None else checkpoint_network(checkpoint)
    if not source.trained:
        log.warning("exporting an UNTRAINED network (%s): mrm.trained=false", source.description)
    images = _verification_images(verify_images)
    graph = (
        UncertaintyGraph(network, net_size) if flip else DisparityGraph(network, net_size, flip=False)
    ).eval()
    metadata = build_metadata(source, net_size, flip, opset, deconv)
    metadata.update(_checked_extra_metadata(extra_metadata or {}, metadata))
    with atomic_path(output, suffix=".tmp.onnx") as tmp:
        log.info("[2/4] exporting with %s, opset %d, net size %dx%d", EXPORTER, opset, *net_size)
        export_onnx(_exported_graph(graph, deconv), tmp, opset)
        log.info("[3/4] tidying, writing metadata, onnx.checker, the service's contract")
        finalize_model(tmp, metadata)
        check_contract(tmp)
        export_seconds = time.perf_counter() - start
        providers = _providers_to_verify()
        log.info("[4/4] verifying %s against PyTorch on %d images", "+".join(providers), len(images))
        start = time.perf_counter()
        cases = verify(tmp, graph, images, providers)
        verify_seconds = time.perf_counter() - start
        _check_cases(cases)
    log.info("wrote %s (%.1f MB)", output, output.stat().st_size / 1e6)
    return ExportReport(
        output=output,
        net_size=net_size,
        flip=flip,
        opset=opset,
        trained=source.trained,
        checkpoint_sha256=source.checkpoint_sha256,
        metadata=metadata,
        cases=cases,
        export_seconds=export_seconds,
        verify_seconds=verify_seconds,
    )
