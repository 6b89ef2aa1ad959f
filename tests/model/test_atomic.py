"""`model.atomic`: a writer that fails leaves the old file (and no temporary one); a new file gets the
ordinary permissions."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pytest

from model.atomic import atomic_path, write_bytes_atomic
from model.checkpoint import read_checkpoint, save_checkpoint
from model.disp_io import read_disparity_png, write_disparity_png
from model.network import ModelConfig, build_model
from tests.conftest import file_size_limit


def test_failed_write_keeps_the_old_file(tmp_path: Path) -> None:
    out = tmp_path / "out.bin"
    write_bytes_atomic(out, b"old")
    with pytest.raises(KeyboardInterrupt), atomic_path(out) as tmp:
        tmp.write_bytes(b"half")
        raise KeyboardInterrupt
    assert out.read_bytes() == b"old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]


def test_new_file_gets_umask_permissions_and_parents(tmp_path: Path) -> None:
    umask = os.umask(0o022)
    try:
        out = tmp_path / "a" / "b" / "x.png"
        write_disparity_png(out, np.full((4, 5), 2.5, np.float32))
    finally:
        os.umask(umask)
    assert stat.S_IMODE(out.stat().st_mode) == 0o644
    np.testing.assert_array_equal(read_disparity_png(out), np.full((4, 5), 2.5, np.float32))


def test_checkpoint_save_is_atomic(tmp_path: Path) -> None:
    """A write that fails half-way (a 1 MiB file size limit: the kernel refuses the rest, as a full disk
    would) raises `OSError` in one line and leaves the previous checkpoint, and no temporary file."""
    net = build_model()
    path = tmp_path / "ckpt.pt"
    save_checkpoint(path, net, ModelConfig(), step=3)
    with file_size_limit(1 << 20), pytest.raises(OSError) as raised:
        save_checkpoint(path, net, ModelConfig(), step=4)
    assert str(raised.value).startswith(f"cannot write checkpoint {path}: the write failed with ")
    assert "\n" not in str(raised.value) and "GiB free there" in str(raised.value)
    assert read_checkpoint(path)["step"] == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt.pt"]
