"""The FastAPI application: ``create_app(settings)`` and the module-level ``app`` for uvicorn.

The onnxruntime sessions are created once, in the lifespan, before the server accepts
connections; the warm-up inference then runs in a background thread, and ``GET /ready`` turns
200 when it has passed. ``/health`` answers from the first moment.
"""

from __future__ import annotations

import logging
import sys
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from dmin.service import __version__
from dmin.service.bench import CLIP_PAIR
from dmin.service.deps import require_token
from dmin.service.errors import APIError, install_handlers
from dmin.service.memory import fix_thresholds, limit_malloc_arenas
from dmin.service.middleware import BodyLimitMiddleware, ObservabilityMiddleware
from dmin.service.routes import benchmark, health, interpolate, length, metrics, model, rig, ui
from dmin.service.schemas import BatchRequest, InterpolateRequest, LengthRequest
from dmin.service.settings import EXAMPLES_DIR, Settings, get_settings
from dmin.service.state import ServiceState
from fastapi import Depends, FastAPI
from fastapi.concurrency import run_in_threadpool
from fastapi.middleware.cors import CORSMiddleware
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.openapi.utils import get_openapi
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse

log = logging.getLogger(__name__)

DESCRIPTION = """Motion in-betweening: give the clip before a gap and the clip after it, get the
transition. `method` "dmin" runs the DMIN generator (ONNX) with CCD IK on the legs; "slerp" is the
Interp baseline and works on any skeleton. Errors always have the shape
`{"error": {"code", "message", "details", "request_id"}}`."""


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    if not logging.getLogger().handlers:
        # A uvicorn worker process (DMIN_WORKERS > 1) starts here, not in `dmin`'s main(): its
        # own log lines (request ids of 500s, warm-up) need the same handler.
        logging.basicConfig(level=settings.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    if settings.malloc_arenas:
        limit_malloc_arenas(settings.malloc_arenas)
    if settings.malloc_trim_from:
        fix_thresholds(settings.malloc_trim_from)
    sys.setswitchinterval(settings.gil_switch_ms / 1000.0)
    state = ServiceState(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # Failing here stops the server: a service without its model is misconfigured.
        await run_in_threadpool(state.load)
        assert state.batcher is not None
        state.batcher.start()
        if settings.warmup:
            state.warmup_thread = threading.Thread(target=state.warm_up, name="dmin-warmup", daemon=True)
            state.warmup_thread.start()
        else:
            assert state.engine is not None
            state.engine._warm.set()
        try:
            yield
        finally:
            await state.batcher.stop()
            await run_in_threadpool(state.close)

    app = FastAPI(
        title="DMIN-serve",
        version=__version__,
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,
        redoc_url=None,
        openapi_url=None,
        # No trailing-slash redirects: Starlette's ran before any route dependency (so before
        # the token check) and built Location from the request's Host header. /model/ is a 404.
        redirect_slashes=False,
    )
    app.state.dmin = state
    install_handlers(app)
    for r in (
        health.router,
        interpolate.router,
        length.router,
        rig.router,
        model.router,
        metrics.router,
        benchmark.router,
        ui.router,
    ):
        app.include_router(r)
    _docs_routes(app)
    _page_routes(app)

    # Middleware: the last added runs first. Observability (request id, metrics, 500s) wraps
    # everything, so even a 413 from the body limit gets an id and is counted.
    app.add_middleware(BodyLimitMiddleware, max_bytes=settings.max_body_bytes)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=settings.cors_origins,
            allow_methods=["GET", "POST"],
            allow_headers=["Authorization", "Content-Type"],
        )
    app.add_middleware(ObservabilityMiddleware, metrics=state.metrics)
    return app


def _openapi_schema(app: FastAPI) -> dict[str, Any]:
    if app.openapi_schema:
        return app.openapi_schema
    schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    # Bodies parsed by hand (JSON or multipart; per-item batch errors) still get their models
    # in the components, so the request bodies on /docs are documented.
    comps = schema.setdefault("components", {}).setdefault("schemas", {})
    for m in (InterpolateRequest, BatchRequest, LengthRequest):
        js = m.model_json_schema(ref_template="#/components/schemas/{model}")
        for name, sub in js.pop("$defs", {}).items():
            comps.setdefault(name, sub)
        comps[m.__name__] = js
    app.openapi_schema = schema
    return schema


def _docs_routes(app: FastAPI) -> None:
    # Declared here, not by FastAPI's defaults, so that DMIN_API_TOKEN covers them too.
    @app.get("/openapi.json", include_in_schema=False, dependencies=[Depends(require_token)])
    async def openapi() -> JSONResponse:
        return JSONResponse(_openapi_schema(app))

    @app.get("/docs", include_in_schema=False, dependencies=[Depends(require_token)])
    async def docs() -> HTMLResponse:
        return get_swagger_ui_html(openapi_url="/openapi.json", title="DMIN-serve API")


def _page_routes(app: FastAPI) -> None:
    # The page itself and its scripts: service/routes/ui.py.
    @app.get("/examples/{name}", include_in_schema=False, dependencies=[Depends(require_token)])
    async def example(name: str) -> FileResponse:
        if name not in CLIP_PAIR:
            raise APIError(404, "not_found", f"no example named {name!r}; there are {list(CLIP_PAIR)}")
        return FileResponse(EXAMPLES_DIR / name, media_type="text/plain")


def __getattr__(name: str) -> Any:
    # ``uvicorn service.app:app`` works without building an app at import time for everyone else.
    if name == "app":
        return create_app()
    raise AttributeError(name)
