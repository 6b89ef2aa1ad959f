"""Video input of `mrm-predict`: every frame through the model, out as a side-by-side video or one `.npy` each.

- mp4: `OUTPUT_DIR/<stem>_<quantity>.mp4` (MPEG-4 Part 2, fourcc `mp4v`), the input frame on the left and the
  magma-coloured map on the right: 2W x H at the input's frame rate. Each frame is coloured over its own
  min..max (a preview, like `format=colormap`).
- npy: `OUTPUT_DIR/<stem>/000000.npy`, ... one float32 (H, W) map per frame.

Nothing half-written: the video goes to a temporary file and the frames to a temporary folder in OUTPUT_DIR,
renamed at the end; a decode error removes them. OpenCV (`opencv-python-headless`, the `video` extra) is
imported here only, so the service and image prediction run without it.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from tqdm import tqdm

from service.engine.session import DepthSession
from service.errors import ImageError
from service.maps.codec import colorize
from service.maps.pipeline import MapRequest, predict, quantity_map, render

VIDEO_SUFFIXES = frozenset({".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm"})
MP4_FOURCC = "mp4v"
#: Frames per second written when the container does not say (0 or NaN).
FALLBACK_FPS = 25.0


class VideoError(ImageError):
    """The video cannot be read or written, or OpenCV is missing (one-line reason)."""


def is_video(path: Path) -> bool:
    return path.suffix.lower() in VIDEO_SUFFIXES


def import_cv2() -> ModuleType:
    """OpenCV, or VideoError saying which package to install."""
    try:
        import cv2
    except ImportError as exc:
        raise VideoError(
            "video input needs OpenCV: pip install opencv-python-headless (or monoresmatch[video])"
        ) from exc
    return cv2


def _frames(cv2: ModuleType, capture: Any, max_pixels: int) -> Iterator[np.ndarray]:
    """(H, W, 3) uint8 RGB frames until the end; VideoError for a frame over `max_pixels`."""
    while True:
        ok, bgr = capture.read()
        if not ok:
            return
        if bgr.shape[0] * bgr.shape[1] > max_pixels:
            raise VideoError(f"frames of {bgr.shape[1]}x{bgr.shape[0]} exceed max_pixels={max_pixels}")
        yield cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _open(cv2: ModuleType, source: Path) -> tuple[Any, float, int | None]:
    """(capture, frames per second, frame count or None); VideoError if OpenCV cannot open it."""
    capture = cv2.VideoCapture(str(source))
    if not capture.isOpened():
        raise VideoError(f"cannot open {source.name}: corrupt or unsupported video")
    fps = float(capture.get(cv2.CAP_PROP_FPS))
    count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    return capture, fps if fps > 0 else FALLBACK_FPS, count if count > 0 else None


def _progress(source: Path, total: int | None) -> tqdm:
    return tqdm(total=total, desc=source.name, unit="frame", file=sys.stderr, leave=False)


def video_to_mp4(
    session: DepthSession, source: Path, output: Path, request: MapRequest, max_pixels: int
) -> int:
    """Write the side-by-side video of `source` to `output` (module docstring); returns the frame count."""
    cv2 = import_cv2()
    capture, fps, total = _open(cv2, source)
    handle, tmp_name = tempfile.mkstemp(dir=output.parent, prefix=f".{output.stem}.", suffix=output.suffix)
    os.close(handle)
    writer = None
    count = 0
    try:
        with _progress(source, total) as bar:
            for rgb in _frames(cv2, capture, max_pixels):
                height, width = rgb.shape[:2]
                if writer is None:
                    fourcc = cv2.VideoWriter_fourcc(*MP4_FOURCC)
                    writer = cv2.VideoWriter(tmp_name, fourcc, fps, (2 * width, height))
                    if not writer.isOpened():
                        raise VideoError(f"OpenCV cannot write {MP4_FOURCC} video to {output.name}")
                values = quantity_map(predict(session, rgb, request), request.quantity)
                writer.write(np.concatenate([rgb, colorize(values)], axis=1)[..., ::-1])
                count += 1
                bar.update()
        if writer is None:
            raise VideoError(f"no frame could be decoded from {source.name}: corrupt or unsupported video")
        writer.release()
        os.replace(tmp_name, output)
    finally:
        capture.release()
        if writer is not None:
            writer.release()
        Path(tmp_name).unlink(missing_ok=True)
    return count


def video_to_npy(
    session: DepthSession, source: Path, folder: Path, request: MapRequest, max_pixels: int
) -> int:
    """Write one `.npy` per frame of `source` into the new folder `folder`; returns the frame count."""
    cv2 = import_cv2()
    if folder.exists():
        raise VideoError(f"{folder} already exists: remove it, or choose another --output-dir")
    capture, _, total = _open(cv2, source)
    tmp = Path(tempfile.mkdtemp(dir=folder.parent, prefix=f".{folder.name}."))
    count = 0
    try:
        with _progress(source, total) as bar:
            for rgb in _frames(cv2, capture, max_pixels):
                body = render(predict(session, rgb, request), request).encoded.body
                (tmp / f"{count:06d}.npy").write_bytes(body)
                count += 1
                bar.update()
        if count == 0:
            raise VideoError(f"no frame could be decoded from {source.name}: corrupt or unsupported video")
        os.replace(tmp, folder)
    finally:
        capture.release()
        shutil.rmtree(tmp, ignore_errors=True)
    return count
