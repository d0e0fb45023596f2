"""The officer's web console: static files served at / from the API's own origin, and the two reads
only the console needs (who the token belongs to, and what the map's offline base is drawn from).

The page (static/index.html and its ES modules) talks to the same /api/v1 endpoints and telemetry
WebSocket as every other client; the API enforces the roles, the page only hides what an observer
may not do. Leaflet is vendored under static/vendor/leaflet, so nothing is fetched from a CDN.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles

from ..deps import Observer, ServiceDep
from ..errors import ServiceError
from ..responses import errors

STATIC_DIR = Path(__file__).resolve().parent / "static"

router = APIRouter()


@router.get("/", include_in_schema=False)
def console_page() -> FileResponse:
    # no-cache: a browser revalidates the page after an upgrade instead of running an old console
    return FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-cache"})


@router.get("/ui", include_in_schema=False)
def console_alias() -> RedirectResponse:
    return RedirectResponse("/", status_code=307)


@router.get("/api/v1/console/whoami", tags=["console"], responses=errors(401))
def whoami(who: Observer) -> dict:
    """The officer the token belongs to and whether it may command (the console hides commands otherwise)."""
    return {"name": who.name, "role": who.role, "may_command": who.may_command}


@router.get("/api/v1/console/map", tags=["console"], responses=errors(401))
def console_map(svc: ServiceDep, _who: Observer) -> dict:
    """What the console's offline base map is drawn from: the known obstacles (GeoJSON, Points carry
    radius_m), the geofence (Polygon or null), the fleet frame's origin (null until a vehicle has
    reported its home) and the XYZ tile URL of `serve --tiles` (null: no tile layer)."""
    try:
        frame = svc.frame()
        origin = {"lat_deg": frame.lat_deg, "lon_deg": frame.lon_deg, "alt_m": frame.alt_m}
    except ServiceError:
        origin = None
    return {"obstacles": svc.settings.obstacle_map or {"type": "FeatureCollection", "features": []},
            "geofence": svc.settings.geofence, "origin": origin,
            "tiles_url": svc.settings.tiles_url}


def include_console(app: FastAPI) -> None:
    """Serve the console at / and its files under /static."""
    app.include_router(router)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")
