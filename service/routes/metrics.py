"""GET /metrics: Prometheus exposition of the app's registry."""

from __future__ import annotations

from dmin.service.deps import Authorized, State
from fastapi import APIRouter
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

router = APIRouter(tags=["model"], dependencies=[Authorized])


@router.get(
    "/metrics",
    response_class=Response,
    summary="Prometheus metrics: requests, latency, generator forward time",
    responses={200: {"content": {"text/plain": {}}}},
)
async def metrics(state: State) -> Response:
    return Response(generate_latest(state.metrics.registry), media_type=CONTENT_TYPE_LATEST)
