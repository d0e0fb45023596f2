"""The PX4 SITL tier: the GCS and the service fly real PX4 (SIH quadrotors) unchanged.

Run with `make test-px4` and PX4_SITL_BIN set to a built px4 binary of px4_sitl_default; without
it every test here is skipped with a line that says how to enable the tier. PX4 runs in real
time and binds fixed ports, so the tier is slow and one fleet runs at a time.
"""

from __future__ import annotations

import asyncio
import json
import math
import signal

import numpy as np
import pymap3d
import pytest
from pymavlink.dialects.v20 import common as M

from bench.px4_sitl import ENABLE_HINT, GCS_PORT, CuttableRelay, px4_binary, run_px4_fleet
from gcs.cli import formation_for
from gcs.control.consensus import Leader, Limits
from gcs.formation_flight import FormationFlight, FormationPlan
from gcs.frames import FleetFrame
from gcs.ground_control import GroundControl
from gcs.upload_checks import has_position
from tests.side_link import SideLink
from tests.sitl import wait_until
from tests.stack import WORLD, Service, Stack, free_tcp_port, officer_token, png_ok, world_home

pytestmark = pytest.mark.skipif(px4_binary() is None, reason=ENABLE_HINT)
N = 3
ORIGIN = world_home()


@pytest.fixture(scope="module")
def px4(tmp_path_factory):
    with run_px4_fleet(px4_binary(), N, tmp_path_factory.mktemp("px4"), ORIGIN, world=WORLD) as fleet:
        yield fleet


def test_group_commands_and_formation_fly_px4_and_leave_its_parameters_as_they_were(px4):
    async def scenario() -> dict:
        gcs = GroundControl()
        await gcs.connect(f"udpin://127.0.0.1:{GCS_PORT}")
        try:
            ids = [v.sysid for v in await gcs.wait_for_vehicles(N, 60)]
            saved = {s: (await gcs.get_param(s, "RTL_RETURN_ALT"), await gcs.get_param(s, "MIS_TAKEOFF_ALT"))
                     for s in ids}
            out = await gcs.group(ids, "arm_takeoff", alt_m=8.0)
            assert all(o.ok for o in out.values()), out

            async def up():
                while not all(gcs.vehicle(s).relative_alt_m > 7.0 for s in ids):
                    await asyncio.sleep(0.2)
            await asyncio.wait_for(up(), 90)
            frame = FleetFrame.at_home_of(gcs.vehicle(ids[0]))
            start = np.array([frame.vehicle_origin(gcs.vehicle(s)) + gcs.vehicle(s).pos_ned_m for s in ids]).mean(0)
            start[2] = -8.0
            vel = np.array([2.0, 0.0, 0.0])
            plan = FormationPlan(formation_for("wedge", N, 6.0), lambda t: Leader(start + vel * t, vel, 0.0),
                                 limits=Limits(along_track_min_mps=None, speed_max_mps=5.0))
            flight = FormationFlight(gcs, ids, plan, frame)
            stats = await flight.run(25.0)
            pos, _, _ = flight.measured()
            error = float(np.linalg.norm(pos - flight.controller.slots(plan.reference(25.0)), axis=1).max())
            await flight.disengage()
            assert all(o.ok for o in (await gcs.cluster_rtl(ids)).values())

            async def down():
                while any(gcs.vehicle(s).armed for s in ids):
                    await asyncio.sleep(0.5)
            await asyncio.wait_for(down(), 180)
            assert {s: await gcs.restore_params(s) for s in ids} == {s: {} for s in ids}
            after = {s: (await gcs.get_param(s, "RTL_RETURN_ALT"), await gcs.get_param(s, "MIS_TAKEOFF_ALT"))
                     for s in ids}
            assert after == saved, "the vehicles' RTL and takeoff parameters are back as they were"
            return {"error_m": error, **stats.summary()}
        finally:
            await gcs.close()

    result = asyncio.run(scenario())
    assert result["error_m"] < 2.5 and not result["dropped"], result


