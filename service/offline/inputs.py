"""The inputs of `mrm-predict`: files, folders and globs expanded to one sorted list, a shard of it, and names
printed safely.

A `**` glob is matched here over `os.walk(followlinks=False)`, not with `glob.glob`: Python's recursive glob
follows directory symlinks, so two self-links in a folder make its walk exponential. Here a symlink to a
directory is never entered (a symlink to a file is an input like any file).
"""

from __future__ import annotations

import argparse
import fnmatch
import glob
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

_RECURSIVE = "**"


@dataclass(frozen=True)
class Shard:
    """Shard `k` (0-based) of `n`: the inputs whose index i in the sorted listing has i % n == k."""

    k: int
    n: int

    def __str__(self) -> str:
        return f"{self.k}/{self.n}"


ALL = Shard(0, 1)


def parse_shard(text: str) -> Shard:
    """``"K/N"`` -> ``Shard(K, N)`` with ``0 <= K < N``; raises ``argparse.ArgumentTypeError`` otherwise."""
    try:
        k_text, n_text = text.split("/")
        shard = Shard(int(k_text), int(n_text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected K/N (e.g. 0/4), got {text!r}") from None
    if shard.n < 1 or not 0 <= shard.k < shard.n:
        raise argparse.ArgumentTypeError(f"need 0 <= K < N in K/N, got {text!r}")
    return shard


def shown(name: object) -> str:
    """`name` (a path or any text) fit for one line of a terminal: backslash, control, format and other
    non-printable characters escaped as in a Python literal (`\\n`, `\\x1b`, `\\u200e`); bytes the file system
    name could not decode (surrogate escapes) shown as `\\xNN`. Why: a name holding a newline would forge
    a line of the report, an ESC sequence could rewrite the terminal."""
    out = []
    for char in str(name):
        code = ord(char)
        if char == "\\":
            out.append("\\\\")
        elif 0xDC80 <= code <= 0xDCFF:  # os.fsdecode's surrogateescape of an undecodable byte
            out.append(f"\\x{code - 0xDC00:02x}")
        elif char.isprintable():
            out.append(char)
        else:
            out.append(repr(char)[1:-1] if code < 0x10000 else f"\\U{code:08x}")
    return "".join(out)


def _split_pattern(pattern: str) -> tuple[Path, list[str]]:
    """(the folder before the first component with a wildcard, the components from there on)."""
    parts = Path(pattern).parts
    for index, part in enumerate(parts):
        if glob.has_magic(part):
            return Path(*parts[:index]) if index else Path("."), list(parts[index:])
    return Path(pattern), []


def _component_matches(pattern: str, name: str) -> bool:
    """One path component against one pattern component; like glob, `*` does not match a leading dot."""
    if name.startswith(".") and not pattern.startswith("."):
        return False
    return fnmatch.fnmatchcase(name, pattern)


def _matches(pattern: list[str], parts: tuple[str, ...]) -> bool:
    """`parts` (a relative path) against `pattern`, where a `**` component is zero or more non-hidden folders."""
    if not pattern:
        return not parts
    head, rest = pattern[0], pattern[1:]
    if head == _RECURSIVE:
        if _matches(rest, parts):
            return True
        return bool(parts) and not parts[0].startswith(".") and _matches(pattern, parts[1:])
    return bool(parts) and _component_matches(head, parts[0]) and _matches(rest, parts[1:])


def _walk_glob(root: Path, pattern: list[str]) -> Iterator[Path]:
    """Files under `root` whose relative path matches `pattern`; directory symlinks are never entered."""
    for folder, _, files in os.walk(root, followlinks=False):
        relative = Path(folder).relative_to(root).parts
        for name in files:
            if _matches(pattern, (*relative, name)):
                yield Path(folder, name)


def glob_files(pattern: str) -> list[Path]:
    """The regular files (or symlinks to them) a glob pattern matches; `**` is recursive, without loops."""
    if _RECURSIVE not in pattern:
        candidates: Iterable[Path] = (Path(p) for p in glob.glob(pattern))
    else:
        root, rest = _split_pattern(pattern)
        candidates = _walk_glob(root, rest) if root.is_dir() else ()
    return [p for p in candidates if p.is_file()]


def expand_inputs(patterns: Iterable[str], suffixes: frozenset[str]) -> tuple[list[Path], list[str]]:
    """(input files sorted by path, without duplicates; patterns that matched nothing).

    A folder gives its files (not recursive) whose suffix is in `suffixes`; a file is taken as given; a glob
    gives the files it matches. The order does not depend on the order of the patterns, so every shard of
    a run sees the same listing.
    """
    found: set[Path] = set()
    unmatched: list[str] = []
    for pattern in patterns:
        path = Path(pattern)
        if path.is_dir():
            matches = [p for p in path.iterdir() if p.suffix.lower() in suffixes and p.is_file()]
        elif path.is_file():
            matches = [path]
        elif glob.has_magic(pattern):
            matches = glob_files(pattern)
        else:
            matches = []
        if not matches:
            unmatched.append(pattern)
        found.update(matches)
    return sorted(found, key=os.fsencode), unmatched
