"""`inference.GRPCInferenceService` on `grpc_port`, in the REST app's process, event loop, session and limiter.

Health, metadata and inference of `monoresmatch` as /v2 answers them over REST; the calls the protocol leaves
optional (repository, statistics, shared memory, streaming) answer UNIMPLEMENTED. A REST v2 error becomes the
gRPC status of its HTTP status (GRPC_CODES); QueueFullError and ModelNotReadyError also carry `retry-after`
(seconds) in the trailing metadata, as REST's Retry-After. ServerReady and ModelReady answer `ready: false`
(the protocol's answer, what `tritonclient`'s `is_*_ready` read) while the model loads, and ModelReady also
for another model or version; metadata and inference answer UNAVAILABLE and NOT_FOUND for those.

The server takes at most `max_concurrency + queue_size + RPC_RESERVE` calls at once (grpc answers
RESOURCE_EXHAUSTED past it): gRPC reads a whole request before its handler runs, so this, with
`max_receive_message_length = max_upload_bytes`, bounds the request bytes held as the REST body limit does.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, replace
from functools import partial
from typing import TypeVar

import grpc
from tritonclient.grpc import service_pb2 as pb
from tritonclient.grpc import service_pb2_grpc

from service.engine.session import DepthSession
from service.engine.state import ServiceState, get_session
from service.errors import ModelNotReadyError, OutputTooLargeError, QueueFullError, ServiceError
from service.grpc.translate import infer_response, rest_body, tensor_metadata
from service.maps.pipeline import Timings
from service.protocols import v2

log = logging.getLogger(__name__)

T = TypeVar("T")

#: The gRPC status of each REST v2 status (service.protocols.v2.status_of). 413 (a request or answer over
#: its byte limit) is RESOURCE_EXHAUSTED, what grpc itself answers for a message over its size limit.
GRPC_CODES: dict[int, grpc.StatusCode] = {
    400: grpc.StatusCode.INVALID_ARGUMENT,
    404: grpc.StatusCode.NOT_FOUND,
    408: grpc.StatusCode.DEADLINE_EXCEEDED,
    413: grpc.StatusCode.RESOURCE_EXHAUSTED,
    499: grpc.StatusCode.CANCELLED,
    503: grpc.StatusCode.UNAVAILABLE,
    504: grpc.StatusCode.DEADLINE_EXCEEDED,
}
RETRY_AFTER_KEY = "retry-after"
#: Calls admitted beyond the inference places: health and metadata calls while every place is taken.
RPC_RESERVE = 8
#: Room for the response's fields beside its raw output bytes in max_send_message_length, bytes.
RESPONSE_OVERHEAD_BYTES = 64 * 1024


def grpc_code(exc: ServiceError) -> grpc.StatusCode:
    """The gRPC status for `exc`: that of its REST v2 status."""
    return GRPC_CODES.get(v2.status_of(exc), grpc.StatusCode.INVALID_ARGUMENT)


def _trailing_metadata(exc: ServiceError) -> tuple[tuple[str, str], ...]:
    if isinstance(exc, QueueFullError | ModelNotReadyError):
        return ((RETRY_AFTER_KEY, str(exc.retry_after_s)),)
    return ()


def served_session(state: ServiceState, model_name: str, model_version: str) -> DepthSession:
    """The ready session when the call names the served model (and version, if any), else 404 / 503."""
    if model_name != v2.MODEL_NAME:
        raise v2.UnknownModelError(f"unknown model {model_name!r}: this server serves {v2.MODEL_NAME!r}")
    session = get_session(state)
    if model_version and model_version != session.info.version:
        raise v2.UnknownModelError(
            f"unknown version {model_version!r} of {v2.MODEL_NAME!r}: it serves {session.info.version!r}"
        )
    return session


@dataclass(frozen=True)
class Answer:
    """The response and the seconds its request spent in each step."""

    response: pb.ModelInferResponse
    timings: Timings


def _check_output_size(parsed: v2.ParsedRequest, max_output_bytes: int) -> None:
    """Refuse (413) before inference outputs (4 bytes a value) larger than `max_output_bytes`."""
    height, width = parsed.image.shape[:2]
    size = height * width * 4 * len(parsed.outputs)
    if size > max_output_bytes:
        raise OutputTooLargeError(
            f"the outputs for a {width}x{height} image are {size} bytes, over "
            f"max_output_bytes={max_output_bytes}: send a smaller image"
        )


def process(
    request: pb.ModelInferRequest, session: DepthSession, max_pixels: int, max_output_bytes: int
) -> Answer:
    """Parse and decode, infer, encode one call (blocking; runs in the inference slot, as REST v2's): the REST
    v2 codec and the pipeline's predict step (`v2.predict_outputs`), only the messages are gRPC's."""
    start = time.perf_counter()
    parsed = v2.parse_request(*rest_body(request), max_pixels=max_pixels)
    decode_s = time.perf_counter() - start
    _check_output_size(parsed, max_output_bytes)
    outputs = v2.predict_outputs(parsed, decode_s, session)
    start = time.perf_counter()
    response = infer_response(
        outputs.maps,
        model_version=outputs.prediction.info.version,
        request_id=parsed.request_id,
        parameters=outputs.parameters,
    )
    return Answer(response, replace(outputs.prediction.timings, encode_s=time.perf_counter() - start))


# The method names are the protocol's (CamelCase), as the generated base class declares them.
class InferenceServicer(service_pb2_grpc.GRPCInferenceServiceServicer):
    """The protocol's calls over one app's ServiceState; every answer is counted in its metrics."""

    def __init__(self, state: ServiceState) -> None:
        self.state = state

    async def _answer(
        self, method: str, context: grpc.aio.ServicerContext, handler: Callable[[], Awaitable[T]]
    ) -> T:
        """`await handler()`, its ServiceError as the matching gRPC status, the call counted and timed."""
        start = time.perf_counter()
        code = grpc.StatusCode.OK
        try:
            return await handler()
        except ServiceError as exc:
            code = grpc_code(exc)
            await context.abort(code, exc.detail, trailing_metadata=_trailing_metadata(exc))
            raise  # abort raises; this line is never reached
        except asyncio.CancelledError:
            code = grpc.StatusCode.CANCELLED
            raise
        except Exception:
            code = grpc.StatusCode.INTERNAL
            log.exception("gRPC %s failed", method)
            await context.abort(code, "internal error (details in the server log)")
            raise
        finally:
            metrics = self.state.metrics
            metrics.grpc_requests.labels(method=method, code=code.name).inc()
            metrics.grpc_latency.labels(method=method).observe(time.perf_counter() - start)

    async def ServerLive(
        self, request: pb.ServerLiveRequest, context: grpc.aio.ServicerContext
    ) -> pb.ServerLiveResponse:
        async def live() -> pb.ServerLiveResponse:
            return pb.ServerLiveResponse(live=True)

        return await self._answer("ServerLive", context, live)

    async def ServerReady(
        self, request: pb.ServerReadyRequest, context: grpc.aio.ServicerContext
    ) -> pb.ServerReadyResponse:
        async def ready() -> pb.ServerReadyResponse:
            return pb.ServerReadyResponse(ready=self.state.session is not None)

        return await self._answer("ServerReady", context, ready)

    async def ModelReady(
        self, request: pb.ModelReadyRequest, context: grpc.aio.ServicerContext
    ) -> pb.ModelReadyResponse:
        async def ready() -> pb.ModelReadyResponse:
            try:
                served_session(self.state, request.name, request.version)
            except (ModelNotReadyError, v2.UnknownModelError):
                return pb.ModelReadyResponse(ready=False)
            return pb.ModelReadyResponse(ready=True)

        return await self._answer("ModelReady", context, ready)

    async def ServerMetadata(
        self, request: pb.ServerMetadataRequest, context: grpc.aio.ServicerContext
    ) -> pb.ServerMetadataResponse:
        async def metadata() -> pb.ServerMetadataResponse:
            return pb.ServerMetadataResponse(
                name=v2.MODEL_NAME, version=v2.SERVER_VERSION, extensions=list(v2.EXTENSIONS)
            )

        return await self._answer("ServerMetadata", context, metadata)

    async def ModelMetadata(
        self, request: pb.ModelMetadataRequest, context: grpc.aio.ServicerContext
    ) -> pb.ModelMetadataResponse:
        async def metadata() -> pb.ModelMetadataResponse:
            session = served_session(self.state, request.name, request.version)
            return pb.ModelMetadataResponse(
                name=v2.MODEL_NAME,
                versions=[session.info.version],
                platform=v2.PLATFORM,
                inputs=tensor_metadata(v2.INPUTS),
                outputs=tensor_metadata(
                    [*v2.OUTPUTS, *([v2.UNCERTAINTY_OUTPUT] if session.has_uncertainty else [])]
                ),
            )

        return await self._answer("ModelMetadata", context, metadata)

    async def ModelInfer(
        self, request: pb.ModelInferRequest, context: grpc.aio.ServicerContext
    ) -> pb.ModelInferResponse:
        return await self._answer("ModelInfer", context, partial(self._infer, request, context))

    async def _infer(
        self, request: pb.ModelInferRequest, context: grpc.aio.ServicerContext
    ) -> pb.ModelInferResponse:
        state = self.state
        session = served_session(state, request.model_name, request.model_version)
        settings = state.settings

        async def gone() -> bool:
            return bool(context.cancelled())

        async with state.limiter.admit():
            job = partial(process, request, session, settings.max_pixels, settings.max_output_bytes)
            # the image is parsed in the slot: the deadline rule assumes the network size, as REST v2 does
            net_pixels = session.info.net_height * session.info.net_width
            result = await state.limiter.run(job, gone, pixels=net_pixels)
        response, timings = result.value.response, result.value.timings
        state.metrics.inference_latency.observe(timings.inference_s)
        state.metrics.observe_stages(timings.decode_s, timings.inference_s, timings.encode_s)
        return response


async def start_grpc_server(state: ServiceState) -> grpc.aio.Server:
    """Bind `settings.host:settings.grpc_port` and start serving `state` (call from the app's event loop).

    Raises RuntimeError (grpc's) when the address cannot be bound.
    """
    settings = state.settings
    server = grpc.aio.server(
        options=[
            ("grpc.max_receive_message_length", settings.max_upload_bytes),
            ("grpc.max_send_message_length", settings.max_output_bytes + RESPONSE_OVERHEAD_BYTES),
            # grpc's default SO_REUSEPORT would let a second server share a port that is in use, silently.
            ("grpc.so_reuseport", 0),
        ],
        maximum_concurrent_rpcs=settings.max_concurrency + settings.queue_size + RPC_RESERVE,
    )
    service_pb2_grpc.add_GRPCInferenceServiceServicer_to_server(InferenceServicer(state), server)
    address = f"{settings.host}:{settings.grpc_port}"
    server.add_insecure_port(address)
    await server.start()
    log.info("gRPC (Open Inference Protocol) on %s", address)
    return server


def check_port_free(host: str, port: int) -> None:
    """Raise OSError when `host:port` cannot be bound now (in use, or not an address of this machine).

    `mrm-serve` checks before it starts, so a taken gRPC port is a one-line error rather than a failed
    startup with a traceback.
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        probe.bind((host, port))
