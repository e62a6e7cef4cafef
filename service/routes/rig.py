"""POST /rig: how the service would map one clip's rig onto the model, without interpolating.

The answer comes from the code the transitions use (service.clips for parsing and the exact
skeleton match, service.rigs for the plan and the fit), so what a user checks here is what
``POST /interpolate`` will do with that rig.
"""

from __future__ import annotations

from typing import Any, Literal

from dmin.service import rigs
from dmin.service.body import is_heavy, is_json, media_type, parse_body, unsupported_media_type
from dmin.service.clips import parse_clip
from dmin.service.deps import Authorized, PipelineDep, SettingsDep
from dmin.service.errors import APIError, ErrorResponse
from dmin.service.offload import run_cpu
from dmin.service.pipeline import Pipeline
from dmin.service.schemas import BVHClip, JSONClip, UpAxis
from fastapi import APIRouter, Request
from pydantic import BaseModel, ConfigDict, Field

router = APIRouter(tags=["rig"], dependencies=[Authorized])


class RigRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    clip: BVHClip | JSONClip = Field(description="one clip of the rig (BVH text or the JSON clip form)")
    joint_map: dict[str, str] | None = Field(
        None, description="{clip joint: model joint}: overrides the rig recognition for those joints (may be partial)"
    )
    up: UpAxis = Field("auto", description="the clip's up axis; auto: found from the clip (head above feet)")


class RigResponse(BaseModel):
    kind: Literal["native", "retarget"] = Field(
        description="native: the model's own skeleton and zero pose (joints reordered and scaled); "
        "retarget: any other humanoid rig, transferred through the bone directions of the key frames"
    )
    joints: dict[str, str] = Field(description="{clip joint: model joint} for the clip joints the model reads")
    roles: dict[str, str] = Field(description="{body role (hips, upper_leg_l, ...): clip joint}")
    carried: list[str] = Field(
        description="clip joints no model joint maps to: kept in the output, their local rotations "
        "interpolated between the key frames"
    )
    missing: list[str] = Field(
        description="model joints the clip lacks: the model gets a neutral pose there, the answer never has them"
    )
    up: str = Field(description="the clip's up axis as used (y, -y, z, -z, x, -x)")
    scale: float | None = Field(description="clip units -> model units (by leg length)")
    fps: float = Field(description="the clip's frame rate")
    frames: int = Field(description="the clip's frame count")
    model_fps: float = Field(description="the model's frame rate; other rates are resampled")
    supported: bool = Field(description="whether method 'dmin' runs on clips of this rig at this frame rate")
    reason: str | None = Field(None, description="why not, when supported is false")


def _request_schema() -> dict[str, Any]:
    # Inline: the app registers the hand-parsed bodies of its own routes in the components, and
    # BVHClip, the one model this body refers to, is among them (InterpolateRequest's).
    js = RigRequest.model_json_schema(ref_template="#/components/schemas/{model}")
    js.pop("$defs", None)
    return js


@router.post(
    "/rig",
    response_model=RigResponse,
    responses={c: {"model": ErrorResponse} for c in (400, 401, 413, 415, 422, 500, 503)},
    summary="The mapping of a clip's rig onto the model's skeleton",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": _request_schema()}},
        }
    },
)
async def rig(request: Request, pipeline: PipelineDep, settings: SettingsDep) -> RigResponse:
    """`{"clip", "joint_map"?, "up"?}` -> which clip joint plays which model joint, the joints
    carried through, the model joints the clip lacks, the up axis, the scale and the frame rate."""
    mt = media_type(request)
    if not is_json(mt):
        raise unsupported_media_type(mt, "application/json")
    req = await parse_body(request, RigRequest, settings.max_json_depth)
    return await run_cpu(inspect_rig, pipeline, req, heavy=is_heavy(request))


def inspect_rig(pipeline: Pipeline, req: RigRequest) -> RigResponse:
    """The plan and fit that a transition on this clip's rig would use (see ``Pipeline._match``)."""
    if pipeline.engine is None:
        raise APIError(503, "model_unavailable", "no model is loaded; the rig mapping is onto the model's skeleton")
    m = parse_clip(req.clip, "clip", pipeline.limits)
    lay = pipeline.engine.layout
    p = rigs.plan_clip(m, lay, req.joint_map, None if req.up == "auto" else req.up)
    retarget = None
    if p.kind == "retarget":
        # The fit of a transition is made on the last before-frame; with the clip on both sides
        # of a gap that is this clip's last frame.
        retarget = rigs.context(p, m, m, pipeline.context, pipeline.model_fps).retarget
    out: dict[str, Any] = rigs.describe(p, m, m.fps, retarget)
    reason = _unsupported(m.fps, pipeline.model_fps)
    return RigResponse(
        **out, frames=m.num_frames, model_fps=pipeline.model_fps, supported=reason is None, reason=reason
    )


def _unsupported(fps: float, model_fps: float) -> str | None:
    # A rate out of range still has a mapping worth showing: the answer says so instead of a 422.
    if rigs.same_rate(fps, model_fps):
        return None
    try:
        rigs.check_fps(fps)
    except APIError as err:
        return f"{err.code}: {err.message}"
    return None
