"""The outermost safety net: every request gets a JSON answer, and each failure is logged once.

uvicorn cancels the requests still running when the shutdown grace (`shutdown_timeout_s`) is over and
answers them with a plain-text 500 and a traceback; here they get a JSON 503 (`Retry-After`, connection
closed) and one log line. An unexpected exception has already been answered (JSON 500) and logged by the
app's handler when it reaches this middleware; it is not re-raised, so uvicorn does not log it again.
"""

from __future__ import annotations

import asyncio
import logging

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.http.upload import send_json

log = logging.getLogger(__name__)

SHUTDOWN_DETAIL = "server shutting down: the request outlived shutdown_timeout_s; retry"


class ResponseGuardMiddleware:
    """Pure ASGI middleware: JSON 503 for requests cancelled at shutdown; no second log of a 500."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = False

        async def send_tracking(message: Message) -> None:
            nonlocal started
            started = started or message["type"] == "http.response.start"
            await send(message)

        try:
            await self.app(scope, receive, send_tracking)
        except asyncio.CancelledError:
            log.warning("%s %s: cancelled at shutdown", scope["method"], scope["path"])
            if not started:
                headers = ((b"retry-after", b"1"), (b"connection", b"close"))
                await send_json(send, 503, {"detail": SHUTDOWN_DETAIL}, headers)
        except Exception:
            if not started:  # the app's handlers answer every exception; this is a last resort
                log.exception("unhandled error on %s %s", scope["method"], scope["path"])
                await send_json(send, 500, {"detail": "internal server error"})
