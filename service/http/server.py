"""uvicorn as the depth service runs it: a connection cap, a header deadline, quiet accept failures.

uvicorn times out idle keep-alive connections, but it has no deadline for a request's headers (a client
that sends one header byte every few seconds holds its socket for ever), no size cap on a head that arrives
in one read (h11 bounds only incomplete ones) and no cap on open connections
(its `limit_concurrency` answers 503 only once a request has arrived, so idle sockets still use up file
descriptors until accept() fails). `GuardedH11Protocol` adds both per connection; the body deadline is the
upload middleware's (`service.http.upload`). When the process does run out of descriptors, the event loop logs
every failed accept with a traceback: `ResourceErrorFilter` turns those into one line per interval, and drops
the accept() retries that asyncio schedules for each of them and that fire after the server closed its socket.
"""

from __future__ import annotations

import asyncio
import errno
import json
import logging
import math
import resource
import time
from typing import Any

import h11
import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.settings import Settings

log = logging.getLogger(__name__)

#: File descriptors kept free of client connections: the model file, logs, the event loop, onnxruntime,
#: and one spooled multipart upload file per admitted request (added per request place).
FD_RESERVE = 64
#: Errors of accept() and friends when the process or the system is out of a resource.
RESOURCE_ERRNOS = frozenset({errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM})
RESOURCE_LOG_INTERVAL_S = 10.0
HEAD_END = b"\r\n\r\n"
REQUEST_LINE_BYTES = 256  # kept of a head's start: enough of the request line to see its path
#: After a 431, how long the rest of the client's head is read and dropped before the socket closes, s.
DRAIN_S = 1.0


class RateLimitedLog:
    """Emits at most one record per `interval_s` and says how many it held back since the last one."""

    def __init__(self, logger: logging.Logger, interval_s: float) -> None:
        self.logger = logger
        self.interval_s = interval_s
        self._last = -math.inf
        self._held_back = 0

    def allow(self) -> int | None:
        """None while inside the interval (counted as held back), else how many were held back before."""
        now = time.monotonic()
        if now - self._last < self.interval_s:
            self._held_back += 1
            return None
        self._last, held_back, self._held_back = now, self._held_back, 0
        return held_back

    def log(self, level: int, message: str, *args: object) -> None:
        held_back = self.allow()
        if held_back is not None:
            suffix = f" ({held_back} more like it in the last {self.interval_s:g} s)" if held_back else ""
            self.logger.log(level, message + suffix, *args)


def _is_resource_error(record: logging.LogRecord) -> bool:
    exc = record.exc_info[1] if record.exc_info else None
    if isinstance(exc, OSError) and exc.errno in RESOURCE_ERRNOS:
        return True
    return "Too many open files" in record.getMessage()


def _is_stale_accept_retry(record: logging.LogRecord) -> bool:
    """asyncio's retry of accept() (`_start_serving`, scheduled a second after each accept that ran out of a
    resource) that fired after the listening socket closed: a ValueError on fd -1, with nothing left to retry."""
    exc = record.exc_info[1] if record.exc_info else None
    return isinstance(exc, ValueError) and "_start_serving" in record.getMessage()


class ResourceErrorFilter(logging.Filter):
    """Handler filter: out-of-descriptor records (any logger) pass once per interval, as one line; stale accept()
    retries (`_is_stale_accept_retry`, one per failed accept: thousands at a shutdown) do not pass."""

    def __init__(self, interval_s: float = RESOURCE_LOG_INTERVAL_S) -> None:
        super().__init__()
        self._limit = RateLimitedLog(log, interval_s)

    def filter(self, record: logging.LogRecord) -> bool:
        if _is_stale_accept_retry(record):
            return False
        if not _is_resource_error(record):
            return True
        held_back = self._limit.allow()
        if held_back is None:
            return False
        exc = record.exc_info[1] if record.exc_info else None
        first_line = (record.getMessage().splitlines() or [""])[0]
        record.msg = "%s: %s (%d more like it in the last %g s; lower max_connections or raise ulimit -n)"
        record.args = (
            first_line,
            exc if exc is not None else "out of a resource",
            held_back,
            self._limit.interval_s,
        )
        record.exc_info, record.exc_text, record.stack_info = None, None, None
        return True


