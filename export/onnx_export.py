"""Export monoResMatch to ONNX with its pre- and post-processing inside the graph, and prove it matches PyTorch.

`export_model(output, checkpoint=...)` builds `export.wrapper.DisparityGraph` around the network, exports it with
the **TorchScript exporter** (`torch.onnx.export(..., dynamo=False)`, pinned), tidies the graph, writes the
`mrm.*` metadata, runs the ONNX checker and verifies onnxruntime against the PyTorch module on real images at
three sizes. The file only appears at `output` (atomic rename) once all of that passed.

Graph contract: input `image` uint8 (N, H, W, 3) RGB, output `disparity` float32 (N, H, W) in pixels of the input
image; N, H and W are dynamic (`DYNAMIC_AXES`, the one place they are declared).

Why the TorchScript exporter (both were tried on this graph; both give a correct dynamic N/H/W graph that matches
PyTorch to ~1e-7 relative):
- it emits the requested opset exactly (17 by default); the dynamo exporter only emits opset >= 18, and its
  down-conversion to 17 failed in the onnx version converter and silently left the model at 18;
- its node names are the module paths (`/network/initial/disp0/Conv`), which is how int8 quantization picks what
  stays float; the dynamo exporter names nodes `node_Conv_1161` and embeds stack traces with local paths;
- it exports a 128x256 model faster (9 s against 15 s on a busy 2-core machine), which keeps the service's and the
  tests' small exports quick;
- after the tidy below, onnxruntime (CPU EP) runs its 384x1280 graph at least as fast as the dynamo exporter's
  (median 21.8 s against 25.0 s per KITTI frame, interleaved runs on a heavily loaded 2-core machine; 30.2 s
  without the tidy).
The TorchScript exporter is deprecated upstream; torch is pinned (2.13.0), and `dynamo=False` is explicit.

Graph tidy (`_tidy_graph`): the TorchScript exporter writes `Pad(x, pads, "")` with an explicit empty optional
input, which stops onnxruntime's PadFusion from folding the TF-'SAME' pads into the following Conv (38
full-resolution copies, ~7 % of the run time); trailing empty optional inputs are dropped, which ONNX defines as
the same node. Identity aliases of deduplicated initializers are replaced by copies (quantization needs them).
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import logging
import math
import os
import sys
import tempfile
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from export.wrapper import DisparityGraph
from model.checkpoint import CheckpointError, check_state_dict, model_config_from, read_checkpoint
from model.network import SIZE_MULTIPLE, MonoResMatch, build_model

log = logging.getLogger(__name__)

INPUT_NAME = "image"
OUTPUT_NAME = "disparity"
#: The dynamic axes of the graph, declared here only.
DYNAMIC_AXES: dict[str, dict[int, str]] = {
    INPUT_NAME: {0: "N", 1: "H", 2: "W"},
    OUTPUT_NAME: {0: "N", 1: "H", 2: "W"},
}
DEFAULT_NET_SIZE = (384, 1280)
DEFAULT_OPSET = 17
MIN_OPSET = 17
MAX_OPSET = 20  # the TorchScript exporter's highest opset in torch 2.13
EXPORTER = "torch.onnx.export(dynamo=False) (TorchScript)"

#: Verification tolerances: max |onnx - torch| in px, and that divided by max |disparity|.
ABS_TOL_PX = 1e-3
REL_TOL = 1e-4

#: KITTI defaults for the metadata a server needs to turn disparity into metres (depth = f * B / d).
KITTI_BASELINE_M = 0.54
KITTI_FOCAL_RATIO = 721.5377 / 1242.0

#: The sample data the repository carries (tests/data): the default verification images.
DATA_DIR = Path(__file__).resolve().parents[1] / "tests" / "data"
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".tif", ".tiff")
OPENVINO_EP = "OpenVINOExecutionProvider"
CPU_EP = "CPUExecutionProvider"


class ExportError(RuntimeError):
    """The export cannot be done or did not verify (one-line reason)."""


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


def package_version() -> str:
    try:
        return importlib.metadata.version("monoresmatch")
    except importlib.metadata.PackageNotFoundError:
        return "0+unknown"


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


def load_network(checkpoint: Path | None, seed: int = 0) -> tuple[MonoResMatch, NetworkSource]:
    """The network in eval mode and where it came from.

    `checkpoint=None` gives the seeded reference initialisation (untrained). From a checkpoint: `trained` is its
    `trained` entry (default true); the camera of the training data is `train_config["baseline_m"]` and
    `train_config["focal_ratio"]` (focal length / image width) when present, else KITTI (0.54 m, 721.5377/1242).
    Raises `CheckpointError` (one line) for a missing, unreadable or mismatching checkpoint.
    """
    if checkpoint is None:
        torch.manual_seed(seed)
        net = build_model().eval()
        source = NetworkSource(
            trained=False,
            checkpoint_sha256="",
            description=f"random-init (seed={seed})",
            train_baseline_m=KITTI_BASELINE_M,
            train_focal_ratio=KITTI_FOCAL_RATIO,
        )
        return net, source
    checkpoint = Path(checkpoint)
    payload = read_checkpoint(checkpoint)
    net = build_model(model_config_from(payload))
    check_state_dict(net, payload["model"], str(checkpoint))
    net.load_state_dict(payload["model"])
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
    return net.eval(), source


def build_metadata(
    source: NetworkSource, net_size: tuple[int, int], flip: bool, opset: int
) -> dict[str, str]:
    """The `mrm.*` metadata_props (all strings)."""
    return {
        "mrm.version": package_version(),
        "mrm.trained": "true" if source.trained else "false",
        "mrm.checkpoint_sha256": source.checkpoint_sha256,
        "mrm.net_height": str(net_size[0]),
        "mrm.net_width": str(net_size[1]),
        "mrm.flip": "true" if flip else "false",
        "mrm.train_baseline_m": repr(source.train_baseline_m),
        "mrm.train_focal_ratio": repr(source.train_focal_ratio),
        "mrm.opset": str(opset),
        "mrm.source": source.description,
    }


def _checked_extra_metadata(extra: Mapping[str, str], built: Mapping[str, str]) -> dict[str, str]:
    """A copy of `extra`; ExportError for a key outside `mrm.*` or one that `built` already has."""
    for key in extra:
        if not key.startswith("mrm.") or key in built:
            raise ExportError(f"extra metadata key {key!r} must be a new mrm.* key")
    return dict(extra)


def export_onnx(graph: DisparityGraph, path: Path, opset: int) -> None:
    """Trace `graph` to `path` with the TorchScript exporter (input/output names, `DYNAMIC_AXES`)."""
    example = torch.zeros(1, 375, 1242, 3, dtype=torch.uint8)
    with warnings.catch_warnings():
        # Deprecation notice of the TorchScript exporter and TracerWarnings for the (static) network size checks.
        warnings.simplefilter("ignore")
        with torch.no_grad():
            torch.onnx.export(
                graph,
                (example,),
                str(path),
                input_names=[INPUT_NAME],
                output_names=[OUTPUT_NAME],
                dynamic_axes=DYNAMIC_AXES,
                opset_version=opset,
                do_constant_folding=True,
                dynamo=False,
            )


def finalize_model(path: Path, metadata: Mapping[str, str]) -> None:
    """`_tidy_graph`, write `metadata` and a doc string, run the checker and check the interface."""
    import onnx

    model = onnx.load(str(path))
    _tidy_graph(model)
    del model.metadata_props[:]
    for key, value in metadata.items():
        model.metadata_props.add(key=key, value=value)
    model.doc_string = "monoResMatch: image uint8 (N, H, W, 3) RGB -> disparity float32 (N, H, W) in pixels of the input image"
    onnx.save(model, str(path))
    onnx.checker.check_model(str(path), full_check=True)
    _check_interface(onnx.load(str(path), load_external_data=False))


def _tidy_graph(model: Any) -> None:
    """In place: drop trailing empty optional inputs (lets onnxruntime fold the TF-'SAME' Pads into the Convs),
    and replace `Identity(initializer)` nodes by a copy of the initializer. The exporter deduplicates equal
    initializers through Identity nodes (all the zero biases of a fresh network share one); quantization needs
    each Conv's bias to be an initializer of its own."""
    graph = model.graph
    for node in graph.node:
        while node.input and node.input[-1] == "":
            node.input.pop()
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


