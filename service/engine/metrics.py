"""The service's Prometheus collectors, shared by its transports (REST and gRPC): requests, latencies, the wait
for an inference slot, seconds per stage (decode, inference, encode), queue depth, inferences in flight.

Each app owns its registry (so several apps in one process, as in tests, do not collide); every label set is
bounded (route templates, standard methods, gRPC method and code names, the three stages).
"""

from __future__ import annotations

from collections.abc import Callable

from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
)

_LATENCY_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
#: The `stage` label values of `mrm_stage_seconds`, in the order a request passes them.
STAGES = ("decode", "inference", "encode")


class ServiceMetrics:
    """The service's collectors, in a registry of their own."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "mrm_http_requests",
            "HTTP requests answered, by route template, method and status code",
            ["route", "method", "status"],
            registry=self.registry,
        )
        self.request_latency = Histogram(
            "mrm_http_request_duration_seconds",
            "Time from request start to the end of the response, by route template",
            ["route"],
            buckets=_LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.inference_latency = Histogram(
            "mrm_inference_duration_seconds",
            "Time one onnxruntime run takes (without queueing, decoding or encoding)",
            buckets=_LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.queue_wait = Histogram(
            "mrm_queue_wait_seconds",
            "Time an admitted request waits for an inference slot (REST and gRPC)",
            buckets=(0.001, *_LATENCY_BUCKETS_S),
            registry=self.registry,
        )
        self.stage_latency = Histogram(
            "mrm_stage_seconds",
            "Time one request spends in a stage of its work in the slot: decode, inference or encode",
            ["stage"],
            buckets=(0.001, *_LATENCY_BUCKETS_S),
            registry=self.registry,
        )
        self.grpc_requests = Counter(
            "mrm_grpc_requests",
            "gRPC calls answered, by method of inference.GRPCInferenceService and status code name",
            ["method", "code"],
            registry=self.registry,
        )
        self.grpc_latency = Histogram(
            "mrm_grpc_request_duration_seconds",
            "Time from a gRPC call's start to its answer, by method",
            ["method"],
            buckets=_LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.queue_depth = Gauge(
            "mrm_queue_depth", "Requests waiting for an inference slot", registry=self.registry
        )
        self.in_flight = Gauge("mrm_inferences_in_flight", "Inferences running now", registry=self.registry)
        self.ready = Gauge(
            "mrm_model_ready", "1 once the model is loaded and warmed up", registry=self.registry
        )

    def watch_queue(self, waiting: Callable[[], float], running: Callable[[], float]) -> None:
        """Read queue depth and in-flight count from the limiter at scrape time."""
        self.queue_depth.set_function(waiting)
        self.in_flight.set_function(running)

    def observe_stages(self, decode_s: float, inference_s: float, encode_s: float) -> None:
        """Record one request's seconds in each stage (one observation per stage)."""
        for stage, seconds in zip(STAGES, (decode_s, inference_s, encode_s), strict=True):
            self.stage_latency.labels(stage=stage).observe(seconds)

    def render(self) -> bytes:
        """The registry in the Prometheus text format."""
        return generate_latest(self.registry)
