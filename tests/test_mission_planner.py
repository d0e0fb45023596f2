"""Mission planning against a fleet snapshot: vehicle selection, limits, obstacle detours, mission items."""

from __future__ import annotations

import math

import numpy as np
import pymap3d
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as M

from gcs.control.barrier import Obstacles
from gcs.frames import FleetFrame
from gcs.state import VehicleState
from gcs.upload_checks import check_items, has_position
from mission.errors import MissionValidationError
from mission.plan import MissionPlan, VehicleLeg, qgc_plan
from mission.planner import FleetView, MissionLimits, _segment_distance, detour, plan_mission
from mission.spec import DustSpec, PatrolSpec, WaterSpec

HOME = (30.2741, 120.1551, 10.0)
FRAME = FleetFrame(*HOME)


def lonlat(n, e):
    lat, lon, _ = pymap3d.ned2geodetic(n, e, 0.0, *HOME)
    return [float(lon), float(lat)]


def polygon(n0, e0, n1, e1):
    return {"type": "Polygon", "coordinates": [[lonlat(n0, e0), lonlat(n0, e1), lonlat(n1, e1), lonlat(n1, e0),
                                                 lonlat(n0, e0)]]}


def vehicle(sysid: int, **kw) -> VehicleState:
    v = VehicleState(sysid, last_heard_s=100.0, mode="HOLD", battery_remaining=0.9,
                     health={"gyro": True, "accel": True, "mag": True, "gps": True},
                     home_lat_deg=HOME[0], home_lon_deg=HOME[1], home_alt_m=HOME[2])
    v.home_ned_m = np.zeros(3)
    v.pos_ned_m = np.array([0.0, 4.0 * (sysid - 1), 0.0])
    for k, val in kw.items():
        setattr(v, k, val)
    return v


def view(n=3, busy=None, changes=None) -> FleetView:
    changes = changes or {}
    return FleetView({s: vehicle(s, **changes.get(s, {})) for s in range(1, n + 1)}, busy or {}, 100.5)


def test_dust_plan_covers_area_with_one_leg_per_vehicle():
    plan = plan_mission(DustSpec(vehicles=3, area=polygon(-90, 0, 0, 60), spacing_m=20), view(), FRAME)
    assert plan.sysids == [1, 2, 3]
    alts = [leg.transit_alt_m for leg in plan.legs]
    assert len(set(alts)) == 3 and min(alts) > plan.legs[0].work_alt_m  # own transit layers above the work
    for leg in plan.legs:
        items, index = leg.build(FRAME)
        assert items[0].command == M.MAV_CMD_NAV_TAKEOFF and items[-1].command == M.MAV_CMD_NAV_LAND
        home = FRAME.geodetic(np.array([*leg.home_ne, 0.0]))
        for it in (items[0], items[-2], items[-1]):  # takeoff at home, then back above home, land there
            assert (it.lat_deg, it.lon_deg) == pytest.approx((float(home[0][0]), float(home[1][0])), abs=1e-9)
        assert items[-2].command == M.MAV_CMD_NAV_WAYPOINT and items[-2].alt_m == leg.transit_alt_m
        assert len(items) == len(index)
        work = [i for i, (it, k) in enumerate(zip(items, index, strict=True)) if k >= 0 and
                it.command == M.MAV_CMD_NAV_WAYPOINT and k < len(leg.waypoints_ne)]
        assert [index[i] for i in work] == list(range(len(leg.waypoints_ne)))
        assert all(items[i].alt_m == leg.work_alt_m for i in work)
    assert MissionPlan.from_dict(plan.to_dict()) == plan


def test_water_plan_samples_every_site_once_and_exactly():
    sites = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"id": i}, "geometry": {"type": "Point", "coordinates": lonlat(*ne)}}
        for i, ne in ((7, (-30, 10)), (8, (-60, 40)), (9, (20, 50)), (10, (40, -20)))]}
    plan = plan_mission(WaterSpec(vehicles=2, sites=sites, hover_s=4), view(), FRAME)
    assert sorted(s for leg in plan.legs for s in leg.site_ids) == [7, 8, 9, 10]
    for leg in plan.legs:
        items = leg.items(FRAME)
        assert not any(it.command == M.MAV_CMD_USER_1 for it in items), "stock PX4 refuses custom commands"
        samples = [k for k, it in enumerate(items) if it.command == M.MAV_CMD_NAV_LOITER_TIME]
        assert len(samples) == len(leg.site_ids) and all(items[k].param1 == 4 for k in samples)
        # the hover is over the site itself, at the work altitude
        sites = [FRAME.geodetic(np.array([*leg.waypoints_ne[i], 0.0])) for i in leg.sample_at]
        assert all((items[k].lat_deg, items[k].lon_deg) == pytest.approx((float(a[0]), float(b[0])))
                   and items[k].alt_m == leg.work_alt_m for k, (a, b, _) in zip(samples, sites, strict=True))
    # resuming at waypoint 1 skips the first site and keeps the rest
    leg = max(plan.legs, key=lambda x: len(x.site_ids))
    resumed = leg.items(FRAME, first_waypoint=1, start_ne=[5.0, 5.0])
    assert sum(it.command == M.MAV_CMD_NAV_LOITER_TIME for it in resumed) == len(leg.site_ids) - 1
    here = FRAME.geodetic(np.array([5.0, 5.0, 0.0]))
    assert (resumed[0].lat_deg, resumed[0].lon_deg) == pytest.approx((float(here[0][0]), float(here[1][0])))


