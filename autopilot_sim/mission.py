"""Mission items as stored on the vehicle, and how each is validated and located.

Items are kept exactly as uploaded (MISSION_ITEM_INT fields), so a download returns what was
uploaded. Positions resolve to the vehicle's local NED frame through a geodetic converter.
Upload checks follow PX4's MAVLink mission manager (mavlink_mission.cpp,
parse_mavlink_mission_item): which commands it parses in which frame, and the MISSION_ACK
result it refuses the others with. What PX4's navigator checks afterwards lives in feasibility.py.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

from pymavlink.dialects.v20 import common as mavlink

M = mavlink
NAV_WAYPOINT = M.MAV_CMD_NAV_WAYPOINT
NAV_LOITER_UNLIM = M.MAV_CMD_NAV_LOITER_UNLIM
NAV_LOITER_TIME = M.MAV_CMD_NAV_LOITER_TIME
NAV_RETURN_TO_LAUNCH = M.MAV_CMD_NAV_RETURN_TO_LAUNCH
NAV_LAND = M.MAV_CMD_NAV_LAND
NAV_TAKEOFF = M.MAV_CMD_NAV_TAKEOFF
NAV_DELAY = M.MAV_CMD_NAV_DELAY
DO_CHANGE_SPEED = M.MAV_CMD_DO_CHANGE_SPEED
DO_JUMP = M.MAV_CMD_DO_JUMP
FENCE_POLYGON_INCLUSION = M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION
FENCE_POLYGON_EXCLUSION = M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION
FENCE_CIRCLE_INCLUSION = M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION
FENCE_CIRCLE_EXCLUSION = M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION
FENCE_COMMANDS = frozenset({FENCE_POLYGON_INCLUSION, FENCE_POLYGON_EXCLUSION, FENCE_CIRCLE_INCLUSION,
                            FENCE_CIRCLE_EXCLUSION})

# The commands this emulator flies; every other accepted command completes at once (PX4 has
# no camera, gimbal, gripper or winch on this airframe either, and moves on).
POSITION_COMMANDS = frozenset({NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_LAND, NAV_TAKEOFF})

# What PX4 parses with coordinates (MAV_FRAME_GLOBAL*, the _INT frames in MISSION_ITEM_INT).
GLOBAL_FRAME_COMMANDS = frozenset({
    NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_LAND, NAV_TAKEOFF, M.MAV_CMD_NAV_LOITER_TO_ALT,
    M.MAV_CMD_NAV_ROI, M.MAV_CMD_DO_SET_ROI, M.MAV_CMD_DO_SET_ROI_LOCATION, M.MAV_CMD_NAV_VTOL_TAKEOFF,
    M.MAV_CMD_NAV_VTOL_LAND, M.MAV_CMD_CONDITION_GATE, M.MAV_CMD_NAV_FENCE_RETURN_POINT, *FENCE_COMMANDS,
    M.MAV_CMD_NAV_RALLY_POINT, M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_DO_AUTOTUNE_ENABLE,
})
# What PX4 parses without coordinates (MAV_FRAME_MISSION). Note NAV_DELAY, RTL and
# DO_CHANGE_SPEED are only accepted here, and SET_CAMERA_ZOOM is not accepted at all.
MISSION_FRAME_COMMANDS = frozenset({
    DO_JUMP, M.MAV_CMD_NAV_ROI, M.MAV_CMD_DO_SET_ROI, M.MAV_CMD_DO_WINCH, M.MAV_CMD_DO_GRIPPER, DO_CHANGE_SPEED,
    M.MAV_CMD_DO_SET_HOME, M.MAV_CMD_DO_LAND_START, M.MAV_CMD_DO_TRIGGER_CONTROL, M.MAV_CMD_DO_DIGICAM_CONTROL,
    M.MAV_CMD_DO_MOUNT_CONFIGURE, M.MAV_CMD_DO_MOUNT_CONTROL, M.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW,
    M.MAV_CMD_SET_CAMERA_FOCUS, M.MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, M.MAV_CMD_IMAGE_START_CAPTURE,
    M.MAV_CMD_IMAGE_STOP_CAPTURE, M.MAV_CMD_VIDEO_START_CAPTURE, M.MAV_CMD_VIDEO_STOP_CAPTURE,
    M.MAV_CMD_DO_CONTROL_VIDEO, M.MAV_CMD_DO_SET_CAM_TRIGG_DIST, M.MAV_CMD_OBLIQUE_SURVEY,
    M.MAV_CMD_DO_SET_CAM_TRIGG_INTERVAL, M.MAV_CMD_SET_CAMERA_MODE, M.MAV_CMD_SET_CAMERA_SOURCE,
    M.MAV_CMD_DO_VTOL_TRANSITION, NAV_DELAY, NAV_RETURN_TO_LAUNCH, M.MAV_CMD_DO_SET_ROI_WPNEXT_OFFSET,
    M.MAV_CMD_DO_SET_ROI_NONE, M.MAV_CMD_CONDITION_DELAY, M.MAV_CMD_CONDITION_DISTANCE, M.MAV_CMD_DO_SET_ACTUATOR,
    M.MAV_CMD_DO_AUTOTUNE_ENABLE, M.MAV_CMD_COMPONENT_ARM_DISARM,
})
ROI_COMMANDS = frozenset({M.MAV_CMD_NAV_ROI, M.MAV_CMD_DO_SET_ROI})

GLOBAL_FRAMES_ABS = frozenset({M.MAV_FRAME_GLOBAL, M.MAV_FRAME_GLOBAL_INT})
GLOBAL_FRAMES_REL = frozenset({M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT})
GLOBAL_FRAMES = GLOBAL_FRAMES_ABS | GLOBAL_FRAMES_REL
LOCAL_FRAMES = frozenset({M.MAV_FRAME_LOCAL_NED})  # stored and served back, but PX4 refuses them in uploads
MISSION_FRAME = M.MAV_FRAME_MISSION


@dataclass(frozen=True)
class MissionItem:
    """One stored item. In every global frame x, y hold degE7 integers (as MISSION_ITEM_INT
    carries them whatever the frame says); in local frames they hold metres."""

    seq: int
    frame: int
    command: int
    current: int
    autocontinue: int
    param1: float
    param2: float
    param3: float
    param4: float
    x: int | float
    y: int | float
    z: float
    mission_type: int = M.MAV_MISSION_TYPE_MISSION

    def with_seq(self, seq: int) -> MissionItem:
        return replace(self, seq=seq)

    def lat_lon_deg(self) -> tuple[float, float]:
        if self.frame in GLOBAL_FRAMES:
            return self.x / 1e7, self.y / 1e7
        return float(self.x), float(self.y)

    def has_position(self) -> bool:
        """False only for NaN coordinates (a legacy float MISSION_ITEM can carry them): PX4 then
        holds the current horizontal position. 0/0 is a place, 0°N 0°E, and PX4 flies there."""
        lat, lon = self.lat_lon_deg()
        return not (math.isnan(lat) or math.isnan(lon))


GeodeticToLocal = Callable[[float, float, float], tuple[float, float, float]]


def item_local_target(
    item: MissionItem, to_local: GeodeticToLocal, home_alt_amsl_m: float, current_ned: tuple[float, float, float]
) -> tuple[float, float, float]:
    """Where a position item sends the vehicle, in its local NED frame.

    NaN coordinates mean 'where the vehicle is' and a NaN altitude keeps the current altitude,
    as PX4's FlightTaskAuto locks the position for a non-finite setpoint.
    """
    north, east, down = current_ned
    if item.frame in LOCAL_FRAMES:
        if item.has_position():
            north, east = float(item.x), float(item.y)
        if not math.isnan(item.z):
            down = float(item.z)
        return north, east, down
    alt_amsl = math.nan
    if not math.isnan(item.z):
        alt_amsl = item.z + home_alt_amsl_m if item.frame in GLOBAL_FRAMES_REL else item.z
    if item.has_position():
        lat, lon = item.lat_lon_deg()
        north, east, _ = to_local(lat, lon, home_alt_amsl_m)
    if not math.isnan(alt_amsl):
        # Altitude apart from the projection, as PX4's -(alt - reference alt): a far target's
        # tangent-plane 'down' would be the Earth's curvature, not the altitude asked for.
        down = -(alt_amsl - home_alt_amsl_m)
    return north, east, down


@dataclass(frozen=True)
class Rejection:
    """An upload PX4 refuses: the MISSION_ACK result, and its STATUSTEXT (None: PX4 sends none)."""

    result: int
    reason: str
    statustext: str | None = "IGN MISSION_ITEM: Invalid item"


def _value_result(it: MissionItem) -> int:
    """MAV_MISSION_ACCEPTED, or the INVALID_PARAMn naming the first value that is not a number or
    not a place. PX4's parser stores any (mavlink_mission.cpp parse_mavlink_mission_item); the
    emulator refuses an infinite parameter, a latitude past +-90 or a longitude past +-180 (degE7
    integers reach +-214 degrees). NaN keeps its meaning ('unset', 'hold the current altitude')."""
    params = (it.param1, it.param2, it.param3, it.param4)
    for k, value in enumerate(params):
        if math.isinf(value):
            return M.MAV_MISSION_INVALID_PARAM1 + k
    if math.isinf(it.z):
        return M.MAV_MISSION_INVALID_PARAM7
    if it.frame in GLOBAL_FRAMES:
        lat, lon = it.lat_lon_deg()
        if abs(lat) > 90.0:
            return M.MAV_MISSION_INVALID_PARAM5_X
        if abs(lon) > 180.0:
            return M.MAV_MISSION_INVALID_PARAM6_Y
    return M.MAV_MISSION_ACCEPTED


def _parse_result(it: MissionItem) -> int:
    """MAV_MISSION_ACCEPTED if PX4's parser takes the item, else the result it acks with."""
    if it.frame in GLOBAL_FRAMES:
        if it.command not in GLOBAL_FRAME_COMMANDS:
            return M.MAV_MISSION_UNSUPPORTED
        if it.command in ROI_COMMANDS and int(it.param1) not in (M.MAV_ROI_LOCATION, M.MAV_ROI_NONE):
            return M.MAV_MISSION_INVALID_PARAM1
        return M.MAV_MISSION_ACCEPTED
    if it.frame == MISSION_FRAME:
        if it.command not in MISSION_FRAME_COMMANDS:
            return M.MAV_MISSION_UNSUPPORTED
        if it.command in ROI_COMMANDS and int(it.param1) not in (M.MAV_ROI_NONE, M.MAV_ROI_WPNEXT, M.MAV_ROI_WPINDEX):
            return M.MAV_MISSION_INVALID_PARAM1
        return M.MAV_MISSION_ACCEPTED
    return M.MAV_MISSION_UNSUPPORTED_FRAME


