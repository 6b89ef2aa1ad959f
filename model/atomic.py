"""Atomic file writes: a reader sees the old file or the whole new one, never a partial one (torch-free).

    with atomic_path(out, suffix=".png") as tmp:
        image.save(tmp)             # write anything to `tmp`; on success it replaces `out`

Why one helper: an interrupted run (Ctrl-C, a full disk, a failed verification) must leave no half-written
checkpoint, proxy label, list or model, and every writer in the project gets that from the same few lines.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str = ".tmp") -> Iterator[Path]:
    """Yield a fresh temporary file beside `path`; on a clean exit it replaces `path` (``os.replace``).

    The parent folders are created. The temporary file gets the mode of an ordinary new file (0666 & ~umask,
    where ``mkstemp`` would leave 0600). On any exception, KeyboardInterrupt included, it is removed and
    `path` is left as it was. `suffix` keeps the extension that some writers (matplotlib, onnx) read.
    """
    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=suffix, dir=dest.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        yield tmp
        os.replace(tmp, dest)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    """Write `data` to `path` atomically (see `atomic_path`)."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
