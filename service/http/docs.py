"""/docs (Swagger UI) and /redoc, off by default (`MRM_DOCS=true` turns them on): pinned CDN scripts under
Subresource Integrity and a Content-Security-Policy.

FastAPI's defaults load `swagger-ui-dist@5` and `redoc@2` from a CDN without an integrity hash: whatever the CDN
serves runs against this service, with its origin. Here each file is an exact version whose sha384 (`SRI`) the
browser checks before running it (computed from the npm packages, which jsDelivr serves byte for byte), and the
page's policy allows those CDN files, this origin's /openapi.json and the one inline script (by its hash), nothing
else. Why off by default: a production service need not offer a page that runs third-party code; the OpenAPI
document (/openapi.json) stays served either way (clients and tests read it).
"""

from __future__ import annotations

import base64
import hashlib
import html
import json

from fastapi import FastAPI
from starlette.responses import HTMLResponse

SWAGGER_UI_VERSION = "5.17.14"
REDOC_VERSION = "2.1.5"
CDN = "https://cdn.jsdelivr.net"
SWAGGER_JS_URL = f"{CDN}/npm/swagger-ui-dist@{SWAGGER_UI_VERSION}/swagger-ui-bundle.js"
SWAGGER_CSS_URL = f"{CDN}/npm/swagger-ui-dist@{SWAGGER_UI_VERSION}/swagger-ui.css"
REDOC_JS_URL = f"{CDN}/npm/redoc@{REDOC_VERSION}/bundles/redoc.standalone.js"
#: Subresource Integrity of each pinned file (sha384 of the file in its npm package).
SRI = {
    SWAGGER_JS_URL: "sha384-wmyclcVGX/WhUkdkATwhaK1X1JtiNrr2EoYJ+diV3vj4v6OC5yCeSu+yW13SYJep",
    SWAGGER_CSS_URL: "sha384-wxLW6kwyHktdDGr6Pv1zgm/VGJh99lfUbzSn6HNHBENZlCN7W602k9VkGdxuFvPn",
    REDOC_JS_URL: "sha384-0GrsyTQc9Oqd8h+b2dbc4XdR2T/DYpy0tLNNstyx+LBMUyiBbcWPbEs9aRmUcaxD",
}


def _script_hash(script: str) -> str:
    return (
        "'sha256-" + base64.b64encode(hashlib.sha256(script.encode("utf-8")).digest()).decode("ascii") + "'"
    )


def content_security_policy(inline_script: str | None = None) -> str:
    """The docs pages' policy: scripts and styles from CDN only (plus `inline_script`, by hash), data from here.

    Styles allow 'unsafe-inline' (both UIs set style attributes at run time); workers may be blob: (ReDoc's).
    """
    scripts = f"{CDN} {_script_hash(inline_script)}" if inline_script is not None else CDN
    return "; ".join(
        (
            "default-src 'none'",
            f"script-src {scripts}",
            f"style-src {CDN} 'unsafe-inline'",
            "img-src 'self' data:",
            "font-src 'self' data:",
            "connect-src 'self'",
            "worker-src blob:",
            "object-src 'none'",
            "base-uri 'none'",
            "form-action 'none'",
            "frame-ancestors 'none'",
        )
    )


def _tag(url: str) -> str:
    return f'integrity="{SRI[url]}" crossorigin="anonymous"'


def swagger_ui_page(title: str, openapi_url: str) -> tuple[str, str]:
    """The Swagger UI page and the policy it runs under."""
    config = {"url": openapi_url, "dom_id": "#swagger-ui", "layout": "BaseLayout", "deepLinking": True}
    script = (
        f"SwaggerUIBundle(Object.assign({json.dumps(config)}, "
        "{presets: [SwaggerUIBundle.presets.apis, SwaggerUIBundle.SwaggerUIStandalonePreset]}));"
    )
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<link rel="stylesheet" href="{SWAGGER_CSS_URL}" {_tag(SWAGGER_CSS_URL)}>
</head><body><div id="swagger-ui"></div>
<script src="{SWAGGER_JS_URL}" {_tag(SWAGGER_JS_URL)}></script>
<script>{script}</script>
</body></html>
"""
    return page, content_security_policy(script)


def redoc_page(title: str, openapi_url: str) -> tuple[str, str]:
    """The ReDoc page and the policy it runs under (no inline script)."""
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title></head><body>
<redoc spec-url="{html.escape(openapi_url)}"></redoc>
<script src="{REDOC_JS_URL}" {_tag(REDOC_JS_URL)}></script>
</body></html>
"""
    return page, content_security_policy()


def _response(page_and_policy: tuple[str, str]) -> HTMLResponse:
    page, policy = page_and_policy
    headers = {
        "Content-Security-Policy": policy,
        "X-Content-Type-Options": "nosniff",
        "Referrer-Policy": "no-referrer",
    }
    return HTMLResponse(page, headers=headers)


def install_docs(app: FastAPI) -> None:
    """Serve /docs and /redoc for `app` (created with `docs_url=None, redoc_url=None`)."""
    openapi_url = app.openapi_url or "/openapi.json"

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui() -> HTMLResponse:
        return _response(swagger_ui_page(f"{app.title} - Swagger UI", openapi_url))

    @app.get("/redoc", include_in_schema=False)
    async def redoc() -> HTMLResponse:
        return _response(redoc_page(f"{app.title} - ReDoc", openapi_url))
