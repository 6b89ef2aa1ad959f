"""GET /v1/model: what is being served and how."""

from __future__ import annotations

from fastapi import APIRouter
from pydantic import BaseModel

from service.http.deps import SessionDep, StateDep
from service.http.routes.ops import DetailResponse

router = APIRouter(tags=["model"])


class ModelResponse(BaseModel):
    model_id: str
    version: str
    trained: bool
    warning: str | None
    checkpoint_sha256: str
    net_height: int
    net_width: int
    flip: bool
    train_baseline_m: float
    train_focal_ratio: float
    opset: int
    metadata: dict[str, str]
    provider: str
    providers: list[str]
    precision: str
    threads: int
    load_s: float | None
    #: int8 models only (else None): how this CPU class relates to the one the int8 error was measured on
    #: (`checked`, `equivalent`, `unrecorded`; a `worse` model is refused at load), that class, and why
    int8_status: str | None = None
    int8_checked_on: str | None = None
    int8_reason: str | None = None


@router.get(
    "/v1/model",
    summary="The served model: its ONNX metadata, input resolution, execution providers and threads",
    responses={503: {"model": DetailResponse, "description": "model not ready"}},
)
async def model_info(session: SessionDep, state: StateDep) -> ModelResponse:
    info = session.info
    return ModelResponse(
        model_id=info.model_id,
        version=info.version,
        trained=info.trained,
        warning=info.warning,
        checkpoint_sha256=info.checkpoint_sha256,
        net_height=info.net_height,
        net_width=info.net_width,
        flip=info.flip,
        train_baseline_m=info.train_baseline_m,
        train_focal_ratio=info.train_focal_ratio,
        opset=info.opset,
        metadata=dict(info.metadata),
        provider=session.provider,
        providers=list(session.providers),
        precision=session.precision,
        threads=session.threads,
        load_s=state.load_s,
        int8_status=session.int8.status if session.int8 else None,
        int8_checked_on=session.int8.checked_on if session.int8 else None,
        int8_reason=session.int8.reason if session.int8 else None,
    )
