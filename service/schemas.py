"""Request and response models: they validate the bodies and make the OpenAPI page meaningful."""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from service.errors import ErrorBody


class BVHClip(BaseModel):
    """A clip as BVH text."""

    model_config = ConfigDict(extra="forbid")
    bvh: str = Field(description="the whole BVH file (HIERARCHY and MOTION)")


# The JSON clip form (docs/clip-format.md) is validated by motion.clipjson, which owns it; here it
# is an object that is not ``{"bvh": ...}``.
JSONClip = dict[str, Any]


class InterpolateRequest(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [{"before": {"bvh": "HIERARCHY ..."}, "after": {"bvh": "HIERARCHY ..."}, "frames": 30,
                          "method": "dmin", "ik": True, "output": "json"}]
        },
    )

    before: BVHClip | JSONClip = Field(description="the clip before the gap; the transition starts after its last frame")
    after: BVHClip | JSONClip = Field(description="the clip after the gap; the transition ends before its first frame")
    frames: int | None = Field(None, ge=1, description="transition length in frames; null: the AIN chooses")
    method: Literal["dmin", "slerp"] = Field("dmin", description="dmin: the generator; slerp: the Interp baseline (any skeleton)")
    ik: bool = Field(True, description="fix the legs with CCD IK towards the generator's predicted foot positions")
    output: Literal["json", "bvh"] = Field("json", description="bvh: also return the result as BVH text")
    include_context: bool = Field(False, description="with output bvh: the BVH holds before + transition + after")
    joint_map: dict[str, str] | None = Field(None, description="rename the clip's joints {clip name: model name}")


class Transition(BaseModel):
    root_positions: list[list[float]] = Field(description="(n, 3) world position of the root (trajectory) joint")
    rotations: list[list[list[float]]] = Field(description="(n, J, 4) local rotations, unit quaternions (w, x, y, z)")


class Timing(BaseModel):
    model_config = ConfigDict(extra="allow")
    parse: float = 0.0
    ain: float = 0.0
    generator: float = 0.0
    ik: float = 0.0
    total: float = 0.0


class InterpolateResponse(BaseModel):
    frames: int = Field(description="transition length n")
    frames_source: Literal["request", "ain"]
    method: Literal["dmin", "slerp"]
    fps: float
    joints: list[str] = Field(description="joint names of the before clip, in its order")
    root_joint: str = Field(description="the joint whose positions are root_positions")
    ik_applied: bool
    transition: Transition
    bvh: str | None = Field(None, description="with output bvh: the result in the before clip's skeleton")
    timing_ms: Timing


class ItemError(BaseModel):
    error: ErrorBody


class BatchRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    items: list[InterpolateRequest] = Field(description="transitions; all run through one batched forward pass")


class BatchResponse(BaseModel):
    results: list[InterpolateResponse | ItemError] = Field(description="one per item, in order; a failed item has an error")
    timing_ms: Timing


class LengthRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    before: BVHClip | JSONClip
    after: BVHClip | JSONClip
    joint_map: dict[str, str] | None = None


class LengthResponse(BaseModel):
    frames: int = Field(description="the most probable transition length")
    classes: list[int] = Field(description="the frame counts the AIN chooses between")
    probabilities: list[float]


class Health(BaseModel):
    status: Literal["ok"] = "ok"


class Ready(BaseModel):
    ready: bool
    detail: str | None = None


class ModelInfo(BaseModel):
    generator: dict[str, Any] = Field(description="path, inputs, outputs and metadata of the generator")
    ain: dict[str, Any]
    layout: dict[str, Any] = Field(description="dmin.layout: skeleton, roles, canvas")
    classes: list[int]
    fps: float
    limits: dict[str, Any]


class StageStats(BaseModel):
    p50: float
    p95: float
    p99: float
    mean: float


class BenchmarkResult(BaseModel):
    runs: int
    frames: list[int]
    clip_pair: list[str]
    ms: dict[str, dict[str, StageStats]] = Field(description="{frames: {stage: stats}} in milliseconds")
