"""End to end over real HTTP: a uvicorn service process, an emulator process over UDP, a SQLite file.

One stack serves the module (3 simulated quadrotors at 4x speed, the default world); tests run in
file order and each leaves the fleet landed and idle for the next.
"""

from __future__ import annotations

import json
import signal

import httpx
import pytest

from .stack import geojson_ok, png_ok, run_stack, wait_until

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(900)]
WORLD_SITES = {w["id"]: w for w in json.loads(
    (__import__("pathlib").Path(__file__).resolve().parent.parent / "autopilot_sim/worlds/demo.json").read_text()
)["water_sites"]}


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    with run_stack(tmp_path_factory.mktemp("stack"), vehicles=3, speedup=4.0) as s:
        yield s


def _sites(stack, ids):
    return {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"id": i},
         "geometry": {"type": "Point", "coordinates": stack.lonlat(WORLD_SITES[i]["north_m"],
                                                                    WORLD_SITES[i]["east_m"])}} for i in ids]}


def test_auth_roles_and_health(stack):
    # httpx's default 5 s timeout is too short for a service that a loaded CI machine stalls.
    assert httpx.get(stack.service.url + "/healthz", timeout=30.0).status_code == 200
    anon = stack.client()
    r = anon.get("/missions")
    assert r.status_code == 401 and "bearer" in r.json()["detail"].lower()
    bad = stack.client("uavc_not-a-token")
    assert bad.get("/vehicles").status_code == 401
    obs = stack.client(stack.observer)
    assert obs.get("/vehicles").status_code == 200
    r = obs.post("/missions", json={"type": "patrol", "vehicles": 1, "route": {"type": "LineString",
                                                                              "coordinates": [[0, 0], [0, 0.001]]}})
    assert r.status_code == 403 and "observer" in r.json()["detail"]
    r = obs.post("/fleet/commands", json={"action": "arm", "vehicles": [1]})
    assert r.status_code == 403
    assert stack.client(stack.commander).get("/missions").json() == []  # nothing was half-created
    metrics = httpx.get(stack.service.url + "/metrics", headers={"Authorization": f"Bearer {stack.observer}"})
    assert metrics.status_code == 200 and "uavc_http_requests_total" in metrics.text


def test_bad_requests_get_clear_4xx(stack):
    c = stack.client(stack.commander)
    area = stack.polygon(-60, 0, 0, 60)
    cases = [
        (c.post("/missions", content=b"{not json", headers={"Content-Type": "application/json"}), 400,
         "malformed JSON"),
        (c.post("/missions", json={"type": "firework", "vehicles": 1}), 422, "type"),
        (c.post("/missions", json={"type": "dust_monitoring", "vehicles": 1, "area": area, "altitude_m": 500}),
         422, "altitude_m 500"),
        (c.post("/missions", json={"type": "dust_monitoring", "vehicles": 1,
                                   "area": stack.polygon(-3000, -3000, 3000, 3000)}), 422, "above the"),
        (c.post("/missions", json={"type": "dust_monitoring", "vehicles": 1,
                                   "area": {"type": "Polygon", "coordinates": [[[0, 0], [1, 1]]]}}), 422, ""),
        (c.post("/missions", json={"type": "dust_monitoring", "vehicles": [42], "area": area}), 422,
         "unknown vehicle 42"),
        (c.post("/missions", json={"type": "dust_monitoring", "vehicles": 9, "area": area}), 422,
         "need 9 healthy idle vehicles"),
        (c.post("/missions", json={"type": "dust_monitoring", "vehicles": 1, "area": stack.polygon(130, 20, 170, 60)}),
         422, "from obstacle 1"),
        (c.get("/missions/9999"), 404, "no mission 9999"),
        (c.get("/vehicles/77"), 404, "unknown vehicle 77"),
        (c.post("/fleet/commands", json={"action": "arm", "vehicles": [77]}), 404, "unknown vehicle 77"),
        (c.post("/fleet/commands", json={"action": "explode", "vehicles": [1]}), 422, "action"),
    ]
    for r, status, text in cases:
        assert r.status_code == status, (r.status_code, r.text)
        assert text in r.json()["detail"], r.json()
    assert c.get("/missions").json() == []
    audit = c.get("/audit").json()
    assert any(a["action"] == "mission.create" and a["outcome"].startswith("rejected") for a in audit)