def _check_interface(model: Any) -> None:
    """The graph's input and output are the contract's: names, element types and symbolic N/H/W."""
    import onnx

    expected = {INPUT_NAME: onnx.TensorProto.UINT8, OUTPUT_NAME: onnx.TensorProto.FLOAT}
    values = list(model.graph.input) + list(model.graph.output)
    found = {v.name: v for v in values if v.name in expected}
    for name, elem_type in expected.items():
        if name not in found:
            raise ExportError(f"exported graph has no {name!r} tensor")
        tensor_type = found[name].type.tensor_type
        dims = tensor_type.shape.dim
        if tensor_type.elem_type != elem_type:
            raise ExportError(
                f"exported {name!r} has element type {tensor_type.elem_type}, expected {elem_type}"
            )
        for axis, symbol in DYNAMIC_AXES[name].items():
            if dims[axis].dim_param != symbol:
                raise ExportError(f"exported {name!r} axis {axis} is not dynamic ({dims[axis]})")


def read_rgb(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file (alpha dropped, grey expanded)."""
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ExportError(f"cannot read image {path}")
    return np.ascontiguousarray(bgr[:, :, ::-1])


def default_verification_images(data_dir: Path = DATA_DIR) -> list[tuple[str, np.ndarray]]:
    """Real KITTI frames at the three verification sizes (W x H): 1242x375 as recorded, 640x480 and 1920x1080
    resized from two other KITTI frames (INTER_AREA / INTER_LINEAR)."""
    import cv2

    kitti = data_dir / "kitti2015_stereo_sample" / "training" / "image_2" / "000046_10.png"
    objects = data_dir / "kitti_object_lidar_sample" / "training" / "image_2"
    needed = [kitti, objects / "000000.png", objects / "000001.png"]
    missing = [str(p) for p in needed if not p.is_file()]
    if missing:
        raise ExportError(f"verification images not found ({missing[0]}); pass --verify-images DIR")
    small = cv2.resize(read_rgb(needed[1]), (640, 480), interpolation=cv2.INTER_AREA)
    large = cv2.resize(read_rgb(needed[2]), (1920, 1080), interpolation=cv2.INTER_LINEAR)
    return [
        ("kitti 1242x375", read_rgb(kitti)),
        ("kitti 640x480", small),
        ("kitti 1920x1080", large),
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
    import onnxruntime as ort

    available = ort.get_available_providers()
    return [CPU_EP] + ([OPENVINO_EP] if OPENVINO_EP in available else [])


def make_session(path: Path, provider: str) -> Any:
    """An onnxruntime session on exactly `provider` (OpenVINO on its CPU device); fails if it does not load."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.log_severity_level = 3
    if provider == OPENVINO_EP:
        session = ort.InferenceSession(
            str(path), options, providers=[OPENVINO_EP], provider_options=[{"device_type": "CPU"}]
        )
    else:
        session = ort.InferenceSession(str(path), options, providers=[provider])
    if session.get_providers()[0] != provider:
        raise ExportError(f"onnxruntime did not start {provider} (got {session.get_providers()})")
    return session


def verify(
    path: Path, graph: DisparityGraph, images: Sequence[tuple[str, np.ndarray]], providers: Sequence[str]
) -> tuple[VerificationCase, ...]:
    """Run every image through `graph` and through `path` on each provider; the figures, nothing raised.

    One provider session at a time (at 384x1280 the OpenVINO EP holds ~3.6 GB, the CPU EP ~1.5 GB)."""
    references = []
    for name, rgb in tqdm(images, desc="verify: torch", unit="image", file=sys.stderr, disable=None):
        batch = np.ascontiguousarray(rgb[None])
        start = time.perf_counter()
        with torch.no_grad():
            expected = graph(torch.from_numpy(batch)).numpy()
        references.append((name, batch, expected, time.perf_counter() - start))
    cases: list[VerificationCase] = []
    for provider in providers:
        session = make_session(path, provider)
        short = provider.replace("ExecutionProvider", "")
        for name, batch, expected, torch_seconds in tqdm(
            references, desc=f"verify: {short}", unit="image", file=sys.stderr, disable=None
        ):
            start = time.perf_counter()
            (got,) = session.run([OUTPUT_NAME], {INPUT_NAME: batch})
            onnx_seconds = time.perf_counter() - start
            if got.shape != expected.shape or got.dtype != np.float32:
                raise ExportError(
                    f"{provider} returned {got.dtype} {got.shape} for {name}, expected float32 {expected.shape}"
                )
            diff = np.abs(got.astype(np.float64) - expected.astype(np.float64))
            cases.append(
                VerificationCase(
                    name=name,
                    provider=short,
                    height=int(batch.shape[1]),
                    width=int(batch.shape[2]),
                    max_abs_diff_px=float(np.nan_to_num(diff, nan=np.inf).max()),
                    max_abs_disp_px=float(np.abs(expected).max()),
                    onnx_seconds=onnx_seconds,
                    torch_seconds=torch_seconds,
                )
            )
        del session
    return tuple(cases)


def format_cases(cases: Sequence[VerificationCase]) -> str:
    """The verification figures as a text table."""
    header = f"{'image':<18} {'provider':<9} {'max|diff| px':>12} {'max|disp| px':>12} {'rel':>9} {'ok':>3}"
    lines = [header, "-" * len(header)]
    for c in cases:
        lines.append(
            f"{c.name:<18} {c.provider:<9} {c.max_abs_diff_px:>12.3e} {c.max_abs_disp_px:>12.4g} "
            f"{c.rel_diff:>9.2e} {'yes' if c.passed else 'NO':>3}"
        )
    lines.append(f"tolerance: max|diff| <= {ABS_TOL_PX:g} px and rel <= {REL_TOL:g}")
    return "\n".join(lines)


def check_options(net_size: tuple[int, int], opset: int) -> None:
    net_h, net_w = net_size
    if net_h <= 0 or net_w <= 0 or net_h % SIZE_MULTIPLE or net_w % SIZE_MULTIPLE:
        raise ExportError(f"net size must be positive multiples of {SIZE_MULTIPLE}, got {net_h}x{net_w}")
    if not MIN_OPSET <= opset <= MAX_OPSET:
        raise ExportError(f"opset must be in [{MIN_OPSET}, {MAX_OPSET}] (TorchScript exporter), got {opset}")


def temporary_path(output: Path) -> Path:
    """A fresh temporary file beside `output` (same filesystem, so os.replace is atomic), mode 0666 & ~umask."""
    output.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{output.name}.", suffix=".tmp.onnx", dir=output.parent)
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes it 0600; the model is an ordinary file
    return Path(tmp)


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
) -> ExportReport:
    """Export, check and verify; the model appears at `output` only if everything passed.

    `checkpoint=None` exports the seeded random initialisation (`mrm.trained=false`, logged as a warning).
    Verification: onnxruntime (CPU EP, and the OpenVINO EP when it is installed) against the PyTorch module on
    `verify_images` (each at its own size) or, by default, real KITTI frames at 1242x375, 640x480 and 1920x1080;
    every case must have max |diff| <= ABS_TOL_PX and max |diff| / max |disparity| <= REL_TOL.
    `extra_metadata` adds `mrm.*` keys of the caller's (e.g. `mrm.source_sha256`, the archive the weights came
    from); it may not replace a key the export writes itself.
    Raises `CheckpointError` (bad checkpoint), `VerificationError` (mismatch, with the figures) or `ExportError`.
    """
    output = Path(output)
    net_size = (int(net_size[0]), int(net_size[1]))
    check_options(net_size, opset)
    start = time.perf_counter()
    log.info(
        "[1/4] loading the network (%s)", checkpoint if checkpoint is not None else f"random-init seed={seed}"
    )
    network, source = load_network(checkpoint, seed)
    if not source.trained:
        log.warning("exporting an UNTRAINED network (%s): mrm.trained=false", source.description)
    if verify_images is None:
        images = default_verification_images()
    else:
        if not verify_images:
            raise ExportError("no verification images given")
        images = [(Path(p).name, read_rgb(Path(p))) for p in verify_images]
    graph = DisparityGraph(network, net_size, flip).eval()
    metadata = build_metadata(source, net_size, flip, opset)
    metadata.update(_checked_extra_metadata(extra_metadata or {}, metadata))
    tmp = temporary_path(output)
    try:
        log.info("[2/4] exporting with %s, opset %d, net size %dx%d", EXPORTER, opset, *net_size)
        export_onnx(graph, tmp, opset)
        log.info("[3/4] tidying, writing metadata, onnx.checker")
        finalize_model(tmp, metadata)
        export_seconds = time.perf_counter() - start
        providers = _providers_to_verify()
        log.info("[4/4] verifying %s against PyTorch on %d images", "+".join(providers), len(images))
        start = time.perf_counter()
        cases = verify(tmp, graph, images, providers)
        verify_seconds = time.perf_counter() - start
        failed = [c for c in cases if not c.passed]
        if failed:
            worst = max(failed, key=lambda c: c.max_abs_diff_px)
            raise VerificationError(
                f"ONNX output differs from PyTorch on {len(failed)} of {len(cases)} checks "
                f"(worst: {worst.name} on {worst.provider}, max |diff| {worst.max_abs_diff_px:.3e} px, "
                f"rel {worst.rel_diff:.2e}; tolerance {ABS_TOL_PX:g} px / {REL_TOL:g}); nothing written",
                cases,
            )
        os.replace(tmp, output)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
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
