"""Video input of `mrm-predict`: every frame through the model, out as a side-by-side video or one `.npy` each.

- mp4: `OUTPUT_DIR/<stem>_<quantity>.mp4` (MPEG-4 Part 2, fourcc `mp4v`), the input frame on the left and the
  magma-coloured map on the right: 2W x H at the input's frame rate. The whole clip is coloured over one range,
  the min..max of its valid values over every frame, so a colour means the same depth from the first frame to
  the last (a per-frame range makes a static scene flicker whenever a near object enters). Why a first pass
  and not a running range: a range that only widens changes the colours of the first frames once it does; the
  first pass stores the maps (float32, in a temporary file beside the output, as large as the npy output would
  be) and the second reads the frames again, so the model runs once per frame. The range is reported on
  mrm-predict's line for the video.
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
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any, BinaryIO

import numpy as np
from tqdm import tqdm

from service.engine.session import DepthSession
from service.errors import ImageError
from service.maps.codec import colorize, valid_range
from service.maps.pipeline import FocalSource, MapRequest, predict, quantity_map, render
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
        raise VideoError(f"cannot open {shown(source.name)}: corrupt or unsupported video")
    fps = float(capture.get(cv2.CAP_PROP_FPS))
    count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
    return capture, fps if fps > 0 else FALLBACK_FPS, count if count > 0 else None


def _progress(source: Path, total: int | None) -> tqdm:
    return tqdm(total=total, desc=shown(source.name), unit="frame", file=sys.stderr, leave=False)


def _check_complete(source: Path, count: int, declared: int | None) -> None:
    """VideoError unless frames were decoded, and as many as the container declares (when it does)."""
    if count == 0:
        raise VideoError(f"no frame could be decoded from {shown(source.name)}: corrupt or unsupported video")
    if declared is not None and count < declared:
        raise VideoError(
            f"decoded {count} of the {declared} frames {shown(source.name)} declares: truncated or corrupt video"
        )


@dataclass(frozen=True)
class VideoSummary:
    """What a video gave: its frame count, the colour range of the mp4 (None for npy, or no valid value),
    the unit of the map and where the focal came from."""

    frames: int
    focal_source: FocalSource
    unit: str
    value_range: tuple[float, float] | None = None

    def note(self) -> str:
        """`5 frames, colour range 1.52..27.1 px, focal assumed`: mrm-predict's line for the video."""
        colour = ""
        if self.value_range is not None:
            low, high = self.value_range
            colour = f", colour range {low:.4g}..{high:.4g} {self.unit}"
        return f"{self.frames} frames{colour}, focal {self.focal_source.value}"


def _widen(value_range: tuple[float, float] | None, values: np.ndarray) -> tuple[float, float] | None:
    frame_range = valid_range(values)
    if value_range is None or frame_range is None:
        return value_range or frame_range
    return min(value_range[0], frame_range[0]), max(value_range[1], frame_range[1])


def _maps_pass(
    session: DepthSession, cv2: ModuleType, source: Path, request: MapRequest, max_pixels: int, maps: BinaryIO
) -> tuple[int, tuple[float, float] | None, FocalSource]:
    """First pass: every frame's map appended to `maps` (float32, row-major); (frames, clip range, focal)."""
    capture, _, total = _open(cv2, source)
    count, value_range, focal_source = 0, None, FocalSource.ASSUMED
    try:
        with _progress(source, total) as bar:
            for rgb in _frames(cv2, capture, max_pixels):
                prediction = predict(session, rgb, request)
                values = np.ascontiguousarray(quantity_map(prediction, request.quantity), dtype=np.float32)
                maps.write(values.tobytes())
                value_range, focal_source = _widen(value_range, values), prediction.focal.source
                count += 1
                bar.update()
    finally:
        capture.release()
    _check_complete(source, count, total)
    return count, value_range, focal_source


def _write_pass(
    cv2: ModuleType,
    source: Path,
    tmp_name: str,
    maps: BinaryIO,
    value_range: tuple[float, float] | None,
    max_pixels: int,
) -> None:
    """Second pass: each frame again beside its stored map, coloured over the clip's range."""
    capture, fps, _ = _open(cv2, source)
    writer = None
    try:
        for rgb in _frames(cv2, capture, max_pixels):
            height, width = rgb.shape[:2]
            if writer is None:
                writer = cv2.VideoWriter(
                    tmp_name, cv2.VideoWriter_fourcc(*MP4_FOURCC), fps, (2 * width, height)
                )
                if not writer.isOpened():
                    raise VideoError(
                        f"OpenCV cannot write {MP4_FOURCC} video to {shown(Path(tmp_name).name)}"
                    )
            data = maps.read(4 * height * width)
            if len(data) != 4 * height * width:
                break  # a frame the first pass could not decode: the video ends where the maps do
            values = np.frombuffer(data, dtype=np.float32).reshape(height, width)
            writer.write(np.concatenate([rgb, colorize(values, value_range)], axis=1)[..., ::-1])
    finally:
        capture.release()
        if writer is not None:
            writer.release()


def video_to_mp4(
    session: DepthSession, source: Path, output: Path, request: MapRequest, max_pixels: int
) -> VideoSummary:
    """Write the side-by-side video of `source` to `output` (module docstring)."""
    cv2 = import_cv2()
    handle, tmp = create_temporary_file(output, output.suffix)  # VideoWriter then writes to the name
    os.close(handle)
    tmp_name = str(tmp)
    try:
        with tempfile.TemporaryFile(dir=output.parent, prefix=f".{output.stem}.maps.") as maps:
            count, value_range, focal_source = _maps_pass(session, cv2, source, request, max_pixels, maps)
            maps.seek(0)
            _write_pass(cv2, source, tmp_name, maps, value_range, max_pixels)
        os.replace(tmp_name, output)
    finally:
        Path(tmp_name).unlink(missing_ok=True)
    return VideoSummary(count, focal_source, request.quantity.unit, value_range)


def video_to_npy(
    session: DepthSession, source: Path, folder: Path, request: MapRequest, max_pixels: int
) -> VideoSummary:
    """Write one `.npy` per frame of `source` into `folder` (replacing a folder there)."""
    cv2 = import_cv2()
    capture, _, total = _open(cv2, source)
    tmp = make_temporary_dir(folder)
    count, focal_source = 0, FocalSource.ASSUMED
    try:
        with _progress(source, total) as bar:
            for rgb in _frames(cv2, capture, max_pixels):
                rendered = render(predict(session, rgb, request), request)
                (tmp / f"{count:06d}.npy").write_bytes(rendered.encoded.body)
                focal_source = rendered.focal_source
                count += 1
                bar.update()
        _check_complete(source, count, total)
        replace_dir(tmp, folder)
    finally:
        capture.release()
        shutil.rmtree(tmp, ignore_errors=True)
    return VideoSummary(count, focal_source, request.quantity.unit)