def install_resource_error_filter() -> None:
    """Add a ResourceErrorFilter to every handler of the root logger (call after logging is set up)."""
    for handler in logging.getLogger().handlers:
        if not any(isinstance(existing, ResourceErrorFilter) for existing in handler.filters):
            handler.addFilter(ResourceErrorFilter())


def _raw_response(
    status: int, reason: str, detail: str, extra: tuple[str, ...] = (), key: str = "detail"
) -> bytes:
    """A complete HTTP/1.1 JSON error response that closes the connection (written without h11); `key` is
    the protocol's error field (`detail` for /v1, `error` for /v2)."""
    body = json.dumps({key: detail}).encode("utf-8")
    lines = [
        f"HTTP/1.1 {status} {reason}",
        "content-type: application/json",
        f"content-length: {len(body)}",
        "connection: close",
        *extra,
    ]
    return ("\r\n".join(lines) + "\r\n\r\n").encode("ascii") + body


class HeadCounter:
    """Counts the bytes of one request head (up to its blank line) as they arrive, in any number of pieces.

    Why not h11's own limit: it bounds only a head that is still incomplete, so a head that arrives whole
    in one read passes whatever its size.
    """

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self._seen = 0
        self._tail = b""  # the last 3 bytes seen, for a blank line split across reads
        self._done = False
        self.start = b""  # the head's first bytes: the request line, for the protocol of the error body

    @property
    def error_key(self) -> str:
        """`error` when the request line names a /v2 path (the Open Inference Protocol's field), else `detail`."""
        parts = self.start.split(b" ", 2)
        return (
            "error" if len(parts) > 1 and (parts[1] == b"/v2" or parts[1].startswith(b"/v2/")) else "detail"
        )

    def feed(self, data: bytes) -> bool:
        """Whether the head is still within `max_bytes` after `data` (True once it has ended within it)."""
        if self._done:
            return True
        if len(self.start) < REQUEST_LINE_BYTES:
            self.start = (self.start + data)[:REQUEST_LINE_BYTES]
        window = self._tail + data
        end = window.find(HEAD_END)
        if end >= 0:
            self._done = True
            return self._seen + end - len(self._tail) + len(HEAD_END) <= self.max_bytes
        self._seen += len(data)
        self._tail = window[-(len(HEAD_END) - 1) :]
        return self._seen <= self.max_bytes


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a cap on open connections and a deadline for each request's headers.

    Past `max_connections`, a new connection is answered 503 (`Retry-After: 1`) and closed at once, before
    any of its bytes are read. A connection whose request headers are not complete `header_timeout_s` after
    it opened (or after its previous response) is answered 408 and closed; one whose request head passes
    `max_header_bytes` is answered 431 and closed, however the head arrives. Subclass it through
    `protocol_class`, which sets the three limits.
    """

    max_connections = 1024
    header_timeout_s = 10.0
    max_header_bytes = 16 * 1024
    _refusals = RateLimitedLog(log, RESOURCE_LOG_INTERVAL_S)
    _header_timeouts = RateLimitedLog(log, RESOURCE_LOG_INTERVAL_S)
    _header_refusals = RateLimitedLog(log, RESOURCE_LOG_INTERVAL_S)

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._header_deadline: asyncio.TimerHandle | None = None
        self._refused = False
        self._head = HeadCounter(self.max_header_bytes)

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        if len(self.connections) > self.max_connections:
            self._refused = True
            detail = f"server busy: {self.max_connections} connections open (max_connections)"
            transport.write(_raw_response(503, "Service Unavailable", detail, ("retry-after: 1",)))
            transport.close()
            self._refusals.log(logging.WARNING, "refused a connection: %d open", self.max_connections)
            return
        self._arm_header_deadline()

    def data_received(self, data: bytes) -> None:
        if self._refused:
            return  # answered and closing: what still arrives is read and dropped
        if self.conn.their_state is h11.IDLE and not self._head.feed(data):
            self._refuse_head()
            return
        super().data_received(data)

    def _refuse_head(self) -> None:
        """Answer 431 and close: FIN first, then drop what the client still sends (no reset before it reads)."""
        self._refused = True
        self._disarm_header_deadline()
        detail = f"request head larger than max_header_bytes={self.max_header_bytes}"
        reason = "Request Header Fields Too Large"
        self.transport.write(_raw_response(431, reason, detail, key=self._head.error_key))
        if self.transport.can_write_eof():
            self.transport.write_eof()
        self.loop.call_later(DRAIN_S, self.transport.close)
        self._header_refusals.log(logging.INFO, "closed a connection: %s", detail)

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_header_deadline()
        super().connection_lost(exc)

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._head = HeadCounter(self.max_header_bytes)
        if not self.transport.is_closing():
            self._arm_header_deadline()

    def _arm_header_deadline(self) -> None:
        self._disarm_header_deadline()
        self._header_deadline = self.loop.call_later(self.header_timeout_s, self._header_deadline_passed)

    def _disarm_header_deadline(self) -> None:
        if self._header_deadline is not None:
            self._header_deadline.cancel()
            self._header_deadline = None

    def _header_deadline_passed(self) -> None:
        """Close the connection if it is still waiting for (the rest of) a request's headers."""
        self._header_deadline = None
        if self.transport.is_closing() or self.conn.their_state is not h11.IDLE:
            return
        detail = f"request headers not received within header_timeout_s={self.header_timeout_s:g}"
        self.transport.write(_raw_response(408, "Request Timeout", detail))
        self.transport.close()
        self._header_timeouts.log(logging.INFO, "closed a connection: %s", detail)


