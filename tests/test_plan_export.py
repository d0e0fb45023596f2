"""QGroundControl .plan export (GET /api/v1/missions/{id}/plan?vehicle=N and .../plans.zip), each
file read back by an independent reader: MAVSDK's MissionRaw.import_qgroundcontrol_mission.

The app runs in-process over a real SQLite file with a planned mission stored in it (no vehicles:
the export reads only the stored plan); MAVSDK needs a system to make its plugin, so the test
sends it heartbeats from a pymavlink sender on a free loopback port."""

from __future__ import annotations

import asyncio
import io
import json
import socket
import zipfile

import httpx
import numpy as np
import pytest
from pymavlink.dialects.v20 import common as M

from api.app import create_app
from api.auth import add_officer
from api.db import Mission
from api.service import Service, ServiceSettings
from mission.planner import plan_mission
from mission.spec import DustSpec, WaterSpec
from tests.test_mission_planner import FRAME, HOME, lonlat, polygon, view

mavsdk = pytest.importorskip("mavsdk")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync  # noqa: E402

FENCE_VERTEX = M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def _exported(tmp_path, plan) -> tuple[dict[str, httpx.Response], dict[str, bytes]]:
    settings = ServiceSettings(db_url=f"sqlite:///{tmp_path / 'plans.db'}", origin=HOME)
    svc = Service(settings)
    try:
        with svc.sessions() as s:
            token = add_officer(s, "reader", "observer")
            m = Mission(kind=plan.kind, owner="reader", status="done", spec={}, plan=plan.to_dict(),
                        vehicle_progress={})
            s.add(m)
            s.commit()
            mid = m.id
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=create_app(settings, svc)),
                                     base_url="http://service/api/v1",
                                     headers={"Authorization": f"Bearer {token}"}) as c:
            answers = {"none": await c.get(f"/missions/{mid}/plan"),
                       "one": await c.get(f"/missions/{mid}/plan", params={"vehicle": plan.sysids[0]}),
                       "stranger": await c.get(f"/missions/{mid}/plan", params={"vehicle": 99}),
                       "zip": await c.get(f"/missions/{mid}/plans.zip")}
        with zipfile.ZipFile(io.BytesIO(answers["zip"].content)) as zf:
            files = {name: zf.read(name) for name in zf.namelist()}
        return answers, files
    finally:
        svc.engine.dispose()


async def _import_with_mavsdk(paths) -> list:
    """MAVSDK's reading of each .plan file (mission items, fence items)."""
    port = _free_udp_port()
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as mav:
        await mav.add_any_connection(f"udpin://127.0.0.1:{port}")
        sender = M.MAVLink(None, srcSystem=1, srcComponent=1)
        heartbeat = sender.heartbeat_encode(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0, 0,
                                            M.MAV_STATE_STANDBY).pack(sender)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            async def beat() -> None:
                while True:
                    sock.sendto(heartbeat, ("127.0.0.1", port))
                    await asyncio.sleep(0.1)

            beating = asyncio.create_task(beat())
            try:
                system = await mav.first_autopilot(timeout_s=20.0)
                assert system is not None, "MAVSDK heard no autopilot"
                plugin = MissionRawAsync(system)
                try:  # destroyed before Mavsdk is (tests/test_mavsdk_conformance.py says why)
                    return [await plugin.import_qgroundcontrol_mission(str(p)) for p in paths]
                finally:
                    plugin.destroy()
            finally:
                beating.cancel()


@pytest.mark.parametrize("spec", [
    DustSpec(vehicles=2, area=polygon(-90, 0, 0, 60), spacing_m=20),
    WaterSpec(vehicles=2, sites={"type": "MultiPoint", "coordinates": [lonlat(-30, 10), lonlat(20, 50)]}),
], ids=["dust", "water"])
def test_each_vehicles_plan_is_read_by_mavsdk_with_its_takeoff_at_home_and_the_fence(tmp_path, spec):
    plan = plan_mission(spec, view(n=2), FRAME)
    answers, files = asyncio.run(_exported(tmp_path, plan))
    assert answers["none"].status_code == 400
    assert "?vehicle=N" in answers["none"].json()["detail"] and "plans.zip" in answers["none"].json()["detail"]
    assert answers["stranger"].status_code == 404
    one = answers["one"]
    assert one.status_code == 200 and one.headers["content-type"].startswith("application/json")
    assert 'filename="mission1-vehicle1.plan"' in one.headers["content-disposition"]
    assert answers["zip"].headers["content-type"] == "application/zip"
    assert sorted(files) == ["mission1-vehicle1.plan", "mission1-vehicle2.plan"]
    assert json.loads(files["mission1-vehicle1.plan"]) == one.json()

    for name in files:
        (tmp_path / name).write_bytes(files[name])
    imported = asyncio.run(_import_with_mavsdk([tmp_path / name for name in sorted(files)]))
    for name, data, leg in zip(sorted(files), imported, plan.legs, strict=True):
        doc = json.loads(files[name])
        items = data.mission_items
        assert len(items) == len(doc["mission"]["items"]) == len(leg.items(FRAME, start_ne=leg.home_ne))
        takeoff = items[0]
        home_lat, home_lon, _ = (float(np.squeeze(x)) for x in FRAME.geodetic(np.array([*leg.home_ne[:2], 0.0])))
        assert takeoff.command == M.MAV_CMD_NAV_TAKEOFF
        assert abs(takeoff.x - home_lat * 1e7) <= 1 and abs(takeoff.y - home_lon * 1e7) <= 1  # 1e-7 degree
        nav = [it for it in items if it.command in (M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_WAYPOINT,
                                                     M.MAV_CMD_NAV_LOITER_TIME, M.MAV_CMD_NAV_LAND)]
        assert nav and all(it.frame == M.MAV_FRAME_GLOBAL_RELATIVE_ALT for it in nav)
        fence = data.geofence_items
        assert [it.command for it in fence] == [FENCE_VERTEX] * 4
        lats, lons = [it.x for it in fence], [it.y for it in fence]
        # every position the vehicle flies to lies inside the fence's bounding box
        assert all(min(lats) <= it.x <= max(lats) and min(lons) <= it.y <= max(lons) for it in nav)
