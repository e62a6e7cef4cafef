"""POST /predict-length: the AIN's choice of transition length."""

from __future__ import annotations

from dmin.service.body import is_heavy, is_json, media_type, parse_body, unsupported_media_type
from dmin.service.deps import Authorized, PipelineDep, SettingsDep
from dmin.service.errors import ErrorResponse
from dmin.service.offload import run_cpu
from dmin.service.schemas import LengthRequest, LengthResponse
from fastapi import APIRouter, Request

router = APIRouter(tags=["interpolate"], dependencies=[Authorized])


@router.post(
    "/predict-length",
    response_model=LengthResponse,
    responses={c: {"model": ErrorResponse} for c in (400, 401, 413, 415, 422, 500, 503)},
    summary="How many frames the transition should have",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/LengthRequest"}}},
        }
    },
)
async def predict_length(request: Request, pipeline: PipelineDep, settings: SettingsDep) -> LengthResponse:
    """`{"before", "after"}` -> the most probable length and the probability of each class."""
    mt = media_type(request)
    if not is_json(mt):
        raise unsupported_media_type(mt, "application/json")
    req = await parse_body(request, LengthRequest, settings.max_json_depth)
    return await run_cpu(pipeline.predict_length, req.before, req.after, req.joint_map, req.up, heavy=is_heavy(request))
