"""The REST API under /api/v1 (OpenAPI at /docs).

Every endpoint but /healthz needs a bearer token; commands and mission changes need the
commander role. Client errors answer 4xx with {"detail": "<what is wrong>"}; a 500 is a bug.
"""

from __future__ import annotations

import asyncio
import json
import math
import re
import time
from contextlib import asynccontextmanager
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, FastAPI, Query, Request, Security, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from fastapi.security import HTTPBearer
from pydantic import BaseModel, ConfigDict, Field, model_validator
from starlette.exceptions import HTTPException as StarletteHTTPException

from mission.plan import qgc_plan
from mission.spec import KINDS, MissionSpec

from .auth import AuthError, Principal
from .body_limit import DEFAULT_MAX_BODY_BYTES, BodyLimitMiddleware
from .records import MISSION_STATUSES
from .responses import (
    COMMAND,
    MAX_ROW_ID,
    READ,
    MissionId,
    MissionRef,
    OfficerName,
    VehicleId,
    WatershedName,
    errors,
    media,
)
from .service import Service, ServiceError, ServiceSettings
from .workers import WorkerLost

WS_AUTH_CHECK_S = 0.25  # with the 0.5 s token cache: a revoked socket closes within 0.75 s


def _goto_schema(schema: dict) -> None:
    # what _goto_needs_a_point checks, published: a goto names its point
    schema["if"] = {"properties": {"action": {"const": "goto"}}, "required": ["action"]}
    schema["then"] = {"required": ["latitude_deg", "longitude_deg"],
                      "properties": {"latitude_deg": {"type": "number"}, "longitude_deg": {"type": "number"}}}


class FleetCommand(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra=_goto_schema)

    action: Literal["arm", "disarm", "takeoff", "land", "rtl", "hold", "formation", "goto"]
    vehicles: list[Annotated[int, Field(ge=1, le=250)]] = Field(..., min_length=1, max_length=250)
    altitude_m: float | None = Field(None, ge=2.0, le=120.0, description="takeoff / formation altitude")
    shape: Literal["line", "wedge", "column", "circle", "grid"] = "wedge"
    spacing_m: float = Field(8.0, ge=3.0, le=50.0)
    heading_deg: float = Field(0.0, ge=-360.0, le=360.0)
    speed_mps: float = Field(3.0, ge=0.0, le=12.0)
    duration_s: float = Field(30.0, gt=0.0, le=3600.0)
    avoidance: Literal["filter", "mpc"] = Field("filter", description="formation: safety filter or DCBF-MPC")
    latitude_deg: float | None = Field(None, ge=-90.0, le=90.0, description="goto: where the group's centre goes")
    longitude_deg: float | None = Field(None, ge=-180.0, le=180.0)

    @model_validator(mode="after")
    def _goto_needs_a_point(self):
        if self.action == "goto" and (self.latitude_deg is None or self.longitude_deg is None):
            raise ValueError("goto: give latitude_deg and longitude_deg")
        return self


def _validation_message(exc: RequestValidationError) -> str:
    parts = []
    for err in exc.errors():
        if err.get("type") == "json_invalid":
            return f"malformed JSON: {err.get('ctx', {}).get('error', err.get('msg'))}"
        loc = ".".join(str(x) for x in err.get("loc", ()) if x not in ("body",))
        # the discriminated union puts the mission type into the location; keep it, it helps
        parts.append(f"{loc}: {err.get('msg')}" if loc else str(err.get("msg")))
    return "; ".join(parts) or "invalid request"


