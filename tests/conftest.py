"""Shared test fixtures: the sample data the repository carries in `tests/data` (see its README), and the
module-scoped scratch folders (`module_dir`), and a real write failure (`limit_file_size`, `file_size_limit`)."""

from __future__ import annotations

import resource
import shutil
import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "tests" / "data"
GOLDEN = DATA / "golden"
KITTI_LEFT = DATA / "kitti2015_stereo_sample" / "training" / "image_2" / "000046_10.png"
KITTI_RIGHT = DATA / "kitti2015_stereo_sample" / "training" / "image_3" / "000046_10.png"

ModuleDir = Callable[[str], Path]


@pytest.fixture(scope="module")
def module_dir(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ModuleDir]:
    """`module_dir(name)` makes a new folder as `tmp_path_factory.mktemp(name)` does; every folder it made is
    removed when the test module ends.

    Why: the slow modules' exports and training runs hold 0.2-1 GB each. Kept to the end of the session they
    took 10 GB of disk, more than a CI machine may have free (the function-scoped `tmp_path` of a passing test
    goes at its teardown: `tmp_path_retention_policy` in pyproject.toml)."""
    made: list[Path] = []

    def make(name: str) -> Path:
        made.append(tmp_path_factory.mktemp(name))
        return made[-1]

    yield make
    for folder in made:
        shutil.rmtree(folder, ignore_errors=True)


def limit_file_size(limit_bytes: int) -> None:
    """From now on, this process's writes past `limit_bytes` of a file fail (RLIMIT_FSIZE, EFBIG), as on a
    full disk: the kernel refuses them, nothing is mocked. SIGXFSZ is ignored so the write returns the error
    instead of killing the process. Also a `preexec_fn` for a child process."""
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))


@contextmanager
def file_size_limit(limit_bytes: int) -> Iterator[None]:
    """`limit_file_size` inside the block only: the previous limit and SIGXFSZ handler are restored after."""
    old = resource.getrlimit(resource.RLIMIT_FSIZE)
    previous = signal.getsignal(signal.SIGXFSZ)
    limit_file_size(limit_bytes)
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, old)
        signal.signal(signal.SIGXFSZ, previous)
