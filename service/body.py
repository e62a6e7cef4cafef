"""Request bodies read by hand: nesting depth is checked *before* any JSON parser runs, and one
route takes either JSON or multipart/form-data.

The depth check strips string literals with one regex and takes a cumulative sum over the
remaining brackets in numpy, so that it costs microseconds on a typical body and stays linear on
a 16 MB hostile one (a Python loop over the bytes would take seconds).
"""

from __future__ import annotations

import json
import re
from typing import Any, TypeVar

import numpy as np
from fastapi import Request
from pydantic import BaseModel, ValidationError

from service.errors import APIError, from_validation_error

M = TypeVar("M", bound=BaseModel)

# A JSON string: quote, then runs of plain characters or escapes (unrolled, so no backtracking).
_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"', re.S)
_DELTA = np.zeros(256, dtype=np.int8)
_DELTA[ord("[")] = _DELTA[ord("{")] = 1
_DELTA[ord("]")] = _DELTA[ord("}")] = -1
_BRACKETS = re.compile(rb"[\[\]{}]")


def json_depth(body: bytes) -> int:
    """The maximum nesting depth of arrays and objects in a JSON text (strings ignored)."""
    if not _BRACKETS.search(body):
        return 0
    stripped = _STRING.sub(b'""', body)
    delta = _DELTA[np.frombuffer(stripped, dtype=np.uint8)]
    nz = delta[delta != 0]
    if nz.size == 0:
        return 0
    return int(np.cumsum(nz, dtype=np.int64).max())


def check_depth(body: bytes, limit: int) -> None:
    depth = json_depth(body)
    if depth > limit:
        raise APIError(400, "json_too_deep", f"JSON nesting depth {depth} exceeds the limit of {limit} (DMIN_MAX_JSON_DEPTH)",
                       {"depth": depth, "limit": limit})


def parse_model(body: bytes, model: type[M], depth_limit: int) -> M:
    """Bytes -> a validated model; 400 for bad JSON or depth, 422 for a wrong shape."""
    if not body.strip():
        raise APIError(400, "empty_body", "the request body is empty; send a JSON object")
    check_depth(body, depth_limit)
    try:
        return model.model_validate_json(body)
    except ValidationError as exc:
        raise from_validation_error(exc) from None


def load_json(body: bytes, depth_limit: int) -> Any:
    """Bytes -> Python objects, with the depth check first."""
    if not body.strip():
        raise APIError(400, "empty_body", "the request body is empty; send a JSON object")
    check_depth(body, depth_limit)
    try:
        return json.loads(body)
    except (ValueError, RecursionError) as exc:
        raise APIError(400, "malformed_json", f"request body is not valid JSON: {exc}") from None


def validate(obj: Any, model: type[M], loc: tuple[str, ...] = ("body",)) -> M:
    try:
        return model.model_validate(obj)
    except ValidationError as exc:
        raise from_validation_error(exc, loc) from None


def media_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";", 1)[0].strip().lower()


def is_json(mt: str) -> bool:
    return mt == "application/json" or mt.endswith("+json") or mt == ""


_FORM_FIELDS = ("frames", "method", "ik", "output", "include_context", "joint_map")


async def read_interpolate_form(request: Request, model: type[M], depth_limit: int, max_part: int) -> M:
    """multipart/form-data: files (or text fields) ``before`` and ``after`` holding BVH text, and
    the options as fields; ``joint_map`` is a JSON object in a field."""
    async with request.form(max_files=4, max_fields=32, max_part_size=max_part) as form:
        obj: dict[str, Any] = {}
        for key in ("before", "after"):
            part = form.get(key)
            if part is None:
                raise APIError(422, "validation_error", f"multipart body needs a '{key}' part (a BVH file)",
                               [{"loc": ["body", key], "msg": "Field required", "type": "missing"}])
            raw = await part.read() if hasattr(part, "read") else str(part).encode()
            try:
                text = raw.decode("utf-8-sig") if isinstance(raw, bytes) else raw
            except UnicodeDecodeError:
                raise APIError(422, "invalid_bvh", f"{key}: the file is not UTF-8 text", {"clip": key}) from None
            obj[key] = {"bvh": text}
        unknown = sorted(set(form.keys()) - {"before", "after", *_FORM_FIELDS})
        if unknown:
            raise APIError(422, "validation_error", f"unknown form fields: {unknown}",
                           [{"loc": ["body", k], "msg": "Extra inputs are not permitted", "type": "extra_forbidden"} for k in unknown])
        for key in _FORM_FIELDS:
            v = form.get(key)
            if v is None or not isinstance(v, str):
                continue
            v = v.strip()
            if key == "frames" and v.lower() in ("", "null", "none", "auto"):
                continue
            if key == "joint_map":
                if v:
                    obj[key] = load_json(v.encode(), depth_limit)
                continue
            obj[key] = v
    return validate(obj, model)
