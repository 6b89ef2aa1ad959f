"""/docs (Swagger UI) and /redoc, with their scripts pinned to exact versions; off with `MRM_DOCS=false`.

FastAPI's defaults load `swagger-ui-dist@5` and `redoc@2` from a CDN: whatever release is newest when a
browser opens the page runs against this service. Exact versions make the page the one that was reviewed.
The OpenAPI document (/openapi.json) stays served either way: clients and tests read it.
"""

from __future__ import annotations

from fastapi import FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html
from starlette.responses import HTMLResponse

SWAGGER_UI_VERSION = "5.17.14"
REDOC_VERSION = "2.1.5"
_CDN = "https://cdn.jsdelivr.net/npm"
SWAGGER_JS_URL = f"{_CDN}/swagger-ui-dist@{SWAGGER_UI_VERSION}/swagger-ui-bundle.js"
SWAGGER_CSS_URL = f"{_CDN}/swagger-ui-dist@{SWAGGER_UI_VERSION}/swagger-ui.css"
REDOC_JS_URL = f"{_CDN}/redoc@{REDOC_VERSION}/bundles/redoc.standalone.js"


def install_docs(app: FastAPI) -> None:
    """Serve /docs and /redoc for `app` (created with `docs_url=None, redoc_url=None`)."""
    openapi_url = app.openapi_url or "/openapi.json"

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=openapi_url,
            title=f"{app.title} - Swagger UI",
            swagger_js_url=SWAGGER_JS_URL,
            swagger_css_url=SWAGGER_CSS_URL,
            swagger_favicon_url="",
        )

    @app.get("/redoc", include_in_schema=False)
    async def redoc() -> HTMLResponse:
        return get_redoc_html(
            openapi_url=openapi_url,
            title=f"{app.title} - ReDoc",
            redoc_js_url=REDOC_JS_URL,
            redoc_favicon_url="",
            with_google_fonts=False,
        )
