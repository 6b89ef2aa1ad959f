"""The bounded queue: admission, concurrency bound, timeouts, Retry-After, with real worker threads."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest

from service.engine.limiter import InferenceLimiter
from service.errors import InferenceTimeoutError, QueueFullError


class Probe:
    """A blocking job that records how many copies of it run at the same time."""

    def __init__(self, duration_s: float) -> None:
        self.duration_s = duration_s
        self.lock = threading.Lock()
        self.running = 0
        self.max_running = 0

    def __call__(self) -> str:
        with self.lock:
            self.running += 1
            self.max_running = max(self.max_running, self.running)
        time.sleep(self.duration_s)
        with self.lock:
            self.running -= 1
        return threading.current_thread().name


async def _admitted_run(limiter: InferenceLimiter, probe: Probe) -> str:
    async with limiter.admit():
        return (await limiter.run(probe)).value


def test_runs_off_the_loop_and_never_exceed_max_concurrency() -> None:
    async def scenario() -> tuple[list[str], int]:
        limiter = InferenceLimiter(max_concurrency=2, queue_size=10, timeout_s=10)
        probe = Probe(0.05)
        names = await asyncio.gather(*(_admitted_run(limiter, probe) for _ in range(8)))
        limiter.close()
        return names, probe.max_running

    names, max_running = asyncio.run(scenario())
    assert max_running == 2
    assert all(name.startswith("mrm-infer") for name in names)


def test_queue_full_is_immediate_with_retry_after() -> None:
    async def scenario() -> list[str | BaseException]:
        limiter = InferenceLimiter(max_concurrency=1, queue_size=2, timeout_s=10)
        probe = Probe(0.2)
        results = await asyncio.gather(
            *(_admitted_run(limiter, probe) for _ in range(6)), return_exceptions=True
        )
        limiter.close()
        return results

    start = time.perf_counter()
    results = asyncio.run(scenario())
    rejected = [r for r in results if isinstance(r, QueueFullError)]
    assert len(rejected) == 3 and sum(isinstance(r, str) for r in results) == 3
    assert all(r.retry_after_s >= 1 for r in rejected)
    assert time.perf_counter() - start < 0.2 * 3 + 1.0  # the three admitted ran one after another; no waits


def test_retry_after_grows_with_the_backlog_and_the_mean_run_time() -> None:
    async def scenario() -> tuple[int, int]:
        limiter = InferenceLimiter(max_concurrency=1, queue_size=4, timeout_s=10)
        await limiter.run(Probe(0.6))  # mean run time now 0.6 s
        idle = limiter.retry_after_s()
        probe = Probe(0.3)
        tasks = [asyncio.create_task(_admitted_run(limiter, probe)) for _ in range(5)]
        await asyncio.sleep(0.05)
        with pytest.raises(QueueFullError) as busy:
            async with limiter.admit():
                pass
        await asyncio.gather(*tasks)
        limiter.close()
        return idle, busy.value.retry_after_s

    idle, busy = asyncio.run(scenario())
    assert idle == 1  # ceil(0.6 s x (0 admitted + 1))
    assert busy >= 3  # five admitted at ~0.6 s mean: several seconds


def test_timeout_answers_504_but_keeps_the_slot_until_the_run_ends() -> None:
    async def scenario() -> tuple[float, int, int, float]:
        limiter = InferenceLimiter(max_concurrency=1, queue_size=4, timeout_s=0.1)
        probe = Probe(0.4)
        start = time.perf_counter()
        with pytest.raises(InferenceTimeoutError, match=r"longer than timeout_s=0\.1"):
            await limiter.run(probe)
        timed_out_after = time.perf_counter() - start
        running_after_timeout = limiter.running
        # The next job cannot start while the timed-out run still holds the only slot.
        with pytest.raises(InferenceTimeoutError, match="no inference slot"):
            await limiter.run(Probe(0.0))
        await asyncio.sleep(0.5)  # the timed-out run (0.4 s from the start) is over by now
        fast = await limiter.run(Probe(0.0))
        limiter.close()
        return timed_out_after, running_after_timeout, probe.max_running, fast.wait_s

    timed_out_after, running_after_timeout, max_running, wait_s = asyncio.run(scenario())
    assert 0.09 < timed_out_after < 0.35  # at the timeout, not when the run ends (0.4 s)
    assert running_after_timeout == 1 and max_running == 1
    assert wait_s < 0.1


def test_errors_of_the_job_propagate_and_free_the_slot() -> None:
    def boom() -> None:
        raise RuntimeError("onnxruntime failed")

    async def scenario() -> str:
        limiter = InferenceLimiter(max_concurrency=1, queue_size=0, timeout_s=1)
        with pytest.raises(RuntimeError, match="onnxruntime failed"):
            await limiter.run(boom)
        result = await limiter.run(lambda: "ok")
        limiter.close()
        return result.value

    assert asyncio.run(scenario()) == "ok"


def test_bad_limits_are_rejected() -> None:
    with pytest.raises(ValueError, match="bad limits"):
        InferenceLimiter(max_concurrency=0, queue_size=1, timeout_s=1)