def connection_cap(settings: Settings, fd_soft_limit: int | None = None) -> int:
    """`max_connections`, lowered so that the connections plus FD_RESERVE (and one spooled upload file per
    request place) fit the process's file-descriptor limit (RLIMIT_NOFILE's soft value, or `fd_soft_limit`)."""
    if fd_soft_limit is None:
        fd_soft_limit = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
    if fd_soft_limit == resource.RLIM_INFINITY:
        return settings.max_connections
    reserve = FD_RESERVE + settings.max_concurrency + settings.queue_size
    return max(1, min(settings.max_connections, fd_soft_limit - reserve))


def protocol_class(
    max_connections: int, header_timeout_s: float, max_header_bytes: int = GuardedH11Protocol.max_header_bytes
) -> type[GuardedH11Protocol]:
    """A GuardedH11Protocol subclass with these limits (uvicorn instantiates the class it is given)."""
    attributes = {
        "max_connections": max_connections,
        "header_timeout_s": header_timeout_s,
        "max_header_bytes": max_header_bytes,
    }
    return type("ConfiguredH11Protocol", (GuardedH11Protocol,), attributes)


def uvicorn_config(app: Any, settings: Settings) -> uvicorn.Config:
    """The uvicorn configuration of `mrm-serve`: h11 with the guards above, keep-alive and shutdown grace."""
    cap = connection_cap(settings)
    if cap < settings.max_connections:
        log.warning(
            "max_connections=%d lowered to %d to fit the open-file limit (ulimit -n %d)",
            settings.max_connections,
            cap,
            resource.getrlimit(resource.RLIMIT_NOFILE)[0],
        )
    return uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        http=protocol_class(cap, settings.header_timeout_s, settings.max_header_bytes),
        log_config=None,  # keep the root logger the CLI set up: one format for uvicorn and the service
        lifespan="on",
        timeout_keep_alive=math.ceil(settings.keep_alive_timeout_s),
        timeout_graceful_shutdown=math.ceil(settings.shutdown_timeout_s),
        h11_max_incomplete_event_size=settings.max_header_bytes,
        server_header=False,
    )