@pytest.mark.parametrize(("fleet", "spec", "message"), [
    (view(), DustSpec(vehicles=[9], area=polygon(-90, 0, 0, 60)), "unknown vehicle 9"),
    (view(busy={2: 5}), DustSpec(vehicles=[2], area=polygon(-90, 0, 0, 60)), "busy with mission 5"),
    (view(changes={1: {"battery_remaining": 0.1}}), DustSpec(vehicles=[1], area=polygon(-90, 0, 0, 60)), "battery"),
    (view(changes={1: {"last_heard_s": 0.0}}), DustSpec(vehicles=[1], area=polygon(-90, 0, 0, 60)), "not heard"),
    (view(changes={1: {"health": {"gps": False}}}), DustSpec(vehicles=[1], area=polygon(-90, 0, 0, 60)), "gps"),
    (view(n=1), DustSpec(vehicles=2, area=polygon(-90, 0, 0, 60)), "need 2 healthy idle vehicles, 1 available"),
    (view(), DustSpec(vehicles=1, area=polygon(-90, 0, 0, 60), altitude_m=200), "altitude_m 200"),
    (view(), DustSpec(vehicles=1, area=polygon(-90, 0, 0, 60), speed_mps=30), "speed_mps 30"),
    (view(), DustSpec(vehicles=1, area=polygon(-2000, -2000, 2000, 2000)), "above the"),
    (view(), PatrolSpec(vehicles=1, route={"type": "Point", "coordinates": [0, 0]}), "LineString"),
])
def test_rejections_say_why(fleet, spec, message):
    with pytest.raises(MissionValidationError, match=message):
        plan_mission(spec, fleet, FRAME)


def test_obstacles_force_detours_or_rejection():
    obstacles = Obstacles(np.array([[-45.0, 30.0]]), np.array([6.0]))
    limits = MissionLimits(obstacles=obstacles)
    with pytest.raises(MissionValidationError, match="obstacle 1"):  # the survey lines cross it
        plan_mission(DustSpec(vehicles=1, area=polygon(-90, 0, 0, 60)), view(), FRAME, limits)
    # An area beyond the obstacle: the transit from home detours around it.
    spec = DustSpec(vehicles=1, area=polygon(-260, -40, -200, 40), spacing_m=20)
    first = np.array(plan_mission(spec, view(n=1), FRAME).legs[0].waypoints_ne[0])
    midway = first / 2  # the vehicle starts at the origin: the obstacle sits on the straight transit
    plan = plan_mission(spec, view(n=1), FRAME, MissionLimits(obstacles=Obstacles(midway[None], np.array([6.0]))))
    leg = plan.legs[0]
    assert leg.transit_in, "the straight transit would hit the obstacle"
    line = np.vstack([[0.0, 0.0], leg.transit_in, leg.waypoints_ne[0]])
    clearance = min(_segment_distance(midway, a, b) for a, b in zip(line[:-1], line[1:], strict=True))
    assert clearance >= 6.0 + MissionLimits().obstacle_clearance_m


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.floats(-200, 200), st.floats(-200, 200), st.floats(2, 20)), min_size=1, max_size=4),
       st.tuples(st.floats(-300, -250), st.floats(-50, 50)), st.tuples(st.floats(250, 300), st.floats(-50, 50)))
def test_detour_keeps_clear_of_sparse_discs(discs, a, b):
    centres = np.array([d[:2] for d in discs])
    need = np.array([d[2] for d in discs])
    # sparse: discs well apart (a detour around one must not run into the next)
    gaps = [np.linalg.norm(centres[i] - centres[j]) - 2.2 * (need[i] + need[j]) for i in range(len(discs))
            for j in range(i)]
    if any(g < 0 for g in gaps):
        return
    a, b = np.array(a), np.array(b)
    line = np.vstack([a, *detour(a, b, centres, need), b])
    for k in range(len(centres)):
        d = min(_segment_distance(centres[k], p, q) for p, q in zip(line[:-1], line[1:], strict=True))
        assert d >= need[k] - 1e-9


