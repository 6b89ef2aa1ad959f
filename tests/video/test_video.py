"""`mrm-predict` on a video: a clip made with OpenCV from the KITTI frame (5 frames, shifted), run through the
tiny stand-in graph (tests/tiny_onnx.py). Here and not in tests/service: these need OpenCV, the `video` extra."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from service.maps.codec import colorize
from service.offline.predict import main
from tests.conftest import KITTI_LEFT, ModuleDir
from tests.tiny_onnx import tiny_disparity, write_tiny_model

FPS = 10.0
FRAMES = 5
HEIGHT, WIDTH = 120, 320


@pytest.fixture(scope="module")
def model(module_dir: ModuleDir) -> Path:
    return write_tiny_model(module_dir("model") / "tiny.onnx")


@pytest.fixture(scope="module")
def clip(module_dir: ModuleDir) -> Path:
    """clip.mp4: 5 crops of the KITTI frame, each 12 px further right, at 10 frames/s."""
    kitti = cv2.imread(str(KITTI_LEFT))
    path = module_dir("clip") / "clip.mp4"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (WIDTH, HEIGHT))
    assert writer.isOpened()
    for k in range(FRAMES):
        writer.write(np.ascontiguousarray(kitti[200 : 200 + HEIGHT, 12 * k : 12 * k + WIDTH]))
    writer.release()
    return path


def read_frames(path: Path) -> tuple[list[np.ndarray], float]:
    """(RGB frames, frames per second) as OpenCV decodes them."""
    capture = cv2.VideoCapture(str(path))
    fps = capture.get(cv2.CAP_PROP_FPS)
    frames = []
    while True:
        ok, bgr = capture.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    capture.release()
    return frames, fps


def predict(*args: str) -> int:
    return main([*args, "--provider", "cpu"])


def test_mp4_is_the_input_beside_the_coloured_disparity(model: Path, clip: Path, tmp_path: Path) -> None:
    assert predict(str(clip), "--model", str(model), "--format", "mp4", "--output-dir", str(tmp_path)) == 0
    assert [p.name for p in tmp_path.iterdir()] == ["clip_disparity.mp4"]
    inputs, _ = read_frames(clip)
    frames, fps = read_frames(tmp_path / "clip_disparity.mp4")
    assert len(frames) == FRAMES and fps == pytest.approx(FPS)
    assert frames[0].shape == (HEIGHT, 2 * WIDTH, 3)  # side by side: 2W x H
    for rgb, frame in zip(inputs, frames, strict=True):
        coloured = colorize(tiny_disparity(rgb[None])[0])
        # mp4v is lossy: the halves match on average, not bit for bit
        assert np.abs(frame[:, :WIDTH].astype(float) - rgb).mean() < 8
        assert np.abs(frame[:, WIDTH:].astype(float) - coloured).mean() < 8
    assert not np.array_equal(inputs[0], inputs[-1])  # the frames do move


def test_npy_writes_one_map_per_frame(model: Path, clip: Path, tmp_path: Path) -> None:
    assert predict(str(clip), "--model", str(model), "--format", "npy", "--output-dir", str(tmp_path)) == 0
    names = sorted(p.name for p in (tmp_path / "clip").iterdir())
    assert names == [f"{k:06d}.npy" for k in range(FRAMES)]
    inputs, _ = read_frames(clip)
    for k, rgb in enumerate(inputs):
        np.testing.assert_array_equal(
            np.load(tmp_path / "clip" / f"{k:06d}.npy"), tiny_disparity(rgb[None])[0]
        )
    assert [p.name for p in tmp_path.iterdir()] == ["clip"]  # no temporary folder left


@pytest.mark.parametrize("fmt", ["mp4", "npy"])
def test_a_corrupt_video_is_one_line_and_nothing_written(
    model: Path, clip: Path, tmp_path: Path, capsys, fmt: str
) -> None:
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(clip.read_bytes()[:64] + b"\x00garbage" * 100)
    out = tmp_path / "out"
    assert predict(str(bad), "--model", str(model), "--format", fmt, "--output-dir", str(out)) == 1
    err = capsys.readouterr().err
    skipped = [line for line in err.splitlines() if "bad.mp4" in line]
    assert len(skipped) == 1 and "corrupt or unsupported video" in skipped[0] and "Traceback" not in err
    assert list(out.iterdir()) == []


def test_without_opencv_the_error_names_the_package(
    model: Path, clip: Path, tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "cv2", None)  # `import cv2` now raises ImportError
    assert predict(str(clip), "--model", str(model), "--format", "mp4", "--output-dir", str(tmp_path)) == 1
    (line,) = [line for line in capsys.readouterr().err.splitlines() if "clip.mp4" in line]
    assert "opencv-python-headless" in line
    assert list(tmp_path.iterdir()) == []


def test_mp4_refuses_images_and_videos_refuse_image_formats(model: Path, clip: Path, tmp_path: Path) -> None:
    image_as_mp4 = [str(KITTI_LEFT), "--model", str(model), "--format", "mp4", "--output-dir", str(tmp_path)]
    assert predict(*image_as_mp4) == 1
    assert predict(str(clip), "--model", str(model), "--format", "png", "--output-dir", str(tmp_path)) == 1
    assert list(tmp_path.iterdir()) == []


def test_the_service_and_image_prediction_do_not_import_opencv() -> None:
    probe = "import sys, service.http.app, service.offline.predict, service.offline.video; print('cv2' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "False", done.stderr
