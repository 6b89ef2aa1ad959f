"""Stereo file lists: the 2-column image list and the 4-column training list (docs/network.md#proxy-labels),
torch-free.

- Image list (input of ``mrm-proxy``): one pair per line, ``LEFT RIGHT``, paths relative to an image root,
  e.g. KITTI's ``2011_09_26/.../image_02/data/0000000116.jpg 2011_09_26/.../image_03/data/0000000116.jpg``.
  Extra columns are ignored, blank lines and lines starting with ``#`` are skipped.
- Training list (read by the training loader): ``left right left_proxy right_proxy``. Columns 1–2 are
  joined to the image root and columns 3–4 to the proxy root by plain string concatenation in the
  reference loader, so every path here is relative (no leading ``/``).
- Proxy path of an image: the image path with its extension replaced by ``.png``
  (``image_02/data/x.jpg`` → ``image_02/data/x.png``), relative to the proxy root.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from pathlib import Path, PurePosixPath
from typing import NamedTuple

from model.atomic import atomic_path


class StereoPair(NamedTuple):
    """One line of an image list: left and right image paths relative to the image root (POSIX)."""

    left: str
    right: str


def proxy_relpath(image_relpath: str) -> str:
    """Proxy PNG path for an image path: the extension replaced by ``.png`` (added if there is none)."""
    p = PurePosixPath(image_relpath)
    return str(p.with_suffix(".png")) if p.suffix else f"{p}.png"


def _check_relpath(path: str, where: str) -> None:
    p = PurePosixPath(path)
    if p.is_absolute() or ".." in p.parts or path.startswith("~"):
        raise ValueError(f"{where}: path must be relative and stay inside its root, got {path!r}")


def parse_pair_list(lines: Iterable[str], source: str = "<list>") -> list[StereoPair]:
    """Parse image-list lines into pairs.

    Raises ``ValueError`` naming ``source`` and the 1-based line number for a line with fewer than two
    columns or with an absolute path or a ``..`` component (outputs must stay inside the output root).
    """
    pairs: list[StereoPair] = []
    for number, raw in enumerate(lines, start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        cols = line.split()
        where = f"{source}:{number}"
        if len(cols) < 2:
            raise ValueError(f"{where}: expected 'LEFT RIGHT', got {line!r}")
        _check_relpath(cols[0], where)
        _check_relpath(cols[1], where)
        pairs.append(StereoPair(cols[0], cols[1]))
    return pairs


def read_pair_list(path: str | os.PathLike[str]) -> list[StereoPair]:
    """Read an image list file (see ``parse_pair_list``)."""
    with open(path, encoding="utf-8") as f:
        return parse_pair_list(f, source=str(path))


def train_list_line(pair: StereoPair) -> str:
    """The training-list line of a pair: ``left right left_proxy right_proxy``."""
    return f"{pair.left} {pair.right} {proxy_relpath(pair.left)} {proxy_relpath(pair.right)}"


def write_train_list(path: str | os.PathLike[str], pairs: Sequence[StereoPair]) -> None:
    """Write the 4-column training list for ``pairs`` atomically (``model.atomic.atomic_path``)."""
    with atomic_path(path) as tmp, tmp.open("w", encoding="utf-8") as f:
        f.writelines(train_list_line(p) + "\n" for p in pairs)


def pairs_with_proxies(pairs: Sequence[StereoPair], proxy_root: str | os.PathLike[str]) -> list[StereoPair]:
    """The pairs whose left and right proxy PNGs both exist under ``proxy_root``."""
    root = Path(proxy_root)
    return [
        p
        for p in pairs
        if (root / proxy_relpath(p.left)).is_file() and (root / proxy_relpath(p.right)).is_file()
    ]
