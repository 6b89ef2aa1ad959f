"""Log lines of the service: text (`MRM_LOG_FORMAT=text`) or one JSON object per line (`json`), request id in both.

`configure_logging` puts `RequestIdFilter` and the chosen formatter on the root logger's handlers, where the
service's and uvicorn's loggers (`uvicorn.access`, `uvicorn.error`) propagate to. Why JSON: a log collector
(Kubernetes, Loki, CloudWatch) then indexes `request_id`, `status` and `path` without parsing text.
"""

from __future__ import annotations

import json
import logging
import sys
from datetime import datetime, timezone
from typing import Any

from service.request_id import current_request_id
from service.settings import LogFormat

NO_REQUEST = "-"
TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s [%(request_id)s]: %(message)s"
#: uvicorn's access record passes (client, method, path, http_version, status) as its arguments.
_ACCESS_FIELDS = ("client", "method", "path", "http_version", "status")


class RequestIdFilter(logging.Filter):
    """Sets `record.request_id`: the id of the request being served, or NO_REQUEST outside one."""

    def filter(self, record: logging.LogRecord) -> bool:
        record.request_id = current_request_id() or NO_REQUEST
        return True


class JsonFormatter(logging.Formatter):
    """One JSON object per record: time (UTC ISO 8601), level, logger, message, request_id (null outside a
    request); uvicorn access lines add client, method, path, http_version, status; exceptions add `exception`."""

    def format(self, record: logging.LogRecord) -> str:
        request_id = getattr(record, "request_id", NO_REQUEST)
        document: dict[str, Any] = {
            "time": datetime.fromtimestamp(record.created, tz=timezone.utc).isoformat(
                timespec="milliseconds"
            ),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
            "request_id": None if request_id == NO_REQUEST else request_id,
        }
        if record.name == "uvicorn.access" and isinstance(record.args, tuple) and len(record.args) == 5:
            document.update(zip(_ACCESS_FIELDS, record.args, strict=True))
        if record.exc_info:
            document["exception"] = self.formatException(record.exc_info)
        return json.dumps(document, default=str)


def configure_logging(log_format: LogFormat) -> None:
    """Give every root handler (a stderr one if there is none) the request-id filter and `log_format`, and
    route Python warnings through logging, so an unforeseen warning is one formatted line, not raw stderr."""
    logging.captureWarnings(True)
    root = logging.getLogger()
    if not root.handlers:
        root.addHandler(logging.StreamHandler(sys.stderr))
    formatter = JsonFormatter() if log_format == "json" else logging.Formatter(TEXT_FORMAT)
    for handler in root.handlers:
        if not any(isinstance(existing, RequestIdFilter) for existing in handler.filters):
            handler.addFilter(RequestIdFilter())
        handler.setFormatter(formatter)
