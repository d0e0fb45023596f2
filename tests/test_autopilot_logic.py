"""Autopilot logic in-process: mode encoding, parameter encoding, mission service, state machine."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as m

from autopilot_sim import Fleet, FleetConfig, SimError
from autopilot_sim import mission as mi
from autopilot_sim.modes import FlightMode, custom_mode, decode_custom_mode, from_px4
from autopilot_sim.params import SPECS, ParamStore
from autopilot_sim.ports import api_port
from autopilot_sim.protocols import MissionService, decode_param_value, encode_param_value


@pytest.mark.parametrize(("mode", "value"), [
    (FlightMode.POSCTL, 196608), (FlightMode.TAKEOFF, 33816576), (FlightMode.LOITER, 50593792),
    (FlightMode.MISSION, 67371008), (FlightMode.RTL, 84148224), (FlightMode.LAND, 100925440),
    (FlightMode.OFFBOARD, 393216),
])
def test_px4_custom_mode_numbers(mode, value):
    assert custom_mode(mode) == value
    assert decode_custom_mode(value) == mode


def test_unknown_px4_modes_are_refused():
    assert from_px4(4, 9) is None  # AUTO.PRECLAND: not emulated
    assert from_px4(42, 0) is None


@settings(deadline=None)  # Hypothesis' default 200 ms per example fails (as Flaky) when CI stalls us
@given(st.integers(0, 0x7F7FFFFF))
def test_int32_params_travel_bytewise(value):
    # Non-negative only: negative int32 bit patterns are float NaNs, which pymavlink's float
    # packing does not preserve; params.py keeps every INT32 parameter non-negative for that.
    wire = encode_param_value("INT32", value)
    assert decode_param_value(m.MAV_PARAM_TYPE_INT32, wire, "INT32") == value
    assert struct.unpack("<i", struct.pack("<f", wire))[0] == value


def test_int32_parameters_stay_out_of_the_nan_bit_patterns():
    assert all(p.minimum >= 0 for p in SPECS.values() if p.kind == "INT32")


def test_param_store_clamps_rejects_unknown_and_read_only():
    p = ParamStore()
    assert p.set("MPC_XY_VEL_MAX", 99.0) == SPECS["MPC_XY_VEL_MAX"].maximum
    assert p.set("COM_OBL_RC_ACT", 3.4) == 3.0
    with pytest.raises(SimError):
        p.set("NOT_A_PARAM", 1)
    with pytest.raises(SimError):
        p.set("MAV_SYS_ID", 9)
    with pytest.raises(SimError):
        p.set("MPC_XY_P", math.nan)


def test_port_scheme_never_uses_the_gcs_port():
    ports = [api_port(k) for k in range(1000)]
    assert ports[:10] == list(range(14540, 14550))
    assert ports[10] == 14560
    assert 14550 not in ports and len(set(ports)) == 1000


class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _count(n, mission_type=0):
    return m.MAVLink_mission_count_message(1, 1, n, mission_type)


def _item_msg(seq, command=m.MAV_CMD_NAV_WAYPOINT, mission_type=0):
    return m.MAVLink_mission_item_int_message(1, 1, seq, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command, 0, 1,
                                              0, 1, 0, math.nan, 302741000 + seq * 100, 1201551000, 10.0,
                                              mission_type)


def test_mission_service_requests_each_item_retries_and_gives_up():
    """PX4 main's timings: a re-request after 0.25 s of silence, and the transfer abandoned once the
    partner has sent nothing for 5 s (however many re-requests that took)."""
    fleet = Fleet(FleetConfig(vehicles=1))
    svc = MissionService(fleet.vehicles[0])
    clock = _Clock()
    out = svc.on_count(_count(2), "peer", (255, 190), clock())
    assert [(p, msg.get_type(), msg.seq) for p, msg in out] == [("peer", "MISSION_REQUEST_INT", 0)]
    clock.t = 0.2
    assert svc.poll(clock()) == []
    clock.t = 0.26
    assert svc.poll(clock())[0][1].seq == 0  # re-requested after 0.25 s
    clock.t = 1.0
    out = svc.on_item(_item_msg(0), "peer", (255, 190), clock(), is_int=True)
    assert out[0][1].seq == 1
    assert svc.on_item(_item_msg(0), "peer", (255, 190), clock(), is_int=True) == []  # duplicate
    re_requests = 0
    while clock.t < 5.9:  # silent since t = 1.0: re-requests until 5 s have passed
        clock.t += 0.26
        out = svc.poll(clock())
        assert out and out[0][1].get_type() == "MISSION_REQUEST_INT", clock.t
        re_requests += 1
    assert re_requests >= 18
    clock.t += 0.26  # past 6.0 s
    ack = svc.poll(clock())[0][1]
    assert ack.get_type() == "MISSION_ACK" and ack.type == m.MAV_MISSION_OPERATION_CANCELLED
    assert fleet.vehicles[0].mission_items == []  # nothing half-stored


def test_a_count_again_is_taken_only_before_item_0_as_px4_does():
    """PX4: a count while no item has come means our request was lost (ask for item 0 again); after
    item 0 it is refused with an error and a critical text, and the transfer goes on."""
    fleet = Fleet(FleetConfig(vehicles=1))
    v = fleet.vehicles[0]
    svc = MissionService(v)
    svc.on_count(_count(3), "peer", (255, 190), 0.0)
    again = svc.on_count(_count(3), "peer", (255, 190), 0.1)
    assert [(msg.get_type(), msg.seq) for _p, msg in again] == [("MISSION_REQUEST_INT", 0)]
    assert svc.on_item(_item_msg(0), "peer", (255, 190), 0.2, is_int=True)[0][1].seq == 1
    busy = svc.on_count(_count(3), "peer", (255, 190), 0.3)
    assert [(msg.get_type(), msg.type) for _p, msg in busy] == [("MISSION_ACK", m.MAV_MISSION_ERROR)]
    assert any("Busy" in str(ev[2]) for ev in v.events if ev[0] == "statustext")
    assert svc.on_item(_item_msg(1), "peer", (255, 190), 0.4, is_int=True)[0][1].seq == 2  # still going
    assert svc.on_item(_item_msg(3), "peer", (255, 190), 0.5, is_int=True) == []  # out of sequence: ignored
    done = svc.on_item(_item_msg(2), "peer", (255, 190), 0.6, is_int=True)
    assert done[0][1].get_type() == "MISSION_ACK" and done[0][1].type == m.MAV_MISSION_ACCEPTED
    assert len(v.mission_items) == 3


def test_mission_service_stores_a_complete_upload_and_serves_it_back():
    fleet = Fleet(FleetConfig(vehicles=1))
    v = fleet.vehicles[0]
    svc = MissionService(v)
    svc.on_count(_count(3), "peer", (255, 190), 0.0)
    for seq in range(3):
        out = svc.on_item(_item_msg(seq), "peer", (255, 190), 0.0, is_int=True)
    assert out[0][1].get_type() == "MISSION_ACK" and out[0][1].type == m.MAV_MISSION_ACCEPTED
    assert len(v.mission_items) == 3
    req = m.MAVLink_mission_request_int_message(1, 1, 2, 0)
    item = svc.on_request(req, "peer", (255, 190), is_int=True)[0][1]
    assert (item.x, item.y, item.z) == (302741200, 1201551000, 10.0)
    # Our ACK got lost and the GCS sends the last item again: acknowledge again, store nothing new.
    again = svc.on_item(_item_msg(2), "peer", (255, 190), 0.0, is_int=True)
    assert again[0][1].get_type() == "MISSION_ACK" and again[0][1].type == m.MAV_MISSION_ACCEPTED
    # Any other item with no transfer open is answered as PX4 does: an error, and a critical text.
    stale = svc.on_item(_item_msg(1), "peer", (255, 190), 0.0, is_int=True)
    assert [(msg.get_type(), msg.type) for _p, msg in stale] == [("MISSION_ACK", m.MAV_MISSION_ERROR)]
    assert any("IGN MISSION_ITEM: No transfer" in str(ev[2]) for ev in v.events if ev[0] == "statustext")
    bad = m.MAVLink_mission_request_int_message(1, 1, 9, 0)
    assert svc.on_request(bad, "peer", (255, 190), is_int=True)[0][1].type == m.MAV_MISSION_INVALID_SEQUENCE


def airborne(alt=10.0, **params):
    fleet = Fleet(FleetConfig(vehicles=1, param_overrides=params))
    v = fleet.vehicles[0]
    assert v.arm().ok and v.takeoff(v.home_alt_amsl_m + alt).ok
    fleet.run(12)
    return fleet, v


def test_arming_is_refused_with_a_reason():
    fleet = Fleet(FleetConfig(vehicles=1))
    v = fleet.vehicles[0]
    fleet.battery_remaining[0] = 0.04
    out = v.arm()
    assert not out.ok and "battery" in out.reason
    assert ("statustext", m.MAV_SEVERITY_CRITICAL, out.reason) in v.events
    fleet.battery_remaining[0] = 1.0
    assert not v.set_mode(FlightMode.OFFBOARD).ok  # no setpoints
    assert v.takeoff(math.nan).reason == "Takeoff denied: disarmed"


def test_rtl_climbs_returns_descends_and_lands_at_home():
    fleet, v = airborne(RTL_RETURN_ALT=20.0, RTL_DESCEND_ALT=10.0)
    lat, lon, _ = fleet.frame.to_geodetic(fleet.origins_ned[:1] + [[40.0, 30.0, 0.0]])
    v.reposition(float(lat[0]), float(lon[0]), v.home_alt_amsl_m + 10.0, 8.0)
    fleet.run(15)
    assert v.rtl().ok
    phases, max_alt = [], 0.0
    for _ in range(int(80 / fleet.frame_dt_s)):
        fleet.run(fleet.frame_dt_s)
        max_alt = max(max_alt, v.alt_rel_m)
        if not phases or phases[-1] != v._rtl_phase:
            phases.append(v._rtl_phase)
        if not v.armed:
            break
    assert phases[:4] == ["climb", "return", "descend", "loiter"] and "land" in phases
    assert 19.5 < max_alt < 20.5
    assert not v.armed and v.landed
    assert np.hypot(*v.pos_local[:2]) < 0.5


def test_mission_with_takeoff_loiter_and_land_items_in_process():
    fleet = Fleet(FleetConfig(vehicles=1))
    v = fleet.vehicles[0]

    def item(seq, cmd, dn, de, alt, p1=0.0):
        lat, lon, _ = fleet.frame.to_geodetic(fleet.origins_ned[:1] + [[dn, de, 0.0]])
        return mi.MissionItem(seq, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, cmd, int(seq == 0), 1, p1, 1.0, 0.0,
                              math.nan, int(round(lat[0] * 1e7)), int(round(lon[0] * 1e7)), alt)

    v.set_mission([item(0, mi.NAV_TAKEOFF, 0, 0, 8), item(1, mi.NAV_LOITER_TIME, 20, 0, 8, p1=3.0),
                   item(2, mi.NAV_LAND, 20, 10, 0)], m.MAV_MISSION_TYPE_MISSION)
    assert v.set_mode(FlightMode.MISSION).ok
    assert v.arm().ok
    reached, t_loiter = [], None
    for _ in range(int(90 / fleet.frame_dt_s)):
        fleet.run(fleet.frame_dt_s)
        for ev in v.events:
            if ev[0] == "item_reached":
                reached.append((ev[1], fleet.time_s))
        v.events.clear()
        if v.mission_current == 1 and t_loiter is None and np.hypot(v.pos_local[0] - 20, v.pos_local[1]) < 1.0:
            t_loiter = fleet.time_s
        if not v.armed:
            break
    assert [r[0] for r in reached] == [0, 1, 2]
    assert reached[1][1] - t_loiter >= 3.0 - 1e-6  # loitered its time
    assert v.mission_finished and not v.armed
    assert math.dist(v.pos_local[:2], (20, 10)) < 1.0


def test_crash_disarms_and_forbids_arming():
    fleet, v = airborne()
    fleet.crash(0, "test")
    assert not v.armed and v.crashed
    assert not v.arm().ok
    fleet.run(5)
    assert v.pos_local[2] == pytest.approx(0.0)  # fell to the ground


def test_attitude_target_in_offboard_tilts_and_accelerates():
    from autopilot_sim.vehicle import OffboardTarget

    fleet, v = airborne()
    pitch = math.radians(-8)  # nose down
    q = np.array([math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0])
    hover = fleet.airframe.hover_thrust_fraction / math.cos(pitch)
    nan3 = np.full(3, np.nan)

    def send():
        v.set_offboard_target(OffboardTarget(nan3, nan3, nan3, math.nan, math.nan, fleet.time_s,
                                             attitude_quat=q, thrust=hover))

    send()
    assert v.set_mode(FlightMode.OFFBOARD).ok
    alt0 = v.alt_rel_m
    for _ in range(40):
        send()
        fleet.run(0.05)
    # Accelerating north: g tan(8 deg) = 1.4 m/s^2 against SIH's 1 N/(m/s) drag on 1 kg, which
    # also caps it at 1.4 m/s (1.2 m/s after these 2 s).
    assert v.vel_ned[0] > 1.0
    assert abs(v.alt_rel_m - alt0) < 1.0
