"""Operations routes: liveness, readiness, Prometheus metrics."""

from __future__ import annotations

from fastapi import APIRouter, Response
from pydantic import BaseModel

from service.http.deps import MetricsDep, StateDep

router = APIRouter(tags=["operations"])


class StatusResponse(BaseModel):
    status: str


class DetailResponse(BaseModel):
    detail: str


@router.get("/healthz", summary="Liveness: the process answers")
async def healthz() -> StatusResponse:
    return StatusResponse(status="alive")


@router.get(
    "/readyz",
    summary="Readiness: 200 once the model is loaded and warmed up, else 503 with the reason",
    responses={503: {"model": DetailResponse, "description": "loading, warming up, or failed to load"}},
)
async def readyz(state: StateDep) -> StatusResponse:
    if state.session is None:
        raise state.not_ready()
    return StatusResponse(status="ready")


@router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}}},
)
async def metrics(service_metrics: MetricsDep) -> Response:
    return Response(service_metrics.render(), media_type=service_metrics.content_type)
