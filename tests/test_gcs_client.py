"""The ground station's client side against real emulator processes over UDP (and pure parts)."""

from __future__ import annotations

import asyncio
import math

import pytest
from pymavlink.dialects.v20 import common as m

from gcs.errors import CommandError, LinkError, ParamError, UnknownVehicle
from gcs.ground_control import GroundControl, MissionItem
from gcs.links import LinkUrl, SequenceStats
from gcs.px4 import mode_name, mode_numbers
from gcs.tlog import read_tlog
from gcs.upload_checks import UploadRefused
from tests.sitl import run_sim


@pytest.mark.parametrize(("url", "expected"), [
    ("udpin://0.0.0.0:14550", ("udpin", "0.0.0.0", 14550)),
    ("udp://:14540", ("udpin", "0.0.0.0", 14540)),
    ("udpout://127.0.0.1:14580", ("udpout", "127.0.0.1", 14580)),
])
def test_link_urls(url, expected):
    u = LinkUrl.parse(url)
    assert (u.scheme, u.host, u.port) == expected


def test_serial_and_bad_urls():
    s = LinkUrl.parse("serial:///dev/ttyUSB0:57600")
    assert (s.device, s.baud) == ("/dev/ttyUSB0", 57600)
    for bad in ("tcp://x:1", "udpin://0.0.0.0:99999", "udpout://:14550", "serial:///dev/ttyUSB0"):
        with pytest.raises(LinkError):
            LinkUrl.parse(bad)


def test_sequence_loss_counts_gaps_and_wraps():
    s = SequenceStats()
    for seq in [250, 251, 253, 254, 255, 0, 3]:
        s.update(seq)
    assert s.lost == 1 + 2 and s.received == 7
    assert s.loss_fraction == pytest.approx(3 / 10)


def test_px4_mode_names_round_trip():
    for name in ("POSCTL", "HOLD", "MISSION", "RTL", "LAND", "OFFBOARD", "TAKEOFF"):
        main, sub = mode_numbers(name)
        assert mode_name((main << 16) | (sub << 24)) == name
    with pytest.raises(ValueError):
        mode_numbers("WARP")


