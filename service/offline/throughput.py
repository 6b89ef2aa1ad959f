"""Throughput mode of `mrm-predict --jobs N`: N files in flight at once, results in input order.

Why it is faster than one file after another on the same cores: one image's decode, encode and file I/O
(single-threaded Python and Pillow) overlap another's inference, and OpenVINO runs N inference streams of
cores/N threads each (`SessionConfig.streams`), which keeps the cores busier than one stream over all of them.
The outputs are those of the latency mode: the same graph, precision and per-image work.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TypeVar

S = TypeVar("S")
T = TypeVar("T")


def ordered_map(
    work: Callable[[S], T], items: Iterable[S], jobs: int, catch: tuple[type[Exception], ...]
) -> Iterator[tuple[S, T | Exception]]:
    """(item, work(item)) in the order of `items`, with `jobs` calls running at once in threads.

    An exception of a `catch` type is yielded in place of the result; any other is raised when its item's
    turn comes. At most 2 x `jobs` items are submitted ahead of the one being yielded, so the results
    waiting to be consumed stay bounded on a long input. `jobs` < 1 raises ValueError.
    """
    if jobs < 1:
        raise ValueError(f"jobs must be at least 1, got {jobs}")

    def guarded(item: S) -> T | Exception:
        try:
            return work(item)
        except catch as exc:
            return exc

    pending: deque[tuple[S, Future[T | Exception]]] = deque()
    with ThreadPoolExecutor(max_workers=jobs, thread_name_prefix="mrm-predict") as pool:
        for item in items:
            pending.append((item, pool.submit(guarded, item)))
            if len(pending) >= 2 * jobs:
                done, future = pending.popleft()
                yield done, future.result()
        while pending:
            done, future = pending.popleft()
            yield done, future.result()
