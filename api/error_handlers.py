"""Every error the API answers is {"detail": "<what is wrong>"}: the one place where the services'
domain errors (api.errors), auth errors, a lost worker and request validation become HTTP answers."""

from __future__ import annotations

import re

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from .auth import AuthError
from .errors import ServiceError, http_status
from .workers import WorkerLost


def validation_message(exc: RequestValidationError) -> str:
    parts = []
    for err in exc.errors():
        if err.get("type") == "json_invalid":
            return f"malformed JSON: {err.get('ctx', {}).get('error', err.get('msg'))}"
        loc = ".".join(str(x) for x in err.get("loc", ()) if x not in ("body",))
        # the discriminated union puts the mission type into the location; keep it, it helps
        parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
    return "; ".join(parts) or "invalid request"


def allowed_methods(app: FastAPI, path: str) -> list[str]:
    """The methods the OpenAPI document declares for the path (every operation of every template
    that matches it)."""
    if not hasattr(app.state, "path_methods"):
        app.state.path_methods = [
            (re.compile("^" + re.sub(r"\\{[^/]+?\\}", "[^/]+", re.escape(template)) + "$"),
             {m.upper() for m in ops})
            for template, ops in app.openapi()["paths"].items()]
    return sorted({m for pattern, methods in app.state.path_methods if pattern.match(path) for m in methods})


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ServiceError)
    async def _service_error(_request: Request, exc: ServiceError):
        return JSONResponse({"detail": exc.message}, status_code=http_status(exc))

    @app.exception_handler(AuthError)
    async def _auth_error(_request: Request, exc: AuthError):
        headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
        return JSONResponse({"detail": exc.message}, status_code=exc.status, headers=headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        headers = dict(exc.headers or {})
        if exc.status_code == 405:  # the router names only the first matching route's methods
            headers["Allow"] = ", ".join(allowed_methods(app, request.url.path))
            return JSONResponse({"detail": f"{request.method} is not allowed here; allowed: {headers['Allow']}"},
                                status_code=405, headers=headers)
        return JSONResponse({"detail": str(exc.detail)}, status_code=exc.status_code, headers=headers)

    @app.exception_handler(WorkerLost)
    async def _worker_lost(_request: Request, exc: WorkerLost):
        return JSONResponse({"detail": str(exc)}, status_code=503)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_request: Request, exc: RequestValidationError):
        msg = validation_message(exc)
        return JSONResponse({"detail": msg}, status_code=400 if msg.startswith("malformed JSON") else 422)