def test_dust_before_after_comparison(stack):
    c = stack.client(stack.commander)
    area = stack.polygon(-90, 0, 0, 60)  # south-east of home, clear of the world's obstacles
    body = {"type": "dust_monitoring", "vehicles": 2, "area": area, "altitude_m": 20, "speed_mps": 10,
            "spacing_m": 20, "phase": "before"}
    r = c.post("/missions", json=body)
    assert r.status_code == 201, r.text
    before = r.json()
    assert before["status"] in ("queued", "planning", "flying") and len(before["vehicles"]) == 2
    plan = c.get(f"/missions/{before['id']}/plan", params={"vehicle": before["vehicles"][0]}).json()
    assert plan["fileType"] == "Plan" and plan["mission"]["items"][0]["command"] == 22  # NAV_TAKEOFF
    done = stack.wait_mission(c, before["id"], ("done", "failed"), 240)
    assert done["status"] == "done", done["message"]
    res = c.get(f"/missions/{before['id']}/result").json()
    stats = res["survey"]["grid_stats"]
    assert 44.0 <= stats["min"] <= stats["max"] <= 50.0, stats
    assert png_ok(c.get(f"/missions/{before['id']}/result/map.png").content)
    assert geojson_ok(c.get(f"/missions/{before['id']}/result.geojson").json())
    stack.wait_idle(c)

    r = c.post("/missions", json={**body, "phase": "after", "compare_with": before["id"]})
    assert r.status_code == 201, r.text
    after = stack.wait_mission(c, r.json()["id"], ("done", "failed"), 240)
    assert after["status"] == "done", after["message"]
    res = c.get(f"/missions/{after['id']}/result").json()
    stats = res["survey"]["grid_stats"]
    assert 33.0 <= stats["min"] <= stats["max"] <= 40.0, stats
    cmp = c.get("/dust/comparison", params={"before": before["id"], "after": after["id"]}).json()
    assert cmp["comparison"]["mean_reduction_ugm3"] > 5.0
    assert png_ok(c.get("/dust/comparison.png", params={"before": before["id"], "after": after["id"]}).content)
    stack.wait_idle(c)


def test_water_sampling_and_watershed(stack):
    c = stack.client(stack.commander)
    body = {"type": "water_sampling", "vehicles": 2, "sites": _sites(stack, [10, 11, 12]), "period": "normal",
            "watershed": "demo-river", "speed_mps": 10, "altitude_m": 5, "hover_s": 2}
    r = c.post("/missions", json=body)
    assert r.status_code == 201, r.text
    m = stack.wait_mission(c, r.json()["id"], ("done", "failed"), 240)
    assert m["status"] == "done", m["message"]
    res = c.get(f"/missions/{m['id']}/result").json()
    assert res["sites_sampled"] == [10, 11, 12]
    by_site = {s["site"]: s for s in res["evaluation"]["sites"]}
    assert by_site[12]["pi"] > 0.4 and by_site[12]["mild_pollution"]
    assert by_site[10]["pi"] < 0.4 and by_site[11]["pi"] < 0.4
    assert geojson_ok(c.get(f"/missions/{m['id']}/result.geojson").json())
    ws = stack.client(stack.observer).get("/watersheds/demo-river/evaluation").json()
    assert ws["missions"] == [m["id"]] and ws["evaluation"]["mild_pollution_sites"] == [12]
    assert stack.client(stack.observer).get("/watersheds/nowhere/evaluation").status_code == 404
    stack.wait_idle(c)


