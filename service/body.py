"""Request bodies read by hand: nesting depth is checked before a recursive parser runs, and one
route takes either JSON or multipart/form-data.

The depth check is a few numpy passes over the bytes (strings found from their unescaped
quotes, then a cumulative sum over the brackets outside them): linear at C speed on a 16 MB
hostile body, where a Python loop over the bytes would take seconds. Pydantic's parser
always gets it first. orjson (:func:`load_json`, the batch route) refuses nesting deeper than
1024 by itself, without recursing on the C stack, so a body of a megabyte or more is parsed
first and its containers counted instead, which is cheaper for a batch of BVH texts.
"""

from __future__ import annotations

import re
from typing import Any, TypeVar

import numpy as np
from dmin.motion import jit
from dmin.service import fast_body
from dmin.service.errors import APIError, from_validation_error
from dmin.service.offload import HEAVY_FROM, run_cpu
from fastapi import Request
from orjson import loads as _loads
from pydantic import BaseModel, ValidationError
from starlette.datastructures import FormData
from starlette.formparsers import MultiPartException, MultiPartParser

M = TypeVar("M", bound=BaseModel)


_DELTA = np.zeros(256, dtype=np.int8)
_DELTA[ord("[")] = _DELTA[ord("{")] = 1
_DELTA[ord("]")] = _DELTA[ord("}")] = -1
_KEEP = b'[]{}"'
_DROP = bytes(c for c in range(256) if c not in _KEEP)


def _hides_quotes(body: bytes) -> bool:
    """Whether an escape could hide a quote: ``\\\\`` or ``\\"`` somewhere (not ``\\n``,
    ``\\t``, the escapes a BVH in JSON is full of). Looking at the byte after each backslash
    in numpy beats searching for the two-byte needles with ``bytes.find``."""
    a = np.frombuffer(body, dtype=np.uint8)
    after = a[np.flatnonzero(a[:-1] == 92) + 1]
    return bool(((after == 92) | (after == 34)).any())


def json_depth(body: bytes) -> int:
    """The maximum nesting depth of arrays and objects in a JSON text (brackets inside strings
    ignored). Escapes are blanked first (``\\\\`` then ``\\"``, left to right as JSON reads
    them), so that every quote left opens or closes a string; then only brackets and quotes are
    kept (``bytes.translate``, C speed: a typical body keeps a few dozen bytes of its 100 kB),
    and a bracket counts when an even number of quotes precede it. With the compiled kernels on,
    :func:`dmin.service.fast_body.depth` reads the bytes once instead, with the GIL released."""
    if jit.ENABLED:
        return int(fast_body.depth(np.frombuffer(body, dtype=np.uint8), fast_body.KINDS))
    if b"\\" in body and _hides_quotes(body):
        body = body.replace(b"\\\\", b"__").replace(b'\\"', b"__")
    # In slices: one translate of a whole large body would hold the GIL for its length.
    step = 1 << 18
    kept = b"".join(body[i : i + step].translate(None, _DROP) for i in range(0, len(body), step))
    a = np.frombuffer(kept, dtype=np.uint8)
    if a.size == 0:
        return 0
    quote = a == 34
    outside = (np.cumsum(quote) % 2 == 0) & ~quote
    delta = _DELTA[a] * outside
    return max(int(np.cumsum(delta, dtype=np.int64).max()), 0)


def check_depth(body: bytes, limit: int) -> None:
    depth = json_depth(body)
    if depth > limit:
        raise APIError(
            400,
            "json_too_deep",
            f"JSON nesting depth {depth} exceeds the limit of {limit} (DMIN_MAX_JSON_DEPTH)",
            {"depth": depth, "limit": limit},
        )


_BOM = b"\xef\xbb\xbf"


def _without_bom(body: bytes) -> bytes:
    """A UTF-8 byte order mark at the start is dropped, as the BVH reader drops it: editors on
    Windows write one, and no JSON parser here accepts it."""
    return body[3:] if body.startswith(_BOM) else body


def parse_model(body: bytes, model: type[M], depth_limit: int) -> M:
    """Bytes -> a validated model; 400 for bad JSON or depth, 422 for a wrong shape."""
    body = _without_bom(body)
    if not body.strip():
        raise APIError(400, "empty_body", "the request body is empty; send a JSON object")
    check_depth(body, depth_limit)
    try:
        return model.model_validate_json(body)
    except ValidationError as exc:
        raise from_validation_error(exc) from None


# Bodies up to this size get the byte-level depth check before parsing; larger ones are parsed
# first (orjson refuses nesting deeper than 1024 by itself, without deep recursion) and their
# parsed containers counted, which for a batch of BVH texts is ~100 objects instead of a scan of
# megabytes (docs/benchmarks.md, "Service speed"). A large body with many containers (the JSON clip form)
# still gets the byte-level check.
_WALK_FROM = 1 << 20
_WALK_BUDGET = 20_000


def _depth_of(obj: Any, budget: int) -> int | None:
    """The nesting depth of parsed JSON, or None once more than ``budget`` containers were seen."""
    depth, stack, seen = 0, [(obj, 1)], 0
    while stack:
        o, d = stack.pop()
        children = o.values() if isinstance(o, dict) else o if isinstance(o, list) else None
        if children is None:
            continue
        seen += 1
        if seen > budget:
            return None
        depth = max(depth, d)
        stack.extend((c, d + 1) for c in children if isinstance(c, dict | list))
    return depth


def load_json(body: bytes, depth_limit: int) -> Any:
    """Bytes -> Python objects, 400 when malformed or nested deeper than ``depth_limit``."""
    body = _without_bom(body)
    if not body.strip():
        raise APIError(400, "empty_body", "the request body is empty; send a JSON object")
    if len(body) < _WALK_FROM:
        check_depth(body, depth_limit)
    try:
        obj = _loads(body)
    except (ValueError, RecursionError) as exc:
        check_depth(body, depth_limit)  # orjson's own depth limit is one way to get here
        raise APIError(400, "malformed_json", f"request body is not valid JSON: {exc}") from None
    if len(body) >= _WALK_FROM:
        depth = _depth_of(obj, _WALK_BUDGET)
        if depth is None or depth > depth_limit:
            check_depth(body, depth_limit)  # too many to walk, or too deep: the byte-level check's error
    return obj


# Bodies from this size are parsed in a worker thread: the depth scan, orjson and pydantic hold
# the GIL and the event loop for as long as the body is large, and /health and every other
# connection wait meanwhile. Below it the thread hop costs more than the parse.
OFF_LOOP_FROM = 64 * 1024


def is_heavy(request: Request) -> bool:
    """Whether the request's body is offload.HEAVY_FROM bytes or more, so that its CPU work runs
    in the heavy lane: its size as read (:func:`parse_body` and :func:`load_body` record it),
    else as declared (a multipart body is read part by part)."""
    size = getattr(request.state, "body_size", None)
    if size is None:
        try:
            size = int(request.headers.get("content-length", "0"))
        except ValueError:
            size = 0
    return size >= HEAVY_FROM


async def _read(request: Request) -> bytes:
    body = await request.body()
    request.state.body_size = len(body)
    return body


async def parse_body(request: Request, model: type[M], depth_limit: int) -> M:
    """The request's JSON body as ``model`` (:func:`parse_model`), off the event loop when large."""
    body = await _read(request)
    if len(body) < OFF_LOOP_FROM:
        return parse_model(body, model, depth_limit)
    return await run_cpu(parse_model, body, model, depth_limit, heavy=is_heavy(request))


async def load_body(request: Request, depth_limit: int) -> Any:
    """The request's JSON body as Python objects (:func:`load_json`), off the event loop when large."""
    body = await _read(request)
    if len(body) < OFF_LOOP_FROM:
        return load_json(body, depth_limit)
    return await run_cpu(load_json, body, depth_limit, heavy=is_heavy(request))


def validate(obj: Any, model: type[M], loc: tuple[str, ...] = ("body",)) -> M:
    try:
        return model.model_validate(obj)
    except ValidationError as exc:
        raise from_validation_error(exc, loc) from None


def media_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";", 1)[0].strip().lower()


def is_json(mt: str) -> bool:
    """Only ``application/json``: a POST without a Content-Type (or with ``text/plain``) is one a
    cross-site page can make a browser send without a CORS preflight, so it is never parsed."""
    return mt == "application/json"


