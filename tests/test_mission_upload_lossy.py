"""Mission uploads through a link that loses 30 % each way and reorders (0-100 ms of jitter per
datagram), against the emulator's PX4-strict mission service: a count that arrives after item 0, or
an item after the transfer ended, is answered with MAV_MISSION_ERROR and a critical STATUSTEXT, as
PX4 does, and ends the upload. The ground station must therefore never have a copy in flight behind
the one the autopilot acts on; every upload here must end accepted, with the items stored as sent."""

from __future__ import annotations

import asyncio

import pytest
from pymavlink.dialects.v20 import common as m

from bench.lossy_relay import TO_SERVICE, TO_VEHICLE, LossyRelay
from gcs.ground_control import GroundControl, MissionItem
from tests.sitl import free_port_plan, run_sim

UPLOADS = 4


@pytest.mark.sitl
@pytest.mark.timeout(300)
def test_uploads_over_a_lossy_reordering_link_all_end_accepted(tmp_path):
    _, gcs_port = free_port_plan(1)

    async def upload_all(relay: LossyRelay) -> list[str]:
        gcs = GroundControl()
        try:
            await gcs.connect(f"udpin://127.0.0.1:{gcs_port}")
            await gcs.wait_for_vehicles(1, timeout_s=60.0)
            home = gcs.vehicle(1)
            texts = []
            for k in range(UPLOADS):
                count = 3 + 2 * k  # short ones too: their end comes soonest after a stale copy
                items = [MissionItem(m.MAV_CMD_NAV_WAYPOINT, home.home_lat_deg + 1e-4 * (j + k),
                                     home.home_lon_deg, 20.0) for j in range(count)]
                kind = m.MAV_MISSION_TYPE_MISSION
                if k % 2:
                    kind = m.MAV_MISSION_TYPE_FENCE
                    items = [MissionItem(m.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, home.home_lat_deg + d_lat,
                                         home.home_lon_deg + d_lon, 0.0, param1=4.0, frame=m.MAV_FRAME_GLOBAL)
                             for d_lat, d_lon in ((-1e-3, -1e-3), (-1e-3, 1e-3), (1e-3, 1e-3), (1e-3, -1e-3))]
                await gcs.upload_mission(1, items, kind)
                stored = await gcs.download_mission(1, kind)
                assert [(round(i.lat_deg, 6), round(i.lon_deg, 6)) for i in stored] == \
                       [(round(i.lat_deg, 6), round(i.lon_deg, 6)) for i in items], k
            texts = [str(text) for _t, _sev, text in gcs.vehicle(1).statustext]
            return texts
        finally:
            await gcs.close()

    async def main() -> tuple[list[str], dict]:
        relay = LossyRelay(("127.0.0.1", gcs_port), loss=0.3, jitter_s=(0.0, 0.1), seed=5)
        with relay, run_sim(tmp_path, vehicles=1, gcs_port=relay.port):
            texts = await asyncio.wait_for(upload_all(relay), 240)
        return texts, relay.stats.as_dict()

    texts, stats = asyncio.run(main())
    for direction in (TO_SERVICE, TO_VEHICLE):  # the link really lost datagrams both ways
        assert stats[direction]["dropped"] > 0.2 * stats[direction]["received"], stats
    refusals = [t for t in texts if "Busy" in t or "No transfer" in t]
    assert refusals == [], refusals
