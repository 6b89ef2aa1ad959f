"""The streaming body limit: declared and streamed bodies over the limit stop being read at once."""

from __future__ import annotations

import asyncio
import json

from starlette.requests import Request
from starlette.responses import PlainTextResponse
from starlette.types import Message, Receive, Scope, Send

from service.errors import BodyTooLargeError
from service.http.upload import BodySizeLimitMiddleware

CHUNK = 64 * 1024
LIMIT = 256 * 1024


async def echo_length(scope: Scope, receive: Receive, send: Send) -> None:
    """An app that reads the whole body and answers its length; the limit's BodyTooLargeError -> 413."""
    try:
        body = await Request(scope, receive).body()
    except BodyTooLargeError as exc:
        await PlainTextResponse(exc.detail, status_code=413)(scope, receive, send)
        return
    await PlainTextResponse(str(len(body)))(scope, receive, send)


def _drive(headers: list[tuple[bytes, bytes]], chunks: int) -> tuple[int, bytes, int]:
    """Send `chunks` chunks of CHUNK bytes through the middleware; (status, body, chunks the app pulled)."""
    pulled = 0
    sent: list[Message] = []

    async def receive() -> Message:
        nonlocal pulled
        pulled += 1
        return {"type": "http.request", "body": b"x" * CHUNK, "more_body": pulled < chunks}

    async def send(message: Message) -> None:
        sent.append(message)

    scope: Scope = {"type": "http", "method": "POST", "path": "/", "headers": headers, "query_string": b""}
    asyncio.run(BodySizeLimitMiddleware(echo_length, max_bytes=LIMIT)(scope, receive, send))
    status = next(m["status"] for m in sent if m["type"] == "http.response.start")
    body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    return status, body, pulled


def test_a_declared_length_over_the_limit_is_refused_before_reading() -> None:
    total = 1000 * CHUNK
    status, body, pulled = _drive([(b"content-length", str(total).encode())], chunks=1000)
    assert status == 413 and pulled == 0
    assert json.loads(body) == {"detail": f"request body larger than max_upload_bytes={LIMIT}"}


def test_a_streamed_body_stops_being_read_just_past_the_limit() -> None:
    status, body, pulled = _drive([(b"transfer-encoding", b"chunked")], chunks=1000)
    assert status == 413 and b"max_upload_bytes" in body
    assert pulled == LIMIT // CHUNK + 1  # the first chunk past the limit, no more


def test_a_body_at_the_limit_passes_whole() -> None:
    chunks = LIMIT // CHUNK
    status, body, pulled = _drive([(b"content-length", str(LIMIT).encode())], chunks=chunks)
    assert (status, body, pulled) == (200, str(LIMIT).encode(), chunks)
