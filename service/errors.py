"""Domain exceptions of the depth service; HTTP-free (their status codes are assigned in `service.http.handlers`).

Each carries a one-line, user-facing `detail`. Codec errors (`ImageError`) are shared with `mrm-predict`.
"""

from __future__ import annotations

#: Characters of an error message a client is shown at most (/v1 `detail`, /v2 `error`); the rest is cut.
MAX_DETAIL_CHARS = 500


def one_line(text: str, limit: int = MAX_DETAIL_CHARS) -> str:
    """`text` on one line (whitespace runs made one space), cut to `limit` characters with "..." where longer.

    Why a cap: messages quote the client's input (a parameter's value, a tensor's name), which has no bound.
    """
    flat = " ".join(text.split())
    return flat if len(flat) <= limit else flat[: limit - 3] + "..."


#: The status of a request whose client left before its answer (nginx's 499): counted, never sent.
CLIENT_CLOSED_REQUEST = 499


class ServiceError(Exception):
    """Base of every expected failure; `detail` (one line, `one_line`) is safe to show to the client."""

    def __init__(self, detail: str) -> None:
        detail = one_line(detail)
        super().__init__(detail)
        self.detail = detail


class ImageError(ServiceError):
    """The uploaded bytes cannot be used as an image."""


class EmptyImageError(ImageError):
    """No bytes at all."""


class UnsupportedImageError(ImageError):
    """Not an image in a supported format (text, HTML, an unknown format, an unsupported pixel mode)."""


class CorruptImageError(ImageError):
    """A supported format whose data is broken or truncated."""


class ImageTooLargeError(ImageError):
    """More pixels than `max_pixels` (read from the header, before any decoding)."""


class ImageTooSmallError(ImageError):
    """A side shorter than the minimum the network can use."""


class BodyTooLargeError(ServiceError):
    """The request body is longer than `max_upload_bytes`."""


class BodyTimeoutError(ServiceError):
    """The request body did not arrive within `body_timeout_s` (slow client, or a Content-Length it never sends)."""


class OutputTooLargeError(ServiceError):
    """The requested output format would be larger than `max_output_bytes` for this image."""


class ClientDisconnectedError(ServiceError):
    """The client closed the connection before its answer (during the upload, or while queued)."""


class BadRequestError(ServiceError):
    """A well-formed HTTP request the service cannot use (missing multipart field, wrong content type)."""


class UnsupportedParameterError(ServiceError):
    """Valid parameters that do not go together, or that this model cannot answer (uncertainty of a model
    exported without flip, a point cloud of the uncertainty)."""


class UnsupportedContentTypeError(ServiceError):
    """The request's Content-Type is neither `image/*` nor `multipart/form-data`."""


class ModelNotReadyError(ServiceError):
    """The model is still loading or warming up, or failed to load; retry after `retry_after_s` seconds."""

    def __init__(self, detail: str, retry_after_s: int) -> None:
        super().__init__(detail)
        self.retry_after_s = retry_after_s


class QueueFullError(ServiceError):
    """Every inference slot and queue place is taken; retry after `retry_after_s` seconds."""

    def __init__(self, detail: str, retry_after_s: int) -> None:
        super().__init__(detail)
        self.retry_after_s = retry_after_s


class InferenceTimeoutError(ServiceError):
    """Waiting for a slot plus the inference took longer than `timeout_s`."""


class ModelLoadError(ServiceError):
    """The ONNX file is missing, unreadable, or does not follow the model contract.

    `detail` is for the log and the CLI (full path, onnxruntime's own message); `public_detail` (default:
    `detail`) is what `/readyz` shows, so that a probe learns the file name and a short reason only.
    """

    def __init__(self, detail: str, public_detail: str | None = None) -> None:
        super().__init__(detail)
        self.public_detail = self.detail if public_detail is None else one_line(public_detail)
        self.detail = detail  # uncut: it goes to the log and the CLI, never to a client
