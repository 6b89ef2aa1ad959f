"""`mrm-evaluate`: depth metrics (and KITTI D1-all) of a model or of saved predictions on KITTI.

The protocol is the reference's (MRM `utils/evaluate_kitti.py`, docs/network.md#evaluation-protocol):
disparity in pixels at the original resolution -> depth = baseline·focal/disparity -> clamp to [1e-3, 80] m ->
score the GT pixels -> average the per-image metrics. Datasets (all paths relative to `--data-root`):

- `eigen`: KITTI raw + the 697-line `eigen_test_files.txt` (default: `<data-root>/eigen_test_files.txt`);
  GT from the Velodyne scans via monodepth's `generate_depth_map`; Garg crop; focal and baseline from
  `<date>/calib_cam_to_cam.txt`. Prediction files are named `<drive>_<frame>.npy`.
- `kitti2015`: the stereo training layout (`training/image_2`, `training/disp_occ_0`); GT depth from the GT
  disparity; focal and baseline from `--calib`, else `training/calib_cam_to_cam/<seq>.txt`, else monodepth's
  width_to_focal table with a 0.54 m baseline; plus D1-all. No crop, as monodepth. Files `<frame>.npy`
  (e.g. `000046_10.npy`).
- `kitti-object`: the object layout (`training/{image_2,velodyne,calib}`); GT from the Velodyne scan
  projected with P2·R0_rect·Tr_velo_to_cam; Garg crop; focal and baseline from P2/P3. Files `<frame>.npy`
  (`000000.npy`).

For kitti2015 and kitti-object `--filenames` is optional (default: every frame found); its first column is an
image path relative to the data root or a bare frame name.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, Protocol

import numpy as np
from PIL import Image
from tqdm import tqdm

from model import disp_io
from model.atomic import write_bytes_atomic
from model.cli_common import CliError, OneLineArgumentParser, fail, setup_logging
from model.eval import kitti
from model.eval.metrics import (
    DEPTH_METRICS,
    EvalOptions,
    d1_all,
    depth_eval_mask,
    disp_to_depth,
    evaluate_depth,
    mean_over_images,
)
from model.nearest import resize_nearest
from model.sizes import DEFAULT_NET_SIZE, check_net_size

PROG = "mrm-evaluate"
DATASETS = ("eigen", "kitti2015", "kitti-object")
_IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg")

log = logging.getLogger(__name__)


class FrameTruth(NamedTuple):
    """Ground truth of one frame at the original image resolution."""

    depth_m: np.ndarray  # (H, W) float32, 0 where there is no measurement
    mask: np.ndarray  # (H, W) bool, the pixels scored
    focal_px: float
    baseline_m: float
    inf_depth_to_zero: bool  # what a zero predicted disparity becomes (see metrics.disp_to_depth)
    disp_px: np.ndarray | None = None  # (H, W) GT disparity, 0 = none; only where D1-all is defined


class Frame(Protocol):
    """One evaluation frame: its name, left image, where it was listed, and how to build its GT."""

    @property
    def frame_id(self) -> str: ...

    @property
    def image(self) -> Path: ...

    @property
    def where(self) -> str: ...

    def truth(self, options: EvalOptions) -> FrameTruth: ...


def _listed(path: Path, where: str) -> Path:
    """`path` if it is a file, else a `CliError` naming it and the list line that asked for it."""
    if not path.is_file():
        raise CliError(f"file not found: {path} (listed at {where})")
    return path


def _existing_image(path: Path) -> Path | None:
    """`path`, or the same name with another image extension (lists say .jpg where KITTI ships .png)."""
    if path.is_file():
        return path
    for ext in _IMAGE_EXTENSIONS:
        candidate = path.with_suffix(ext)
        if candidate.is_file():
            return candidate
    return None


def _image_size(path: Path, where: str) -> tuple[int, int]:
    """(height, width) of an image, read from its header."""
    try:
        with Image.open(path) as im:
            width, height = im.size
    except OSError as exc:
        raise CliError(f"cannot read image {path} (listed at {where}): {exc}") from exc
    return height, width


def _list_lines(list_path: Path) -> list[tuple[int, str]]:
    """Non-blank lines of a list file as (1-based line number, first column)."""
    if not list_path.is_file():
        raise CliError(f"file list not found: {list_path}")
    with open(list_path, encoding="utf-8") as f:
        return [(n, line.split()[0]) for n, line in enumerate(f, start=1) if line.strip()]


# ---------------------------------------------------------------------------------------------- datasets


@dataclass(frozen=True)
class EigenFrame:
    """A KITTI raw frame of the Eigen test split."""

    entry: kitti.EigenTestEntry
    image: Path
    velodyne: Path
    calib_dir: Path
    where: str

    @property
    def frame_id(self) -> str:
        return self.entry.frame_id

    def truth(self, options: EvalOptions) -> FrameTruth:
        shape = _image_size(self.image, self.where)
        depth_m = kitti.generate_depth_map(self.calib_dir, self.velodyne, shape, cam=self.entry.cam)
        focal_px, baseline_m = kitti.raw_focal_baseline(
            self.calib_dir / "calib_cam_to_cam.txt", self.entry.cam
        )
        return FrameTruth(
            depth_m, depth_eval_mask(depth_m, options), focal_px, baseline_m, inf_depth_to_zero=True
        )


def eigen_frames(data_root: Path, list_path: Path) -> list[EigenFrame]:
    """The frames of an Eigen test list; every image, scan and calibration file must exist."""
    if not list_path.is_file():
        raise CliError(f"file list not found: {list_path}")
    try:
        entries = kitti.read_eigen_test_list(list_path)
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    frames = []
    for entry in entries:
        where = f"{list_path}:{entry.line_no}"
        image = _existing_image(data_root / entry.image)
        if image is None:
            raise CliError(f"file not found: {data_root / entry.image} (listed at {where})")
        calib_dir = data_root / entry.date
        _listed(calib_dir / "calib_cam_to_cam.txt", where)
        _listed(calib_dir / "calib_velo_to_cam.txt", where)
        velodyne = _listed(data_root / entry.velodyne, where)
        frames.append(EigenFrame(entry, image, velodyne, calib_dir, where))
    return frames


def _read_disp_png(path: Path) -> np.ndarray:
    """A KITTI 16-bit disparity PNG as float32 pixels (value / 256; 0 = no GT)."""
    with Image.open(path) as im:
        raw = np.array(im)
    if raw.dtype != np.uint16:
        raise CliError(f"{path}: expected a 16-bit disparity PNG, got {raw.dtype}")
    return raw.astype(np.float32) / 256.0


@dataclass(frozen=True)
class Kitti2015Frame:
    """A KITTI 2015 stereo training frame with its GT disparity (`disp_occ_0`)."""

    image: Path
    gt_disp: Path
    calib: Path | None  # calib_cam_to_cam file; None = width_to_focal table
    where: str

    @property
    def frame_id(self) -> str:
        return self.image.stem

    def truth(self, options: EvalOptions) -> FrameTruth:
        disp_px = _read_disp_png(self.gt_disp)
        if self.calib is not None:
            focal_px, baseline_m = kitti.raw_focal_baseline(self.calib)
        else:
            width = disp_px.shape[1]
            if width not in kitti.WIDTH_TO_FOCAL_PX:
                raise CliError(
                    f"{self.gt_disp}: no calibration and width {width} is not in the width_to_focal table "
                    f"({sorted(kitti.WIDTH_TO_FOCAL_PX)}); pass --calib"
                )
            focal_px, baseline_m = kitti.WIDTH_TO_FOCAL_PX[width], kitti.KITTI_BASELINE_M
        mask = disp_px > 0  # monodepth's KITTI path: every GT pixel, no depth range, no crop
        depth_m = np.zeros_like(disp_px)
        depth_m[mask] = focal_px * baseline_m / disp_px[mask]
        return FrameTruth(depth_m, mask, focal_px, baseline_m, inf_depth_to_zero=False, disp_px=disp_px)


def _resolve_image(data_root: Path, token: str, default_dir: str, where: str) -> Path:
    """The image a list line names: a path relative to the data root, or a bare frame name (`default_dir`)."""
    relative = Path(token) if ("/" in token or Path(token).suffix) else Path(default_dir) / f"{token}.png"
    image = _existing_image(data_root / relative)
    if image is None:
        raise CliError(f"file not found: {data_root / relative} (listed at {where})")
    return image


def kitti2015_frames(data_root: Path, list_path: Path | None, calib: Path | None) -> list[Kitti2015Frame]:
    """KITTI 2015 frames: those of the list, or every `training/disp_occ_0/*_10.png`."""
    if list_path is None:
        gt_dir = data_root / "training" / "disp_occ_0"
        listed = [(gt, str(gt)) for gt in sorted(gt_dir.glob("*_10.png"))]
        if not listed:
            raise CliError(f"no *_10.png ground truth under {gt_dir}")
        images = [
            (_resolve_image(data_root, f"training/image_2/{gt.name}", "", where), where)
            for gt, where in listed
        ]
    else:
        images = [
            (_resolve_image(data_root, token, "training/image_2", f"{list_path}:{n}"), f"{list_path}:{n}")
            for n, token in _list_lines(list_path)
        ]
    frames = []
    for image, where in images:
        gt_disp = _listed(image.parent.parent / "disp_occ_0" / f"{image.stem}.png", where)
        frame_calib = calib
        if frame_calib is None:
            per_frame = image.parent.parent / "calib_cam_to_cam" / f"{image.stem.split('_')[0]}.txt"
            frame_calib = per_frame if per_frame.is_file() else None
        frames.append(Kitti2015Frame(image, gt_disp, frame_calib, where))
    sources = {"calibration file" if f.calib is not None else "width_to_focal table, 0.54 m" for f in frames}
    log.info("kitti2015: focal and baseline from the %s", " / ".join(sorted(sources)))
    return frames


@dataclass(frozen=True)
class ObjectFrame:
    """A KITTI object training frame with its Velodyne scan and calibration."""

    image: Path
    velodyne: Path
    calib: Path
    where: str

    @property
    def frame_id(self) -> str:
        return self.image.stem

    def truth(self, options: EvalOptions) -> FrameTruth:
        calib = kitti.read_object_calib(self.calib)
        points = kitti.load_velodyne_points(self.velodyne)
        depth_m = kitti.object_depth_map(calib, points, _image_size(self.image, self.where))
        focal_px, baseline_m = calib.focal_baseline
        return FrameTruth(
            depth_m, depth_eval_mask(depth_m, options), focal_px, baseline_m, inf_depth_to_zero=True
        )


def object_frames(data_root: Path, list_path: Path | None) -> list[ObjectFrame]:
    """KITTI object frames: those of the list, or every `training/image_2/*.png`."""
    if list_path is None:
        image_dir = data_root / "training" / "image_2"
        images = [(image, str(image)) for image in sorted(image_dir.glob("*.png"))]
        if not images:
            raise CliError(f"no *.png images under {image_dir}")
    else:
        images = [
            (_resolve_image(data_root, token, "training/image_2", f"{list_path}:{n}"), f"{list_path}:{n}")
            for n, token in _list_lines(list_path)
        ]
    return [
        ObjectFrame(
            image,
            _listed(image.parent.parent / "velodyne" / f"{image.stem}.bin", where),
            _listed(image.parent.parent / "calib" / f"{image.stem}.txt", where),
            where,
        )
        for image, where in images
    ]


# -------------------------------------------------------------------------------------------- predictors

Predictor = Callable[[Frame, tuple[int, int]], np.ndarray]
"""(frame, (H, W) of its GT) -> disparity (H, W) in pixels of the original image."""
OnnxPredictorFactory = Callable[[Path, str], Predictor]
"""(model path, --device) -> the predictor of an exported graph; `export.evaluate_onnx` gives it (model/ may not
import the service's session factory)."""


def as_disparity(disp: np.ndarray, shape: tuple[int, int], source: str) -> np.ndarray:
    """Validate a predicted disparity map: (H, W) after dropping singleton axes, finite; float64 copy."""
    disp = np.squeeze(np.asarray(disp))
    if disp.shape != shape:
        raise CliError(f"{source}: prediction has shape {disp.shape}, expected {shape} (original image size)")
    if not np.all(np.isfinite(disp)):
        raise CliError(f"{source}: prediction holds non-finite values")
    return disp.astype(np.float64)


class DirectoryPredictor:
    """Reads `<dir>/<frame_id>.npy` (disparity in pixels at the original resolution)."""

    def __init__(self, directory: Path, frames: Sequence[Frame]) -> None:
        if not directory.is_dir():
            raise CliError(f"predictions directory not found: {directory}")
        missing = [f for f in frames if not (directory / f"{f.frame_id}.npy").is_file()]
        if missing:
            first = missing[0]
            raise CliError(
                f"{len(missing)} of {len(frames)} predictions missing, e.g. {directory / first.frame_id}.npy "
                f"for {first.image} (listed at {first.where})"
            )
        self.directory = directory

    def __call__(self, frame: Frame, shape: tuple[int, int]) -> np.ndarray:
        path = self.directory / f"{frame.frame_id}.npy"
        try:
            disp = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise CliError(f"cannot read {path}: {exc}") from exc
        return as_disparity(disp, shape, str(path))


def read_rgb(path: Path) -> np.ndarray:
    """An image as (H, W, 3) uint8 RGB (`model.disp_io.read_rgb`); CliError (one line) if it cannot be read."""
    try:
        return disp_io.read_rgb(path)
    except OSError as exc:
        raise CliError(f"cannot read image {path}: {exc}") from exc


def disparity_to_original(disp_net_px: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """cv2 bilinear resize of a network-resolution disparity to (H, W) times W / net_width
    (docs/network.md#output-resize), so the result is in pixels of the original image."""
    import cv2

    height, width = shape
    resized = cv2.resize(disp_net_px.astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)
    return resized * (width / disp_net_px.shape[1])


def _check_net_size(size_hw: tuple[int, int]) -> tuple[int, int]:
    try:
        return check_net_size(size_hw)
    except ValueError as exc:
        raise CliError(f"network input {exc}") from None


def _checkpoint_frame_size(path: Path) -> tuple[int, int] | None:
    """(frame_height, frame_width) from a checkpoint's `train_config`, if it records them."""
    from model.checkpoint import read_checkpoint

    train_config = read_checkpoint(path).get("train_config") or {}
    height, width = train_config.get("frame_height"), train_config.get("frame_width")
    return (int(height), int(width)) if height and width else None


class TorchPredictor:
    """Runs a `.pt` checkpoint as the reference's test path does (docs/network.md#output-resize): nearest
    resize to the network size, refined[0], optional flip post-processing at network resolution, bilinear
    resize back."""

    def __init__(self, path: Path, device: str, post_process: bool, net_size: tuple[int, int] | None) -> None:
        try:
            import torch

            import model
            from model.checkpoint import CheckpointError
            from model.postprocess import FlipBlend
        except ImportError as exc:
            raise CliError(f"--model .pt needs torch ({exc}); pip install 'monoresmatch[train]'") from exc
        if device == "auto":
            device = "cuda" if torch.cuda.is_available() else "cpu"
        try:
            self.net = model.load_checkpoint(path, map_location=device)
            if net_size is None:
                net_size = _checkpoint_frame_size(path) or DEFAULT_NET_SIZE
        except CheckpointError as exc:
            raise CliError(str(exc)) from exc
        self.net_size = _check_net_size(net_size)
        self.device = torch.device(device)
        # The exported graph's flip blend (docs/network.md#flip-post-processing), so a .pt and its .onnx are
        # post-processed alike.
        self.flip_blend = FlipBlend(self.net_size[1]).to(self.device) if post_process else None
        self._torch = torch
        log.info("model %s on %s, network input %dx%d", path, device, self.net_size[0], self.net_size[1])

    def __call__(self, frame: Frame, shape: tuple[int, int]) -> np.ndarray:
        torch = self._torch
        rgb = resize_nearest(read_rgb(frame.image), self.net_size)  # (h, w, 3) uint8
        # TF convert_image_dtype: uint8 -> float32 times 1/255.
        x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float() * (1.0 / 255.0)
        if self.flip_blend is not None:
            x = torch.cat([x, torch.flip(x, dims=[3])], dim=0)  # (2, 3, h, w): [I, fliplr(I)]
        with torch.inference_mode():
            disp = self.net(x.to(self.device)).refined[0].float()  # (B, 1, h, w), px of the network input
            if self.flip_blend is not None:
                disp = self.flip_blend(disp[0:1], disp[1:2])  # (1, 1, h, w)
        disp_net = disp[0, 0].cpu().numpy()  # (h, w)
        return as_disparity(disparity_to_original(disp_net, shape), shape, str(frame.image))


# ------------------------------------------------------------------------------------------------ scoring


def score_frame(truth: FrameTruth, disp_px: np.ndarray, options: EvalOptions) -> dict[str, float]:
    """Metrics of one frame from its predicted disparity (pixels, original resolution)."""
    pred_depth_m = disp_to_depth(disp_px, truth.focal_px, truth.baseline_m, truth.inf_depth_to_zero)
    result = evaluate_depth(truth.depth_m, pred_depth_m, truth.mask, options)
    if truth.disp_px is not None:
        result["d1_all"] = d1_all(truth.disp_px, disp_px, truth.disp_px > 0)
    return result


def evaluate(frames: Sequence[Frame], predictor: Predictor, options: EvalOptions) -> dict[str, Any]:
    """Per-image metrics averaged over `frames`, plus `n_images`."""
    per_image = []
    for frame in tqdm(frames, desc="evaluate", unit="frame", file=sys.stderr):
        truth = frame.truth(options)
        if not truth.mask.any():
            raise CliError(f"{frame.image} (listed at {frame.where}): no ground-truth pixel to evaluate")
        per_image.append(score_frame(truth, predictor(frame, truth.depth_m.shape), options))
    metrics: dict[str, Any] = mean_over_images(per_image)
    metrics["n_images"] = len(per_image)
    return metrics


def format_table(metrics: dict[str, Any]) -> str:
    """The metrics as a two-row text table (names, values), monodepth-style."""
    keys = [k for k in (*DEPTH_METRICS, "d1_all") if k in metrics]
    header = "".join(f"{k:>10}" for k in keys)
    values = "".join(f"{metrics[k]:10.4f}" for k in keys)
    return f"{header}\n{values}\n({metrics['n_images']} images)\n"


def write_json_atomic(path: Path, payload: dict[str, Any]) -> None:
    """Write `payload` as indented JSON, atomically (`model.atomic.write_bytes_atomic`)."""
    write_bytes_atomic(path, (json.dumps(payload, indent=2) + "\n").encode("utf-8"))


# ---------------------------------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(
        prog=PROG,
        description="Depth metrics (abs_rel, sq_rel, rmse, rmse_log, a1-a3; D1-all on kitti2015) of a model "
        "or of saved disparities, with the monodepth/monoResMatch KITTI protocol.",
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--model", type=Path, help="a .pt checkpoint or an exported .onnx graph")
    source.add_argument(
        "--predictions",
        type=Path,
        help="folder of <frame>.npy disparities in pixels at the original resolution "
        "(eigen: <drive>_<frame>.npy, e.g. 2011_09_26_drive_0002_sync_0000000069.npy)",
    )
    parser.add_argument("--dataset", required=True, choices=DATASETS)
    parser.add_argument(
        "--data-root", required=True, type=Path, help="KITTI raw / KITTI 2015 / KITTI object root"
    )
    parser.add_argument(
        "--filenames",
        type=Path,
        help="frame list (eigen: default <data-root>/eigen_test_files.txt; others: default all frames)",
    )
    parser.add_argument(
        "--calib", type=Path, help="kitti2015 only: a calib_cam_to_cam.txt used for every frame"
    )
    parser.add_argument(
        "--post-process",
        action="store_true",
        help=".pt only: flip post-processing (an .onnx graph has its own)",
    )
    parser.add_argument(
        "--height",
        type=int,
        help=f".pt only: network input height (default: checkpoint's or {DEFAULT_NET_SIZE[0]})",
    )
    parser.add_argument(
        "--width",
        type=int,
        help=f".pt only: network input width (default: checkpoint's or {DEFAULT_NET_SIZE[1]})",
    )
    parser.add_argument("--device", default="auto", help="auto (cuda if available), cpu, cuda, cuda:N")
    parser.add_argument(
        "--min-depth", type=float, default=EvalOptions.min_depth_m, help="metres (default 1e-3)"
    )
    parser.add_argument(
        "--max-depth", type=float, default=EvalOptions.max_depth_m, help="metres (default 80)"
    )
    parser.add_argument(
        "--no-garg-crop", action="store_true", help="eigen/kitti-object: score the whole image"
    )
    parser.add_argument("--output", type=Path, help="write the metrics here as JSON (e.g. metrics.json)")
    parser.add_argument("--verbose", action="store_true", help="debug logging")
    return parser


def _check_args(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Combinations argparse cannot express; each failure is a one-line usage error (exit 2)."""
    is_pt = args.model is not None and args.model.suffix == ".pt"
    if args.model is not None and args.model.suffix not in (".pt", ".onnx"):
        parser.error(f"--model must be a .pt checkpoint or an .onnx graph, got {args.model}")
    if args.post_process and not is_pt:
        parser.error(
            "--post-process applies to .pt checkpoints only (an .onnx graph and saved predictions "
            "carry their own)"
        )
    if (args.height is None) != (args.width is None):
        parser.error("give both --height and --width, or neither")
    if args.height is not None and not is_pt:
        parser.error("--height/--width apply to .pt checkpoints only")
    if args.calib is not None and args.dataset != "kitti2015":
        parser.error("--calib applies to --dataset kitti2015 only")
    if args.no_garg_crop and args.dataset == "kitti2015":
        parser.error("--no-garg-crop: kitti2015 is scored without a crop already")
    if not 0 < args.min_depth < args.max_depth:
        parser.error(f"need 0 < --min-depth < --max-depth, got {args.min_depth} and {args.max_depth}")


def _frames(args: argparse.Namespace) -> Sequence[Frame]:
    if not args.data_root.is_dir():
        raise CliError(f"data root not found: {args.data_root}")
    if args.dataset == "eigen":
        return eigen_frames(args.data_root, args.filenames or args.data_root / "eigen_test_files.txt")
    if args.dataset == "kitti2015":
        if args.calib is not None and not args.calib.is_file():
            raise CliError(f"calibration file not found: {args.calib}")
        return kitti2015_frames(args.data_root, args.filenames, args.calib)
    return object_frames(args.data_root, args.filenames)


def _predictor(
    args: argparse.Namespace, frames: Sequence[Frame], onnx_predictor: OnnxPredictorFactory | None
) -> Predictor:
    if args.predictions is not None:
        return DirectoryPredictor(args.predictions, frames)
    if args.model.suffix == ".onnx":
        if onnx_predictor is None:
            raise CliError("an .onnx model is evaluated by the installed mrm-evaluate (export.evaluate_onnx)")
        return onnx_predictor(args.model, args.device)
    net_size = (args.height, args.width) if args.height is not None else None
    return TorchPredictor(args.model, args.device, args.post_process, net_size)


def main(argv: list[str] | None = None, onnx_predictor: OnnxPredictorFactory | None = None) -> int:
    """`mrm-evaluate` (installed as `export.evaluate_onnx.main`, which gives `onnx_predictor`); returns the exit
    status (bad arguments exit 2 from the parser)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    _check_args(parser, args)
    setup_logging(args.verbose)
    options = EvalOptions(
        min_depth_m=args.min_depth, max_depth_m=args.max_depth, garg_crop=not args.no_garg_crop
    )
    try:
        frames = _frames(args)
        predictor = _predictor(args, frames, onnx_predictor)
        metrics = evaluate(frames, predictor, options)
        if args.output is not None:
            write_json_atomic(args.output, metrics)
    except CliError as exc:
        fail(PROG, str(exc), exc.exit_code)
    except (OSError, ValueError, KeyError) as exc:
        fail(PROG, f"{type(exc).__name__}: {exc}")
    sys.stdout.write(f"{args.dataset}:\n{format_table(metrics)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
