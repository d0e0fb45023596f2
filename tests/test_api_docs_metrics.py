"""The HTTP surface around the API: Swagger UI and ReDoc from vendored assets (no CDN), /metrics
(its route labels, the scrape token, the per-vehicle gauges fed by real MAVLink datagrams, the
formation loops' figures), CORS off by default and on for named origins, and the OpenAPI
document's bearer scheme and WebSocket message schema. In-process app, a real SQLite file, the GCS
on a free loopback UDP port."""

from __future__ import annotations

import asyncio
import re
import socket
import time

import httpx
from pymavlink.dialects.v20 import common as M

from api.app import create_app
from api.auth import add_officer
from api.metrics import _loop_families
from api.service import Service, ServiceSettings
from gcs.formation_flight import LoopStats

SCRAPE_TOKEN = "scrape-me-0123456789"
HOME = (30.2741, 120.1551, 10.0)
PX4_HOLD = (4 << 16) | (3 << 24)  # PX4 custom_mode: main mode AUTO, sub mode LOITER


def _service(tmp_path, **extra) -> tuple[Service, str]:
    settings = ServiceSettings(db_url=f"sqlite:///{tmp_path / 'svc.db'}", origin=HOME,
                               allowed_vehicles=frozenset({1}), metrics_token=SCRAPE_TOKEN, **extra)
    svc = Service(settings)
    with svc.sessions() as s:
        token = add_officer(s, "watcher", "observer")
    return svc, token


def _client(svc: Service) -> httpx.AsyncClient:
    return httpx.AsyncClient(transport=httpx.ASGITransport(app=create_app(svc.settings, svc)),
                             base_url="http://service")


def test_docs_pages_load_only_vendored_assets_and_metrics_name_their_routes(tmp_path):
    async def run():
        svc, token = _service(tmp_path)
        try:
            async with _client(svc) as c:
                pages = {p: await c.get(p) for p in ("/docs", "/redoc")}
                assets = set()
                for r in pages.values():
                    assert r.status_code == 200 and "cdn" not in r.text.lower() and "googleapis" not in r.text
                    assets |= set(re.findall(r'"(/docs-assets/[^"]+)"', r.text))
                fetched = {a: await c.get(a) for a in sorted(assets)}
                await c.get("/no/such/page")
                metrics = (await c.get("/metrics", headers={"Authorization": f"Bearer {token}"})).text
                return pages, fetched, metrics
        finally:
            svc.engine.dispose()

    pages, fetched, metrics = asyncio.run(run())
    assert {"/docs-assets/swagger-ui/swagger-ui-bundle.js", "/docs-assets/swagger-ui/swagger-ui.css",
            "/docs-assets/redoc/redoc.standalone.js"} <= set(fetched)
    assert all(r.status_code == 200 and len(r.content) > 500 for r in fetched.values())  # the favicon is 628 bytes
    assert fetched["/docs-assets/swagger-ui/swagger-ui.css"].headers["content-type"].startswith("text/css")
    assert 'route="/docs",status="200"' in metrics and 'route="/redoc",status="200"' in metrics
    assert 'route="/docs-assets/{path}",status="200"' in metrics
    unmatched = re.findall(r'uavc_http_requests_total\{method="GET",route="unmatched",status="(\d+)"\} (\S+)', metrics)
    assert unmatched == [("404", "1.0")], unmatched  # only the page that does not exist


