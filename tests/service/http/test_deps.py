"""The request-scoped dependencies are coroutines: FastAPI runs a plain `def` dependency in its thread pool,
so each would add a thread hop to every request; /v1/depth's one hop is the inference slot's."""

from __future__ import annotations

import inspect
import typing

from service.http import deps


def test_every_dependency_of_a_request_runs_on_the_event_loop() -> None:
    annotated = (deps.StateDep, deps.SettingsDep, deps.MetricsDep, deps.LimiterDep, deps.SessionDep)
    for alias in annotated:
        (depends,) = typing.get_args(alias)[1:]
        assert inspect.iscoroutinefunction(depends.dependency), depends.dependency
