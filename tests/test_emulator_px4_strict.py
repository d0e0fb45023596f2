"""The emulator is never more lenient than PX4 (main, 2026-03): uploads, mission feasibility,
arming, takeoff altitude and the geofence, each against PX4's own texts, results and defaults."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m

from autopilot_sim import Fleet, FleetConfig
from autopilot_sim import geofence as gf
from autopilot_sim import mission as mi
from autopilot_sim.arming import RESOLVE
from autopilot_sim.modes import FlightMode
from autopilot_sim.params import SPECS
from autopilot_sim.protocols import MissionService
from autopilot_sim.vehicle import OffboardTarget

REL = m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


def _fleet(**params):
    fleet = Fleet(FleetConfig(vehicles=1, param_overrides=params))
    return fleet, fleet.vehicles[0]


def _item(fleet, seq, cmd, dn=0.0, de=0.0, alt=10.0, p1=0.0, frame=REL, mtype=m.MAV_MISSION_TYPE_MISSION):
    lat, lon, _ = fleet.frame.to_geodetic(fleet.origins_ned[:1] + [[dn, de, 0.0]])
    return mi.MissionItem(seq, frame, cmd, int(seq == 0), 1, p1, 0.0, 0.0, math.nan,
                          int(round(lat[0] * 1e7)), int(round(lon[0] * 1e7)), alt, mtype)


def _raw(seq, cmd, frame=m.MAV_FRAME_MISSION, p1=0.0, x=0, y=0, z=0.0, mtype=m.MAV_MISSION_TYPE_MISSION):
    return mi.MissionItem(seq, frame, cmd, 0, 1, p1, 0.0, 0.0, 0.0, x, y, z, mtype)


def _texts(v):
    return [ev[2] for ev in v.events if ev[0] == "statustext"]


def _airborne(alt=10.0, **params):
    fleet, v = _fleet(**params)
    assert v.arm().ok and v.takeoff(v.home_alt_amsl_m + alt).ok
    fleet.run(20)  # PX4 SIH climbs a 10 m takeoff in about 12 s (spool-up, ramp, 1.5 m/s below 10 m)
    return fleet, v


# -- 1. 0°N 0°E is a place -----------------------------------------------------------------------
def test_zero_zero_is_a_position_and_nan_is_not():
    assert _raw(0, mi.NAV_WAYPOINT, REL, x=0, y=0).has_position()
    nan_item = mi.MissionItem(0, m.MAV_FRAME_LOCAL_NED, mi.NAV_WAYPOINT, 0, 1, 0, 0, 0, 0, math.nan, math.nan, -5.0)
    assert not nan_item.has_position()


def test_takeoff_item_at_zero_zero_climbs_then_heads_for_the_gulf_of_guinea():
    fleet, v = _fleet()
    takeoff = _raw(0, mi.NAV_TAKEOFF, REL, x=0, y=0, z=5.0)
    v.set_mission([takeoff, _item(fleet, 1, mi.NAV_LAND, 0, 0, 0)], m.MAV_MISSION_TYPE_MISSION)
    far = [t for t in _texts(v) if t.startswith("First waypoint far away from home: ")]
    assert far and far[0].endswith("m. Correct mission loaded?")
    assert int(far[0].split(": ")[1].split("m.")[0]) > 5_000_000  # a warning, thousands of km
    assert v.mission.valid  # MIS_DIST_1WP only warns in this PX4
    assert v.set_mode(FlightMode.MISSION).ok and v.arm().ok
    fleet.run(8)
    assert "Climb to 5.0 meters above home" in _texts(v)
    fleet.run(10)
    lat, lon, _ = fleet.frame.to_geodetic(fleet.origins_ned[:1] + v.pos_local)
    target = np.array(v.to_local(0.0, 0.0, v.home_alt_amsl_m))
    assert np.hypot(*v.pos_local[:2]) > 5.0  # left the pad horizontally, towards 0/0
    heading = target[:2] / np.linalg.norm(target[:2])
    assert float(v.pos_local[:2] @ heading) > 0.9 * np.hypot(*v.pos_local[:2])


# -- 2. what PX4's mission manager parses -------------------------------------------------------
@pytest.mark.parametrize(("item", "result"), [
    (_raw(0, m.MAV_CMD_USER_1, p1=3.0), m.MAV_MISSION_UNSUPPORTED),
    (_raw(0, mi.NAV_DELAY, REL, p1=3.0), m.MAV_MISSION_UNSUPPORTED),  # NAV_DELAY only in FRAME_MISSION
    (_raw(0, mi.NAV_WAYPOINT, m.MAV_FRAME_MISSION), m.MAV_MISSION_UNSUPPORTED),
    (_raw(0, m.MAV_CMD_SET_CAMERA_ZOOM), m.MAV_MISSION_UNSUPPORTED),
    (_raw(0, mi.NAV_WAYPOINT, m.MAV_FRAME_LOCAL_NED), m.MAV_MISSION_UNSUPPORTED_FRAME),
    (_raw(0, m.MAV_CMD_DO_SET_ROI, REL, p1=m.MAV_ROI_WPNEXT), m.MAV_MISSION_INVALID_PARAM1),
    (_raw(0, mi.FENCE_CIRCLE_INCLUSION, REL, p1=50.0), m.MAV_MISSION_ERROR),  # fence item in a mission
])
def test_upload_refusals_match_px4(item, result):
    rejection = mi.check_upload([item], m.MAV_MISSION_TYPE_MISSION)
    assert rejection is not None and rejection.result == result


@pytest.mark.parametrize("cmd", [mi.DO_JUMP, mi.DO_CHANGE_SPEED, mi.NAV_RETURN_TO_LAUNCH, mi.NAV_DELAY,
                                 m.MAV_CMD_DO_SET_ACTUATOR, m.MAV_CMD_DO_GRIPPER, m.MAV_CMD_DO_WINCH,
                                 m.MAV_CMD_IMAGE_START_CAPTURE, m.MAV_CMD_DO_MOUNT_CONTROL])
def test_px4_mission_frame_commands_are_accepted(cmd):
    assert mi.check_upload([_raw(0, cmd)]) is None


def test_user_1_upload_is_refused_with_px4_text_and_nothing_stored():
    fleet, v = _fleet()
    svc = MissionService(v)
    svc.on_count(m.MAVLink_mission_count_message(1, 1, 1, 0), "peer", (255, 190), 0.0)
    msg = m.MAVLink_mission_item_int_message(1, 1, 0, m.MAV_FRAME_MISSION, m.MAV_CMD_USER_1, 0, 1, 3, 0, 0, 0,
                                             0, 0, 0.0, 0)
    ack = svc.on_item(msg, "peer", (255, 190), 0.0, is_int=True)[0][1]
    assert ack.get_type() == "MISSION_ACK" and ack.type == m.MAV_MISSION_UNSUPPORTED
    assert "IGN MISSION_ITEM: Invalid item" in _texts(v)
    assert v.mission_items == []


def test_fence_polygon_needs_three_vertices():
    two = [_raw(k, mi.FENCE_POLYGON_INCLUSION, REL, p1=2, mtype=m.MAV_MISSION_TYPE_FENCE) for k in range(2)]
    assert mi.check_upload(two, m.MAV_MISSION_TYPE_FENCE).result == m.MAV_MISSION_ERROR
    three = [_raw(k, mi.FENCE_POLYGON_INCLUSION, REL, p1=3, mtype=m.MAV_MISSION_TYPE_FENCE) for k in range(3)]
    assert mi.check_upload(three, m.MAV_MISSION_TYPE_FENCE) is None
    vertex_in_mission_frame = _raw(0, mi.FENCE_POLYGON_INCLUSION, p1=3, mtype=m.MAV_MISSION_TYPE_FENCE)
    assert mi.check_upload([vertex_in_mission_frame], m.MAV_MISSION_TYPE_FENCE).result == m.MAV_MISSION_UNSUPPORTED


# -- 2b. the navigator's feasibility check ------------------------------------------------------
@pytest.mark.parametrize(("items", "text"), [
    (lambda f: [_item(f, 0, mi.NAV_TAKEOFF, alt=0.0), _item(f, 1, mi.NAV_LAND, alt=0.0)],
     "Mission rejected: Takeoff altitude below home altitude!"),
    (lambda f: [_item(f, 0, mi.NAV_WAYPOINT), _item(f, 1, mi.NAV_TAKEOFF)],
     "Mission rejected: takeoff not first waypoint item"),
    (lambda f: [_item(f, 0, mi.NAV_LAND, alt=0.0)], "Mission rejected: starts with landing"),
    (lambda f: [_raw(0, m.MAV_CMD_DO_VTOL_TRANSITION, p1=3)],
     "Mission rejected: Mission contains VTOL items but vehicle is not a VTOL"),
    (lambda f: [_raw(0, m.MAV_CMD_CONDITION_DELAY, p1=3)], "Mission rejected: item 1: unsupported cmd: 112"),
])
def test_infeasible_mission_is_stored_but_mission_mode_and_arming_are_refused(items, text):
    fleet, v = _fleet()
    v.set_mission(items(fleet), m.MAV_MISSION_TYPE_MISSION)
    assert text in _texts(v)
    assert v.mission_items and not v.mission.valid  # stored (and downloadable), not flyable
    out = v.set_mode(FlightMode.MISSION)
    assert out.result == m.MAV_RESULT_TEMPORARILY_REJECTED
    assert out.reason == "Switching to Mission is currently not available"


def test_do_jump_repeats_the_leg():
    fleet, v = _fleet()
    v.set_mission([_item(fleet, 0, mi.NAV_TAKEOFF, alt=5), _item(fleet, 1, mi.NAV_WAYPOINT, 8, 0, 5),
                   mi.MissionItem(2, m.MAV_FRAME_MISSION, mi.DO_JUMP, 0, 1, 1.0, 1.0, 0, 0, 0, 0, 0.0),
                   _item(fleet, 3, mi.NAV_LAND, 8, 0, 0)], m.MAV_MISSION_TYPE_MISSION)
    assert v.mission.valid and v.set_mode(FlightMode.MISSION).ok and v.arm().ok
    reached = []
    for _ in range(int(60 / fleet.frame_dt_s)):
        fleet.run(fleet.frame_dt_s)
        reached += [ev[1] for ev in v.events if ev[0] == "item_reached"]
        v.events.clear()
        if not v.armed:
            break
    assert reached == [0, 1, 1, 3]


# -- 3. arming refused in Return and Land -------------------------------------------------------
@pytest.mark.parametrize("mode", [FlightMode.RTL, FlightMode.LAND])
def test_arming_refused_in_return_and_land(mode):
    fleet, v = _fleet()
    assert v.set_mode(mode).ok
    out = v.arm(force=True)  # PX4 runs the checks on a forced MAVLink arm as well
    assert out.result == m.MAV_RESULT_TEMPORARILY_REJECTED and out.reason == RESOLVE
    assert RESOLVE == "Arming denied: Resolve system health failures first"
    assert not v.armed


def test_a_cleared_mission_keeps_mission_mode_and_arming_in_it_is_refused():
    # Seen on PX4 SIH: a vehicle that landed at the end of its mission stays in AUTO.MISSION; once
    # the mission is cleared, arming there is refused until the mode changes.
    fleet, v = _fleet()
    v.set_mission([_item(fleet, 0, mi.NAV_TAKEOFF, alt=5.0), _item(fleet, 1, mi.NAV_WAYPOINT, 10.0, 0.0, 5.0)],
                  m.MAV_MISSION_TYPE_MISSION)
    assert v.set_mode(FlightMode.MISSION).ok
    v.set_mission([], m.MAV_MISSION_TYPE_MISSION)
    assert v.mode == FlightMode.MISSION
    out = v.arm()
    assert out.result == m.MAV_RESULT_TEMPORARILY_REJECTED and out.reason == RESOLVE
    assert v.set_mode(FlightMode.LOITER).ok and v.arm().ok


# -- 4. takeoff altitude --------------------------------------------------------------------------
def test_low_takeoff_is_accepted_and_does_not_lift_off():
    fleet, v = _fleet()
    assert v.arm().ok
    assert v.takeoff(v.home_alt_amsl_m + 0.1).ok  # PX4 denies no altitude
    fleet.run(3)
    assert v.landed and v.mode == FlightMode.TAKEOFF


def test_takeoff_below_current_altitude_is_raised_to_it():
    fleet, v = _airborne(10.0)
    v.events.clear()
    assert v.set_mode(FlightMode.LOITER).ok and v.takeoff(v.home_alt_amsl_m + 2.0).ok
    assert "Already higher than takeoff altitude" in _texts(v)
    fleet.run(3)
    assert v.alt_rel_m > 9.0


def test_default_takeoff_altitude_is_said():
    fleet, v = _fleet()
    assert v.arm().ok and v.takeoff(math.nan).ok
    assert "Using default takeoff altitude: 2.5 m" in _texts(v)
    fleet.run(10)
    assert v.alt_rel_m == pytest.approx(2.5, abs=0.8)


@pytest.mark.parametrize(("name", "default", "lo", "hi"), [
    ("MIS_TAKEOFF_ALT", 2.5, None, None), ("MPC_TKO_SPEED", 1.5, 1.0, 5.0), ("MIS_DIST_1WP", 10000.0, -1, 100000),
    ("GF_ACTION", 2, 0, 5), ("GF_MAX_HOR_DIST", 0.0, 0, 10000), ("GF_MAX_VER_DIST", 0.0, 0, 10000),
    ("GF_PREDICT", 0, 0, 1), ("MPC_JERK_AUTO", 4.0, 1, 80), ("MIS_TKO_LAND_REQ", 0, 0, 5),
])
def test_px4_defaults_and_ranges(name, default, lo, hi):
    spec = SPECS[name]
    assert spec.default == default
    if lo is not None:
        assert (spec.minimum, spec.maximum) == (lo, hi)


# -- 5. geofence ---------------------------------------------------------------------------------
def test_point_in_polygon_and_zone_parsing():
    square = np.array([[0.0, 0.0], [0.0, 10.0], [10.0, 10.0], [10.0, 0.0]])
    assert gf.point_in_polygon(np.array([5.0, 5.0]), square)
    assert not gf.point_in_polygon(np.array([15.0, 5.0]), square)
    items = [_raw(0, 5000, REL)] + [_raw(k + 1, mi.FENCE_POLYGON_EXCLUSION, REL, p1=4) for k in range(4)]
    items.append(_raw(5, mi.FENCE_CIRCLE_INCLUSION, REL, p1=30.0))
    zones = gf.zones_from_items(items, lambda lat, lon: (lat, lon))
    assert [z.command for z in zones] == [mi.FENCE_POLYGON_EXCLUSION, mi.FENCE_CIRCLE_INCLUSION]
    assert len(zones[0].points_ne) == 4 and zones[1].radius_m == 30.0


def test_braking_distance_grows_with_speed():
    d = [gf.braking_distance(v, 5.0, 3.0, 4.0) for v in (0.0, 2.0, 5.0, 10.0)]
    assert d == sorted(d) and d[0] > 0  # still accelerating when the brake starts
    assert d[3] > 10.0 ** 2 / (2 * 3.0)  # longer than a constant-deceleration stop


def test_fence_without_home_is_dropped():
    fleet, v = _fleet()
    v.set_mission([_item(fleet, 0, mi.FENCE_CIRCLE_INCLUSION, 100, 0, 0, p1=20.0,
                         mtype=m.MAV_MISSION_TYPE_FENCE)], m.MAV_MISSION_TYPE_FENCE)
    assert "Geofence invalid, doesn't contain Home position" in _texts(v)
    assert v.fence.zones == []


def test_mission_waypoint_outside_fence_makes_mission_invalid():
    fleet, v = _fleet()
    v.set_mission([_item(fleet, 0, mi.FENCE_CIRCLE_INCLUSION, 0, 0, 0, p1=30.0, mtype=m.MAV_MISSION_TYPE_FENCE)],
                  m.MAV_MISSION_TYPE_FENCE)
    v.set_mission([_item(fleet, 0, mi.NAV_TAKEOFF, alt=5), _item(fleet, 1, mi.NAV_WAYPOINT, 50, 0, 5)],
                  m.MAV_MISSION_TYPE_MISSION)
    assert "Geofence violation for waypoint 2" in _texts(v) and not v.mission.valid


def _fly_north(fleet, v, seconds, speed=4.0):
    nan3 = np.full(3, np.nan)
    for _ in range(int(seconds / 0.05)):
        if v.mode == FlightMode.OFFBOARD:
            v.set_offboard_target(OffboardTarget(nan3, np.array([speed, 0.0, 0.0]), nan3, math.nan, math.nan,
                                                 fleet.time_s))
        fleet.run(0.05)


def _offboard(fleet, v):
    nan3 = np.full(3, np.nan)
    v.set_offboard_target(OffboardTarget(nan3, np.zeros(3), nan3, math.nan, math.nan, fleet.time_s))
    assert v.set_mode(FlightMode.OFFBOARD).ok


def test_max_distance_breach_holds_where_it_was_seen():
    fleet, v = _airborne(10.0, GF_MAX_HOR_DIST=20.0)
    v.events.clear()
    _offboard(fleet, v)
    _fly_north(fleet, v, 12)
    assert "Geofence: exceeding maximum distance to Home" in _texts(v)
    assert "Failsafe activated" in _texts(v)
    assert v.mode == FlightMode.LOITER
    fleet.run(8)
    assert 19.0 < v.pos_local[0] < 23.0  # held at the breach, not after coasting on
    assert np.linalg.norm(v.vel_ned) < 0.3


def test_predicted_breach_triggers_before_the_line():
    fleet, v = _airborne(10.0, GF_MAX_HOR_DIST=30.0, GF_PREDICT=1)
    _offboard(fleet, v)
    nan3 = np.full(3, np.nan)
    while v.mode == FlightMode.OFFBOARD and fleet.time_s < 40:
        v.set_offboard_target(OffboardTarget(nan3, np.array([4.0, 0.0, 0.0]), nan3, math.nan, math.nan,
                                             fleet.time_s))
        fleet.run(0.05)
    assert v.mode == FlightMode.LOITER
    seen_at = float(v.pos_local[0])
    # PX4's prediction starts the stop while still accelerating at MPC_ACC_HOR_MAX: at 4 m/s
    # its braking point is ~19.5 m ahead, so the breach is seen ~10 m out, and the hold is there.
    assert 8.0 < seen_at < 14.0
    assert gf.braking_distance(4.0, 5.0, 3.0, 4.0) == pytest.approx(19.5, abs=0.5)
    fleet.run(10)
    assert 25.0 < v.pos_local[0] < 33.0 and np.linalg.norm(v.vel_ned) < 0.3


def test_exclusion_zone_breach_returns_with_gf_action_3():
    fleet, v = _airborne(10.0, GF_ACTION=3)
    v.set_mission([_item(fleet, 0, mi.FENCE_CIRCLE_EXCLUSION, 30, 0, 0, p1=8.0, mtype=m.MAV_MISSION_TYPE_FENCE)],
                  m.MAV_MISSION_TYPE_FENCE)
    assert len(v.fence.zones) == 1
    _offboard(fleet, v)
    _fly_north(fleet, v, 10)
    assert "Geofence: approaching or outside geofence" in _texts(v)
    assert v.mode == FlightMode.RTL


def test_max_altitude_breach_and_none_action_ignores_it():
    fleet, v = _airborne(12.0, GF_MAX_VER_DIST=10.0)
    assert "Geofence: exceeding maximum altitude above Home" in _texts(v)
    fleet2, v2 = _airborne(12.0, GF_MAX_VER_DIST=10.0, GF_ACTION=0)
    assert not any(t.startswith("Geofence") for t in _texts(v2)) and v2.mode == FlightMode.LOITER


def test_reposition_outside_fence_is_not_flown():
    fleet, v = _airborne(10.0, GF_MAX_HOR_DIST=20.0)
    lat, lon, _ = fleet.frame.to_geodetic(fleet.origins_ned[:1] + [[60.0, 0.0, 0.0]])
    assert v.reposition(float(lat[0]), float(lon[0]), v.home_alt_amsl_m + 10.0, 5.0).ok
    assert "Reposition is outside geofence" in _texts(v)
    fleet.run(8)
    assert abs(v.pos_local[0]) < 2.0


def test_arming_refused_outside_the_fence():
    fleet, v = _fleet(GF_MAX_HOR_DIST=20.0)
    lat, lon, _ = fleet.frame.to_geodetic(fleet.origins_ned[:1] + [[50.0, 0.0, 0.0]])
    assert v.set_home(False, float(lat[0]), float(lon[0]), v.home_alt_amsl_m).ok
    out = v.arm()
    assert out.result == m.MAV_RESULT_TEMPORARILY_REJECTED and out.reason == RESOLVE
    assert "Geofence: exceeding maximum distance to Home" in _texts(v)
