"""The browser page: `/` (service/http/static/index.html) and `/static/...`, under a strict Content-Security-Policy.

The page is plain files (no build step, no CDN: it works offline); three.js is vendored in static/vendor/three
with its licence. Every answer carries the policy and `nosniff`, so a file that somehow held markup or script
from a request could not run: the page only ever loads its own scripts and styles and talks to this origin.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from starlette.responses import FileResponse, Response
from starlette.staticfiles import StaticFiles
from starlette.types import Scope

STATIC_DIR = Path(__file__).resolve().with_name("static")
CONTENT_SECURITY_POLICY = "; ".join(
    (
        "default-src 'self'",
        "script-src 'self'",
        "style-src 'self'",
        "img-src 'self' blob: data:",
        "media-src 'self' blob:",
        "connect-src 'self'",
        "font-src 'self'",
        "object-src 'none'",
        "base-uri 'none'",
        "form-action 'none'",
        "frame-ancestors 'none'",
    )
)
SECURITY_HEADERS = {
    "Content-Security-Policy": CONTENT_SECURITY_POLICY,
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
}


class _SecureStaticFiles(StaticFiles):
    """StaticFiles whose files carry SECURITY_HEADERS (a missing file is the app's usual JSON 404)."""

    async def get_response(self, path: str, scope: Scope) -> Response:
        response = await super().get_response(path, scope)
        response.headers.update(SECURITY_HEADERS)
        return response


def install_page(app: FastAPI) -> None:
    """Serve the page at `/` and its assets under `/static/` (not in the OpenAPI document)."""

    @app.get("/", include_in_schema=False)
    async def index() -> FileResponse:
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html", headers=SECURITY_HEADERS)

    app.mount("/static", _SecureStaticFiles(directory=STATIC_DIR), name="static")
