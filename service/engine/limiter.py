"""A bounded queue in front of the one session: `max_concurrency` runs, `queue_size` more waiting, a timeout.

A request first takes a place (`admit`: 503 at once when all `max_concurrency + queue_size` are taken),
then reads its body, then waits for one of the `max_concurrency` run slots (`run`). In the slot it is
decoded, inferred and encoded: at most `max_concurrency` decoded images, maps and encoded answers exist at
once, which is what bounds the service's memory (bodies: at most one per place).

The blocking work runs in a worker thread of a private pool, off the event loop. A run that overruns
`timeout_s` answers its request with 504 but keeps its slot until the thread really finishes (an onnxruntime
run cannot be interrupted), so the number of concurrent runs never exceeds `max_concurrency`.
"""

from __future__ import annotations

import asyncio
import math
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Generic, TypeVar

from service.errors import ClientDisconnectedError, InferenceTimeoutError, QueueFullError

T = TypeVar("T")

_EMA_WEIGHT = 0.2  # weight of the newest run in the running mean behind Retry-After
#: Seconds one run is assumed to take before any run has been timed and without a warm-up estimate.
DEFAULT_RUN_S = 1.0


@dataclass(frozen=True)
class Timed(Generic[T]):
    """A run's result, the seconds it waited for a slot and the seconds it ran."""

    value: T
    wait_s: float
    run_s: float


class InferenceLimiter:
    """Admission control and off-loop execution for blocking inference calls (use from one event loop)."""

    def __init__(
        self,
        max_concurrency: int,
        queue_size: int,
        timeout_s: float,
        observe_wait: Callable[[float], None] | None = None,
    ) -> None:
        """`observe_wait(seconds)`, when given, is told each slot wait (`Timed.wait_s`), for metrics."""
        if max_concurrency < 1 or queue_size < 0 or timeout_s <= 0:
            raise ValueError(f"bad limits: {max_concurrency=} {queue_size=} {timeout_s=}")
        self.max_concurrency = max_concurrency
        self.queue_size = queue_size
        self.timeout_s = timeout_s
        self._slots = asyncio.Semaphore(max_concurrency)
        self._executor = ThreadPoolExecutor(max_workers=max_concurrency, thread_name_prefix="mrm-infer")
        self._admitted = 0  # requests holding a place: reading their body, waiting for a slot, or running
        self._running = 0  # worker threads busy (including runs whose request already timed out)
        self._mean_run_s = 0.0
        self._first_estimate_s = DEFAULT_RUN_S
        self._observe_wait = observe_wait

    @property
    def running(self) -> int:
        """Inferences running now."""
        return self._running

    @property
    def waiting(self) -> int:
        """Admitted requests not running (reading their body or queued for a slot)."""
        return max(0, self._admitted - self._running)

    def estimate_run_s(self, seconds: float) -> None:
        """Seed the run time assumed until the first run is timed (e.g. a warm-up inference's)."""
        if seconds > 0:
            self._first_estimate_s = seconds

    def retry_after_s(self) -> int:
        """Seconds a rejected client should wait: the expected time to drain what is admitted now (>= 1).

        Uses the running mean of timed runs, or the seeded estimate (`estimate_run_s`) before the first.
        """
        run_s = self._mean_run_s or self._first_estimate_s
        backlog = self._admitted / self.max_concurrency + 1
        return max(1, math.ceil(run_s * backlog))

    @asynccontextmanager
    async def admit(self) -> AsyncIterator[None]:
        """Hold one of the `max_concurrency + queue_size` places for a request's decode, run and encode.

        Raises QueueFullError at once (never waits) when every place is taken.
        """
        if self._admitted >= self.max_concurrency + self.queue_size:
            raise QueueFullError(
                f"server busy: {self._running} inferences running and {self.waiting} requests waiting",
                retry_after_s=self.retry_after_s(),
            )
        self._admitted += 1
        try:
            yield
        finally:
            self._admitted -= 1

    async def run(
        self, fn: Callable[[], T], client_gone: Callable[[], Awaitable[bool]] | None = None
    ) -> Timed[T]:
        """Run `fn` in a worker thread once one of the `max_concurrency` slots is free.

        Raises InferenceTimeoutError when waiting for the slot plus running exceeds `timeout_s`, and
        ClientDisconnectedError (without running `fn`) when `client_gone()` says so once the slot is held.
        """
        loop = asyncio.get_running_loop()
        start = loop.time()
        try:
            await asyncio.wait_for(self._slots.acquire(), self.timeout_s)
        except asyncio.TimeoutError as exc:
            raise InferenceTimeoutError(f"no inference slot free within timeout_s={self.timeout_s}") from exc
        wait_s = loop.time() - start
        if self._observe_wait is not None:
            self._observe_wait(wait_s)
        try:
            if client_gone is not None and await client_gone():
                raise ClientDisconnectedError("client disconnected while queued: not run")
        except BaseException:
            self._slots.release()
            raise
        self._running += 1
        future = loop.run_in_executor(self._executor, _timed_call, fn)
        future.add_done_callback(self._release)
        try:
            value, run_s = await asyncio.wait_for(asyncio.shield(future), max(self.timeout_s - wait_s, 0.0))
        except asyncio.TimeoutError as exc:
            raise InferenceTimeoutError(f"inference took longer than timeout_s={self.timeout_s}") from exc
        return Timed(value, wait_s, run_s)

    def _release(self, future: asyncio.Future[tuple[T, float]]) -> None:
        """Done-callback of every run, timed out or not: frees its slot and updates the mean run time."""
        self._running -= 1
        self._slots.release()
        if not future.cancelled() and future.exception() is None:
            run_s = future.result()[1]
            self._mean_run_s = (
                run_s if not self._mean_run_s else self._mean_run_s + _EMA_WEIGHT * (run_s - self._mean_run_s)
            )

    def close(self) -> None:
        """Stop the worker pool after the runs in progress (call at shutdown)."""
        self._executor.shutdown(wait=True)


def _timed_call(fn: Callable[[], T]) -> tuple[T, float]:
    start = time.perf_counter()
    value = fn()
    return value, time.perf_counter() - start
