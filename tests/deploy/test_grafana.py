"""deploy/grafana/monoresmatch.json: every PromQL expression names only metrics (and labels) that a real server
exports, read from the /metrics of the app under uvicorn, with gRPC on, after one REST and one gRPC inference."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from typing import Any

import grpc
import httpx
import numpy as np
import pytest
from prometheus_client.parser import text_string_to_metric_families
from tritonclient.grpc import service_pb2, service_pb2_grpc

from tests.conftest import KITTI_LEFT, REPO, ModuleDir
from tests.service.conftest import free_port
from tests.service.live import live_app, model_settings, wait_for
from tests.tiny_onnx import write_tiny_model

DASHBOARD = REPO / "deploy" / "grafana" / "monoresmatch.json"
#: PromQL words an expression may use besides metric and label names.
PROMQL_WORDS = frozenset({"sum", "rate", "histogram_quantile", "by"})
#: The panels an operator reads first; each must be on the dashboard.
PANELS = ("Request rate", "Latency", "Queue wait", "Stages", "Queue depth", "Errors by status")


@pytest.fixture(scope="module")
def exported(module_dir: ModuleDir) -> Iterator[dict[str, set[str]]]:
    """Sample name -> label names, as a live server's /metrics lists them after REST and gRPC traffic."""
    model = write_tiny_model(module_dir("model") / "monoresmatch.onnx", (128, 256), flip=True)
    port = free_port()
    with live_app(model_settings(model, grpc_port=port)) as live:
        assert wait_for(lambda: httpx.get(f"{live.base_url}/readyz").status_code == 200, 60)
        png = KITTI_LEFT.read_bytes()
        answer = httpx.post(f"{live.base_url}/v1/depth", content=png, headers={"content-type": "image/png"})
        assert answer.status_code == 200, answer.text
        rgb = np.zeros((32, 48, 3), np.uint8)
        tensor = service_pb2.ModelInferRequest.InferInputTensor(
            name="image", datatype="UINT8", shape=[1, 32, 48, 3]
        )
        request = service_pb2.ModelInferRequest(
            model_name="monoresmatch", inputs=[tensor], raw_input_contents=[rgb.tobytes()]
        )
        with grpc.insecure_channel(f"127.0.0.1:{port}") as channel:
            service_pb2_grpc.GRPCInferenceServiceStub(channel).ModelInfer(request, timeout=60)
        text = httpx.get(f"{live.base_url}/metrics").text
    names: dict[str, set[str]] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            names.setdefault(sample.name, set()).update(sample.labels)
    yield names


def _expressions(dashboard: dict[str, Any]) -> list[str]:
    return [target["expr"] for panel in dashboard["panels"] for target in panel["targets"]]


def _names_in(expr: str) -> tuple[set[str], set[str]]:
    """(metric names, label names) an expression uses: selectors' names, then matchers and by-clause labels."""
    without_strings = re.sub(r'"[^"]*"', '""', expr)
    without_ranges = re.sub(r"\[[^\]]*\]", "", without_strings)
    labels = set(re.findall(r"([a-zA-Z_]\w*)\s*(?:=~|!=|=)", without_ranges))
    for group in re.findall(r"\bby\s*\(([^)]*)\)", without_ranges):
        labels |= {name.strip() for name in group.split(",")}
    bare = re.sub(r"\{[^}]*\}|\bby\s*\([^)]*\)", " ", without_ranges)
    words = set(re.findall(r"[a-zA-Z_:][\w:]*", bare)) - PROMQL_WORDS
    return words, labels


def test_the_dashboard_has_the_operators_panels() -> None:
    dashboard = json.loads(DASHBOARD.read_text())
    titles = [panel["title"] for panel in dashboard["panels"]]
    for wanted in PANELS:
        assert any(title.startswith(wanted) for title in titles), (wanted, titles)
    assert all(panel["datasource"]["uid"] == "${datasource}" for panel in dashboard["panels"])


def test_every_expression_uses_only_exported_metrics_and_their_labels(exported: dict[str, set[str]]) -> None:
    expressions = _expressions(json.loads(DASHBOARD.read_text()))
    assert len(expressions) >= 10
    for expr in expressions:
        metrics, labels = _names_in(expr)
        assert metrics, expr
        assert metrics <= set(exported), (expr, sorted(metrics - set(exported)))
        known = set().union(*(exported[name] for name in metrics))
        assert labels <= known, (expr, sorted(labels - known))


def test_the_name_check_can_fail(exported: dict[str, set[str]]) -> None:
    metrics, labels = _names_in('sum by (stage) (rate(mrm_stage_second_sum{stage="decode"}[5m]))')
    assert metrics == {"mrm_stage_second_sum"} and labels == {"stage"}
    assert not metrics <= set(exported)
