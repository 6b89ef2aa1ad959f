"""Handing freed heap memory back to the operating system after a large request.

glibc keeps freed blocks below its mmap threshold (which it raises, up to 32 MiB, each time a large mmapped
block is freed) in its heaps, so after one large image the process stays as big as that image made it.
`malloc_trim(0)` returns the free pages of every heap. Elsewhere than glibc (musl, macOS) it is a no-op.
"""

from __future__ import annotations

import ctypes
import ctypes.util
from collections.abc import Callable


def _load_malloc_trim() -> Callable[[int], int] | None:
    name = ctypes.util.find_library("c")
    if name is None:
        return None
    try:
        trim = ctypes.CDLL(name).malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    function: Callable[[int], int] = trim
    return function


_MALLOC_TRIM = _load_malloc_trim()


def release_freed_memory() -> bool:
    """Return freed heap pages to the system (glibc's malloc_trim); False where that is not available."""
    if _MALLOC_TRIM is None:
        return False
    _MALLOC_TRIM(0)
    return True
