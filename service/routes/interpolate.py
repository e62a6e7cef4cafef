"""POST /interpolate (JSON or multipart) and POST /interpolate/batch."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
from dmin.service.body import (
    OFF_LOOP_FROM,
    is_heavy,
    is_json,
    load_body,
    media_type,
    parse_body,
    read_interpolate_form,
    unsupported_media_type,
    validate,
)
from dmin.service.deps import Authorized, PipelineDep, SettingsDep, State
from dmin.service.errors import APIError, ErrorResponse, request_id_of
from dmin.service.jsonio import JSONBytes, dumps, dumps_sliced
from dmin.service.offload import run_cpu
from dmin.service.respond import Answer
from dmin.service.runner import InternalError
from dmin.service.schemas import BatchResponse, InterpolateRequest, InterpolateResponse, Timing
from fastapi import APIRouter, Request, Response

log = logging.getLogger(__name__)

router = APIRouter(tags=["interpolate"], dependencies=[Authorized])

_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorResponse} for code in (400, 401, 413, 415, 422, 500, 503)
}

_FORM_SCHEMA = {
    "type": "object",
    "required": ["before", "after"],
    "properties": {
        "before": {"type": "string", "format": "binary", "description": "BVH file before the gap"},
        "after": {"type": "string", "format": "binary", "description": "BVH file after the gap"},
        "frames": {"type": "integer", "minimum": 1},
        "method": {"type": "string", "enum": ["dmin", "slerp"], "default": "dmin"},
        "ik": {"type": "boolean", "default": True},
        "output": {"type": "string", "enum": ["json", "bvh"], "default": "json"},
        "include_context": {"type": "boolean", "default": False},
        "joint_map": {"type": "string", "description": "JSON object {clip joint name: model joint name}"},
        "self_check": {"type": "boolean", "default": True},
    },
}


def _count(state: Any, resp: Answer) -> None:
    state.metrics.transitions.labels(resp.method, resp.frames_source).inc()
    if resp.self_check is not None:
        state.metrics.self_checks.labels(resp.self_check.method).inc()


@router.post(
    "/interpolate",
    response_model=InterpolateResponse,
    responses=_ERRORS,
    summary="Generate the transition between two clips",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {"schema": {"$ref": "#/components/schemas/InterpolateRequest"}},
                "multipart/form-data": {"schema": _FORM_SCHEMA},
            },
        }
    },
)
async def interpolate(
    request: Request, pipeline: PipelineDep, settings: SettingsDep, state: State
) -> Response:
    """The transition starts after the last frame of `before` and ends before the first frame of
    `after` (neither key frame is repeated). Send JSON, or multipart/form-data with files
    `before` and `after` (`curl -F before=@a.bvh -F after=@b.bvh`) and the options as fields."""
    mt = media_type(request)
    if mt == "multipart/form-data":
        req = await read_interpolate_form(
            request, InterpolateRequest, settings.max_json_depth, settings.max_body_bytes
        )
    elif is_json(mt):
        req = await parse_body(request, InterpolateRequest, settings.max_json_depth)
    else:
        raise unsupported_media_type(mt, "application/json or multipart/form-data")
    # Concurrent requests are micro-batched; the CPU work runs in a worker thread, off the event
    # loop, so /health and other requests keep being served meanwhile.
    heavy = is_heavy(request)
    out = (
        await state.batcher.submit(req, heavy) if state.batcher is not None else pipeline.interpolate_batch([req])[0]
    )
    if isinstance(out, InternalError):
        raise out.original  # a 500 with the request id (service.middleware)
    if isinstance(out, Exception):
        raise out
    _count(state, out)
    if not _large(out):
        return JSONBytes(dumps(out))
    # A large response is serialised off the event loop, as its request was parsed.
    return JSONBytes(await run_cpu(dumps_sliced, out, heavy=heavy))


def _large(out: Answer) -> bool:
    """Whether a response's JSON is about body.OFF_LOOP_FROM bytes or more (a rotation's four
    numbers are some 40 bytes of it)."""
    return 40 * np.size(out.transition.rotations) // 4 >= OFF_LOOP_FROM or len(out.bvh or "") >= OFF_LOOP_FROM


@router.post(
    "/interpolate/batch",
    response_model=BatchResponse,
    responses=_ERRORS,
    summary="Many transitions through one batched forward pass",
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/BatchRequest"}}},
        }
    },
)
async def interpolate_batch(
    request: Request, pipeline: PipelineDep, settings: SettingsDep, state: State
) -> Response:
    """`{"items": [<interpolate body>, ...]}` -> `{"results": [...]}` in the same order. An item
    that fails (bad clip, unknown skeleton...) gets `{"error": {...}}` in its slot; the others
    still run."""
    mt = media_type(request)
    if not is_json(mt):
        raise unsupported_media_type(mt, "application/json")
    obj = await load_body(request, settings.max_json_depth)
    if not isinstance(obj, dict) or set(obj) != {"items"} or not isinstance(obj["items"], list):
        raise APIError(
            422,
            "validation_error",
            'the batch body is {"items": [<interpolate body>, ...]}',
            [
                {
                    "loc": ["body", "items"],
                    "msg": "a list of interpolate bodies is required",
                    "type": "missing",
                }
            ],
        )
    raw = obj["items"]
    if not raw:
        raise APIError(
            422,
            "validation_error",
            "items is empty",
            [{"loc": ["body", "items"], "msg": "empty", "type": "too_short"}],
        )
    if len(raw) > settings.max_batch_items:
        raise APIError(
            422,
            "too_many_items",
            f"{len(raw)} items, more than the limit of {settings.max_batch_items} (DMIN_MAX_BATCH_ITEMS)",
            {"items": len(raw), "limit": settings.max_batch_items},
        )
    reqs: list[InterpolateRequest | APIError] = []
    for i, item in enumerate(raw):
        try:
            reqs.append(validate(item, InterpolateRequest, ("body", "items", str(i))))
        except APIError as exc:
            reqs.append(exc)
    valid = [r for r in reqs if isinstance(r, InterpolateRequest)]

    # Each transition is serialised as soon as its chunk is done, in the pipeline's thread, while
    # the next chunk's forward pass runs (Pipeline.interpolate_batch's on_result).
    encoded: dict[int, bytes] = {}

    def ready(k: int, o: Answer | Exception) -> None:
        if not isinstance(o, Exception):
            encoded[k] = dumps_sliced(o) if _large(o) else dumps(o)

    def run() -> tuple[list[Any], float]:
        import time

        t0 = time.perf_counter()
        out = pipeline.interpolate_batch(valid, batch_request=True, on_result=ready) if valid else []
        return out, 1000.0 * (time.perf_counter() - t0)

    outs, total = await run_cpu(run, heavy=is_heavy(request))
    it = iter(enumerate(outs))
    rid = request_id_of(request)
    results: list[bytes] = []
    for r in reqs:
        k, o = next(it) if isinstance(r, InterpolateRequest) else (-1, r)
        if isinstance(o, InternalError):
            log.error("batch item failed request_id=%s: %r", rid, o.original)
            results.append(
                dumps(
                    APIError(
                        500,
                        "internal_error",
                        "internal server error in this item; quote the request id",
                        {"request_id": rid},
                    ).content(rid)
                )
            )
        elif isinstance(o, APIError):
            state.metrics.errors.labels(o.code).inc()
            results.append(dumps(o.content(rid)))
        else:
            _count(state, o)
            results.append(encoded[k] if k in encoded else dumps(o))
    timing = dumps(Timing(total=round(total, 3)).model_dump())
    # Joins, not +: the body is megabytes, and each + would copy it again.
    return JSONBytes(b"".join((b'{"results":[', b",".join(results), b'],"timing_ms":', timing, b"}")))
