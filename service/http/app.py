"""The app factory: `create_app(settings) -> FastAPI`.

The model loads and warms up in the background once the server is up, so `/healthz` answers at once and
`/readyz` says 503 with the reason (loading, or why loading failed) until the session is ready. With
`grpc_port` set, the lifespan also serves the Open Inference Protocol over gRPC (`service.grpc.server`) on the
same state: one session, one limiter, one set of metrics for both transports.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager, suppress

from fastapi import FastAPI

from service.contract import package_version
from service.engine.limiter import InferenceLimiter
from service.engine.metrics import ServiceMetrics
from service.engine.session import DepthSession, SessionConfig, load_session
from service.engine.state import ServiceState
from service.errors import ModelLoadError
from service.grpc.server import start_grpc_server
from service.http.docs import install_docs
from service.http.guard import ResponseGuardMiddleware
from service.http.handlers import install_exception_handlers
from service.http.metrics import MetricsMiddleware
from service.http.page import install_page
from service.http.routes import depth as routes_depth
from service.http.routes import model as routes_model
from service.http.routes import ops as routes_ops
from service.http.routes import v2 as routes_v2
from service.http.upload import BodySizeLimitMiddleware
from service.request_id import RequestIdMiddleware
from service.settings import Settings

log = logging.getLogger(__name__)

SessionLoader = Callable[[Settings], DepthSession]


def load_configured_session(settings: Settings) -> DepthSession:
    """Load and warm up the session that `settings` describe (blocking; seconds)."""
    config = SessionConfig(
        provider=settings.provider,
        threads=settings.threads,
        precision=settings.precision,
        openvino_options=settings.openvino_options,
        session_config=settings.session_config,
        cache_dir=settings.cache_dir,
        release_after_pixels=settings.release_after_pixels,
    )
    return load_session(settings.model_path, config, warmup_runs=settings.warmup_runs)


async def _load_in_background(state: ServiceState, loader: SessionLoader) -> None:
    start = time.perf_counter()
    try:
        session = await asyncio.to_thread(loader, state.settings)
    except ModelLoadError as exc:
        log.error("model not loaded: %s", exc.detail)
        state.mark_failed(exc.public_detail)
        return
    except Exception as exc:
        log.exception("model not loaded")
        state.mark_failed(f"{type(exc).__name__} (details in the server log)")
        return
    state.mark_ready(session, time.perf_counter() - start)
    log.info("ready: %s on %s", session.info.model_id, session.provider)


def create_app(
    settings: Settings | None = None, *, session_loader: SessionLoader = load_configured_session
) -> FastAPI:
    """Build the service. `session_loader` (default: from `settings`) runs in a thread at startup."""
    settings = settings if settings is not None else Settings()
    metrics = ServiceMetrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        limiter = InferenceLimiter(
            settings.max_concurrency,
            settings.queue_size,
            settings.timeout_s,
            observe_wait=metrics.queue_wait.observe,
        )
        metrics.watch_queue(lambda: limiter.waiting, lambda: limiter.running)
        state = ServiceState(settings=settings, metrics=metrics, limiter=limiter)
        app.state.service = state
        grpc_server = await start_grpc_server(state) if settings.grpc_port else None
        loading = asyncio.create_task(_load_in_background(state, session_loader))
        try:
            yield
        finally:
            if grpc_server is not None:  # in-flight calls get the same grace as HTTP requests
                await grpc_server.stop(settings.shutdown_timeout_s)
            loading.cancel()  # a load still running finishes in its thread; nobody waits for its result
            with suppress(asyncio.CancelledError):
                await loading
            await asyncio.to_thread(limiter.close)

    app = FastAPI(
        title="monoResMatch depth service",
        summary="Monocular depth (Tosi et al., CVPR 2019) from one image, on CPU with onnxruntime",
        version=package_version(),
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        # Starlette's slash redirect builds an absolute URL from the Host header (an open redirect): none at all
        redirect_slashes=False,
    )
    install_exception_handlers(app)
    app.include_router(routes_depth.router)
    app.include_router(routes_model.router)
    app.include_router(routes_ops.router)
    app.include_router(routes_v2.router)
    if settings.docs:
        install_docs(app)
    install_page(app)
    # Added last = outermost: metrics see every answer, including the body limit's early 413 and the
    # guard's 503 for requests cancelled at shutdown.
    app.add_middleware(
        BodySizeLimitMiddleware, max_bytes=settings.max_upload_bytes, timeout_s=settings.body_timeout_s
    )
    app.add_middleware(ResponseGuardMiddleware)
    app.add_middleware(MetricsMiddleware, metrics=metrics, static_paths=frozenset(app.openapi()["paths"]))
    app.add_middleware(RequestIdMiddleware)
    app.add_middleware(routes_v2.V2ErrorBodyMiddleware)
    return app
