"""The one place where domain exceptions become HTTP responses: a status code each, a JSON `detail` always."""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from service.errors import (
    BadRequestError,
    BodyTooLargeError,
    CorruptImageError,
    EmptyImageError,
    ImageTooLargeError,
    ImageTooSmallError,
    InferenceTimeoutError,
    ModelNotReadyError,
    QueueFullError,
    ServiceError,
    UnsupportedContentTypeError,
    UnsupportedImageError,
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
    ImageTooSmallError: 422,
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


async def _service_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ServiceError)
    headers = {"Retry-After": str(exc.retry_after_s)} if isinstance(exc, QueueFullError) else None
    status = status_code_of(exc)
    if status >= 500 and status not in (503, 504):
        log.error("%s: %s", type(exc).__name__, exc.detail)
    return JSONResponse({"detail": exc.detail}, status_code=status, headers=headers)


async def _unexpected_error(request: Request, exc: Exception) -> JSONResponse:
    log.exception("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return JSONResponse({"detail": "internal server error"}, status_code=500)


def install_exception_handlers(app: FastAPI) -> None:
    """Map ServiceError subclasses to their status codes and anything unexpected to a JSON 500."""
    app.add_exception_handler(ServiceError, _service_error)
    app.add_exception_handler(Exception, _unexpected_error)
