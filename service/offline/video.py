"""Video input of `mrm-predict`: every frame through the model, out as a side-by-side video or one `.npy` each.

- mp4: `OUTPUT_DIR/<stem>_<quantity>.mp4` (MPEG-4 Part 2, fourcc `mp4v`), the input frame on the left and the
  magma-coloured map on the right: 2W x H at the input's frame rate. Each frame is coloured over its own
  min..max (a preview, like `format=colormap`).
- npy: `OUTPUT_DIR/<stem>/000000.npy`, ... one float32 (H, W) map per frame.

Nothing half-written: the video goes to a temporary file and the frames to a temporary folder in OUTPUT_DIR,
renamed at the end; a decode error removes them. A video that ends before the frame count its container
declares (a truncated file) is an error too: fewer frames decoded than declared. FFmpeg's own log lines
(thousands for a damaged stream) are kept off stderr: OPENCV_FFMPEG_LOGLEVEL=-8 (quiet) unless the user set
it, before OpenCV opens its first video. OpenCV (`opencv-python-headless`, the `video` extra) is
imported here only, so the service and image prediction run without it.
"""

from __future__ import annotations

import os
import shutil
import sys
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
from service.offline.atomic import create_temporary_file, make_temporary_dir, replace_dir
from service.offline.inputs import shown

VIDEO_SUFFIXES = frozenset({".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm"})
MP4_FOURCC = "mp4v"
#: Frames per second written when the container does not say (0 or NaN).
FALLBACK_FPS = 25.0
#: FFmpeg's av_log level for OpenCV's capture: AV_LOG_QUIET; the failure is reported as one line instead.
FFMPEG_LOGLEVEL = "-8"


class VideoError(ImageError):
    """The video cannot be read or written, or OpenCV is missing (one-line reason)."""


def is_video(path: Path) -> bool:
    return path.suffix.lower() in VIDEO_SUFFIXES


def import_cv2() -> ModuleType:
    """OpenCV, or VideoError saying which package to install."""
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", FFMPEG_LOGLEVEL)
    os.environ.setdefault("OPENCV_LOG_LEVEL", "SILENT")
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
    return tqdm(total=total, desc=shown(source.name), unit="frame", file=sys.stderr, leave=False)


def _check_complete(source: Path, count: int, declared: int | None) -> None:
    """VideoError unless frames were decoded, and as many as the container declares (when it does)."""
    if count == 0:
        raise VideoError(f"no frame could be decoded from {source.name}: corrupt or unsupported video")
    if declared is not None and count < declared:
        raise VideoError(
            f"decoded {count} of the {declared} frames {source.name} declares: truncated or corrupt video"
        )


def video_to_mp4(
    session: DepthSession, source: Path, output: Path, request: MapRequest, max_pixels: int
) -> int:
    """Write the side-by-side video of `source` to `output` (module docstring); returns the frame count."""
    cv2 = import_cv2()
    capture, fps, total = _open(cv2, source)
    handle, tmp = create_temporary_file(output, output.suffix)  # VideoWriter then writes to the name
    os.close(handle)
    tmp_name = str(tmp)
    writer: Any = None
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
        _check_complete(source, count, total)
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
    """Write one `.npy` per frame of `source` into `folder` (replacing a folder there); returns the frame
    count."""
    cv2 = import_cv2()
    capture, _, total = _open(cv2, source)
    tmp = make_temporary_dir(folder)
    count = 0
    try:
        with _progress(source, total) as bar:
            for rgb in _frames(cv2, capture, max_pixels):
                body = render(predict(session, rgb, request), request).encoded.body
                (tmp / f"{count:06d}.npy").write_bytes(body)
                count += 1
                bar.update()
        _check_complete(source, count, total)
        replace_dir(tmp, folder)
    finally:
        capture.release()
        shutil.rmtree(tmp, ignore_errors=True)
    return count
