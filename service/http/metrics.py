"""The HTTP side of the metrics (`service.engine.metrics`): the request middleware, its route and method labels.

Each app owns its registry (so several apps in one process, as in tests, do not collide). The request
middleware is pure ASGI and labels by route template (`/v1/depth`), never by an arbitrary raw path, and by
one of the standard methods or `other`, so nothing a client sends can blow up the label set. A client that
left before its answer is counted with status 499.
"""

from __future__ import annotations

import time
from collections.abc import Collection

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.engine.metrics import ServiceMetrics

UNMATCHED_ROUTE = "<unmatched>"
KNOWN_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "DELETE", "PATCH", "OPTIONS", "TRACE", "CONNECT"})
OTHER_METHOD = "other"


def route_template(scope: Scope, static_paths: Collection[str]) -> str:
    """The path template of the route that handled `scope`.

    A request answered before routing (the body limit's early 413) has no route yet: it is labelled with
    its path when that is one of the app's `static_paths`, else UNMATCHED_ROUTE.
    """
    path = getattr(scope.get("route"), "path", None)
    if isinstance(path, str):
        return path
    return scope["path"] if scope["path"] in static_paths else UNMATCHED_ROUTE


def method_label(method: str) -> str:
    """`method` when it is a standard HTTP method, else OTHER_METHOD."""
    return method if method in KNOWN_METHODS else OTHER_METHOD


class MetricsMiddleware:
    """Counts every HTTP response (including those other middleware answer early) and times it."""

    def __init__(self, app: ASGIApp, metrics: ServiceMetrics, static_paths: Collection[str]) -> None:
        self.app = app
        self.metrics = metrics
        self.static_paths = static_paths

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500  # what the client sees if the app raises before answering

        async def send_recording_status(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_recording_status)
        finally:
            route = route_template(scope, self.static_paths)
            labels = {"route": route, "method": method_label(scope["method"]), "status": str(status)}
            self.metrics.requests.labels(**labels).inc()
            self.metrics.request_latency.labels(route=route).observe(time.perf_counter() - start)
