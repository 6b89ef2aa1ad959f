"""`mrm-evaluate` with exported graphs: `model.eval.evaluate` plus the ONNX predictor over the service's session.

An `.onnx` model is opened by the service's one session factory (`service.engine.session.load_session`,
provider `cpu`, or `cuda` with the CPU fallback for `--device cuda*`), so the figures are those of the graph as
it is served. This lives in export/ because model/ may not import service/.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import numpy as np

from export.errors import ExportError
from export.frames import read_rgb
from model.cli_common import CliError
from model.eval import evaluate
from model.nearest import resize_nearest
from service.contract import INPUT_NAME
from service.engine.session import DepthSession, SessionConfig, load_session
from service.errors import ModelLoadError

log = logging.getLogger(__name__)


class OnnxPredictor:
    """Runs an exported `.onnx` graph (`service.contract`: input `image` uint8 (N, H, W, 3) RGB, output
    `disparity` float32 (N, H, W) in pixels of the input image, post-processing inside the graph). A graph with a
    static input size other than the image's is fed a nearest-resized image and its output is resized back
    (docs/network.md#output-resize)."""

    def __init__(self, path: Path, device: str) -> None:
        if not path.is_file():
            raise CliError(f"model not found: {path}")
        config = SessionConfig(provider="cuda" if device.startswith("cuda") else "cpu")
        try:
            self.session: DepthSession = load_session(path, config)
        except ModelLoadError as exc:
            raise CliError(f"cannot load {path}: {exc}") from exc
        dims = next(i.shape for i in self.session.ort_session.get_inputs() if i.name == INPUT_NAME)
        static = len(dims) == 4 and isinstance(dims[1], int) and isinstance(dims[2], int)
        self.input_size: tuple[int, int] | None = (dims[1], dims[2]) if static else None
        log.info(
            "onnx model %s on %s, input size %s", path, self.session.provider, self.input_size or "dynamic"
        )

    def __call__(self, frame: evaluate.Frame, shape: tuple[int, int]) -> np.ndarray:
        try:
            rgb = read_rgb(frame.image)
        except ExportError as exc:
            raise CliError(str(exc)) from exc
        size = self.input_size or rgb.shape[:2]
        if size != rgb.shape[:2]:
            rgb = resize_nearest(rgb, size)
        disp_px = self.session.predict(np.ascontiguousarray(rgb))  # (h, w), px of the graph's input
        if disp_px.shape != shape:
            disp_px = evaluate.disparity_to_original(disp_px, shape)
        return evaluate.as_disparity(disp_px, shape, str(frame.image))


def main(argv: list[str] | None = None) -> int:
    """Entry point of `mrm-evaluate` (`model.eval.evaluate.main` with the ONNX predictor)."""
    return evaluate.main(argv, onnx_predictor=OnnxPredictor)


if __name__ == "__main__":
    sys.exit(main())
