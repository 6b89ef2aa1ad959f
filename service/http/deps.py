"""The typed dependencies routes take from the app's runtime state (`service.engine.state`)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.engine.limiter import InferenceLimiter
from service.engine.metrics import ServiceMetrics
from service.engine.session import DepthSession
from service.engine.state import ServiceState, get_session
from service.settings import Settings


def get_state(request: Request) -> ServiceState:
    state: ServiceState = request.app.state.service
    return state


# The dependencies are coroutines: FastAPI runs a plain `def` dependency in its thread pool, a thread hop per
# dependency per request for what is an attribute read.
async def _state(request: Request) -> ServiceState:
    return get_state(request)


StateDep = Annotated[ServiceState, Depends(_state)]


async def _settings(state: StateDep) -> Settings:
    return state.settings


async def _metrics(state: StateDep) -> ServiceMetrics:
    return state.metrics


async def _limiter(state: StateDep) -> InferenceLimiter:
    return state.limiter


async def _session(state: StateDep) -> DepthSession:
    return get_session(state)


SettingsDep = Annotated[Settings, Depends(_settings)]
MetricsDep = Annotated[ServiceMetrics, Depends(_metrics)]
LimiterDep = Annotated[InferenceLimiter, Depends(_limiter)]
SessionDep = Annotated[DepthSession, Depends(_session)]