async def _session(sim, tmp_path):
    gcs = GroundControl()
    tlog = tmp_path / "flight.tlog"
    await gcs.connect(f"udpin://127.0.0.1:{sim.gcs_port}", name="gcs", tlog_path=tlog)
    try:
        vs = await gcs.wait_for_vehicles(3, timeout_s=20)
        assert [v.sysid for v in vs] == [1, 2, 3]
        assert all(v.mode == "HOLD" and not v.armed for v in vs)
        # Parameters: float and INT32 (bytewise) both round-trip.
        assert await gcs.set_param(1, "MIS_TAKEOFF_ALT", 6.0) == pytest.approx(6.0)
        assert await gcs.set_param(1, "COM_OBL_RC_ACT", 4) == 4
        assert await gcs.get_param(1, "COM_OBL_RC_ACT") == 4
        # A parameter the vehicle does not list is never sent.
        with pytest.raises(ParamError, match="has no parameter NOT_A_PARAM"):
            await gcs.set_param(1, "NOT_A_PARAM", 1.0)
        # A journaled change is put back by restore_params, and only the first old value counts.
        before = await gcs.get_param(2, "RTL_RETURN_ALT")
        await gcs.set_param(2, "RTL_RETURN_ALT", before + 7.0, remember=True)
        await gcs.set_param(2, "RTL_RETURN_ALT", before + 9.0, remember=True)
        assert await gcs.restore_params(2) == {}
        assert await gcs.get_param(2, "RTL_RETURN_ALT") == pytest.approx(before)
        assert gcs.params.journaled(2) == {}
        # A refused command carries its MAV_RESULT.
        with pytest.raises(CommandError) as err:
            await gcs.set_mode(2, "OFFBOARD")
        assert err.value.result == m.MAV_RESULT_DENIED
        # Group commands: per-vehicle outcomes, an unknown vehicle does not stall the others.
        out = await gcs.group([1, 2, 3, 9], "arm")
        assert [out[s].ok for s in (1, 2, 3)] == [True, True, True]
        assert not out[9].ok and "no vehicle" in out[9].error
        out = await gcs.group([1, 2, 3], "takeoff", stagger_s=0.2, alt_m=5.0)
        assert all(o.ok for o in out.values())

        async def airborne():
            while not all(v.relative_alt_m > 4.2 for v in gcs.vehicles()):
                await asyncio.sleep(0.1)

        await asyncio.wait_for(airborne(), 30)
        # goto (DO_REPOSITION as COMMAND_INT): vehicle 1 flies 20 m north and holds there.
        v1 = gcs.vehicle(1)
        target_lat = v1.lat_deg + 20.0 / 111_320.0
        await gcs.goto(1, target_lat, v1.lon_deg, v1.home_alt_m + 5.0, 4.0)

        async def arrived():
            while abs(gcs.vehicle(1).lat_deg - target_lat) * 111_320.0 > 1.0:
                await asyncio.sleep(0.1)

        await asyncio.wait_for(arrived(), 30)
        assert gcs.vehicle(1).mode == "HOLD"
        # Mission upload and download of vehicle 3.
        home = gcs.vehicle(3)
        items = [MissionItem(m.MAV_CMD_NAV_WAYPOINT, home.home_lat_deg + 1e-4 * k, home.home_lon_deg, 8.0,
                             param2=1.0) for k in range(1, 4)]
        items.append(MissionItem(m.MAV_CMD_DO_CHANGE_SPEED, param1=1.0, param2=4.0, param3=-1.0, param4=0.0,
                                 frame=m.MAV_FRAME_MISSION))
        # An item at 0,0, or farther from home than the mission reaches, never leaves the GCS.
        with pytest.raises(UploadRefused, match=r"item 1 \(MAV_CMD_NAV_WAYPOINT\).*0,0"):
            await gcs.upload_mission(3, [items[0], MissionItem(m.MAV_CMD_NAV_WAYPOINT, 0.0, 0.0, 8.0)])
        with pytest.raises(UploadRefused, match="beyond the mission's extent of 20 m"):
            await gcs.upload_mission(3, items, max_distance_m=20.0)
        await gcs.upload_mission(3, items, max_distance_m=100.0)
        back = await gcs.download_mission(3)
        assert len(back) == len(items)
        for a, b in zip(items, back, strict=True):
            assert (a.command, a.frame) == (b.command, b.frame)
            assert a.lat_deg == pytest.approx(b.lat_deg, abs=1e-7) and a.param2 == pytest.approx(b.param2)
        # Everyone lands; link health shows the traffic and no loss on loopback.
        out = await gcs.group([1, 2, 3], "land")
        assert all(o.ok for o in out.values())
        health = gcs.link_health()
        # Telemetry comes every ~30 ms; 3 s, not 1 s, because a stall of this process just before the
        # read leaves the newest datagrams unread. A link that stopped updating still fails.
        assert all(h["received"] > 20 and h["lost"] == 0 and h["last_message_age_s"] < 3.0 for h in health), health
        with pytest.raises(UnknownVehicle):
            gcs.vehicle(42)
    finally:
        await gcs.close()
    packets = read_tlog(tlog)
    assert len(packets) > 100
    parser = m.MAVLink(None)
    kinds = {parser.decode(bytearray(p)).get_type() for _, p in packets}
    assert {"HEARTBEAT", "COMMAND_LONG", "COMMAND_ACK"} <= kinds
    times = [t for t, _ in packets]
    assert times == sorted(times) and not math.isnan(times[0])


@pytest.mark.sitl
def test_ground_control_commands_params_missions_groups_and_tlog(tmp_path):
    with run_sim(tmp_path, vehicles=3, speedup=3.0) as sim:
        asyncio.run(asyncio.wait_for(_session(sim, tmp_path), 120))
        assert "Traceback" not in sim.log()
