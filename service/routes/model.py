"""GET /model: what is being served, read from the ONNX artifacts' metadata."""

from __future__ import annotations

import dataclasses

from dmin.service.deps import Authorized, PipelineDep, SettingsDep
from dmin.service.errors import ErrorResponse
from dmin.service.schemas import ModelInfo
from fastapi import APIRouter

router = APIRouter(tags=["model"], dependencies=[Authorized])


@router.get(
    "/model",
    response_model=ModelInfo,
    responses={401: {"model": ErrorResponse}, 503: {"model": ErrorResponse}},
    summary="Model metadata: skeleton, canvas, AIN classes, licence, limits in force",
)
async def model(pipeline: PipelineDep, settings: SettingsDep) -> ModelInfo:
    eng = pipeline.engine
    assert eng is not None
    return ModelInfo(
        generator=eng.metadata["generator"],
        ain=eng.metadata["ain"],
        layout=dataclasses.asdict(eng.layout),
        classes=eng.classes,
        fps=eng.fps,
        limits={
            "max_body_bytes": settings.max_body_bytes,
            "max_json_depth": settings.max_json_depth,
            "max_frames": settings.max_frames,
            "max_joints": settings.max_joints,
            "max_gap": pipeline.max_gap,
            "max_batch_items": settings.max_batch_items,
            "max_benchmark_runs": settings.max_benchmark_runs,
        },
    )
