"""Schemathesis against the live `mrm-serve`'s own OpenAPI document, /v1 and /v2 alike: no 5xx, every answer
conforms, and every JSON answer is strict JSON (no NaN or Infinity).

Bounded: at most 30 examples per operation and no shrinking, so the whole run takes well under a minute.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from schemathesis import APIOperation
from schemathesis.checks import not_a_server_error
from schemathesis.specs.openapi.checks import content_type_conformance, response_schema_conformance

from tests.conftest import ModuleDir
from tests.service.conftest import ServerProcess, ready_server


@pytest.fixture(scope="module")
def live_server(module_dir: ModuleDir, model_path: Path) -> Iterator[ServerProcess]:
    with ready_server(
        module_dir("schema"),
        "--model",
        str(model_path),
        "--provider",
        "cpu",
        "--threads",
        "1",
        "--queue-size",
        "32",
    ) as proc:
        yield proc


def strict_json_body(ctx: object, response: Any, case: Any) -> bool | None:
    """A JSON answer parses with NaN, Infinity and -Infinity refused (Python would write them)."""
    if response.headers.get("content-type", [""])[0].startswith("application/json"):

        def refuse(name: str) -> None:
            raise AssertionError(f"{case.method} {case.path}: non-standard JSON constant {name}")

        json.loads(response.content, parse_constant=refuse)
    return None


@settings(
    max_examples=30,
    deadline=None,
    phases=[Phase.explicit, Phase.generate],
    suppress_health_check=list(HealthCheck),
)
@given(data=st.data())
def _check_operation(data: st.DataObject, operation: APIOperation, base_url: str) -> None:
    case = data.draw(operation.as_strategy())
    case.call_and_validate(
        base_url=base_url,
        checks=[not_a_server_error, response_schema_conformance, content_type_conformance, strict_json_body],
        timeout=30,
    )


def test_the_live_api_conforms_to_its_schema(live_server: ServerProcess) -> None:
    schema = schemathesis.openapi.from_url(f"{live_server.base_url}/openapi.json")
    operations = [result.ok() for result in schema.get_all_operations()]
    assert {operation.path for operation in operations} >= {
        "/v1/depth",
        "/v1/model",
        "/readyz",
        "/v2/models/{model_name}/infer",
        "/v2/models/{model_name}/versions/{model_version}/infer",
        "/v2/health/ready",
    }
    start = time.monotonic()
    for operation in operations:
        _check_operation(operation=operation, base_url=live_server.base_url)
    assert time.monotonic() - start < 60
    assert "Traceback" not in live_server.log()
