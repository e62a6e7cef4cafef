"""The preview page: ``GET /`` (service/static/index.html) and its files under ``GET /static/``.

Both are open even when DMIN_API_TOKEN is set: a browser cannot put a bearer token on a page
load, and these files hold no data (no clips, no model details). Everything the page shows comes
from the API routes, which the page calls with the token the user types in.
"""

from __future__ import annotations

import re
from pathlib import Path

from dmin.service.errors import APIError
from fastapi import APIRouter
from fastapi.responses import FileResponse, HTMLResponse

STATIC_DIR = Path(__file__).resolve().parent.parent / "static"

# The folder is flat; a name is one path segment, so nothing outside it can be reached.
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
# Explicit types: ES modules must come as JavaScript whatever the host's mimetypes table says.
_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".png": "image/png",
    ".txt": "text/plain; charset=utf-8",
}
# Revalidate every time (ETag): a new release never runs with last release's scripts.
_HEADERS = {"Cache-Control": "no-cache", "X-Content-Type-Options": "nosniff"}

router = APIRouter(include_in_schema=False)


@router.get("/")
async def page() -> HTMLResponse:
    index = STATIC_DIR / "index.html"
    if not index.is_file():
        return HTMLResponse('<p>DMIN-serve. See <a href="/docs">/docs</a>.</p>')
    return HTMLResponse(index.read_text(encoding="utf-8"), headers=_HEADERS)


@router.get("/static/{name}")
async def static_file(name: str) -> FileResponse:
    path = STATIC_DIR / name
    media = _TYPES.get(path.suffix.lower())
    if not _NAME.match(name) or media is None or not path.is_file():
        raise APIError(404, "not_found", f"no static file named {name!r}")
    return FileResponse(path, media_type=media, headers=_HEADERS)
