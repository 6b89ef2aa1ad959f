"""The runtime state one running service holds (settings, metrics, limiter, the session once loaded), shared by
its transports: the HTTP app's dependencies and the gRPC servicer read the same object."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Literal

from service.engine.limiter import InferenceLimiter
from service.engine.metrics import ServiceMetrics
from service.engine.session import DepthSession
from service.errors import ModelNotReadyError
from service.settings import Settings

LoadStatus = Literal["loading", "ready", "failed"]
#: Retry-After while loading is the time loading has taken so far (as long again), within these bounds, s.
LOADING_RETRY_AFTER_S = (1, 30)
#: Retry-After once loading failed: only a restart with a fixed model helps; probes need not hurry.
FAILED_RETRY_AFTER_S = 60


@dataclass
class ServiceState:
    """Everything one running app holds; the session appears once loading and warm-up succeed."""

    settings: Settings
    metrics: ServiceMetrics
    limiter: InferenceLimiter
    status: LoadStatus = "loading"
    reason: str = "model loading and warming up"
    session: DepthSession | None = None
    load_s: float | None = None
    started: float = field(default_factory=time.monotonic)

    def mark_ready(self, session: DepthSession, load_s: float) -> None:
        self.session, self.load_s, self.status, self.reason = session, load_s, "ready", "ready"
        if session.warmup_run_s is not None:
            self.limiter.estimate_run_s(
                session.warmup_run_s, session.info.net_height * session.info.net_width
            )
        self.metrics.ready.set(1)

    def mark_failed(self, reason: str) -> None:
        self.status, self.reason = "failed", f"model not loaded: {reason}"

    def not_ready(self) -> ModelNotReadyError:
        """The 503 to answer while there is no session, with a Retry-After for the load status."""
        if self.status == "failed":
            return ModelNotReadyError(self.reason, FAILED_RETRY_AFTER_S)
        low, high = LOADING_RETRY_AFTER_S
        elapsed = math.ceil(time.monotonic() - self.started)
        return ModelNotReadyError(self.reason, min(high, max(low, elapsed)))


def get_session(state: ServiceState) -> DepthSession:
    """The ready session, or ModelNotReadyError (503) with the reason it is not ready."""
    if state.session is None:
        raise state.not_ready()
    return state.session
