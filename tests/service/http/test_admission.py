"""Deadline-aware admission on a real server: a burst against a slow session gets 200s and immediate 503s
(with Retry-After), never a 504.

The session is slowed by `SlowSession`, a test-only wrapper that sleeps inside each call of the real
onnxruntime session's `predict` (then runs it): a fixed, known run time, so that what the limiter expects
is what happens on a machine of any speed. The warm-up runs through the wrapper, as the service's does, so
it seeds the limiter's estimate with the slowed time. Nothing here asserts on a timing value.
"""

from __future__ import annotations

import asyncio
import base64
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from service.engine.limiter import InferenceLimiter
from service.engine.session import DepthSession
from service.errors import QueueFullError
from service.http.app import load_configured_session
from service.settings import Settings
from tests.service.conftest import NET_SIZE
from tests.service.live import live_app, model_settings, png_bytes, wait_for

#: The sleep added to each inference, s, and the timeout: one queued run behind the running one fits (4 s), a
#: second would not (6 s). The timeout sits half a run from both, so a run may be 0.5 s slower than expected
#: (a loaded machine: with 1 s runs and 0.25 s of slack, two test suites sharing 2 cores got a 504) without
#: turning an admitted request into a 504.
SLOW_RUN_S = 2.0
TIMEOUT_S = 5.0


def slow_loader(settings: Settings) -> DepthSession:
    """The configured session, its `predict` made SLOW_RUN_S slower (test-only: a sleep, then the real run)."""
    session = load_configured_session(settings)
    predict = session.predict

    def slow(image: np.ndarray) -> np.ndarray:
        time.sleep(SLOW_RUN_S)
        return predict(image)

    session.predict = slow  # type: ignore[method-assign]
    session.warm_up(1)  # the estimate the limiter is seeded with, through the slowed call
    return session


@pytest.mark.parametrize("route", ["v1", "v2"])
def test_a_burst_on_a_slow_session_gets_only_200_and_immediate_503(model_path: Path, route: str) -> None:
    height, width = NET_SIZE
    image = png_bytes(width, height, value=80)
    settings = model_settings(model_path, max_concurrency=1, queue_size=8, timeout_s=TIMEOUT_S, warmup_runs=0)
    with live_app(settings, slow_loader) as live:
        assert wait_for(lambda: httpx.get(f"{live.base_url}/readyz").status_code == 200, 60)
        url, kwargs = _request(live.base_url, route, image)
        responses: list[httpx.Response] = []
        lock = threading.Lock()

        def post() -> None:
            response = httpx.post(url, timeout=60, **kwargs)
            with lock:
                responses.append(response)

        threads = [threading.Thread(target=post) for _ in range(8)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=60)
    statuses = sorted(response.status_code for response in responses)
    assert len(statuses) == 8 and set(statuses) == {200, 503}, statuses
    for response in responses:
        if response.status_code == 503:
            assert int(response.headers["retry-after"]) >= 1
            body = response.json()
            assert "timeout_s" in (body.get("detail") or body["error"])


def _request(base_url: str, route: str, image: bytes) -> tuple[str, dict[str, object]]:
    if route == "v1":
        return f"{base_url}/v1/depth", {"content": image}
    tensor = {
        "name": "image_bytes",
        "datatype": "BYTES",
        "shape": [1],
        "data": [base64.b64encode(image).decode()],
    }
    return f"{base_url}/v2/models/monoresmatch/infer", {"json": {"inputs": [tensor]}}


def test_an_idle_limiter_runs_what_it_expects_to_overrun() -> None:
    """Nothing queued: the request runs (a retry would meet the same estimate), and a second one is refused."""

    async def scenario() -> tuple[str, QueueFullError]:
        limiter = InferenceLimiter(max_concurrency=1, queue_size=4, timeout_s=0.5)
        limiter.estimate_run_s(0.3, pixels=100)  # 3 ms per pixel

        def job() -> str:
            time.sleep(0.05)
            return "ran"

        first = asyncio.create_task(limiter.run(job, pixels=1000))  # 3 s expected, on an idle limiter
        await asyncio.sleep(0)
        with pytest.raises(QueueFullError) as refused:
            await limiter.run(job, pixels=100)
        value = (await first).value
        limiter.close()
        return value, refused.value

    value, refused = asyncio.run(scenario())
    assert value == "ran"
    assert refused.retry_after_s >= 1 and "timeout_s=0.5" in refused.detail


def test_the_estimate_follows_the_measured_runs_per_pixel() -> None:
    async def scenario() -> tuple[float, float]:
        limiter = InferenceLimiter(max_concurrency=1, queue_size=4, timeout_s=30)
        limiter.estimate_run_s(10.0, pixels=10)  # seeded: 1 s per pixel
        seeded = limiter.expected_run_s(1000)
        for _ in range(30):
            await limiter.run(lambda: None, pixels=1000)  # far faster than 1 s per pixel
        limiter.close()
        return seeded, limiter.expected_run_s(1000)

    seeded, learned = asyncio.run(scenario())
    assert seeded == pytest.approx(1000.0)
    assert learned < seeded / 10
