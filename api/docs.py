"""Swagger UI at /docs and ReDoc at /redoc from assets vendored in the package (api/docs_assets),
not from a CDN: the pages work on a machine with no network, as a field laptop often is.

Both are ordinary routes (left out of the OpenAPI document), so /metrics counts them under their
own paths.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

ASSETS_DIR = Path(__file__).resolve().parent / "docs_assets"
ASSETS_URL = "/docs-assets"
DOCS_URL, REDOC_URL, OAUTH2_REDIRECT_URL = "/docs", "/redoc", "/docs/oauth2-redirect"


def install_docs(app: FastAPI) -> None:
    """The app must be made with docs_url=None, redoc_url=None (FastAPI's own pages load a CDN)."""
    router = APIRouter(include_in_schema=False)
    title = f"{app.title} API"

    @router.get(DOCS_URL, response_class=HTMLResponse)
    def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url, title=title, oauth2_redirect_url=OAUTH2_REDIRECT_URL,
            swagger_js_url=f"{ASSETS_URL}/swagger-ui/swagger-ui-bundle.js",
            swagger_css_url=f"{ASSETS_URL}/swagger-ui/swagger-ui.css",
            swagger_favicon_url=f"{ASSETS_URL}/swagger-ui/favicon-32x32.png",
            swagger_ui_parameters={"persistAuthorization": True})

    @router.get(OAUTH2_REDIRECT_URL, response_class=HTMLResponse)
    def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @router.get(REDOC_URL, response_class=HTMLResponse)
    def redoc() -> HTMLResponse:
        return get_redoc_html(openapi_url=app.openapi_url, title=title, with_google_fonts=False,
                              redoc_js_url=f"{ASSETS_URL}/redoc/redoc.standalone.js",
                              redoc_favicon_url=f"{ASSETS_URL}/swagger-ui/favicon-32x32.png")

    app.include_router(router)
    app.mount(ASSETS_URL, StaticFiles(directory=ASSETS_DIR), name="docs-assets")
