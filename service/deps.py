"""The app's runtime state and the typed dependencies routes take from it."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Annotated, Literal

from fastapi import Depends, Request

from service.errors import ModelNotReadyError
from service.inference import InferenceLimiter
from service.metrics import ServiceMetrics
from service.session import DepthSession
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
            self.limiter.estimate_run_s(session.warmup_run_s)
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


def get_state(request: Request) -> ServiceState:
    state: ServiceState = request.app.state.service
    return state


StateDep = Annotated[ServiceState, Depends(get_state)]


def get_settings(state: StateDep) -> Settings:
    return state.settings


def get_metrics(state: StateDep) -> ServiceMetrics:
    return state.metrics


def get_limiter(state: StateDep) -> InferenceLimiter:
    return state.limiter


def get_session(state: StateDep) -> DepthSession:
    """The ready session, or ModelNotReadyError (503) with the reason it is not ready."""
    if state.session is None:
        raise state.not_ready()
    return state.session


SettingsDep = Annotated[Settings, Depends(get_settings)]
MetricsDep = Annotated[ServiceMetrics, Depends(get_metrics)]
LimiterDep = Annotated[InferenceLimiter, Depends(get_limiter)]
SessionDep = Annotated[DepthSession, Depends(get_session)]
