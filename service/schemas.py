"""Request and response models: they validate the bodies and make the OpenAPI page meaningful."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from dmin.service.errors import ErrorBody
from pydantic import BaseModel, ConfigDict, Field, WithJsonSchema


class BVHClip(BaseModel):
    """A clip as BVH text."""

    model_config = ConfigDict(extra="forbid")
    bvh: str = Field(description="the whole BVH file (HIERARCHY and MOTION)")


_CLIP_FORM_SCHEMA: dict[str, Any] = {
    "title": "JSONClip",
    "description": "The JSON clip form (docs/clip-format.md), validated by motion.clipjson.",
    "type": "object",
    "required": ["skeleton", "fps", "root_positions", "rotations"],
    "properties": {
        "skeleton": {
            "type": "object",
            "properties": {
                "joints": {
                    "type": "array",
                    "items": {
                        "type": "object",
                        "required": ["name", "parent", "offset"],
                        "properties": {
                            "name": {"type": "string"},
                            "parent": {"type": ["string", "null"]},
                            "offset": {
                                "type": "array",
                                "items": {"type": "number"},
                                "minItems": 3,
                                "maxItems": 3,
                            },
                            "channels": {"type": "array", "items": {"type": "string"}},
                        },
                    },
                }
            },
        },
        "fps": {"type": "number", "exclusiveMinimum": 0},
        "root_positions": {
            "type": "array",
            "description": "(F, 3) local position of the hierarchy root",
            "items": {"type": "array", "items": {"type": "number"}},
        },
        "rotations": {
            "type": "array",
            "description": "(F, J, 4) local unit quaternions (w, x, y, z)",
            "items": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}},
        },
        "joint_positions": {
            "type": "object",
            "description": "{joint: (F, 3)} position channels of non-root joints",
            "additionalProperties": {
                "type": "array",
                "items": {"type": "array", "items": {"type": "number"}},
            },
        },
        "end_sites": {
            "type": "object",
            "additionalProperties": {"type": "array", "items": {"type": "number"}},
        },
    },
}

# The JSON clip form is validated by motion.clipjson, which owns it (and reports the JSON path of
# a bad value); pydantic only checks that it is an object, and documents it.
JSONClip = Annotated[dict[str, Any], WithJsonSchema(_CLIP_FORM_SCHEMA)]


UpAxis = Literal["auto", "y", "-y", "z", "-z", "x", "-x"]


class Key(BaseModel):
    """A known pose inside the transition: frame ``frame`` (1..n) of the answer is this pose."""

    model_config = ConfigDict(extra="forbid")
    frame: Annotated[int, Field(strict=True, ge=1)] = Field(description="frame of the transition, 1..n (the clip's frame rate)")
    bvh: str | None = Field(None, description="the pose as one BVH frame line in the before clip's channel layout (BVH clips)")
    rotations: list[list[float]] | None = Field(None, description="(J, 4) local unit quaternions (w, x, y, z), the clip's joints")
    root_position: list[float] | None = Field(None, description="(3,) local position of the hierarchy root (with rotations)")
    joint_positions: dict[str, list[float]] | None = Field(
        None, description="{joint: (3,)} position channels of other joints (with rotations; default: the before clip's last frame)"
    )


class PathPoint(BaseModel):
    model_config = ConfigDict(extra="forbid")
    frame: Annotated[int, Field(strict=True, ge=1)] = Field(description="frame of the transition, 1..n")
    position: list[float] = Field(description="(3,) world position of the trajectory joint (the response's trajectory)")


class RootPath(BaseModel):
    """World positions of the trajectory joint for some or all transition frames."""

    model_config = ConfigDict(extra="forbid")
    points: list[PathPoint] = Field(min_length=1, description="the path, one point per frame it names")
    weight: Annotated[float, Field(ge=0.0, le=1.0)] = Field(
        1.0,
        description="1: the model is given the path and the root passes through every point; less: the root the "
        "model generates without it (slerp: the interpolation) moves that share of the way to each point",
    )


class InterpolateRequest(BaseModel):
    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "before": {"bvh": "HIERARCHY ..."},
                    "after": {"bvh": "HIERARCHY ..."},
                    "frames": 30,
                    "method": "dmin",
                    "ik": True,
                    "output": "json",
                }
            ]
        },
    )

    before: BVHClip | JSONClip = Field(
        description="the clip before the gap; the transition starts after its last frame"
    )
    after: BVHClip | JSONClip = Field(
        description="the clip after the gap; the transition ends before its first frame"
    )
    # Strict: lax mode reads true as 1 and "30" as 30 (the clip form refuses strings too).
    frames: Annotated[int, Field(strict=True, ge=1)] | None = Field(
        None, description="transition length in frames; null: the AIN chooses"
    )
    method: Literal["dmin", "slerp"] = Field(
        "dmin", description="dmin: the generator; slerp: the Interp baseline (any skeleton)"
    )
    ik: bool = Field(
        True, description="fix the legs with CCD IK towards the generator's predicted foot positions"
    )
    output: Literal["json", "bvh"] = Field("json", description="bvh: also return the result as BVH text")
    include_context: bool = Field(
        False, description="with output bvh: the BVH holds before + transition + after"
    )
    joint_map: dict[str, str] | None = Field(
        None,
        description="{clip joint: model joint}: overrides the rig recognition for those joints (may be partial)",
    )
    up: UpAxis = Field("auto", description="the clip's up axis; auto: found from the clip (head above feet)")
    keys: list[Key] | None = Field(
        None, description="known poses inside the transition (needs frames): the answer passes exactly through each"
    )
    root_path: RootPath | None = Field(None, description="a path for the trajectory joint to follow (needs frames)")
    self_check: bool = Field(
        True,
        description="with method dmin: where a clip is long enough, fill a known gap of the same length "
        "inside it both ways and answer with slerp when it did better there (no keys or root path)",
    )


class Transition(BaseModel):
    """The transition frames with the fields of the JSON clip form: add the before clip's
    ``skeleton`` and ``fps`` and it is a clip (docs/clip-format.md)."""

    root_positions: list[list[float]] = Field(
        description="(n, 3) local position of the hierarchy root (joint 0)"
    )
    rotations: list[list[list[float]]] = Field(
        description="(n, J, 4) local rotations, unit quaternions (w, x, y, z)"
    )
    joint_positions: dict[str, list[list[float]]] = Field(
        default_factory=dict,
        description="{joint: (n, 3)} local positions of the other joints whose positions "
        "differ from their OFFSET (Bandai: Hips, the trajectory)",
    )
    trajectory: list[list[float]] = Field(
        description="(n, 3) world position of the trajectory joint (trajectory_joint)"
    )


class Timing(BaseModel):
    model_config = ConfigDict(extra="allow")
    parse: float = 0.0
    ain: float = 0.0
    generator: float = 0.0
    ik: float = 0.0
    total: float = 0.0


class SelfCheck(BaseModel):
    """What the self-check found on the known gaps inside the clips (docs/service.md)."""

    method: Literal["dmin", "slerp", "base"] = Field(
        description="what the answer is: the generator's, the interpolation's, or (a still pair) the generator's base"
    )
    dmin_error: float = Field(description="the generator's mean joint-position error there, in the clip's units")
    slerp_error: float = Field(description="the interpolation's, the same way")
    base_error: float | None = Field(
        description="the base's, the same way; null where it was no candidate (a pair that moves)"
    )
    stretches: int = Field(description="the known gaps it was measured on: 2, or 1 where only one clip was long enough")


class InterpolateResponse(BaseModel):
    frames: int = Field(description="transition length n")
    frames_source: Literal["request", "ain"]
    method: Literal["dmin", "slerp"]
    fps: float
    joints: list[str] = Field(description="joint names of the before clip, in its order")
    trajectory_joint: str = Field(
        description="the joint whose world positions are transition.trajectory "
        "(the first joint whose position channels move; Bandai: Hips)"
    )
    ik_applied: bool
    self_check: SelfCheck | None = Field(
        None, description="null: not run (method slerp, keys or a root path, both clips too short, self_check false)"
    )
    transition: Transition
    bvh: str | None = Field(None, description="with output bvh: the result in the before clip's skeleton")
    timing_ms: Timing


class ItemError(BaseModel):
    error: ErrorBody


class BatchRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    items: list[InterpolateRequest] = Field(
        description="transitions; all run through one batched forward pass"
    )


class BatchResponse(BaseModel):
    results: list[InterpolateResponse | ItemError] = Field(
        description="one per item, in order; a failed item has an error"
    )
    timing_ms: Timing


class LengthRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    before: BVHClip | JSONClip
    after: BVHClip | JSONClip
    joint_map: dict[str, str] | None = None
    up: UpAxis = "auto"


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