@pytest.fixture(scope="module")
def stack(px4, tmp_path_factory):
    d = tmp_path_factory.mktemp("service")
    db_url = f"sqlite:///{d / 'uavcluster.db'}"
    commander, observer = officer_token(db_url, "alice", "commander"), officer_token(db_url, "bob", "observer")
    service_port = free_tcp_port()  # a UDP port is as free as the TCP one here; the relay owns 14550
    relay = CuttableRelay(GCS_PORT, service_port)
    service = Service(free_tcp_port(), db_url, service_port, 1.0, d / "service.log")
    try:
        service.start(N, timeout_s=120)
        st = Stack(None, service, commander, observer, px4.instances[0].home)
        st.relay, st.px4 = relay, px4
        yield st
    finally:
        service.stop()
        relay.close()


def _sites(stack: Stack, ids: list[int]) -> dict:
    world = json.loads(WORLD.read_text())
    by_id = {s["id"]: s for s in world["water_sites"]}
    return {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"id": i},
         "geometry": {"type": "Point", "coordinates": stack.lonlat(by_id[i]["north_m"], by_id[i]["east_m"])}}
        for i in ids]}


def _no_item_at_null_island(stack: Stack, index: int) -> list:
    link = SideLink.px4(index)
    try:
        items = link.download_mission()
    finally:
        link.close()
    home = stack.px4.instances[index].home
    positioned = [it for it in items if has_position(it.command)]
    assert positioned, "the service uploaded a mission"
    for it in positioned:
        n, e, _ = pymap3d.geodetic2ned(it.x / 1e7, it.y / 1e7, home[2], *home)
        assert (it.x, it.y) != (0, 0) and math.hypot(n, e) < 500.0, (it.seq, it.command, it.x, it.y)
    return items


def test_dust_survey_flies_px4_with_payload_samples_and_no_item_at_null_island(stack):
    c = stack.client(stack.commander)
    body = {"type": "dust_monitoring", "vehicles": N, "area": stack.polygon(-60, -10, 0, 50), "altitude_m": 15,
            "speed_mps": 6, "spacing_m": 20, "phase": "before"}
    r = c.post("/missions", json=body)
    assert r.status_code == 201, r.text
    mid = r.json()["id"]
    stack.wait_mission(c, mid, ("flying",), 120)
    items = _no_item_at_null_island(stack, 0)
    assert items[0].command == M.MAV_CMD_NAV_TAKEOFF
    m = stack.wait_mission(c, mid, ("done", "failed"), 400)
    assert m["status"] == "done", m["message"]
    assert m["samples"] > 20
    res = c.get(f"/missions/{mid}/result").json()
    assert 44.0 <= res["survey"]["grid_stats"]["min"] <= res["survey"]["grid_stats"]["max"] <= 50.0
    assert png_ok(c.get(f"/missions/{mid}/result/map.png").content)
    stack.wait_idle(c, 240)


def test_water_survey_flies_px4_and_the_payload_samples_every_site(stack):
    c = stack.client(stack.commander)
    body = {"type": "water_sampling", "vehicles": N, "sites": _sites(stack, [10, 11, 12]), "period": "normal",
            "watershed": "px4-river", "speed_mps": 6, "altitude_m": 5, "hover_s": 2}
    r = c.post("/missions", json=body)
    assert r.status_code == 201, r.text
    m = stack.wait_mission(c, r.json()["id"], ("done", "failed"), 400)
    assert m["status"] == "done", m["message"]
    res = c.get(f"/missions/{m['id']}/result").json()
    assert res["sites_sampled"] == [10, 11, 12]
    by_site = {s["site"]: s for s in res["evaluation"]["sites"]}
    assert by_site[12]["pi"] > 0.4 and by_site[10]["pi"] < 0.4
    stack.wait_idle(c, 240)


def test_patrol_flies_px4_in_formation(stack):
    c = stack.client(stack.commander)
    route = {"type": "LineString", "coordinates": [stack.lonlat(-20, 0), stack.lonlat(-20, 60)]}
    r = c.post("/missions", json={"type": "patrol", "vehicles": N, "route": route, "laps": 1, "altitude_m": 12,
                                  "speed_mps": 4, "formation": "line", "spacing_m": 8})
    assert r.status_code == 201, r.text
    m = stack.wait_mission(c, r.json()["id"], ("done", "failed"), 400)
    assert m["status"] == "done", m["message"]
    assert c.get(f"/missions/{m['id']}/result").json()["min_separation_m"] > 2.0
    stack.wait_idle(c, 240)


