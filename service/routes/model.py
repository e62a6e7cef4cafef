"""GET /model: what is being served, read from the ONNX artifacts' metadata."""

from __future__ import annotations

import dataclasses
import re
from pathlib import PureWindowsPath
from typing import Any

from dmin.service.deps import Authorized, PipelineDep, SettingsDep
from dmin.service.errors import ErrorResponse
from dmin.service.schemas import ModelInfo
from fastapi import APIRouter

router = APIRouter(tags=["model"], dependencies=[Authorized])


# An absolute path of this machine (or of the one that trained the model: the training config
# in the ONNX metadata holds its cache and output folders): POSIX, home, drive or UNC.
_ABSOLUTE = re.compile(r"(?:/|~|[A-Za-z]:[\\/]|\\\\)")


def without_paths(obj: Any) -> Any:
    """``obj`` with every absolute path replaced by its last component (a file or folder name,
    which is what tells one export from another), so that /model shows no host's layout."""
    if isinstance(obj, dict):
        return {k: without_paths(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [without_paths(v) for v in obj]
    if isinstance(obj, str) and _ABSOLUTE.match(obj):
        # PureWindowsPath splits on both separators; a trailing one leaves the name intact.
        return PureWindowsPath(obj.rstrip("/\\")).name or obj[:1]
    return obj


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
        generator=without_paths(eng.metadata["generator"]),
        ain=without_paths(eng.metadata["ain"]),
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
            "max_benchmark_work": settings.max_benchmark_work,
            "max_work": settings.max_work,
            "max_batch_work": settings.max_batch_work,
            "max_output": settings.max_output,
        },
    )