def test_patrol_in_formation(stack):
    c = stack.client(stack.commander)
    route = {"type": "LineString", "coordinates": [stack.lonlat(-20, 10), stack.lonlat(-20, 90)]}
    r = c.post("/missions", json={"type": "patrol", "vehicles": 3, "route": route, "laps": 1, "altitude_m": 15,
                                  "speed_mps": 5, "formation": "line", "spacing_m": 8, "avoidance": "mpc"})
    assert r.status_code == 201, r.text
    m = stack.wait_mission(c, r.json()["id"], ("done", "failed"), 300)
    assert m["status"] == "done", m["message"]
    res = c.get(f"/missions/{m['id']}/result").json()
    assert res["avoidance"] == "mpc"  # the formation flew the DCBF-MPC (the filter path: test_gcs_formation_sitl)
    assert res["min_separation_m"] > 2.0, res
    assert png_ok(c.get(f"/missions/{m['id']}/result/map.png").content)
    assert geojson_ok(c.get(f"/missions/{m['id']}/result.geojson").json())
    stack.wait_idle(c)


def test_abort_brings_the_cluster_home(stack):
    c = stack.client(stack.commander)
    r = c.post("/missions", json={"type": "dust_monitoring", "vehicles": 2, "area": stack.polygon(-150, 0, 0, 100),
                                  "spacing_m": 15, "speed_mps": 6})
    assert r.status_code == 201, r.text
    mid = r.json()["id"]
    stack.wait_mission(c, mid, ("flying",), 60)
    r = c.post(f"/missions/{mid}/abort")
    assert r.status_code == 200 and r.json()["status"] == "aborted", r.text
    assert c.post(f"/missions/{mid}/abort").status_code == 409
    vs = {v["sysid"]: v for v in c.get("/vehicles").json()}
    wait_until(lambda: all(c.get(f"/vehicles/{s}").json()["mode"] in ("RTL", "LAND") or
                           not c.get(f"/vehicles/{s}").json()["in_air"] for s in r.json()["vehicles"]), 30, 0.2,
               "vehicles returning")
    assert set(vs) == {1, 2, 3}
    stack.wait_idle(c, 120)


def test_restart_mid_mission_loses_nothing(stack):
    c = stack.client(stack.commander)
    body = {"type": "water_sampling", "vehicles": 1, "sites": _sites(stack, [9, 10, 11]), "period": "normal",
            "watershed": "restart", "speed_mps": 8, "altitude_m": 5, "hover_s": 2}
    r = c.post("/missions", json=body)
    assert r.status_code == 201, r.text
    mid = r.json()["id"]
    # Stop the service once the first site's sample is stored, while the vehicle is still flying.
    wait_until(lambda: c.get(f"/missions/{mid}").json()["samples"] >= 5, 120, 0.2, "first sample stored")
    stored = c.get(f"/missions/{mid}").json()
    stack.service.stop(signal.SIGKILL)  # no shutdown handler: what was flushed is all there is
    stack.service.start(3)
    c = stack.client(stack.commander)
    m = c.get(f"/missions/{mid}").json()
    assert m["status"] == "interrupted" and "resume" in m["message"]
    assert m["samples"] >= stored["samples"]
    assert c.get("/missions").json()[0]["id"] == mid
    r = c.post(f"/missions/{mid}/resume")
    assert r.status_code == 200, r.text
    m = stack.wait_mission(c, mid, ("done", "failed"), 240)
    assert m["status"] == "done", m["message"]
    assert c.get(f"/missions/{mid}/result").json()["sites_sampled"] == [9, 10, 11]
    # One reading of each of the five indicators per site: the site the vehicle re-flew after the
    # resume (its hover was not yet recorded as reached) is not stored twice.
    assert m["samples"] == 3 * 5
    stack.wait_idle(c)