def test_abort_and_a_resume_after_the_service_died(stack):
    c = stack.client(stack.commander)
    body = {"type": "dust_monitoring", "vehicles": 2, "area": stack.polygon(-80, -10, 0, 40), "altitude_m": 12,
            "speed_mps": 5, "spacing_m": 20}
    mid = c.post("/missions", json=body).json()["id"]
    m = stack.wait_mission(c, mid, ("flying",), 120)
    wait_until(lambda: all((c.get(f"/vehicles/{s}").json()["relative_alt_m"] or 0) > 5.0 for s in m["vehicles"]),
               90, 0.5, "the mission's vehicles airborne")
    r = c.post(f"/missions/{mid}/abort")
    assert r.status_code == 200 and r.json()["status"] == "aborted", r.text
    stack.wait_idle(c, 240)

    mid = c.post("/missions", json=body).json()["id"]
    wait_until(lambda: c.get(f"/missions/{mid}").json()["samples"] >= 10, 180, 0.5, "samples stored")
    stack.service.stop(signal.SIGKILL)
    stack.service.start(N, timeout_s=120)
    c = stack.client(stack.commander)
    assert c.get(f"/missions/{mid}").json()["status"] == "interrupted"
    assert c.post(f"/missions/{mid}/resume").status_code == 200
    m = stack.wait_mission(c, mid, ("done", "failed"), 400)
    assert m["status"] == "done", m["message"]
    stack.wait_idle(c, 240)


def test_a_link_cut_mid_flight_does_not_stop_the_mission(stack):
    c = stack.client(stack.commander)
    body = {"type": "water_sampling", "vehicles": 2, "sites": _sites(stack, [10, 11]), "period": "normal",
            "watershed": "px4-cut", "speed_mps": 5, "altitude_m": 5, "hover_s": 2}
    mid = c.post("/missions", json=body).json()["id"]
    stack.wait_mission(c, mid, ("flying",), 120)
    wait_until(lambda: (c.get("/vehicles/1").json()["relative_alt_m"] or 0) > 3.0, 60, 0.5, "airborne")
    stack.relay.cut(6.0)  # both ways; PX4's data-link failsafe is off by default (NAV_DLL_ACT 0)
    m = stack.wait_mission(c, mid, ("done", "failed"), 400)
    assert m["status"] == "done", m["message"]
    assert stack.relay.dropped > 0
    stack.wait_idle(c, 240)


def test_a_planted_fly_away_is_stopped_by_the_fence_and_the_watchdog(stack):
    """A rogue peer takes vehicle 1 out of its mission towards a point 2 km away. (A far mission item
    is not a fly-away on PX4: its feasibility check refuses waypoints outside the fence the mission
    uploaded, so the plant that flies is an offboard setpoint stream.)"""
    c = stack.client(stack.commander)
    body = {"type": "dust_monitoring", "vehicles": 2, "area": stack.polygon(-60, -10, 0, 40), "altitude_m": 12,
            "speed_mps": 5, "spacing_m": 20}
    mid = c.post("/missions", json=body).json()["id"]
    stack.wait_mission(c, mid, ("flying",), 120)
    wait_until(lambda: (c.get("/vehicles/1").json()["relative_alt_m"] or 0) > 8.0, 90, 0.5, "vehicle 1 airborne")
    home = stack.px4.instances[0].home
    link = SideLink.px4(0)
    try:
        stopped = link.offboard_fly_away(2000.0, -15.0, 120.0)
    finally:
        link.close()
    assert stopped, "the autopilot left OFFBOARD (the fence's Hold, then the service's recall)"
    farthest = [0.0]

    def ended():
        v = c.get("/vehicles/1").json()
        if v["lat_deg"] is not None:
            n, e, _ = pymap3d.geodetic2ned(v["lat_deg"], v["lon_deg"], home[2], *home)
            farthest[0] = max(farthest[0], math.hypot(n, e))
        m = c.get(f"/missions/{mid}").json()
        return m if m["status"] in ("failed", "done") else None

    m = wait_until(ended, 300, 0.5, "mission ended")
    assert m["status"] == "failed", m
    assert "vehicle 1" in m["message"] and "fence" in m["message"], m["message"]
    stack.wait_idle(c, 300)
    assert farthest[0] < 250.0, f"vehicle 1 got {farthest[0]:.0f} m from home"
