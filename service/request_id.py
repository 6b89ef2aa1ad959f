"""Request IDs: every HTTP response carries `X-Request-Id`, and every log line written while serving it.

The id is the client's `X-Request-Id` when it is a sane token (1-128 visible ASCII characters), else a fresh
uuid4 hex. It lives in a context variable for the request's task, so access and error logs of that request
(uvicorn's access line, the app's handlers) read it through `RequestIdFilter` (see `service.logs`), and in
`scope["state"]["request_id"]` for routes. Why a pure ASGI middleware: it also tags the answers other
middleware give before any route runs (the body limit's early 413).
"""

from __future__ import annotations

import re
import uuid
from contextvars import ContextVar

from starlette.types import ASGIApp, Message, Receive, Scope, Send

HEADER = "X-Request-Id"
_HEADER_KEY = HEADER.lower().encode("latin-1")
_SANE_ID = re.compile(r"[\x21-\x7e]{1,128}")

_current: ContextVar[str | None] = ContextVar("mrm_request_id", default=None)


def current_request_id() -> str | None:
    """The id of the request being served in this context, None outside a request."""
    return _current.get()


def accepted_id(sent: str | None) -> str:
    """`sent` when it is 1-128 visible ASCII characters (no spaces, no control bytes), else a new uuid4 hex."""
    if sent is not None and _SANE_ID.fullmatch(sent):
        return sent
    return uuid.uuid4().hex


def _header(scope: Scope) -> str | None:
    for name, value in scope["headers"]:
        if name == _HEADER_KEY:
            return str(value.decode("latin-1"))
    return None


class RequestIdMiddleware:
    """Pure ASGI middleware: assigns the request id, exposes it to logs, adds it to the response headers.

    It wraps `service.http.guard.ResponseGuardMiddleware`, the one last resort that answers (and logs once) a request
    whose app raised, so that answer carries the id too.
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        request_id = accepted_id(_header(scope))
        # Not reset afterwards: each request runs in a task of its own, and the error handlers that run
        # after this frame (outside it, in the server's error middleware) must still log this id.
        _current.set(request_id)
        scope.setdefault("state", {})["request_id"] = request_id
        id_header = (_HEADER_KEY, request_id.encode("latin-1"))

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = [item for item in message.get("headers", []) if item[0].lower() != _HEADER_KEY]
                message = {**message, "headers": [*headers, id_header]}
            await send(message)

        await self.app(scope, receive, send_with_id)
