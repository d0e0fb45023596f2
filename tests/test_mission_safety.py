"""The mission's safety nets as pure functions: the uploader's item checks, the fence polygon and
the progress watchdog."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M

from gcs.geofence import contains, fence_polygon, signed_distance_m
from gcs.ground_control import MissionItem
from gcs.upload_checks import UploadRefused, check_items
from mission.watchdog import ItemTarget, ProgressWatchdog, WatchdogLimits

HOME = (30.2741, 120.1551)


def wp(lat, lon):
    return MissionItem(M.MAV_CMD_NAV_WAYPOINT, lat, lon, 10.0)


def test_items_at_null_island_without_a_position_or_too_far_are_refused_with_the_item():
    near = wp(HOME[0] + 1e-4, HOME[1])
    speed = MissionItem(M.MAV_CMD_DO_CHANGE_SPEED, param2=5.0, frame=M.MAV_FRAME_MISSION)  # 0,0 is fine here
    check_items(1, [near, speed], *HOME, 100.0)
    takeoff_here = MissionItem(M.MAV_CMD_NAV_TAKEOFF, math.nan, math.nan, 10.0)
    with pytest.raises(UploadRefused, match=r"item 0 \(MAV_CMD_NAV_TAKEOFF\).*no position"):
        check_items(1, [takeoff_here, near], *HOME, None)
    with pytest.raises(UploadRefused, match=r"vehicle 3: mission item 1 \(MAV_CMD_NAV_TAKEOFF\).*0,0"):
        check_items(3, [speed, MissionItem(M.MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, 10.0)], *HOME, None)
    with pytest.raises(UploadRefused, match=r"item 1 .* 111 m from home, beyond the mission's extent of 100 m"):
        check_items(1, [near, wp(HOME[0] + 1e-3, HOME[1])], *HOME, 100.0)
    fence_vertex = MissionItem(M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 0.0, 0.0, 0.0, param1=3)
    with pytest.raises(UploadRefused, match="0,0"):
        check_items(1, [fence_vertex], *HOME, None)


@settings(max_examples=80)
@given(pts=st.lists(st.tuples(st.floats(-500, 500), st.floats(-500, 500)), min_size=1, max_size=12),
       margin=st.floats(1.0, 50.0))
def test_the_fence_keeps_every_planned_point_at_least_its_margin_inside(pts, margin):
    """Four vertices (PX4 uploads each as an item of its own), every point at least the margin inside,
    every side exactly the margin from some point (no side needlessly far out), and no larger than
    the north-east-aligned box around the points."""
    poly = fence_polygon(np.array(pts), margin)
    assert poly.shape == (4, 2)
    for p in pts:
        assert signed_distance_m(poly, np.array(p)) >= margin - 1e-6
    for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        side = (b - a) / np.linalg.norm(b - a)
        gap = min(abs(side[0] * (p[1] - a[1]) - side[1] * (p[0] - a[0])) for p in pts)
        assert gap == pytest.approx(margin, abs=1e-6)
    edges = np.roll(poly, -1, axis=0) - poly
    area = np.linalg.norm(edges[0]) * np.linalg.norm(edges[1])
    span = np.ptp(np.array(pts), axis=0) + 2 * margin
    assert area <= span[0] * span[1] + 1e-6
    assert edges[0][0] * edges[1][1] - edges[0][1] * edges[1][0] > 0  # counter-clockwise


def test_a_round_outline_gets_a_four_vertex_fence():
    angles = np.linspace(0, 2 * math.pi, 400, endpoint=False)
    circle = 300.0 * np.column_stack([np.cos(angles), np.sin(angles)])
    poly = fence_polygon(circle, 30.0)
    assert len(poly) == 4
    assert all(signed_distance_m(poly, p) >= 30.0 - 1e-6 for p in circle)


def test_a_diagonal_strip_is_fenced_along_its_own_direction():
    strip = np.array([[0.0, 0.0], [300.0, 300.0], [310.0, 290.0], [10.0, -10.0]])  # 424 m x 14 m, at 45 degrees
    poly = fence_polygon(strip, 10.0)
    edges = np.roll(poly, -1, axis=0) - poly
    area = np.linalg.norm(edges[0]) * np.linalg.norm(edges[1])
    assert area == pytest.approx((math.hypot(300, 300) + 20) * (math.hypot(10, 10) + 20), rel=1e-9)


def test_signed_distance_and_containment_of_a_square():
    square = np.array([[0.0, 0.0], [0.0, 10.0], [10.0, 10.0], [10.0, 0.0]])
    assert contains(square, (5.0, 5.0)) and not contains(square, (15.0, 5.0))
    assert signed_distance_m(square, np.array([5.0, 2.0])) == pytest.approx(2.0)
    assert signed_distance_m(square, np.array([13.0, 5.0])) == pytest.approx(-3.0)


def _watchdog(**limits):
    fence = np.array([[-100.0, -100.0], [-100.0, 100.0], [100.0, 100.0], [100.0, -100.0]])
    dog = ProgressWatchdog(fence_ne=fence, limits=WatchdogLimits(**limits))
    targets = [ItemTarget(0.0, 0.0, 10.0), None, ItemTarget(50.0, 0.0, 10.0), ItemTarget(50.0, 50.0, 10.0, 4.0)]
    dog.watch(1, targets, 5.0, np.array([0.0, 0.0, 0.0]))
    return dog


def test_a_vehicle_doing_its_mission_raises_no_alarm():
    dog = _watchdog()
    t = 0.0
    for seq, path in ((0, [(0, 0, h) for h in range(0, 11)]), (2, [(n, 0, 10) for n in range(0, 51, 5)]),
                      (3, [(50, e, 10) for e in range(0, 51, 5)])):
        for p in path:
            t += 1.0
            assert dog.update(1, t, seq, np.array(p, dtype=float)) is None


def test_a_vehicle_stuck_on_an_item_raises_a_stall_alarm_once():
    dog = _watchdog()
    assert dog.update(1, 0.0, 0, np.array([0.0, 0.0, 0.0])) is None
    # 10 m climb at 1 m/s, doubled, plus 30 s of slack = 50 s
    assert dog.update(1, 49.0, 0, np.array([0.0, 0.0, 1.0])) is None
    alarm = dog.update(1, 51.0, 0, np.array([0.0, 0.0, 1.0]))
    assert alarm.kind == "stalled" and "mission item 0" in alarm.message
    assert dog.update(1, 60.0, 0, np.array([0.0, 0.0, 1.0])) is None  # raised once


def test_leaving_the_corridor_and_nearing_the_fence_raise_alarms():
    dog = _watchdog()
    dog.update(1, 0.0, 0, np.array([0.0, 0.0, 10.0]))
    dog.update(1, 1.0, 2, np.array([5.0, 0.0, 10.0]))
    alarm = dog.update(1, 2.0, 2, np.array([20.0, 30.0, 10.0]))  # 30 m east of the line to (50, 0)
    assert alarm.kind == "corridor" and "30 m off its planned track" in alarm.message
    dog = _watchdog(corridor_m=1000.0)
    dog.update(1, 0.0, 0, np.array([0.0, 0.0, 10.0]))
    alarm = dog.update(1, 1.0, 0, np.array([95.0, 0.0, 10.0]))
    assert alarm.kind == "fence" and "within 5 m of the geofence" in alarm.message


def test_a_reported_breach_is_an_alarm_even_on_track():
    dog = _watchdog()
    alarm = dog.update(1, 0.0, 0, np.array([0.0, 0.0, 1.0]),
                       fence_breach="Geofence: approaching or outside geofence")
    assert alarm.kind == "fence" and "geofence breach (Geofence: approaching or outside geofence)" in alarm.message


def test_the_fence_ceiling_is_above_every_layer_a_cluster_return_may_climb_to():
    from gcs.ground_control import rtl_layer_m
    from mission.plan import MissionPlan, VehicleLeg
    from mission.preflight import VehicleSetup

    legs = [VehicleLeg(s, [[10.0, 0.0]], 20.0, 20.0 + 4 * s, 5.0) for s in range(1, 6)]
    plan = MissionPlan("dust_monitoring", (30.0, 120.0, 0.0), legs)
    for floor in (0.0, 50.0):  # no map, and a map whose tallest obstacle asks for 50 m
        ceiling = VehicleSetup(None, plan, plan.frame, return_floor_m=floor).ceiling_m()
        highest_start = max(max(leg.transit_alt_m for leg in legs), floor)
        assert ceiling > max(rtl_layer_m(k, highest_start) for k in range(len(legs))) + 5.0
