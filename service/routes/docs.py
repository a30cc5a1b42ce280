"""``/docs``: Swagger UI with its JavaScript and CSS served by the service itself, not from a CDN,
so the page works on a machine without internet access.

The assets come from the ``swagger-ui-bundle-v2`` package (Swagger UI 5, Apache License 2.0; 4.x
cannot read the OpenAPI 3.1 document FastAPI generates) and are mounted at :data:`ASSETS`.
"""

from __future__ import annotations

from fastapi import APIRouter, FastAPI, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles
from swagger_ui_bundle import swagger_ui_path

__all__ = ["ASSETS", "install"]

ASSETS = "/static/swagger-ui"
router = APIRouter()


@router.get("/docs", include_in_schema=False)
async def docs(request: Request) -> HTMLResponse:
    app = request.app
    return get_swagger_ui_html(openapi_url=app.openapi_url, title=f"{app.title} - API docs",
                               swagger_js_url=f"{ASSETS}/swagger-ui-bundle.js",
                               swagger_css_url=f"{ASSETS}/swagger-ui.css",
                               swagger_favicon_url=f"{ASSETS}/favicon-32x32.png")


def install(app: FastAPI) -> None:
    """Serve ``/docs`` and its assets (the app must be created with ``docs_url=None, redoc_url=None``)."""
    app.mount(ASSETS, StaticFiles(directory=str(swagger_ui_path)), name="swagger-ui")
    app.include_router(router)
