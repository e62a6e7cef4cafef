"""GET /health (liveness) and GET /ready (models loaded and warmed up). No token needed."""

from __future__ import annotations

from dmin.service.deps import State
from dmin.service.schemas import Health, Ready
from fastapi import APIRouter
from fastapi.responses import JSONResponse

router = APIRouter(tags=["health"])


@router.get("/health", response_model=Health, summary="Liveness: the process serves requests")
async def health() -> Health:
    return Health()


@router.get(
    "/ready",
    response_model=Ready,
    responses={503: {"model": Ready}},
    summary="Readiness: 200 once the models are loaded and one warm-up inference passed",
)
async def ready(state: State) -> Ready | JSONResponse:
    if state.ready:
        return Ready(ready=True)
    detail = state.load_error or "loading models / warming up"
    return JSONResponse(Ready(ready=False, detail=detail).model_dump(), status_code=503)
