"""World features on the wire: PM2.5 readings and water samples from the payload component
(191), ADS-B intruders, GCS-link failsafe."""

from __future__ import annotations

import json
import math
import struct
import time

import pytest
from pymavlink.dialects.v20 import common as m

from tests.sitl import Gcs, run_sim
from tests.test_sim_mavlink import _upload

PAYLOAD = m.MAV_COMP_ID_ONBOARD_COMPUTER

pytestmark = pytest.mark.sitl

WORLD = {
    "spawn": [{"north_m": 0.0, "east_m": 0.0}],
    "pm25": {"noise_ugm3": 0.2, "before": {"base_ugm3": 45.0}, "after": {"base_ugm3": 35.0}},
    "water_sites": [{"id": 7, "north_m": 0.0, "east_m": 0.0, "radius_m": 5.0,
                     "periods": {"normal": {"pH": 7.1, "COD": 12.0, "TP": 0.05, "NH3N": 0.3, "DO": 6.5}}}],
    "intruders": [{"id": 3, "callsign": "INTR3", "speed_mps": 5.0, "waypoints": [[200, 0, 40], [200, 100, 40]]}],
}


@pytest.fixture
def flying(tmp_path):
    world = tmp_path / "world.json"
    world.write_text(json.dumps(WORLD))
    with run_sim(tmp_path, speedup=4.0, extra=["--world", str(world)]) as sim:
        gcs = Gcs(sim.gcs_port)
        try:
            gcs.wait_heartbeat()
            yield gcs
        finally:
            gcs.close()
    assert "Traceback" not in sim.log()


def named_values(gcs: Gcs, name: str, count: int, timeout_s: float) -> list[float]:
    out = []
    deadline = time.monotonic() + timeout_s
    while len(out) < count and time.monotonic() < deadline:
        msg = gcs.recv("NAMED_VALUE_FLOAT", deadline - time.monotonic(), cond=lambda v: v.name == name,
                       compid=PAYLOAD)
        if msg is not None:
            out.append(msg.value)
    return out


def pm25_over_vehicle_time(gcs: Gcs, vehicle_s: float) -> list[float]:
    """PM25 readings while `vehicle_s` of vehicle time pass (the position stream's clock), so a
    stalled emulator cannot make a silent window look long enough."""
    out, first_ms, last_ms = [], None, None
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and (first_ms is None or last_ms - first_ms < vehicle_s * 1000):
        msg = gcs.recv(["NAMED_VALUE_FLOAT", "LOCAL_POSITION_NED"], 1, compid=None)
        if msg is None:
            continue
        if msg.get_type() == "LOCAL_POSITION_NED":
            last_ms = msg.time_boot_ms
            first_ms = last_ms if first_ms is None else first_ms
        elif msg.name == "PM25":
            out.append(msg.value)
    assert first_ms is not None and last_ms - first_ms >= vehicle_s * 1000, "vehicle time did not advance"
    return out


def test_pm25_readings_follow_the_active_field_and_stop_on_the_ground(flying):
    gcs = flying
    # On the ground the sensor is not reporting: 3 s of vehicle time would hold 6 readings at 2 Hz.
    assert pm25_over_vehicle_time(gcs, 3.0) == []
    gcs.arm_and_takeoff(1, 10.0)
    before = named_values(gcs, "PM25", 10, 10)
    assert len(before) == 10 and abs(sum(before) / 10 - 45.0) < 0.3
    # The phase is the payload's parameter: PARAM_SET to component 191, answered by it.
    wire = struct.unpack("<f", struct.pack("<i", 1))[0]
    gcs.mav.param_set_send(1, PAYLOAD, b"PLD_PM25_PHASE", wire, m.MAV_PARAM_TYPE_INT32)
    echo = gcs.recv("PARAM_VALUE", 10, cond=lambda v: v.param_id == "PLD_PM25_PHASE", compid=PAYLOAD)
    assert echo is not None and struct.unpack("<i", struct.pack("<f", echo.param_value))[0] == 1
    named_values(gcs, "PM25", 2, 3)
    after = named_values(gcs, "PM25", 10, 10)
    assert len(after) == 10 and abs(sum(after) / 10 - 35.0) < 0.3


def test_water_sample_at_a_site_reports_every_indicator(flying):
    """A stock NAV_LOITER_TIME item reached over the site triggers the sampler: no custom command."""
    gcs = flying
    assert gcs.command(1, m.MAV_CMD_USER_1).result == m.MAV_RESULT_UNSUPPORTED  # PX4 has no such command
    home = gcs.recv("HOME_POSITION", 10)
    loiter = {"frame": m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, "command": m.MAV_CMD_NAV_LOITER_TIME, "p1": 2.0,
              "p2": 0.0, "p3": 0.0, "p4": math.nan, "x": home.latitude, "y": home.longitude, "z": 5.0}
    assert _upload(gcs, [loiter]) == m.MAV_MISSION_ACCEPTED
    gcs.arm_and_takeoff(1, 5.0)
    assert gcs.set_mode(1, 4, 4).result == m.MAV_RESULT_ACCEPTED  # AUTO.MISSION
    got = {}
    deadline = time.monotonic() + 30
    while len(got) < 6 and time.monotonic() < deadline:
        msg = gcs.recv("NAMED_VALUE_FLOAT", 1, cond=lambda v: v.name != "PM25", compid=PAYLOAD)
        if msg is not None:
            got[msg.name] = msg.value
    assert got["SITE"] == 7
    assert got["pH"] == pytest.approx(7.1, rel=0.05) and got["DO"] == pytest.approx(6.5, rel=0.05)
    assert set(got) == {"SITE", "pH", "COD", "TP", "NH3N", "DO"}
    text = gcs.recv("STATUSTEXT", 10, cond=lambda t: "Water sample taken at site 7" in t.text, compid=PAYLOAD)
    assert text is not None


def test_intruders_are_reported_as_adsb_vehicles(flying):
    gcs = flying
    first = gcs.recv("ADSB_VEHICLE", 10)
    assert first is not None and first.callsign == "INTR3"
    assert first.flags & m.ADSB_FLAGS_VALID_COORDS
    later = gcs.recv("ADSB_VEHICLE", 10, cond=lambda a: a.lon != first.lon)
    assert later is not None  # it moves
    assert abs(later.hor_velocity - 500) <= 1


def test_gcs_heartbeat_loss_triggers_the_data_link_failsafe(flying):
    gcs = flying
    gcs.set_param(1, "NAV_DLL_ACT", 2, int32=True)  # return
    gcs.set_param(1, "COM_DL_LOSS_T", 5, int32=True)
    gcs.set_param(1, "RTL_RETURN_ALT", 8.0)
    gcs.arm_and_takeoff(1, 8.0)
    end = time.monotonic() + 1.0
    while time.monotonic() < end:  # be a GCS for a while, then go silent
        gcs.mav.heartbeat_send(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        time.sleep(0.2)
    text = gcs.recv("STATUSTEXT", 15, cond=lambda s: "ground station" in s.text)
    assert text is not None
    hb = gcs.recv("HEARTBEAT", 10, cond=lambda h: (h.custom_mode >> 24) & 0xFF == 5)
    assert hb is not None
