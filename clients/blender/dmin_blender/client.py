"""HTTP client for the DMIN service: standard library only (Blender ships no ``requests``).

Everything that goes wrong raises :class:`ServiceError` with a message a user can act on: the
service's own ``{"error": {"code", "message", ...}}`` when it answered, or what stopped the
request (refused connection, timeout, bad URL) when it did not.
"""

from __future__ import annotations

import ipaddress
import json
import logging
import math
import urllib.error
import urllib.parse
import urllib.request
from typing import Any

log = logging.getLogger(__name__)

DEFAULT_URL = "http://127.0.0.1:8000"

# How much of each clip a transition sends (without a BVH to write, which sends both whole): the
# service reads the context around the gap (10 frames at 30 fps for the Bandai model) and, where
# a clip holds them, the stretches of its self-check, two contexts and the gap (at most 3 s).
SENT_SECONDS = 3.8
MIN_SENT_FRAMES = 30


def sent_frames(fps: float) -> int:
    """Frames of each clip a transition sends, at ``fps``: enough for the self-check at every gap."""
    return max(MIN_SENT_FRAMES, int(math.ceil(SENT_SECONDS * fps - 1e-3)) + 1)  # a BVH's 30.00003 fps is 30


class ServiceError(Exception):
    """A failed call; ``status`` is the HTTP status when the service answered."""

    def __init__(self, message: str, status: int | None = None, code: str | None = None,
                 details: Any = None, request_id: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.status = status
        self.code = code
        self.details = details
        self.request_id = request_id


def is_loopback(host: str) -> bool:
    if host in ("localhost", ""):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def endpoint(base_url: str, path: str) -> str:
    """``base_url`` + ``path``; only http(s) URLs (urllib would also open file:// and ftp://)."""
    base = (base_url or "").strip() or DEFAULT_URL
    parts = urllib.parse.urlsplit(base)
    if parts.scheme not in ("http", "https") or not parts.netloc:
        raise ServiceError(f"the service URL must look like {DEFAULT_URL}, not {base_url!r}")
    return base.rstrip("/") + "/" + path.lstrip("/")


def _opener(url: str) -> urllib.request.OpenerDirector:
    host = urllib.parse.urlsplit(url).hostname or ""
    # A system proxy must not swallow calls to a service on this machine.
    if is_loopback(host):
        return urllib.request.build_opener(urllib.request.ProxyHandler({}))
    return urllib.request.build_opener()


def _error_from(exc: urllib.error.HTTPError) -> ServiceError:
    try:
        body = json.loads(exc.read() or b"{}")
    except ValueError:
        body = {}
    err = body.get("error") if isinstance(body, dict) else None
    if isinstance(err, dict) and err.get("message"):
        msg = f"{err['message']} (HTTP {exc.code}, {err.get('code', 'error')})"
        return ServiceError(msg, exc.code, err.get("code"), err.get("details"), err.get("request_id"))
    return ServiceError(f"HTTP {exc.code} {exc.reason}", exc.code)


def request(method: str, base_url: str, path: str, body: Any = None, token: str | None = None,
            timeout: float = 120.0) -> Any:
    """One JSON call; returns the decoded answer."""
    url = endpoint(base_url, path)
    data = None if body is None else json.dumps(body, separators=(",", ":"), allow_nan=False).encode()
    headers = {"Accept": "application/json"}
    if data is not None:
        headers["Content-Type"] = "application/json"
    if token:
        headers["Authorization"] = f"Bearer {token}"
    req = urllib.request.Request(url, data=data, headers=headers, method=method)
    log.debug("%s %s (%d bytes)", method, url, len(data or b""))
    try:
        with _opener(url).open(req, timeout=timeout) as resp:
            raw = resp.read()
    except urllib.error.HTTPError as exc:
        raise _error_from(exc) from None
    except urllib.error.URLError as exc:
        reason = exc.reason
        if isinstance(reason, TimeoutError):
            raise ServiceError(f"{url}: no answer within {timeout:g} s") from None
        raise ServiceError(f"cannot reach the service at {url}: {reason}") from None
    except TimeoutError:
        raise ServiceError(f"{url}: no answer within {timeout:g} s") from None
    try:
        return json.loads(raw)
    except ValueError:
        raise ServiceError(f"{url} did not answer JSON (is it the DMIN service?)") from None


def interpolate(base_url: str, body: dict[str, Any], token: str | None = None, timeout: float = 120.0) -> dict[str, Any]:
    return request("POST", base_url, "/interpolate", body, token, timeout)


def model_info(base_url: str, token: str | None = None, timeout: float = 30.0) -> dict[str, Any]:
    return request("GET", base_url, "/model", None, token, timeout)


def rig_mapping(base_url: str, clip: dict[str, Any], joint_map: dict[str, str] | None = None, up: str = "auto",
                token: str | None = None, timeout: float = 30.0) -> dict[str, Any]:
    """POST /rig: how the service maps the rig of ``clip`` (the JSON clip form) onto its model:
    ``joints`` {bone: model joint}, ``carried``, ``missing``, ``up``, ``scale``, ``fps``, ..."""
    body: dict[str, Any] = {"clip": clip}
    if joint_map:
        body["joint_map"] = joint_map
    if up != "auto":
        body["up"] = up
    return request("POST", base_url, "/rig", body, token, timeout)


def unreachable(exc: ServiceError) -> bool:
    """Whether the service could not say how it maps a rig: it did not answer at all, or it is
    one from before POST /rig (404, 405). Only then does the add-on guess by name itself; any
    other refusal (a rig that is not a humanoid, a bad token) is the answer."""
    return exc.status is None or exc.status in (404, 405)
