"""Pure ASGI middleware (no BaseHTTPMiddleware: it buffers and costs a task per request).

- :class:`BodyLimitMiddleware` refuses a body over the limit before it is read: from its
  Content-Length when it has one, else by counting the bytes as they stream in. After a
  request that moved a megabyte or more it has glibc give the freed memory back
  (:func:`service.memory.release_soon`).
- :class:`ObservabilityMiddleware` gives each request an id (``X-Request-ID``), records the
  Prometheus request metrics by route template, and turns any exception that escaped the app
  into a 500 in the error shape, logged with the id, so that the process keeps serving.
"""

from __future__ import annotations

import itertools
import json
import logging
import os
import re
import time
from typing import Any

from dmin.service import memory
from dmin.service.errors import APIError, BodyTooLarge, error_content
from dmin.service.metrics import Metrics
from starlette.types import ASGIApp, Message, Receive, Scope, Send

log = logging.getLogger("dmin.service.request")

_SAFE_ID = re.compile(r"^[A-Za-z0-9._-]{1,64}$")
# Request ids: a random per-process prefix and a counter (uuid4 per request showed up in
# profiles); unique within the process and unlikely to collide across restarts.
_ID_PREFIX = os.urandom(4).hex()
_ID_COUNTER = itertools.count(1)


async def _send_json(
    send: Send, status: int, content: dict[str, Any], headers: list[tuple[bytes, bytes]] | None = None
) -> None:
    body = json.dumps(content).encode()
    hdrs = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    await send({"type": "http.response.start", "status": status, "headers": hdrs + (headers or [])})
    await send({"type": "http.response.body", "body": body})


class BodyLimitMiddleware:
    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        rid = (scope.get("state") or {}).get("request_id")
        length = None
        for k, v in scope["headers"]:
            if k == b"content-length":
                length = v
                break
        if length is not None:
            try:
                n = int(length)
            except ValueError:
                await _send_json(
                    send,
                    400,
                    error_content("bad_content_length", "Content-Length is not an integer", None, rid),
                )
                return
            if n > self.max_bytes:
                exc = BodyTooLarge(self.max_bytes)
                await _send_json(send, 413, error_content(exc.code, exc.message, exc.details, rid))
                return

        received = 0
        limit = self.max_bytes

        async def counted_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    # Raised inside the route's body read; the APIError handler renders it.
                    raise BodyTooLarge(limit)
            return message

        started = False
        sent = 0

        async def tracked_send(message: Message) -> None:
            nonlocal started, sent
            if message["type"] == "http.response.start":
                started = True
            elif message["type"] == "http.response.body":
                sent += len(message.get("body", b""))
            await send(message)

        try:
            await self.app(scope, counted_receive, tracked_send)
        except BodyTooLarge as exc:
            # Read outside a route (e.g. by a dependency before the handlers run).
            if started:
                raise
            await _send_json(send, 413, error_content(exc.code, exc.message, exc.details, rid))
        finally:
            # The request's buffers are garbage now; glibc would keep their pages (service.memory).
            if received + sent >= memory.TRIM_FROM:
                memory.release_soon()


class ObservabilityMiddleware:
    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        rid = None
        for k, v in scope["headers"]:
            if k == b"x-request-id":
                cand = v.decode("latin-1")
                rid = cand if _SAFE_ID.match(cand) else None
                break
        rid = rid or f"{_ID_PREFIX}-{next(_ID_COUNTER):x}"
        state = scope.setdefault("state", {})
        state["request_id"] = rid
        rid_header = (b"x-request-id", rid.encode())
        status = 500
        started = False
        t0 = time.perf_counter()

        async def send_with_id(message: Message) -> None:
            nonlocal status, started
            if message["type"] == "http.response.start":
                started = True
                status = message["status"]
                message["headers"] = [*message.get("headers", []), rid_header]
            await send(message)

        m = self.metrics
        m.in_flight.inc()
        try:
            await self.app(scope, receive, send_with_id)
        except Exception as exc:  # the last line of defence: the process must keep serving
            if isinstance(exc, APIError):  # raised where no handler ran (should not happen)
                status, content = exc.status, error_content(exc.code, exc.message, exc.details, rid)
            else:
                log.exception(
                    "unhandled error request_id=%s %s %s", rid, scope.get("method"), scope.get("path")
                )
                status = 500
                content = error_content(
                    "internal_error",
                    "internal server error; quote the request id when reporting it",
                    {"request_id": rid},
                    rid,
                )
            if started:
                raise
            await _send_json(send, status, content, [rid_header])
        finally:
            m.in_flight.dec()
            route = scope.get("route")
            # The route template keeps the label set bounded; unknown paths share one label.
            label = getattr(route, "path", None) or "<unmatched>"
            method = scope.get("method", "")
            m.requests.labels(label, method, str(status)).inc()
            m.latency.labels(label, method).observe(time.perf_counter() - t0)