def test_fleet_commands_and_telemetry(stack):
    c = stack.client(stack.commander)
    r = c.post("/fleet/commands", json={"action": "takeoff", "vehicles": [1, 2], "altitude_m": 8})
    assert r.status_code == 200, r.text
    out = r.json()["outcomes"]
    assert out["1"]["ok"] and out["2"]["ok"], out
    wait_until(lambda: all(c.get(f"/vehicles/{s}").json()["relative_alt_m"] > 6 for s in (1, 2)), 60, 0.2,
               "takeoff")
    r = c.post("/fleet/commands", json={"action": "land", "vehicles": [1, 2]})
    assert all(o["ok"] for o in r.json()["outcomes"].values())
    from websockets.sync.client import connect

    ws_url = stack.service.url.replace("http", "ws") + f"/api/v1/telemetry?token={stack.observer}&rate_hz=5"
    with connect(ws_url) as ws:
        frame = json.loads(ws.recv(timeout=10))
    assert {v["sysid"] for v in frame["vehicles"]} == {1, 2, 3}
    audit = c.get("/audit").json()
    assert any(a["action"] == "fleet.takeoff" and a["officer"] == "alice" for a in audit)
    stack.wait_idle(c)


def test_a_planted_fly_away_is_stopped_by_the_fence_and_the_watchdog(stack):
    """A rogue peer on vehicle 1's offboard link reads back the uploaded mission (nothing at 0,0), then
    takes the vehicle out of its mission towards a point 2 km away: the vehicle's geofence holds it, the
    service's watchdog raises an alert, brings it home and fails the mission with the reason."""
    import math

    import pymap3d
    from websockets.sync.client import connect

    from gcs.upload_checks import has_position

    from .side_link import SideLink

    c = stack.client(stack.commander)
    ws_url = stack.service.url.replace("http", "ws") + f"/api/v1/telemetry?token={stack.observer}&rate_hz=2"
    with connect(ws_url) as ws:
        body = {"type": "dust_monitoring", "vehicles": 2, "area": stack.polygon(-60, -10, 0, 40), "altitude_m": 12,
                "speed_mps": 5, "spacing_m": 20}
        mid = c.post("/missions", json=body).json()["id"]
        stack.wait_mission(c, mid, ("flying",), 60)
        wait_until(lambda: (c.get("/vehicles/1").json()["relative_alt_m"] or 0) > 8.0, 60, 0.2, "vehicle 1 up")
        link = SideLink(stack.sim.api_port(0), 1)
        try:
            items = link.download_mission()
            positioned = [it for it in items if has_position(it.command)]
            for it in positioned:
                n, e, _ = pymap3d.geodetic2ned(it.x / 1e7, it.y / 1e7, stack.home[2], *stack.home)
                assert (it.x, it.y) != (0, 0) and math.hypot(n, e) < 500.0, (it.seq, it.command, it.x, it.y)
            assert link.offboard_fly_away(2000.0, -15.0, 60.0), "the fence took the vehicle out of OFFBOARD"
        finally:
            link.close()
        m = stack.wait_mission(c, mid, ("failed", "done"), 120)
        assert m["status"] == "failed" and "vehicle 1" in m["message"] and "fence" in m["message"], m
        alerts = []
        for _ in range(100):
            alerts += json.loads(ws.recv(timeout=10)).get("alerts", [])
            if any(a["vehicle"] == 1 and a["kind"] == "fence" and a["mission_id"] == mid for a in alerts):
                break
        else:
            raise AssertionError(f"no fence alert for vehicle 1 on the WebSocket: {alerts}")
    v = c.get("/vehicles/1").json()
    n, e, _ = pymap3d.geodetic2ned(v["lat_deg"], v["lon_deg"], stack.home[2], *stack.home)
    assert math.hypot(n, e) < 250.0, "held near the fence, not 2 km away"
    stack.wait_idle(c, 120)