async def _send_until(svc: Service, port: int, frames: list[bytes], predicate, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        while not predicate():
            assert time.monotonic() < deadline, "the GCS never took the vehicle's frames in"
            for frame in frames:
                sock.sendto(frame, ("127.0.0.1", port))
            await asyncio.sleep(0.05)


def test_metrics_scrape_token_and_per_vehicle_gauges(tmp_path):
    async def run():
        svc, token = _service(tmp_path)
        link = await svc.gcs.connect("udpin://127.0.0.1:0", name="link0")
        try:
            mav = M.MAVLink(None, srcSystem=1, srcComponent=1)
            mav.WIRE_PROTOCOL_VERSION = "2.0"
            flags = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            frames = [mav.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, flags, PX4_HOLD,
                                           M.MAV_STATE_STANDBY).pack(mav),
                      mav.sys_status_encode(0, 0, 0, 500, 15800, -1, 80, 0, 0, 0, 0, 0, 0).pack(mav)]
            await _send_until(svc, link.local_port, frames,
                              lambda: (v := svc.gcs.state.vehicle(1)) is not None and v.battery_remaining == 0.8)
            async with _client(svc) as c:
                by_scrape = await c.get("/metrics", headers={"Authorization": f"Bearer {SCRAPE_TOKEN}"})
                scrape_elsewhere = await c.get("/api/v1/vehicles", headers={"Authorization": f"Bearer {SCRAPE_TOKEN}"})
                anonymous = await c.get("/metrics")
                by_officer = await c.get("/metrics", headers={"Authorization": f"Bearer {token}"})
            return by_scrape, scrape_elsewhere, anonymous, by_officer, svc.gcs.state.vehicle(1).mode
        finally:
            await svc.gcs.close()
            svc.engine.dispose()

    by_scrape, scrape_elsewhere, anonymous, by_officer, mode = asyncio.run(run())
    assert by_scrape.status_code == 200 and by_officer.status_code == 200
    assert anonymous.status_code == 401 and scrape_elsewhere.status_code == 401  # the scrape token opens /metrics only
    text = by_scrape.text
    assert 'uavc_vehicle_battery_remaining{vehicle="1"} 0.8' in text
    assert 'uavc_vehicle_battery_volts{vehicle="1"} 15.8' in text
    assert mode != "UNKNOWN" and f'uavc_vehicle_mode{{mode="{mode}",vehicle="1"}} 1.0' in text
    assert 'uavc_vehicle_armed{vehicle="1"} 0.0' in text
    age = float(re.search(r'uavc_vehicle_link_age_seconds\{vehicle="1"\} (\S+)', text).group(1))
    assert 0.0 <= age < 60.0
    assert 'uavc_vehicle_mission_progress{mission="",vehicle="1"} 0.0' in text


def test_loop_figures_of_each_formation_in_the_air():
    class Flying:  # what the collector reads of a FormationFlight: its LoopStats
        stats = LoopStats(ticks=40, overruns=3, tick_ms=[1.0] * 39 + [9.0])

    families = {f.name: f for f in _loop_families({"formation/1,2": Flying()})}
    assert families["uavc_loop_ticks"].samples[0].value == 40
    assert families["uavc_loop_overruns"].samples[0].value == 3
    quantiles = {s.labels["quantile"]: s.value for s in families["uavc_loop_tick_seconds"].samples}
    assert quantiles["0.5"] == 0.001 and 0.001 < quantiles["0.99"] <= 0.009


def test_cors_is_off_by_default_and_allows_only_named_origins(tmp_path):
    preflight = {"Origin": "http://console.example", "Access-Control-Request-Method": "GET",
                 "Access-Control-Request-Headers": "authorization"}

    async def answers(path, **extra):
        svc, _ = _service(path, **extra)
        try:
            async with _client(svc) as c:
                return (await c.options("/api/v1/missions", headers=preflight),
                        await c.get("/healthz", headers={"Origin": "http://elsewhere.example"}))
        finally:
            svc.engine.dispose()

    (tmp_path / "off").mkdir()
    (tmp_path / "on").mkdir()
    off, _ = asyncio.run(answers(tmp_path / "off"))
    on, other = asyncio.run(answers(tmp_path / "on", cors_origins=("http://console.example",)))
    assert "access-control-allow-origin" not in off.headers
    assert on.status_code == 200 and on.headers["access-control-allow-origin"] == "http://console.example"
    assert "authorization" in on.headers["access-control-allow-headers"].lower()
    assert "access-control-allow-origin" not in other.headers


def test_openapi_declares_the_bearer_scheme_typed_answers_and_the_websocket_message(tmp_path):
    app = create_app(ServiceSettings(db_url=f"sqlite:///{tmp_path / 'doc.db'}"))
    doc = app.openapi()
    assert doc["components"]["securitySchemes"]["officerToken"] == {
        "type": "http", "scheme": "bearer", "description": doc["components"]["securitySchemes"]["officerToken"][
            "description"]}
    message = doc["components"]["schemas"]["TelemetryMessage"]
    assert set(message["required"]) == {"time_s", "vehicles", "missions", "alerts"}
    assert "WS /api/v1/telemetry" in doc["info"]["description"]
    ok = {path: ops["get"]["responses"]["200"]["content"] for path, ops in doc["paths"].items() if "get" in ops}
    assert ok["/api/v1/missions/{mission_id}"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/MissionPublic"}
    assert "image/png" in ok["/api/v1/missions/{mission_id}/result/map.png"]
    assert "application/geo+json" in ok["/api/v1/missions/{mission_id}/result.geojson"]
    assert "application/zip" in ok["/api/v1/missions/{mission_id}/plans.zip"]
