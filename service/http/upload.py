"""Request bodies: a streaming size limit and a read deadline for every route, and reading the image.

The limit is enforced while the body arrives, so an oversized upload is never held in memory: a declared
Content-Length over the limit is answered 413 before one body byte is read; otherwise the bytes are
counted as they are received and the read fails with BodyTooLargeError (-> 413) as soon as they pass it.
A request with a Content-Encoding (gzip, ...) is answered 415: bodies are read as sent, never inflated.
The whole body must arrive within `body_timeout_s` of the request's headers, else BodyTimeoutError (-> 408):
that bounds slow uploads and a Content-Length larger than what the client sends.
"""

from __future__ import annotations

import asyncio
import json

from starlette.datastructures import UploadFile
from starlette.requests import ClientDisconnect, Request
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import (
    BadRequestError,
    BodyTimeoutError,
    BodyTooLargeError,
    ClientDisconnectedError,
    UnsupportedContentTypeError,
    one_line,
)

IMAGE_FIELD = "image"
RAW_CONTENT_TYPES = ("application/octet-stream",)
DEFAULT_BODY_TIMEOUT_S = 60.0


def _too_large_detail(max_bytes: int) -> str:
    return f"request body larger than max_upload_bytes={max_bytes}"


class BodySizeLimitMiddleware:
    """Pure ASGI middleware: 415 for a compressed body, 413 for HTTP bodies over `max_bytes`, declared or
    streamed; 408 for bodies that have not fully arrived `timeout_s` after the headers."""

    def __init__(self, app: ASGIApp, max_bytes: int, timeout_s: float = DEFAULT_BODY_TIMEOUT_S) -> None:
        self.app = app
        self.max_bytes = max_bytes
        self.timeout_s = timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        encoding = _content_encoding(scope)
        if encoding is not None:
            detail = f"unsupported Content-Encoding {one_line(encoding, 60)!r}: send the body uncompressed"
            await send_json(send, 415, {"detail": detail})
            return
        declared = _content_length(scope)
        if declared is not None and declared > self.max_bytes:
            await send_json(send, 413, {"detail": _too_large_detail(self.max_bytes)})
            return
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.timeout_s
        received = 0
        complete = False

        async def receive_bounded() -> Message:
            nonlocal received, complete
            if complete:  # after the body: only http.disconnect is left, whenever it comes
                return await receive()
            try:
                message = await asyncio.wait_for(receive(), max(deadline - loop.time(), 0.0))
            except asyncio.TimeoutError as exc:
                raise BodyTimeoutError(
                    f"request body not received within body_timeout_s={self.timeout_s:g}"
                ) from exc
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                complete = not message.get("more_body", False)
                if received > self.max_bytes:
                    raise BodyTooLargeError(_too_large_detail(self.max_bytes))
            return message

        await self.app(scope, receive_bounded, send)


def _content_encoding(scope: Scope) -> str | None:
    """The request's Content-Encoding unless absent or `identity` (the service decodes no compression)."""
    for name, value in scope["headers"]:
        if name == b"content-encoding":
            text = value.decode("latin-1").strip()
            if text.lower() not in ("", "identity"):
                return text
    return None


def _content_length(scope: Scope) -> int | None:
    for name, value in scope["headers"]:
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None  # the server rejects a malformed length itself
    return None


async def send_json(
    send: Send, status: int, payload: dict[str, str], headers: tuple[tuple[bytes, bytes], ...] = ()
) -> None:
    """Send a complete JSON response straight through ASGI (for middleware that answers by itself)."""
    body = json.dumps(payload).encode("utf-8")
    all_headers = [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body)).encode("ascii")),
        *headers,
    ]
    await send({"type": "http.response.start", "status": status, "headers": all_headers})
    await send({"type": "http.response.body", "body": body})


async def read_image_bytes(request: Request) -> bytes:
    """The uploaded image: multipart field `image`, or the raw body (`image/*`, octet-stream or no type).

    Raises UnsupportedContentTypeError for other content types, BadRequestError for a multipart body
    without a file in `image`, ClientDisconnectedError when the client leaves before the body is complete;
    the size limit and the deadline are the middleware's.
    """
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type and not _accepted(content_type):
        raise UnsupportedContentTypeError(
            f"unsupported Content-Type {content_type!r}: send image/* or multipart/form-data "
            f"with the image in field {IMAGE_FIELD!r}"
        )
    try:
        if content_type == "multipart/form-data":
            return await _read_multipart(request)
        return await request.body()
    except ClientDisconnect as exc:
        raise ClientDisconnectedError("client disconnected during the upload") from exc


def _accepted(content_type: str) -> bool:
    return (
        content_type == "multipart/form-data"
        or content_type.startswith("image/")
        or content_type in RAW_CONTENT_TYPES
    )


async def _read_multipart(request: Request) -> bytes:
    async with request.form(max_files=1, max_fields=8) as form:
        upload = form.get(IMAGE_FIELD)
        if not isinstance(upload, UploadFile):
            raise BadRequestError(f"multipart body has no file field {IMAGE_FIELD!r}")
        return await upload.read()
