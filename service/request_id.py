"""Request IDs: every HTTP response carries `X-Request-Id`, and every log line written while serving it.

The id is the client's `X-Request-Id` when it is a sane token (1-128 visible ASCII characters), else a fresh
uuid4 hex. It lives in a context variable for the request's task, so access and error logs of that request
(uvicorn's access line, the app's handlers) read it through `RequestIdFilter` (see `service.logs`), and in
`scope["state"]["request_id"]` for routes. Why a pure ASGI middleware: it also tags the answers other
middleware give before any route runs (the body limit's early 413).
"""

from __future__ import annotations

import json
import re
import uuid
from contextvars import ContextVar

from starlette.types import ASGIApp, Message, Receive, Scope, Send

HEADER = "X-Request-Id"
_HEADER_KEY = HEADER.lower().encode("latin-1")
_SANE_ID = re.compile(r"[\x21-\x7e]{1,128}")
_INTERNAL_ERROR = json.dumps({"detail": "internal server error"}).encode("utf-8")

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

    A request whose app raises before answering gets a JSON 500 from here, so that it too carries the id
    (the exception still propagates to the server's error handling and log).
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
        started = False

        async def send_with_id(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
                headers = [item for item in message.get("headers", []) if item[0].lower() != _HEADER_KEY]
                message = {**message, "headers": [*headers, id_header]}
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        except Exception:
            if not started:
                await _send_internal_error(send_with_id)
            raise


async def _send_internal_error(send: Send) -> None:
    headers = [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(_INTERNAL_ERROR)).encode("ascii")),
    ]
    await send({"type": "http.response.start", "status": 500, "headers": headers})
    await send({"type": "http.response.body", "body": _INTERNAL_ERROR})
