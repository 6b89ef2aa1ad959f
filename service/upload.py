"""Request bodies: a streaming size limit for every route, and reading the image out of a request.

The limit is enforced while the body arrives, so an oversized upload is never held in memory: a declared
Content-Length over the limit is answered 413 before one body byte is read; otherwise the bytes are
counted as they are received and the read fails with BodyTooLargeError (-> 413) as soon as they pass it.
"""

from __future__ import annotations

import json

from starlette.datastructures import UploadFile
from starlette.requests import Request
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import BadRequestError, BodyTooLargeError, UnsupportedContentTypeError

IMAGE_FIELD = "image"
RAW_CONTENT_TYPES = ("application/octet-stream",)


def _too_large_detail(max_bytes: int) -> str:
    return f"request body larger than max_upload_bytes={max_bytes}"


class BodySizeLimitMiddleware:
    """Pure ASGI middleware: 413 for HTTP bodies over `max_bytes`, declared or streamed."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = _content_length(scope)
        if declared is not None and declared > self.max_bytes:
            await _send_json(send, 413, {"detail": _too_large_detail(self.max_bytes)})
            return
        received = 0

        async def receive_counted() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    raise BodyTooLargeError(_too_large_detail(self.max_bytes))
            return message

        await self.app(scope, receive_counted, send)


def _content_length(scope: Scope) -> int | None:
    for name, value in scope["headers"]:
        if name == b"content-length":
            try:
                return int(value)
            except ValueError:
                return None  # the server rejects a malformed length itself
    return None


async def _send_json(send: Send, status: int, payload: dict[str, str]) -> None:
    body = json.dumps(payload).encode("utf-8")
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode("ascii"))]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


async def read_image_bytes(request: Request) -> bytes:
    """The uploaded image: multipart field `image`, or the raw body (`image/*`, octet-stream or no type).

    Raises UnsupportedContentTypeError for other content types and BadRequestError for a multipart body
    without a file in `image`; the size limit is the middleware's.
    """
    content_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if content_type == "multipart/form-data":
        async with request.form(max_files=1, max_fields=8) as form:
            upload = form.get(IMAGE_FIELD)
            if not isinstance(upload, UploadFile):
                raise BadRequestError(f"multipart body has no file field {IMAGE_FIELD!r}")
            return await upload.read()
    if content_type and not content_type.startswith("image/") and content_type not in RAW_CONTENT_TYPES:
        raise UnsupportedContentTypeError(
            f"unsupported Content-Type {content_type!r}: send image/* or multipart/form-data "
            f"with the image in field {IMAGE_FIELD!r}"
        )
    return await request.body()
