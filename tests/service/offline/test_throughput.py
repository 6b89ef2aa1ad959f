"""`mrm-predict --jobs N` (service/offline/throughput.py): the same files, byte for byte, as the latency mode, on the
CPU provider and on the default provider (OpenVINO with N streams where it is installed); the images/s line;
the ordered, bounded map underneath. Real sessions on tests/tiny_onnx.py's graph and real KITTI images."""

from __future__ import annotations

import re
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from service.engine.openvino import provider_options
from service.engine.session import SessionConfig, load_session
from service.offline.predict import main
from service.offline.throughput import ordered_map
from tests.service.conftest import Variant

FRAMES = (
    "kitti.png",
    "kitti_cmyk.jpg",
    "kitti_exif6.png",
    "kitti_object_000000.png",
    "kitti_object_000001.png",
)


@pytest.fixture()
def folder(tmp_path: Path, variants: dict[str, Variant]) -> Path:
    folder = tmp_path / "in"
    folder.mkdir()
    for name in FRAMES:
        (folder / name).write_bytes(variants[name].path.read_bytes())
    (folder / "broken.png").write_bytes(b"\x89PNG\r\n\x1a\n not really")
    return folder


def _outputs(folder: Path) -> dict[str, bytes]:
    return {path.name: path.read_bytes() for path in sorted(folder.iterdir())}


@pytest.mark.parametrize("provider", ["cpu", "auto"])
def test_jobs_mode_writes_the_same_files_as_the_latency_mode(
    provider: str, folder: Path, tmp_path: Path, model_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    common = [str(folder), "--model", str(model_path), "--provider", provider]
    for fmt in ("png", "npy"):
        assert main([*common, "--format", fmt, "--output-dir", str(tmp_path / f"latency-{fmt}")]) == 1
        latency_err = capsys.readouterr().err
        argv = [*common, "--format", fmt, "--jobs", "3", "--output-dir", str(tmp_path / f"jobs-{fmt}")]
        assert main(argv) == 1  # broken.png
        jobs_err = capsys.readouterr().err
        latency, jobs = _outputs(tmp_path / f"latency-{fmt}"), _outputs(tmp_path / f"jobs-{fmt}")
        assert len(latency) == len(FRAMES) and jobs == latency
        for err in (latency_err, jobs_err):
            assert f"skipped {folder / 'broken.png'}" in err
            assert re.search(
                rf"wrote {len(FRAMES)} of {len(FRAMES) + 1} maps to .* in [0-9.]+ s \([0-9.]+ images/s\)", err
            )


def test_jobs_must_be_positive(model_path: Path, folder: Path, tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit) as exc:
        main([str(folder), "--model", str(model_path), "--output-dir", str(tmp_path), "--jobs", "0"])
    assert exc.value.code == 2 and "--jobs must be at least 1, got 0" in capsys.readouterr().err


def test_streams_reach_the_openvino_options(model_path: Path) -> None:
    assert '"NUM_STREAMS": "3"' in provider_options(2, "bf16", streams=3)["load_config"]
    session = load_session(model_path, SessionConfig(streams=2))  # auto: OpenVINO where installed
    assert session.predict_batch(np.zeros((1, 32, 48, 3), np.uint8)).shape == (1, 32, 48)


def test_ordered_map_keeps_order_runs_in_parallel_and_bounds_the_lookahead() -> None:
    running, peak, submitted = 0, 0, []
    lock = threading.Lock()

    def work(item: int) -> int:
        nonlocal running, peak
        with lock:
            running += 1
            peak = max(peak, running)
            submitted.append(item)
        time.sleep(0.02 * (5 - item % 5))  # later items finish first
        with lock:
            running -= 1
        if item == 3:
            raise OSError("unreadable")
        return item * 10

    seen = []
    for item, outcome in ordered_map(work, range(12), 3, (OSError,)):
        assert len(submitted) <= item + 1 + 2 * 3  # never more than 2 x jobs ahead
        seen.append((item, outcome if isinstance(outcome, int) else str(outcome)))
    assert seen == [(i, "unreadable" if i == 3 else i * 10) for i in range(12)]
    assert peak == 3


def test_ordered_map_raises_what_it_does_not_catch() -> None:
    def work(item: int) -> int:
        raise KeyError(item)

    with pytest.raises(KeyError):
        list(ordered_map(work, [1, 2], 2, (OSError,)))
    with pytest.raises(ValueError, match="at least 1"):
        list(ordered_map(work, [1], 0, (OSError,)))
