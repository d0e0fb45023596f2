"""The OpenAPI document: the service's description (roles, errors, the telemetry WebSocket, which
OpenAPI cannot declare as an operation) and the WebSocket's message schema among the components,
so a client generator and ReDoc show it beside the HTTP bodies."""

from __future__ import annotations

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from .schemas import TelemetryMessage

DESCRIPTION = """One officer commands a cluster of quadrotors: missions, fleet commands, results.

**Auth.** Every endpoint but `/healthz` needs `Authorization: Bearer <token>` (Authorize above;
tokens come from `uavcluster officer add NAME --role commander|observer`). Observers read;
commanders also create missions and command the fleet. `/metrics` also takes the scrape token of
`--metrics-token`.

**Errors.** Every 4xx is `{"detail": "<what is wrong>"}`: 404 no such thing, 409 not in a state
that allows it, 422 refused as it stands (geometry, fence, range, fleet), 503 not possible yet.

**Telemetry WebSocket** `WS /api/v1/telemetry?token=<token>&rate_hz=2` (or the `Authorization`
header): after the handshake the service pushes one JSON message every 1/`rate_hz` seconds
(`rate_hz` clamped to 0.2-20), schema `TelemetryMessage` below: `time_s` (the GCS clock),
`vehicles` (each as `GET /api/v1/vehicles` answers), `missions` (`id`, `progress` 0-1 of those in
flight) and `alerts` raised since the previous message (`seq`, `time`, `mission_id`, `vehicle`,
`kind`, `message`). The client sends nothing. A missing or unknown token closes the socket with
code 1008; a token revoked while it is open closes it with 4401 within 0.75 s.
"""


def install_openapi(app: FastAPI) -> None:
    def openapi() -> dict:
        if app.openapi_schema is None:
            doc = get_openapi(title=app.title, version=app.version, description=DESCRIPTION, routes=app.routes)
            schemas = doc.setdefault("components", {}).setdefault("schemas", {})
            message = TelemetryMessage.model_json_schema(ref_template="#/components/schemas/{model}")
            for name, schema in message.pop("$defs", {}).items():
                schemas.setdefault(name, schema)
            schemas["TelemetryMessage"] = message
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi
