"""The payload component (191): its decisions (pure), and the standalone `uavcluster payload`
process flying beside the emulator as it would beside a PX4 SITL."""

from __future__ import annotations

import json
import math
import os
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m

from autopilot_sim.payload import COMPID, PayloadComponent
from autopilot_sim.world import World
from tests.sitl import REPO, Gcs, run_sim
from tests.test_sim_mavlink import _upload

WORLD = {
    "home": {"lat_deg": 30.2741, "lon_deg": 120.1551, "alt_m": 10.0},
    "spawn": [{"north_m": 0.0, "east_m": 0.0}],
    "pm25": {"noise_ugm3": 0.2, "before": {"base_ugm3": 45.0}, "after": {"base_ugm3": 35.0}},
    "water_sites": [{"id": 4, "north_m": 6.0, "east_m": 0.0, "radius_m": 5.0,
                     "periods": {"normal": {"pH": 7.1, "COD": 12.0, "TP": 0.05, "NH3N": 0.3, "DO": 6.5},
                                 "dry": {"pH": 7.9, "COD": 20.0, "TP": 0.1, "NH3N": 0.9, "DO": 5.0}}}],
}


def _component(**params) -> PayloadComponent:
    return PayloadComponent(3, World.from_dict(WORLD), np.random.default_rng(1), params)


def _names(msgs) -> list[str]:
    return [x.name for x in msgs if x.get_type() == "NAMED_VALUE_FLOAT"]


def _as_int(wire: float) -> int:
    return struct.unpack("<i", struct.pack("<f", wire))[0]


def test_heartbeat_and_pm25_rate_on_the_vehicle_clock_only_in_the_air():
    c = _component()
    first = c.poll(0.0, 0, False, np.zeros(3))
    hb = [x for x in first if x.get_type() == "HEARTBEAT"]
    assert hb and hb[0].type == m.MAV_TYPE_ONBOARD_CONTROLLER and hb[0].autopilot == m.MAV_AUTOPILOT_INVALID
    assert _names(first) == []  # on the ground: no readings
    readings = [x for k in range(1, 201) for x in c.poll(k * 0.02, k * 20, True, np.array([0.0, 0.0, -20.0]))
                if x.get_type() == "NAMED_VALUE_FLOAT"]
    assert len(readings) == 8  # 4 s at PLD_PM25_RATE 2 Hz
    assert abs(np.mean([r.value for r in readings]) - 45.0) < 0.5


def test_sample_only_within_pld_site_rad_and_for_the_period():
    c = _component()
    assert c.on_item_reached(1, 0, True, np.array([0.0, 0.0, -5.0])) == []  # 6 m away: a transit waypoint
    assert c.on_item_reached(2, 0, True, np.array([4.0, 0.0, -9.0])) == []  # over it at 9 m: out of the hose's reach
    got = c.on_item_reached(2, 0, True, np.array([4.0, 0.0, -5.0]))  # 2 m: within 3 m
    assert _names(got) == ["SITE", "pH", "COD", "TP", "NH3N", "DO"]
    assert got[0].value == 4 and got[-1].get_type() == "STATUSTEXT" and "site 4" in got[-1].text
    c.params.set("PLD_WATER_PERIOD", 0)  # flood: no data at this site
    failed = c.on_item_reached(3, 0, True, np.array([6.0, 0.0, -5.0]))
    assert _names(failed) == [] and "no flood data" in failed[0].text
    c.params.set("PLD_SITE_RAD", 10.0)
    c.params.set("PLD_WATER_PERIOD", 2)
    dry = c.on_item_reached(4, 0, True, np.array([0.0, 0.0, -5.0]))
    assert dry[1].name == "pH" and dry[1].value == pytest.approx(7.9, rel=0.05)


def test_parameter_protocol_for_component_191_only_with_bytewise_int32():
    c = _component()
    set_phase = m.MAVLink_param_set_message(3, COMPID, b"PLD_PM25_PHASE", struct.unpack("<f", struct.pack("<i", 1))[0],
                                            m.MAV_PARAM_TYPE_INT32)
    assert c.addressed(set_phase)
    (peer, echo), = c.handle(set_phase, "gcs")
    assert peer is None and echo.param_type == m.MAV_PARAM_TYPE_INT32 and _as_int(echo.param_value) == 1
    for not_ours in (m.MAVLink_param_set_message(3, 1, b"PLD_PM25_PHASE", 0.0, m.MAV_PARAM_TYPE_INT32),
                     m.MAVLink_param_set_message(3, 0, b"PLD_PM25_PHASE", 0.0, m.MAV_PARAM_TYPE_INT32),
                     m.MAVLink_param_set_message(4, COMPID, b"PLD_PM25_PHASE", 0.0, m.MAV_PARAM_TYPE_INT32)):
        assert not c.addressed(not_ours)
    nan = m.MAVLink_param_set_message(3, COMPID, b"PLD_SITE_RAD", math.nan, m.MAV_PARAM_TYPE_REAL32)
    replies = [msg for _p, msg in c.handle(nan, "gcs")]
    assert c.params["PLD_SITE_RAD"] == 3.0 and replies[-1].param_value == 3.0  # NaN refused, value echoed
    unknown = m.MAVLink_param_set_message(3, COMPID, b"SIM_NOPE", 1.0, m.MAV_PARAM_TYPE_REAL32)
    assert c.handle(unknown, "gcs")[0][1].get_type() == "STATUSTEXT"
    c.handle(m.MAVLink_param_request_list_message(3, COMPID), "gcs")
    listed = {msg.param_id: msg for _p, msg in c.poll_params()}
    assert set(listed) == {"PLD_PM25_PHASE", "PLD_WATER_PERIOD", "PLD_PM25_RATE", "PLD_SITE_RAD", "PLD_REACH_M"}
    assert all(msg.param_count == 5 for msg in listed.values())
    assert listed["PLD_PM25_RATE"].param_type == m.MAV_PARAM_TYPE_REAL32
    read = m.MAVLink_param_request_read_message(3, COMPID, b"", 3)
    assert c.handle(read, "gcs")[0][1].param_id == "PLD_SITE_RAD"
    assert c.handle(m.MAVLink_param_request_read_message(3, COMPID, b"", 99), "gcs") == []


def _payload_values(gcs: Gcs, names: set[str], timeout_s: float) -> dict[str, float]:
    got: dict[str, float] = {}
    deadline = time.monotonic() + timeout_s
    while not names <= set(got) and time.monotonic() < deadline:
        msg = gcs.recv("NAMED_VALUE_FLOAT", 1, cond=lambda v: v.name in names, compid=COMPID)
        if msg is not None:
            got[msg.name] = msg.value
    return got


@pytest.mark.sitl
def test_standalone_payload_beside_the_emulator_samples_at_a_reached_site(tmp_path):
    """The emulator without its in-process payload (--no-payload) plays PX4 SITL; the standalone
    payload listens on the vehicle's offboard link, and the GCS hears it through the
    emulator's link forwarding, as it would through PX4's."""
    world = tmp_path / "world.json"
    world.write_text(json.dumps(WORLD))
    with run_sim(tmp_path, speedup=2.0, extra=["--world", str(world), "--no-payload"]) as sim:
        env = {**os.environ, "MAVLINK20": "1"}
        with open(tmp_path / "payload.log", "w") as log:
            payload = subprocess.Popen([sys.executable, "-m", "api.cli", "payload", "--connect",
                                        f"udpin:127.0.0.1:{sim.api_port(0)}", "--world", str(world), "--seed", "3"],
                                       cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=env)
        gcs = Gcs(sim.gcs_port)
        try:
            gcs.wait_heartbeat()
            gcs.mav.heartbeat_send(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0)  # the GCS link has seen us
            hb = gcs.recv("HEARTBEAT", 20, compid=COMPID)
            assert hb is not None and hb.type == m.MAV_TYPE_ONBOARD_CONTROLLER
            # Its parameters, through the emulator's forwarding both ways.
            gcs.mav.param_set_send(1, COMPID, b"PLD_PM25_RATE", 4.0, m.MAV_PARAM_TYPE_REAL32)
            echo = gcs.recv("PARAM_VALUE", 10, cond=lambda v: v.param_id == "PLD_PM25_RATE", compid=COMPID)
            assert echo is not None and echo.param_value == 4.0
            home = gcs.recv("HOME_POSITION", 10)
            site_lat = home.latitude + int(round(6.0 / 111_320.0 * 1e7))
            loiter = {"frame": m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, "command": m.MAV_CMD_NAV_LOITER_TIME,
                      "p1": 2.0, "p2": 0.0, "p3": 0.0, "p4": math.nan, "x": site_lat, "y": home.longitude, "z": 6.0}
            assert _upload(gcs, [loiter]) == m.MAV_MISSION_ACCEPTED
            gcs.arm_and_takeoff(1, 6.0)
            assert _payload_values(gcs, {"PM25"}, 10)["PM25"] == pytest.approx(45.0, abs=2.0)
            assert gcs.set_mode(1, 4, 4).result == m.MAV_RESULT_ACCEPTED  # AUTO.MISSION
            got = _payload_values(gcs, {"SITE", "pH", "COD", "TP", "NH3N", "DO"}, 40)
            assert got.get("SITE") == 4, got
            assert got["pH"] == pytest.approx(7.1, rel=0.05) and got["DO"] == pytest.approx(6.5, rel=0.05)
        finally:
            gcs.close()
            payload.terminate()
            try:
                payload.wait(timeout=10)
            except subprocess.TimeoutExpired:
                payload.kill()
        assert "Traceback" not in (tmp_path / "payload.log").read_text()
    assert "Traceback" not in sim.log()
