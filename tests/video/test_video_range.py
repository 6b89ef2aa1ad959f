"""A clip's mp4 is coloured over one range, the clip's, and mrm-predict's line for it says which."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.maps.codec import colorize
from tests.conftest import KITTI_LEFT, ModuleDir
from tests.tiny_onnx import tiny_disparity, write_tiny_model
from tests.video.test_video import FPS, FRAMES, HEIGHT, WIDTH, predict, read_frames


@pytest.fixture(scope="module")
def fading_clip(module_dir: ModuleDir) -> Path:
    """fade.mp4: one KITTI crop, darker in each frame (brightness 1.0, 0.8, ... 0.2): each frame's own range
    differs from the clip's."""
    crop = cv2.imread(str(KITTI_LEFT))[200 : 200 + HEIGHT, :WIDTH].astype(np.float32)
    path = module_dir("fade") / "fade.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (WIDTH, HEIGHT))
    for k in range(FRAMES):
        writer.write(np.rint(crop * (1.0 - 0.2 * k)).astype(np.uint8))
    writer.release()
    return path


def test_every_frame_is_coloured_over_the_clips_range(
    fading_clip: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    model = write_tiny_model(tmp_path / "tiny.onnx")
    out = tmp_path / "out"
    assert predict(str(fading_clip), "--model", str(model), "--format", "mp4", "--output-dir", str(out)) == 0
    inputs, _ = read_frames(fading_clip)
    maps = [tiny_disparity(rgb[None])[0] for rgb in inputs]
    low, high = min(float(m.min()) for m in maps), max(float(m.max()) for m in maps)
    line = next(line for line in capsys.readouterr().err.splitlines() if "fade_disparity.mp4:" in line)
    match = re.search(r"(\d+) frames, colour range ([\d.]+)\.\.([\d.]+) px, focal assumed", line)
    assert match is not None, line
    assert int(match[1]) == FRAMES
    assert float(match[2]) == pytest.approx(low, rel=1e-3) and float(match[3]) == pytest.approx(
        high, rel=1e-3
    )
    frames, _ = read_frames(out / "fade_disparity.mp4")
    darker = 0
    for values, frame in zip(maps, frames, strict=True):
        right = frame[:, WIDTH:].astype(float)
        # mp4v is lossy: the halves match on average, not bit for bit
        clip_error = np.abs(right - colorize(values, (low, high))).mean()
        assert clip_error < 8
        frame_error = np.abs(right - colorize(values)).mean()
        if float(values.max()) < 0.75 * high:  # a darker frame: its own range would colour it differently
            assert clip_error < frame_error / 2, (clip_error, frame_error)
            darker += 1
    assert darker >= 2
