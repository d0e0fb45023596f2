"""The REST API under /api/v1 (OpenAPI at /docs), assembled: the service, its error handlers,
middleware and one router per resource (api/routes/).

Every endpoint but /healthz needs a bearer token; commands and mission changes need the
commander role. Client errors answer 4xx with {"detail": "<what is wrong>"}; a 500 is a bug.
"""

from __future__ import annotations

from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware

from .body_limit import DEFAULT_MAX_BODY_BYTES, BodyLimitMiddleware
from .console import include_console
from .docs import install_docs
from .error_handlers import install_error_handlers
from .metrics import MetricsMiddleware
from .openapi import install_openapi
from .routes import fleet, missions, officers, results, system, telemetry
from .service import Service, ServiceSettings

ROUTERS = (system.router, missions.router, results.router, fleet.router, officers.router, telemetry.router)


def create_app(settings: ServiceSettings, service: Service | None = None,
               max_body_bytes: int = DEFAULT_MAX_BODY_BYTES) -> FastAPI:
    """The app; a request body above max_body_bytes gets a 413 before it is parsed."""
    svc = service or Service(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        await svc.start()
        try:
            yield
        finally:
            await svc.stop()

    app = FastAPI(title="uav-cluster", version="0.1.0", lifespan=lifespan, docs_url=None, redoc_url=None)
    app.state.service = svc
    install_error_handlers(app)
    app.add_middleware(BodyLimitMiddleware, max_bytes=max_body_bytes)
    app.add_middleware(MetricsMiddleware, metrics=svc.metrics)
    if settings.cors_origins:  # off unless origins are named: the console is served from the API's own origin
        app.add_middleware(CORSMiddleware, allow_origins=list(settings.cors_origins), allow_methods=["GET", "POST"],
                           allow_headers=["Authorization", "Content-Type"], max_age=600)
    for router in ROUTERS:
        app.include_router(router)
    install_docs(app)
    install_openapi(app)
    include_console(app)
    return app
