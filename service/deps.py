"""The app's runtime state and the typed dependencies routes take from it."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

from fastapi import Depends, Request

from service.errors import ModelNotReadyError
from service.inference import InferenceLimiter
from service.metrics import ServiceMetrics
from service.session import DepthSession
from service.settings import Settings

LoadStatus = Literal["loading", "ready", "failed"]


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

    def mark_ready(self, session: DepthSession, load_s: float) -> None:
        self.session, self.load_s, self.status, self.reason = session, load_s, "ready", "ready"
        self.metrics.ready.set(1)

    def mark_failed(self, reason: str) -> None:
        self.status, self.reason = "failed", f"model not loaded: {reason}"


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
        raise ModelNotReadyError(state.reason)
    return state.session


SettingsDep = Annotated[Settings, Depends(get_settings)]
MetricsDep = Annotated[ServiceMetrics, Depends(get_metrics)]
LimiterDep = Annotated[InferenceLimiter, Depends(get_limiter)]
SessionDep = Annotated[DepthSession, Depends(get_session)]