class MetricsMiddleware:
    """Request counts and latency per route template; plain ASGI (BaseHTTPMiddleware costs more per request)."""

    def __init__(self, app, metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500

        async def send_wrapper(message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            path = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.requests.labels(scope["method"], path, str(status)).inc()
            self.metrics.latency.labels(path).observe(time.perf_counter() - t0)


# Declares the bearer scheme in OpenAPI; the header itself is read below, so a malformed one gets
# its own message instead of HTTPBearer's generic 403.
bearer = HTTPBearer(auto_error=False, description="an officer's token (`uavcluster officer add`)")


async def principal(request: Request, _scheme: Annotated[object, Security(bearer)] = None) -> Principal:
    return request.app.state.service.authenticate(request.headers.get("authorization"))


async def commander(who: Annotated[Principal, Depends(principal)]) -> Principal:
    if not who.may_command:
        raise AuthError(403, f"officer {who.name!r} is an observer: commanding needs the commander role")
    return who


Observer = Annotated[Principal, Depends(principal)]
Commander = Annotated[Principal, Depends(commander)]


async def _wait_authorised(ws: WebSocket, svc: Service, header: str | None, period_s: float) -> bool:
    """Wait period_s, checking the socket's token every WS_AUTH_CHECK_S: a token revoked meanwhile
    closes the socket (4401, the WebSocket twin of HTTP 401) instead of streaming on. False if closed."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + period_s
    while True:
        try:
            svc.authenticate(header)
        except AuthError as exc:
            await ws.close(code=4401, reason=exc.message[:120])
            return False
        left = deadline - loop.time()
        if left <= 0:
            return True
        await asyncio.sleep(min(left, WS_AUTH_CHECK_S))


def _allowed_methods(app: FastAPI, path: str) -> list[str]:
    """The methods the OpenAPI document declares for the path (every operation of every template
    that matches it)."""
    if not hasattr(app.state, "path_methods"):
        app.state.path_methods = [
            (re.compile("^" + re.sub(r"\\{[^/]+?\\}", "[^/]+", re.escape(template)) + "$"),
             {m.upper() for m in ops})
            for template, ops in app.openapi()["paths"].items()]
    return sorted({m for pattern, methods in app.state.path_methods if pattern.match(path) for m in methods})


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

    app = FastAPI(title="uav-cluster", version="0.1.0", lifespan=lifespan,
                  description="One officer commands a cluster of quadrotors: missions, fleet commands, results.")
    app.state.service = svc

    @app.exception_handler(ServiceError)
    async def _service_error(_request: Request, exc: ServiceError):
        return JSONResponse({"detail": exc.message}, status_code=exc.status)

    @app.exception_handler(AuthError)
    async def _auth_error(_request: Request, exc: AuthError):
        headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
        return JSONResponse({"detail": exc.message}, status_code=exc.status, headers=headers)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException):
        headers = dict(exc.headers or {})
        if exc.status_code == 405:  # the router names only the first matching route's methods
            headers["Allow"] = ", ".join(_allowed_methods(app, request.url.path))
            return JSONResponse({"detail": f"{request.method} is not allowed here; allowed: {headers['Allow']}"},
                                status_code=405, headers=headers)
        return JSONResponse({"detail": str(exc.detail)}, status_code=exc.status_code, headers=headers)

    @app.exception_handler(WorkerLost)
    async def _worker_lost(_request: Request, exc: WorkerLost):
        return JSONResponse({"detail": str(exc)}, status_code=503)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(_request: Request, exc: RequestValidationError):
        msg = _validation_message(exc)
        return JSONResponse({"detail": msg}, status_code=400 if msg.startswith("malformed JSON") else 422)

    app.add_middleware(BodyLimitMiddleware, max_bytes=max_body_bytes)
    app.add_middleware(MetricsMiddleware, metrics=svc.metrics)

    v1 = APIRouter(prefix="/api/v1")

    @app.get("/healthz", tags=["system"])
    async def healthz() -> dict:
        vehicles = svc.gcs.vehicles()
        now = svc.gcs.now()
        return {"status": "ok", "vehicles": len(vehicles),
                "vehicles_connected": sum(1 for v in vehicles if now - v.last_heard_s < 3.0),
                "vehicles_ready": sum(1 for v in vehicles if now - v.last_heard_s < 3.0 and v.healthy
                                      and v.home_lat_deg == v.home_lat_deg),
                "missions_active": len(svc.running)}

    @app.get("/metrics", tags=["system"], response_class=Response,
             responses={**media("text/plain", "Prometheus exposition"), **errors(401)})
    async def metrics(_who: Observer) -> Response:
        now = svc.gcs.now()
        svc.metrics.vehicles.set(sum(1 for v in svc.gcs.vehicles() if now - v.last_heard_s < 3.0))
        svc.metrics.missions_active.set(len(svc.running))
        return Response(svc.metrics.render(), media_type="text/plain; version=0.0.4")

    # -- missions ----------------------------------------------------------------------------------
    @v1.post("/missions", status_code=201, tags=["missions"], responses=errors(*COMMAND, 503))
    async def create_mission(spec: Annotated[MissionSpec, Field(discriminator="type")], who: Commander) -> dict:
        return await svc.submit(spec, who, asyncio.get_running_loop().time())

    @v1.get("/missions", tags=["missions"], responses=errors(*READ))
    def list_missions(_who: Observer, status: Literal[MISSION_STATUSES] | None = None,
                      type: Literal[KINDS] | None = None,
                      limit: Annotated[int, Query(ge=1, le=500)] = 50,
                      offset: Annotated[int, Query(ge=0, le=MAX_ROW_ID)] = 0) -> list[dict]:
        return svc.reads.list_missions(status, type, limit, offset)

    @v1.get("/missions/{mission_id}", tags=["missions"], responses=errors(*READ, 404))
    def get_mission(mission_id: MissionId, _who: Observer) -> dict:
        return svc.reads.mission_dict(mission_id)

    @v1.post("/missions/{mission_id}/abort", tags=["missions"], responses=errors(401, 403, 404, 409, 422))
    async def abort_mission(mission_id: MissionId, who: Commander) -> dict:
        return await svc.abort(mission_id, who)

    @v1.post("/missions/{mission_id}/resume", tags=["missions"], responses=errors(401, 403, 404, 409, 422, 503))
    async def resume_mission(mission_id: MissionId, who: Commander) -> dict:
        return await svc.resume(mission_id, who, asyncio.get_running_loop().time())

    @v1.get("/missions/{mission_id}/result", tags=["results"], responses=errors(*READ, 404, 409))
    def mission_result(mission_id: MissionId, _who: Observer) -> dict:
        return svc.reads.result(mission_id)

    @v1.get("/missions/{mission_id}/result/map.png", tags=["results"], response_class=Response,
            responses={**media("image/png", "the evaluated map", binary=True), **errors(*READ, 404, 409)})
    def mission_map(mission_id: MissionId, _who: Observer) -> Response:
        media, data = svc.reads.artifact(mission_id, "map.png")
        return Response(data, media_type=media)

    @v1.get("/missions/{mission_id}/result.geojson", tags=["results"], response_class=Response,
            responses={**media("application/geo+json", "samples and the map as GeoJSON"),
                       **errors(*READ, 404, 409)})
    def mission_geojson(mission_id: MissionId, _who: Observer) -> Response:
        media, data = svc.reads.artifact(mission_id, "result.geojson")
        return Response(data, media_type=media)

    @v1.get("/missions/{mission_id}/plan", tags=["missions"], response_class=JSONResponse,
            responses=errors(*READ, 404))
    def mission_plan(mission_id: MissionId, _who: Observer,
                     vehicle: Annotated[int | None, Query(ge=1, le=255)] = None) -> Response:
        plan = svc.reads.plan(mission_id)
        if vehicle is not None:
            if vehicle not in plan.sysids:
                raise ServiceError(404, f"vehicle {vehicle} does not fly mission {mission_id} "
                                        f"(its vehicles: {', '.join(map(str, plan.sysids))})")
            body = qgc_plan(plan.leg(vehicle), plan.frame)
            return Response(json.dumps(body, indent=2), media_type="application/json", headers={
                "Content-Disposition": f'attachment; filename="mission{mission_id}-vehicle{vehicle}.plan"'})
        body = {"mission": mission_id, "vehicles": {str(leg.sysid): qgc_plan(leg, plan.frame) for leg in plan.legs}}
        return JSONResponse(body)

    @v1.get("/dust/comparison", tags=["results"], responses=errors(*READ, 404, 409))
    async def dust_comparison(before: MissionRef, after: MissionRef, _who: Observer) -> dict:
        return (await svc.reads.dust_comparison(before, after)).result

    @v1.get("/dust/comparison.png", tags=["results"], response_class=Response,
            responses={**media("image/png", "before, after and difference maps", binary=True),
                       **errors(*READ, 404, 409)})
    async def dust_comparison_png(before: MissionRef, after: MissionRef, _who: Observer) -> Response:
        media, data = (await svc.reads.dust_comparison(before, after)).artifacts["map.png"]
        return Response(data, media_type=media)

    @v1.get("/watersheds/{name}/evaluation", tags=["results"], responses=errors(*READ, 404))
    def watershed_evaluation(name: WatershedName, _who: Observer) -> dict:
        return svc.reads.watershed(name)

    # -- fleet -------------------------------------------------------------------------------------
    @v1.get("/vehicles", tags=["fleet"], responses=errors(401))
    async def list_vehicles(_who: Observer) -> list[dict]:
        return svc.vehicles()

    @v1.get("/vehicles/{vehicle_id}", tags=["fleet"], responses=errors(*READ, 404))
    async def get_vehicle(vehicle_id: VehicleId, _who: Observer) -> dict:
        return svc.vehicle_snapshot(vehicle_id)

    @v1.post("/fleet/commands", tags=["fleet"], responses=errors(*COMMAND, 404, 503))
    async def fleet_command(cmd: FleetCommand, who: Commander) -> dict[str, Any]:
        params = cmd.model_dump(exclude={"action", "vehicles", "latitude_deg", "longitude_deg"})
        if cmd.action == "goto":
            params = {"latitude_deg": cmd.latitude_deg, "longitude_deg": cmd.longitude_deg,
                      "altitude_m": cmd.altitude_m, "speed_mps": cmd.speed_mps}
        elif cmd.action != "formation":
            params = {"altitude_m": cmd.altitude_m} if cmd.action == "takeoff" else {}
        outcomes = await svc.fleet_command(cmd.action, cmd.vehicles, who, **params)
        return {"action": cmd.action, "outcomes": {str(s): o for s, o in outcomes.items()}}

    @v1.get("/audit", tags=["system"], responses=errors(401, 403, 422))
    def audit(_who: Commander, limit: Annotated[int, Query(ge=1, le=1000)] = 100) -> list[dict]:
        return svc.reads.audit_log(limit)

    @v1.post("/officers/{name}/revoke", tags=["system"], responses=errors(401, 403, 404, 422))
    def revoke_officer(name: OfficerName, who: Commander) -> dict:
        """Revoke an officer's token at once: its requests get 401 and its telemetry sockets close."""
        if not svc.revoke(name):
            raise ServiceError(404, f"no officer {name!r}")
        svc.audit(who, "officer.revoke", name, {}, "revoked")
        return {"revoked": name}

    @v1.websocket("/telemetry")
    async def telemetry(ws: WebSocket, token: str | None = None, rate_hz: float = 2.0):
        header = ws.headers.get("authorization") or (f"Bearer {token}" if token else None)
        try:
            svc.authenticate(header)
        except AuthError as exc:
            await ws.close(code=1008, reason=exc.message)
            return
        await ws.accept()
        rate = min(max(rate_hz, 0.2), 20.0) if math.isfinite(rate_hz) else 2.0
        seen = svc.alerts[-1]["seq"] if svc.alerts else 0  # alerts raised from now on
        try:
            while True:
                fresh = svc.alerts_since(seen)
                seen = fresh[-1]["seq"] if fresh else seen
                await ws.send_json({"time_s": svc.gcs.now(), "vehicles": svc.vehicles(),
                                    "missions": [{"id": mid, "progress": run.recorder.fraction}
                                                 for mid, run in svc.running.items()],
                                    "alerts": fresh})
                if not await _wait_authorised(ws, svc, header, 1.0 / rate):
                    return
        except (WebSocketDisconnect, RuntimeError):
            return

    app.include_router(v1)
    return app