def unsupported_media_type(mt: str, allowed: str) -> APIError:
    got = f"not {mt[:64]!r}" if mt else "and the request has no Content-Type"
    return APIError(415, "unsupported_media_type", f"send {allowed}, {got}", {"allowed": allowed.split(" or ")})


_FORM_FIELDS = ("frames", "method", "ik", "output", "include_context", "joint_map", "self_check")
_ASCII_COUNT = re.compile(r"[0-9]{1,12}\Z")
MAX_FORM_FILES = 4
MAX_FORM_FIELDS = 32


class _MultiPartParser(MultiPartParser):
    """Starlette's parser, noting whether the closing boundary came: python-multipart's
    ``finalize`` does not check it, so a body cut short would parse with its last part dropped."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.ended = False

    def on_end(self) -> None:
        self.ended = True


def _multipart_error(message: str) -> APIError:
    """Starlette's multipart errors (its messages, its limits) as documented codes."""
    if message.startswith(("Too many files", "Too many fields")):
        return APIError(
            413,
            "too_many_parts",
            f"multipart body: {message}",
            {"max_files": MAX_FORM_FILES, "max_fields": MAX_FORM_FIELDS},
        )
    if "exceeded maximum size" in message:
        return APIError(413, "body_too_large", f"multipart body: {message}")
    return APIError(400, "malformed_multipart", f"multipart body: {message}")


async def read_form(request: Request, max_part: int) -> FormData:
    """The request's multipart/form-data, complete to its closing boundary (else 400)."""
    parser = _MultiPartParser(
        request.headers,
        request.stream(),
        max_files=MAX_FORM_FILES,
        max_fields=MAX_FORM_FIELDS,
        max_part_size=max_part,
    )
    try:
        form = await parser.parse()
    except MultiPartException as exc:
        raise _multipart_error(exc.message) from None
    if not parser.ended:
        await form.close()
        raise APIError(
            400,
            "malformed_multipart",
            "multipart body: it ends before its closing boundary (truncated?)",
        )
    return form


async def read_interpolate_form(request: Request, model: type[M], depth_limit: int, max_part: int) -> M:
    """multipart/form-data: files (or text fields) ``before`` and ``after`` holding BVH text, and
    the options as fields; ``joint_map`` is a JSON object in a field."""
    form = await read_form(request, max_part)
    try:
        obj: dict[str, Any] = {}
        for key in ("before", "after"):
            part = form.get(key)
            if part is None:
                raise APIError(
                    422,
                    "validation_error",
                    f"multipart body needs a '{key}' part (a BVH file)",
                    [{"loc": ["body", key], "msg": "Field required", "type": "missing"}],
                )
            raw = await part.read() if hasattr(part, "read") else str(part).encode()
            try:
                text = (
                    raw
                    if not isinstance(raw, bytes)
                    else raw.decode("utf-8-sig")
                    if len(raw) < OFF_LOOP_FROM
                    else await run_cpu(raw.decode, "utf-8-sig", heavy=is_heavy(request))
                )
            except UnicodeDecodeError:
                raise APIError(
                    422, "invalid_bvh", f"{key}: the file is not UTF-8 text", {"clip": key}
                ) from None
            obj[key] = {"bvh": text}
        unknown = sorted(set(form.keys()) - {"before", "after", *_FORM_FIELDS})
        if unknown:
            raise APIError(
                422,
                "validation_error",
                f"unknown form fields: {unknown}",
                [
                    {"loc": ["body", k], "msg": "Extra inputs are not permitted", "type": "extra_forbidden"}
                    for k in unknown
                ],
            )
        for key in _FORM_FIELDS:
            v = form.get(key)
            if v is None or not isinstance(v, str):
                continue
            v = v.strip()
            if key == "frames":
                if v.lower() in ("", "null", "none", "auto"):
                    continue
                # A form sends text; the JSON body's ``frames`` is a strict integer, so the
                # count is read here, in ASCII digits (anything else stays text: a 422).
                obj[key] = int(v) if _ASCII_COUNT.match(v) else v
                continue
            if key == "joint_map":
                if v:
                    obj[key] = load_json(v.encode(), depth_limit)
                continue
            obj[key] = v
    finally:
        await form.close()
    if sum(len(v["bvh"]) for v in (obj["before"], obj["after"])) < OFF_LOOP_FROM:
        return validate(obj, model)
    return await run_cpu(validate, obj, model, heavy=is_heavy(request))