def check_upload(items: list[MissionItem], mission_type: int = M.MAV_MISSION_TYPE_MISSION) -> Rejection | None:
    """None if PX4's mission manager stores this upload, else how it refuses it (first bad item)."""
    for it in items:
        result = _parse_result(it)
        if result != M.MAV_MISSION_ACCEPTED:
            return Rejection(result, f"item {it.seq}: command {it.command} in frame {it.frame} not supported")
        result = _value_result(it)
        if result != M.MAV_MISSION_ACCEPTED:
            return Rejection(result, f"item {it.seq}: a value is not a number or not a place")
        if mission_type == M.MAV_MISSION_TYPE_MISSION and (
                it.command in FENCE_COMMANDS or it.command == M.MAV_CMD_NAV_RALLY_POINT):
            return Rejection(M.MAV_MISSION_ERROR, f"item {it.seq}: fence or rally item in a mission", None)
        if mission_type == M.MAV_MISSION_TYPE_FENCE and it.command in (
                FENCE_POLYGON_INCLUSION, FENCE_POLYGON_EXCLUSION) and int(it.param1 + 0.5) < 3:
            return Rejection(M.MAV_MISSION_ERROR, f"item {it.seq}: polygon with fewer than 3 vertices", None)
    return None


def validate_items(items: list[MissionItem]) -> str | None:
    """None if the upload is stored, else why not (the mission type is each item's own)."""
    rejection = check_upload(items, items[0].mission_type) if items else None
    return rejection.reason if rejection else None
