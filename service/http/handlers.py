"""The one place where exceptions become HTTP responses: a status code each, a JSON string `detail` always.

A client that went away is answered 499 (nginx's "client closed request": nobody reads it, but the metrics
count it apart from server errors) and logged once, at INFO, without a traceback.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from service.errors import (
    CLIENT_CLOSED_REQUEST,
    BadRequestError,
    BodyTimeoutError,
    BodyTooLargeError,
    ClientDisconnectedError,
    CorruptImageError,
    EmptyImageError,
    ImageTooLargeError,
    ImageTooSmallError,
    InferenceTimeoutError,
    ModelNotReadyError,
    OutputTooLargeError,
    QueueFullError,
    ServiceError,
    UnsupportedContentTypeError,
    UnsupportedImageError,
    UnsupportedParameterError,
    one_line,
)

log = logging.getLogger(__name__)


# Looked up along the exception's MRO (`status_code_of`): a subclass without an entry gets its base's code.
STATUS_CODES: dict[type[ServiceError], int] = {
    EmptyImageError: 400,
    CorruptImageError: 400,
    BadRequestError: 400,
    UnsupportedImageError: 415,
    UnsupportedContentTypeError: 415,
    BodyTooLargeError: 413,
    ImageTooLargeError: 413,
    OutputTooLargeError: 413,
    BodyTimeoutError: 408,
    ClientDisconnectedError: CLIENT_CLOSED_REQUEST,
    ImageTooSmallError: 422,
    UnsupportedParameterError: 422,
    QueueFullError: 503,
    ModelNotReadyError: 503,
    InferenceTimeoutError: 504,
}


def status_code_of(exc: ServiceError) -> int:
    """The HTTP status for `exc`: its class's entry in STATUS_CODES, else its nearest base's, else 500."""
    for cls in type(exc).__mro__:
        if cls in STATUS_CODES:
            return STATUS_CODES[cls]
    return 500


async def _service_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ServiceError)
    status = status_code_of(exc)
    headers: dict[str, str] = {}
    retry_after_s = getattr(exc, "retry_after_s", None)
    if retry_after_s is not None:
        headers["Retry-After"] = str(retry_after_s)
    if isinstance(exc, BodyTimeoutError):
        headers["Connection"] = "close"  # the rest of the body may still come: do not read it as a request
    if isinstance(exc, ClientDisconnectedError):
        log.info("%s %s: %s", request.method, request.url.path, exc.detail)
    elif status >= 500 and status not in (503, 504):
        log.error("%s: %s", type(exc).__name__, exc.detail)
    return JSONResponse({"detail": exc.detail}, status_code=status, headers=headers)


def validation_detail(errors: Sequence[Any]) -> str:
    """FastAPI's list of validation errors as one line: `query.quantity: Input should be ...; ...`."""
    parts = [
        f"{'.'.join(str(part) for part in error.get('loc', ()))}: {error.get('msg', 'invalid')}"
        for error in errors
    ]
    return one_line("; ".join(parts) or "invalid request")


async def _validation_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    return JSONResponse({"detail": validation_detail(exc.errors())}, status_code=422)


async def _unexpected_error(request: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return JSONResponse({"detail": "internal server error"}, status_code=500)


def install_exception_handlers(app: FastAPI) -> None:
    """Map ServiceError subclasses to their status codes, validation errors to a 422 with a string detail,
    and anything unexpected to a JSON 500."""
    app.add_exception_handler(ServiceError, _service_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(Exception, _unexpected_error)
