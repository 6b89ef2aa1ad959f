"""Request ids and log lines in-process: the id on every answer (an unhandled 500 included) and in its logs."""

from __future__ import annotations

import io
import json
import logging
import sys
import warnings
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from service.http.app import create_app
from service.logs import NO_REQUEST, JsonFormatter, RequestIdFilter, configure_logging
from service.request_id import accepted_id
from service.settings import Settings


class _Records(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.records: list[logging.LogRecord] = []
        self.addFilter(RequestIdFilter())

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@pytest.fixture()
def app(tmp_path: Path) -> FastAPI:
    """The real app (no model: nothing here needs one) plus a route that fails the way a bug would."""
    app = create_app(Settings(model_path=tmp_path / "absent.onnx"))

    async def boom() -> None:
        raise RuntimeError("a bug")

    app.add_api_route("/boom", boom)
    return app


@pytest.fixture()
def records() -> Iterator[_Records]:
    handler = _Records()
    logging.getLogger().addHandler(handler)
    try:
        yield handler
    finally:
        logging.getLogger().removeHandler(handler)


def test_an_unhandled_error_answers_500_with_the_id_and_logs_it(app: FastAPI, records: _Records) -> None:
    with TestClient(app, raise_server_exceptions=False) as client:
        response = client.get("/boom", headers={"X-Request-Id": "bug-7"})
    assert response.status_code == 500 and response.json() == {"detail": "internal server error"}
    assert response.headers["x-request-id"] == "bug-7"
    errors = [r for r in records.records if r.levelno >= logging.ERROR and r.exc_info]
    assert errors and all(r.request_id == "bug-7" for r in errors), [r.getMessage() for r in records.records]


def test_every_answer_carries_an_id_and_v2_errors_keep_their_shape(app: FastAPI) -> None:
    with TestClient(app) as client:
        answers = [client.get("/healthz"), client.get("/readyz"), client.get("/v2/health/ready")]
        answers.append(client.post("/v2/models/monoresmatch/infer", content=b"{}"))
        answers.append(client.post("/v1/depth", content=b"x" * (Settings().max_upload_bytes + 1)))
    assert [a.status_code for a in answers] == [200, 503, 503, 503, 413]
    ids = [a.headers["x-request-id"] for a in answers]
    assert len(set(ids)) == len(ids) and all(len(i) == 32 for i in ids)
    assert "not loaded" in answers[2].json()["error"] and set(answers[3].json()) == {"error"}
    assert set(answers[4].json()) == {"detail"}  # /v1 keeps its own error shape


@pytest.mark.parametrize(
    ("sent", "kept"),
    [
        ("abc-123", True),
        ("x" * 128, True),
        ("x" * 129, False),
        ("two words", False),
        ("", False),
        (None, False),
    ],
)
def test_accepted_id_keeps_only_sane_tokens(sent: str | None, kept: bool) -> None:
    assert (accepted_id(sent) == sent) is kept


def test_json_formatter_writes_one_object_per_record_with_access_fields() -> None:
    access = logging.LogRecord(
        "uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/%s" %d',
        ("127.0.0.1:5", "GET", "/v2", "1.1", 200), None,
    )  # fmt: skip
    access.request_id = "r-1"
    document = json.loads(JsonFormatter().format(access))
    assert document["request_id"] == "r-1" and document["status"] == 200 and document["path"] == "/v2"
    assert document["message"] == '127.0.0.1:5 - "GET /v2 HTTP/1.1" 200'
    try:
        raise ValueError("bad")
    except ValueError:
        failure = logging.LogRecord(
            "service", logging.ERROR, __file__, 1, "failed: %s", ("x",), sys.exc_info()
        )
    failure.request_id = NO_REQUEST
    line = JsonFormatter().format(failure)
    assert "\n" not in line and json.loads(line)["request_id"] is None
    assert "ValueError: bad" in json.loads(line)["exception"]


def test_configure_logging_sets_filter_and_format_on_root_handlers() -> None:
    root = logging.getLogger()
    handler = logging.StreamHandler()
    saved = root.handlers[:]
    root.handlers = [handler]
    try:
        configure_logging("json")
        configure_logging("json")  # idempotent: one filter
        assert isinstance(handler.formatter, JsonFormatter)
        assert sum(isinstance(f, RequestIdFilter) for f in handler.filters) == 1
        configure_logging("text")
        assert handler.formatter is not None and "%(request_id)s" in (handler.formatter._fmt or "")
    finally:
        logging.captureWarnings(False)
        root.handlers = saved


def test_configure_logging_turns_a_python_warning_into_one_json_line() -> None:
    root = logging.getLogger()
    stream = io.StringIO()
    saved = root.handlers[:]
    root.handlers = [logging.StreamHandler(stream)]
    try:
        configure_logging("json")
        warnings.warn_explicit("overflow in cast", RuntimeWarning, "probe.py", 1)
    finally:
        logging.captureWarnings(False)
        root.handlers = saved
    (line,) = stream.getvalue().splitlines()
    record = json.loads(line)
    assert record["logger"] == "py.warnings" and "overflow in cast" in record["message"]