def test_qgc_plan_export():
    plan = plan_mission(DustSpec(vehicles=1, area=polygon(-90, 0, 0, 60)), view(n=1), FRAME)
    doc = qgc_plan(plan.legs[0], plan.frame)
    assert doc["fileType"] == "Plan" and doc["mission"]["firmwareType"] == M.MAV_AUTOPILOT_PX4
    items = doc["mission"]["items"]
    assert [it["doJumpId"] for it in items] == list(range(1, len(items) + 1))
    wp = [it for it in items if it["command"] == M.MAV_CMD_NAV_WAYPOINT]
    assert all(math.isfinite(it["params"][4]) and 30 < it["params"][4] < 31 for it in wp)


def test_water_route_detours_between_sites_and_keeps_sample_indices():
    sites = {"type": "MultiPoint", "coordinates": [lonlat(-100, -10), lonlat(-100, 60)]}
    obstacle = Obstacles(np.array([[-100.0, 25.0]]), np.array([4.0]))  # between the two sites
    plan = plan_mission(WaterSpec(vehicles=1, sites=sites), view(n=1), FRAME, MissionLimits(obstacles=obstacle))
    leg = plan.legs[0]
    assert len(leg.waypoints_ne) > 2, "a detour between the sites"
    samples = [leg.waypoints_ne[k] for k in leg.sample_at]
    assert sorted(round(p[1]) for p in samples) == [-10, 60] and all(round(p[0]) == -100 for p in samples)
    items = leg.items(FRAME)
    assert sum(it.command == M.MAV_CMD_NAV_LOITER_TIME for it in items) == 2


def test_no_item_of_any_plan_flies_to_null_island():
    sites = {"type": "MultiPoint", "coordinates": [lonlat(-30, 10), lonlat(20, 50)]}
    for spec in (DustSpec(vehicles=3, area=polygon(-90, 0, 0, 60), spacing_m=20), WaterSpec(vehicles=2, sites=sites)):
        plan = plan_mission(spec, view(), FRAME)
        for leg in plan.legs:
            items = leg.items(FRAME)
            check_items(leg.sysid, items, HOME[0], HOME[1], 1000.0)  # raises on any 0,0 or far item
            positioned = [it for it in items if has_position(it.command)]
            assert positioned and all(math.isfinite(it.lat_deg) and abs(it.lat_deg) > 1 for it in positioned)


def test_a_leg_without_a_home_or_a_position_is_not_built():
    leg = VehicleLeg(1, [[10.0, 0.0]], 20.0, 24.0, 5.0)
    with pytest.raises(ValueError, match="no position to write the takeoff at"):
        leg.items(FRAME)
    items = leg.items(FRAME, start_ne=[1.0, 2.0])
    assert items[-1].command == M.MAV_CMD_NAV_RETURN_TO_LAUNCH  # a plan stored before homes: RTL as before


def test_return_leg_is_checked_to_home_not_to_where_the_vehicle_is():
    # The vehicle is still out at (240, 72) returning from another job; its home is the origin, and the
    # obstacle sits on the straight line home from the survey's end.
    far = view(n=1, changes={1: {"pos_ned_m": np.array([240.0, 72.0, -20.0])}})
    spec = DustSpec(vehicles=1, area=polygon(200, 60, 300, 120), spacing_m=20)
    end = np.array(plan_mission(spec, far, FRAME).legs[0].waypoints_ne[-1])
    obstacle = Obstacles((end / 2)[None], np.array([5.0]))
    leg = plan_mission(spec, far, FRAME, MissionLimits(obstacles=obstacle)).legs[0]
    assert leg.transit_out, "the way home detours"


def test_patrol_plan_gives_each_uav_its_slot_path():
    route = {"type": "LineString", "coordinates": [lonlat(-20, 10), lonlat(-20, 90)]}
    plan = plan_mission(PatrolSpec(vehicles=3, route=route, formation="line", spacing_m=8), view(), FRAME)
    paths = [np.asarray(leg.waypoints_ne) for leg in plan.legs]
    assert all(len(p) == len(plan.route_ne) for p in paths)
    # a line abreast 8 m apart, across an eastward route: the slots differ in north by 8 m
    norths = sorted(round(float(p[0][0] - plan.route_ne[0][0])) for p in paths)
    assert norths[1] - norths[0] == 8 and norths[2] - norths[1] == 8
    assert qgc_plan(plan.legs[0], plan.frame)["mission"]["items"][2]["command"] == M.MAV_CMD_NAV_WAYPOINT
    assert plan.extra["avoidance"] == "filter"
    mpc = plan_mission(PatrolSpec(vehicles=3, route=route, avoidance="mpc"), view(), FRAME)
    assert mpc.extra["avoidance"] == "mpc"
    with pytest.raises(ValueError, match="avoidance"):
        PatrolSpec(vehicles=3, route=route, avoidance="apf")
