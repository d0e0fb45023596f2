"""PX4's mission feasibility check: what the navigator says about a mission it has stored.

PX4 acknowledges an upload as soon as every item parses (mission.py); the navigator then
checks the mission (navigator/MissionFeasibility/FeasibilityChecker.cpp and
mission_feasibility_checker.cpp) and marks it invalid if a check fails, so Mission mode and
arming in it are refused until a valid one arrives. The first-waypoint distance
(MIS_DIST_1WP) only warns. Texts are PX4's STATUSTEXTs; item numbers count from 1 as PX4's do.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as M

from . import mission as mi

# FeasibilityChecker::checkMissionItemValidity: the commands the navigator executes.
NAVIGATOR_COMMANDS = frozenset({
    mi.NAV_WAYPOINT, mi.NAV_LOITER_UNLIM, mi.NAV_LOITER_TIME, mi.NAV_RETURN_TO_LAUNCH, mi.NAV_LAND,
    mi.NAV_TAKEOFF, M.MAV_CMD_NAV_LOITER_TO_ALT, M.MAV_CMD_NAV_VTOL_TAKEOFF, M.MAV_CMD_NAV_VTOL_LAND,
    mi.NAV_DELAY, M.MAV_CMD_CONDITION_GATE, M.MAV_CMD_DO_WINCH, M.MAV_CMD_DO_GRIPPER,
    M.MAV_CMD_DO_AUTOTUNE_ENABLE, mi.DO_JUMP, mi.DO_CHANGE_SPEED, M.MAV_CMD_DO_SET_HOME, M.MAV_CMD_DO_LAND_START,
    M.MAV_CMD_DO_TRIGGER_CONTROL, M.MAV_CMD_DO_DIGICAM_CONTROL, M.MAV_CMD_COMPONENT_ARM_DISARM,
    M.MAV_CMD_IMAGE_START_CAPTURE, M.MAV_CMD_IMAGE_STOP_CAPTURE, M.MAV_CMD_VIDEO_START_CAPTURE,
    M.MAV_CMD_VIDEO_STOP_CAPTURE, M.MAV_CMD_DO_CONTROL_VIDEO, M.MAV_CMD_DO_MOUNT_CONFIGURE,
    M.MAV_CMD_DO_MOUNT_CONTROL, M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, M.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
    M.MAV_CMD_DO_SET_ACTUATOR, M.MAV_CMD_DO_SET_ROI, M.MAV_CMD_NAV_ROI, M.MAV_CMD_DO_SET_ROI_LOCATION,
    M.MAV_CMD_DO_SET_ROI_WPNEXT_OFFSET, M.MAV_CMD_DO_SET_ROI_NONE, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST,
    M.MAV_CMD_OBLIQUE_SURVEY, M.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL, M.MAV_CMD_SET_CAMERA_MODE,
    M.MAV_CMD_SET_CAMERA_SOURCE, M.MAV_CMD_SET_CAMERA_ZOOM, M.MAV_CMD_SET_CAMERA_FOCUS,
    M.MAV_CMD_DO_VTOL_TRANSITION,
})
# MissionBlock::item_contains_position
POSITION_ITEMS = frozenset({
    mi.NAV_WAYPOINT, mi.NAV_LOITER_UNLIM, mi.NAV_LOITER_TIME, mi.NAV_LAND, mi.NAV_TAKEOFF,
    M.MAV_CMD_NAV_LOITER_TO_ALT, M.MAV_CMD_NAV_VTOL_TAKEOFF, M.MAV_CMD_NAV_VTOL_LAND,
})
# Items that do not count as 'the first waypoint' before which a takeoff must come.
_NOT_POSITION_FOR_TAKEOFF = frozenset({
    mi.NAV_DELAY, mi.DO_JUMP, mi.DO_CHANGE_SPEED, M.MAV_CMD_DO_SET_HOME, M.MAV_CMD_DO_LAND_START,
    M.MAV_CMD_DO_TRIGGER_CONTROL, M.MAV_CMD_DO_DIGICAM_CONTROL, M.MAV_CMD_IMAGE_START_CAPTURE,
    M.MAV_CMD_IMAGE_STOP_CAPTURE, M.MAV_CMD_VIDEO_START_CAPTURE, M.MAV_CMD_VIDEO_STOP_CAPTURE,
    M.MAV_CMD_DO_CONTROL_VIDEO, M.MAV_CMD_DO_MOUNT_CONFIGURE, M.MAV_CMD_DO_MOUNT_CONTROL,
    M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, M.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, M.MAV_CMD_DO_SET_ROI,
    M.MAV_CMD_NAV_ROI, M.MAV_CMD_DO_SET_ROI_LOCATION, M.MAV_CMD_DO_SET_ROI_WPNEXT_OFFSET,
    M.MAV_CMD_DO_SET_ROI_NONE, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST, M.MAV_CMD_OBLIQUE_SURVEY,
    M.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL, M.MAV_CMD_SET_CAMERA_MODE, M.MAV_CMD_SET_CAMERA_SOURCE,
    M.MAV_CMD_SET_CAMERA_ZOOM, M.MAV_CMD_SET_CAMERA_FOCUS, M.MAV_CMD_DO_VTOL_TRANSITION,
})
VTOL_ITEMS = frozenset({M.MAV_CMD_NAV_VTOL_TAKEOFF, M.MAV_CMD_NAV_VTOL_LAND, M.MAV_CMD_DO_VTOL_TRANSITION})
GATE = M.MAV_CMD_CONDITION_GATE

DistanceM = Callable[[float, float, float, float], float]  # (lat1, lon1, lat2, lon2) -> metres


@dataclass
class Verdict:
    valid: bool = True
    messages: list[str] = field(default_factory=list)  # critical STATUSTEXTs, in PX4's order

    def fail(self, text: str) -> None:
        self.valid = False
        self.messages.append(text)


def check(items: list[mi.MissionItem], home_lat_lon: tuple[float, float], home_alt_amsl_m: float,
          landed: bool, params, distance_m: DistanceM,
          point_allowed: Callable[[mi.MissionItem], bool] = lambda it: True) -> Verdict:
    """PX4's verdict on a stored mission, for a multicopter with a valid home."""
    out = Verdict()
    if not items:
        out.valid = False  # PX4: a mission of zero items is never valid (and says nothing)
        return out
    dist_1wp = params["MIS_DIST_1WP"]
    first_wp_found = found_position = has_takeoff = landing = False
    takeoff_failed = vtol_failed = False
    last: tuple[float, float, int] | None = None
    for k, it in enumerate(items):
        n = k + 1
        if it.command not in NAVIGATOR_COMMANDS:
            out.fail(f"Mission rejected: item {n}: unsupported cmd: {it.command}")
            return out
        if k == 0 and it.command == mi.NAV_LAND and landed:
            out.fail("Mission rejected: starts with landing")
            return out
        has_pos = it.command in POSITION_ITEMS
        lat, lon = it.lat_lon_deg()
        if has_pos and last is not None and (it.command == GATE or last[2] == GATE):
            gap = distance_m(lat, lon, last[0], last[1])
            if gap < 0.05:
                out.fail(f"Distance between waypoint and gate too close: {int(gap)} meters")
        if has_pos:
            last = (lat, lon, it.command)
        if not first_wp_found and dist_1wp > 0 and has_pos:
            first_wp_found = True
            d = distance_m(lat, lon, *home_lat_lon)
            if not d < dist_1wp:  # a warning only: the mission stays valid
                out.messages.append(f"First waypoint far away from home: {int(d) if math.isfinite(d) else 0}m. "
                                    "Correct mission loaded?")
        if not takeoff_failed and it.command in (mi.NAV_TAKEOFF, M.MAV_CMD_NAV_VTOL_TAKEOFF):
            alt = it.z if it.frame in mi.GLOBAL_FRAMES_REL else it.z - home_alt_amsl_m
            if not alt >= 1.1920929e-07:  # FLT_EPSILON; NaN fails too
                takeoff_failed = True
                out.fail("Mission rejected: Takeoff altitude below home altitude!")
            elif found_position:
                takeoff_failed = True
                out.fail("Mission rejected: takeoff not first waypoint item")
            has_takeoff = True
        if not found_position:
            found_position = it.command not in _NOT_POSITION_FOR_TAKEOFF
        if not vtol_failed and it.command in VTOL_ITEMS:
            vtol_failed = True
            out.fail("Mission rejected: Mission contains VTOL items but vehicle is not a VTOL")
        landing |= it.command == mi.NAV_LAND
    _check_takeoff_land(out, int(params["MIS_TKO_LAND_REQ"]), has_takeoff, landing, landed)
    if out.valid:
        for k, it in enumerate(items):
            if it.command in POSITION_ITEMS and not point_allowed(it):
                out.fail(f"Geofence violation for waypoint {k + 1}")
                break
    return out


def _check_takeoff_land(out: Verdict, req: int, takeoff: bool, landing: bool, landed: bool) -> None:
    if req == 1 and not takeoff:
        out.fail("Mission rejected: Takeoff waypoint required.")
    elif req == 2 and not landing:
        out.fail("Mission rejected: Landing waypoint/pattern required.")
    elif req == 3 and not (takeoff and landing):
        out.fail("Mission rejected: Takeoff or Landing item missing.")
    elif req == 4 or (req == 5 and landed):
        if takeoff and not landing:
            out.fail("Mission rejected: Add Landing item or remove Takeoff.")
        elif landing and not takeoff:
            out.fail("Mission rejected: Add Takeoff item or remove Landing.")
    elif req == 5 and not landing:
        out.fail("Mission rejected: Landing waypoint/pattern required.")


def great_circle_m(lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Haversine distance on PX4's 6371 km sphere (lib/geo get_distance_to_next_waypoint)."""
    p1, p2 = math.radians(lat1), math.radians(lat2)
    dp, dl = p2 - p1, math.radians(lon2 - lon1)
    a = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * 6371000.0 * math.atan2(math.sqrt(a), math.sqrt(1 - a))
