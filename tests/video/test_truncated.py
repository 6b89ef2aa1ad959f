"""A video that ends early (its container declares 10 frames, 1 decodes) fails in `mrm-predict`, in one line,
with FFmpeg's own thousands of log lines kept off stderr; video outputs get the usual permissions and resume."""

from __future__ import annotations

import stat
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.conftest import KITTI_LEFT, ModuleDir
from tests.service.offline.conftest import run_predict
from tests.tiny_onnx import write_tiny_model

FRAMES = 10
HEIGHT, WIDTH = 120, 320


@pytest.fixture(scope="module")
def model(module_dir: ModuleDir) -> Path:
    return write_tiny_model(module_dir("model") / "tiny.onnx")


def write_clip(path: Path) -> Path:
    """10 frames of mp4v at 10 frames/s, crops of the KITTI frame moving right."""
    kitti = cv2.imread(str(KITTI_LEFT))
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (WIDTH, HEIGHT))
    assert writer.isOpened()
    for k in range(FRAMES):
        writer.write(np.ascontiguousarray(kitti[200 : 200 + HEIGHT, 12 * k : 12 * k + WIDTH]))
    writer.release()
    return path


@pytest.fixture(scope="module")
def truncated(module_dir: ModuleDir) -> Path:
    """The clip with the last three quarters of its frame data zeroed: the index (moov, written after the
    data) still declares 10 frames, and only the first decodes."""
    folder = module_dir("truncated")
    data = bytearray(write_clip(folder / "whole.mp4").read_bytes())
    index = data.rfind(b"moov") - 4  # the moov box starts with its 4-byte size
    first_data = data.find(b"mdat") + 4
    assert first_data < index
    cut = first_data + (index - first_data) // 4
    data[cut:index] = bytes(index - cut)
    path = folder / "cut.mp4"
    path.write_bytes(bytes(data))
    capture = cv2.VideoCapture(str(path))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == FRAMES
    capture.release()
    return path


@pytest.mark.parametrize("fmt", ["mp4", "npy"])
def test_a_truncated_video_fails_in_one_line(model: Path, truncated: Path, tmp_path: Path, fmt: str) -> None:
    out = tmp_path / "out"
    done = run_predict(truncated, "--model", model, "--format", fmt, "--output-dir", out)
    assert done.returncode == 1
    (line,) = [line for line in done.stderr.splitlines() if line.startswith("mrm-predict: skipped")]
    assert line.endswith(f"of the {FRAMES} frames cut.mp4 declares: truncated or corrupt video")
    assert "1 of 1 inputs failed" in done.stderr
    assert len(done.stderr.splitlines()) < 20, done.stderr[:2000]  # not FFmpeg's ~2,000 lines
    assert "mpeg4 @" not in done.stderr
    assert list(out.iterdir()) == []


def test_a_whole_video_still_passes_the_frame_count(model: Path, tmp_path: Path) -> None:
    clip = write_clip(tmp_path / "whole.mp4")
    done = run_predict(
        clip, "--model", model, "--format", "npy", "--output-dir", tmp_path / "out", umask=0o022
    )
    assert done.returncode == 0, done.stderr
    folder = tmp_path / "out" / "whole"
    assert len(list(folder.iterdir())) == FRAMES
    assert stat.S_IMODE(folder.stat().st_mode) == 0o755
    assert stat.S_IMODE((folder / "000000.npy").stat().st_mode) == 0o644


def test_video_outputs_resume_and_overwrite(model: Path, tmp_path: Path) -> None:
    clip = write_clip(tmp_path / "whole.mp4")
    out = tmp_path / "out"
    for fmt in ("npy", "mp4"):
        args = [clip, "--model", model, "--format", fmt, "--output-dir", out]
        assert run_predict(*args, umask=0o022).returncode == 0
        again = run_predict(*args)
        assert again.returncode == 0 and "1 already done, 0 to compute" in again.stderr
        forced = run_predict(*args, "--overwrite", umask=0o022)
        assert forced.returncode == 0 and "wrote 1 of 1" in forced.stderr
    assert sorted(p.name for p in out.iterdir()) == ["whole", "whole_disparity.mp4"]
    assert len(list((out / "whole").iterdir())) == FRAMES
    assert stat.S_IMODE((out / "whole_disparity.mp4").stat().st_mode) == 0o644


def test_a_videos_odd_name_is_escaped_once(model: Path, truncated: Path, tmp_path: Path) -> None:
    odd = tmp_path / "cut\n\x1b[2J.mp4"
    odd.write_bytes(truncated.read_bytes())
    done = run_predict(odd, "--model", model, "--format", "npy", "--output-dir", tmp_path / "out")
    assert done.returncode == 1 and "\x1b[2J" not in done.stderr  # (tqdm moves its cursor with ESC [A)
    (line,) = [line for line in done.stderr.splitlines() if line.startswith("mrm-predict: skipped")]
    assert line.endswith("frames cut\\n\\x1b[2J.mp4 declares: truncated or corrupt video")
    assert done.stdout == f"{tmp_path}/cut\\n\\x1b[2J.mp4\n"
