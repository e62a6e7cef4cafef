"""One error shape for every failure: ``{"error": {"code", "message", "details", "request_id"}}``.

Client mistakes raise :class:`APIError` (a 4xx with a stable ``code``); FastAPI's own validation
and HTTP errors are rendered in the same shape by the handlers installed in
:func:`install_handlers`. Faults inside the server become a 500 in
:mod:`service.middleware`, which owns the request id.
"""

from __future__ import annotations

import logging
import re
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

log = logging.getLogger(__name__)


class ErrorBody(BaseModel):
    code: str = Field(description="stable, machine-readable error code")
    message: str = Field(description="what went wrong, for a person")
    details: Any = Field(None, description="structured context (missing joints, the failing field...)")
    request_id: str | None = Field(None, description="also in the X-Request-ID header and the server log")


class ErrorResponse(BaseModel):
    error: ErrorBody


class APIError(Exception):
    """A request the service refuses; rendered as ``status`` with the error shape."""

    def __init__(
        self, status: int, code: str, message: str, details: Any = None, headers: dict[str, str] | None = None
    ) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.details = details
        self.headers = headers

    def content(self, request_id: str | None = None) -> dict[str, Any]:
        return error_content(self.code, self.message, self.details, request_id)


class BodyTooLarge(APIError):
    def __init__(self, limit: int) -> None:
        super().__init__(
            413,
            "body_too_large",
            f"request body exceeds {limit} bytes (DMIN_MAX_BODY_BYTES)",
            {"limit": limit},
        )


def request_id_of(scope_or_request: Any) -> str | None:
    scope = getattr(scope_or_request, "scope", scope_or_request)
    state = scope.get("state") or {}
    return state.get("request_id")


# Error bodies are bounded wherever an error names client input (joint names, joint_map keys,
# JSON paths): a name, key or list item as an error quotes it, a message or other string, and
# the items of a list. Applied to every error body here, whoever raised the error.
MAX_NAME = 64
MAX_TEXT = 1024
MAX_ITEMS = 20
_ELLIPSIS = "\u2026"
_LONG_WORD = re.compile(rf"\S{{{MAX_NAME + 1},}}")


def _clip(s: str, n: int) -> str:
    return s if len(s) <= n else s[:n] + _ELLIPSIS


def bounded_text(s: str) -> str:
    """A message or string value: each run of more than MAX_NAME non-blank characters (a name
    quoted in it) clipped to MAX_NAME, and the whole to MAX_TEXT."""
    if len(s) > MAX_NAME:
        s = _LONG_WORD.sub(lambda m: m.group()[:MAX_NAME] + _ELLIPSIS, s[: 4 * MAX_TEXT])
    return _clip(s, MAX_TEXT)


def bounded(obj: Any, name: bool = False) -> Any:
    """``details`` with names and keys clipped to MAX_NAME characters, other strings bounded
    by :func:`bounded_text`, and lists cut to MAX_ITEMS items plus a last one saying how many
    more there were."""
    if isinstance(obj, str):
        return _clip(obj, MAX_NAME) if name else bounded_text(obj)
    if isinstance(obj, dict):
        return {(_clip(k, MAX_NAME) if isinstance(k, str) else k): bounded(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | set | frozenset):
        items = list(obj)
        out = [bounded(v, name=True) for v in items[:MAX_ITEMS]]
        if len(items) > MAX_ITEMS:
            out.append(f"{_ELLIPSIS} and {len(items) - MAX_ITEMS} more ({len(items)} in all)")
        return out
    return obj


def error_content(
    code: str, message: str, details: Any = None, request_id: str | None = None
) -> dict[str, Any]:
    return {
        "error": {
            "code": code,
            "message": bounded_text(message),
            "details": bounded(details),
            "request_id": request_id,
        }
    }


def error_response(
    status: int,
    code: str,
    message: str,
    details: Any = None,
    request_id: str | None = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:
    return JSONResponse(
        error_content(code, message, details, request_id), status_code=status, headers=headers
    )


def validation_details(errors: list[Any]) -> list[dict[str, Any]]:
    """pydantic errors without the offending input: a 16 MB BVH string must not be echoed back."""
    out = []
    for e in errors:
        item = {"loc": [str(p) for p in e.get("loc", ())], "msg": e.get("msg", ""), "type": e.get("type", "")}
        out.append(item)
    return out


def from_validation_error(exc: ValidationError, prefix: tuple[str, ...] = ("body",)) -> APIError:
    """A pydantic ValidationError of a request body -> 400 (not JSON at all) or 422 (wrong shape)."""
    errors = exc.errors(include_url=False, include_input=False)
    if any(e.get("type") == "json_invalid" for e in errors):
        msg = next(e["msg"] for e in errors if e.get("type") == "json_invalid")
        return APIError(400, "malformed_json", f"request body is not valid JSON: {msg}")
    for e in errors:
        e["loc"] = (*prefix, *e.get("loc", ()))
    details = validation_details(errors)
    first = details[0]
    where = ".".join(first["loc"])
    return APIError(422, "validation_error", f"invalid request: {where}: {first['msg']}", details)


def install_handlers(app: FastAPI) -> None:
    async def on_api_error(request: Request, exc: APIError) -> JSONResponse:
        return error_response(
            exc.status, exc.code, exc.message, exc.details, request_id_of(request), exc.headers
        )

    async def on_validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        details = validation_details(list(exc.errors()))
        first = details[0] if details else {"loc": [], "msg": "invalid request"}
        where = ".".join(first["loc"])
        return error_response(
            422,
            "validation_error",
            f"invalid request: {where}: {first['msg']}",
            details,
            request_id_of(request),
        )

    async def on_http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        codes = {
            401: "unauthorized",
            403: "forbidden",
            404: "not_found",
            405: "method_not_allowed",
            413: "body_too_large",
            415: "unsupported_media_type",
        }
        code = codes.get(exc.status_code, f"http_{exc.status_code}")
        return error_response(
            exc.status_code,
            code,
            str(exc.detail),
            None,
            request_id_of(request),
            headers=getattr(exc, "headers", None),
        )

    app.add_exception_handler(APIError, on_api_error)  # type: ignore[arg-type]
    app.add_exception_handler(RequestValidationError, on_validation)  # type: ignore[arg-type]
    app.add_exception_handler(StarletteHTTPException, on_http)  # type: ignore[arg-type]
