"""Atomic outputs of `mrm-predict`: written under a temporary name in the target's folder, then renamed.

The temporary file or folder is created with mode 0o666 / 0o777 and the process umask applies, as for any
file the user's tools write: `tempfile.mkstemp` / `mkdtemp` would leave every output 0600 / 0700, private
to the user who ran the batch. A failure removes the temporary; the target is then as it was.
"""

from __future__ import annotations

import os
import secrets
import shutil
from pathlib import Path

_ATTEMPTS = 16


def _temporary_name(target: Path, suffix: str) -> Path:
    return target.with_name(f".{target.name}.{secrets.token_hex(6)}{suffix}")


def create_temporary_file(target: Path, suffix: str = ".tmp") -> tuple[int, Path]:
    """(open write-only descriptor, path) of a new, empty file beside `target`. Raises OSError."""
    for _ in range(_ATTEMPTS):
        path = _temporary_name(target, suffix)
        try:
            return os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), path
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name beside {target.name}")


def make_temporary_dir(target: Path) -> Path:
    """A new, empty folder beside `target`. Raises OSError."""
    for _ in range(_ATTEMPTS):
        path = _temporary_name(target, ".tmp")
        try:
            path.mkdir(0o777)
            return path
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name beside {target.name}")


def write_atomically(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file in the same folder and os.replace. Raises OSError."""
    handle, tmp = create_temporary_file(path)
    try:
        with os.fdopen(handle, "wb") as stream:
            stream.write(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def replace_dir(tmp: Path, folder: Path) -> None:
    """Rename the finished folder `tmp` to `folder`, replacing a folder already there. Raises OSError."""
    if not folder.is_dir() or folder.is_symlink():
        os.replace(tmp, folder)  # a file in the way raises
        return
    aside = _temporary_name(folder, ".old")
    os.rename(folder, aside)
    os.rename(tmp, folder)
    shutil.rmtree(aside, ignore_errors=True)
