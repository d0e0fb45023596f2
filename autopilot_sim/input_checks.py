"""What the emulator refuses from a link: non-finite or out-of-range numbers in commands,
setpoints, stream intervals, mission items and parameter writes, and the rate-limited
STATUSTEXT that says so.

Where PX4 refuses, the emulator refuses the same way (PX4's sources named at each rule); where
PX4 takes a value in that cannot be meant (an infinite interval, a latitude of 1e9 degrees), the
emulator refuses too and says so: it may be stricter than PX4, never more lenient. NaN keeps its
MAVLink meaning where a field has one ("unset": keep the current position, the default rate).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable

from pymavlink.dialects.v20 import common as mavlink

M = mavlink
LAT_LIMIT_DEG = 90.0
LON_LIMIT_DEG = 180.0
# A home or target altitude outside this band is a corrupted or forged value, not a place a
# multicopter can be (the Dead Sea shore is -430 m, no multicopter ceiling reaches 10 km).
ALT_AMSL_MIN_M = -1000.0
ALT_AMSL_MAX_M = 10000.0
# A commanded speed beyond any multicopter's (PX4 takes any positive DO_CHANGE_SPEED and lets the
# position controller clamp it; a 1e30 m/s cruise then outlived the command into the next mission).
SPEED_LIMIT_MPS = 100.0

# Parameters (0-based, param1 = 0) each command reads. REQUIRED must be finite; OPTIONAL may also
# be NaN ("unset" in MAVLink), never infinite. A command not listed reads no parameters.
REQUIRED: dict[int, tuple[int, ...]] = {
    M.MAV_CMD_COMPONENT_ARM_DISARM: (0,),
    M.MAV_CMD_DO_SET_MODE: (0, 1),
    M.MAV_CMD_DO_SET_HOME: (0,),
    M.MAV_CMD_DO_FLIGHTTERMINATION: (0,),
    M.MAV_CMD_DO_SET_MISSION_CURRENT: (0,),
    M.MAV_CMD_SET_MESSAGE_INTERVAL: (0, 1),
    M.MAV_CMD_GET_MESSAGE_INTERVAL: (0,),
    M.MAV_CMD_REQUEST_MESSAGE: (0,),
}
OPTIONAL: dict[int, tuple[int, ...]] = {
    M.MAV_CMD_COMPONENT_ARM_DISARM: (1,),
    M.MAV_CMD_NAV_TAKEOFF: (6,),
    M.MAV_CMD_DO_SET_MODE: (2,),
    M.MAV_CMD_DO_REPOSITION: (0, 4, 5, 6),
    M.MAV_CMD_DO_CHANGE_SPEED: (1,),
    M.MAV_CMD_MISSION_START: (0,),
}
_NAMES = {v: k[len("MAV_CMD_"):] for k, v in vars(M).items() if k.startswith("MAV_CMD_") and isinstance(v, int)}


def command_name(command: int) -> str:
    return _NAMES.get(command, str(command))


def _shown(value: float) -> str:
    return f"{value:g}"


def command_problem(command: int, p: list[float]) -> str | None:
    """Why a command's parameters are refused before it runs, or None."""
    for i in REQUIRED.get(command, ()):
        if not math.isfinite(p[i]):
            return f"{command_name(command)} denied: param{i + 1} {_shown(p[i])} is not a number"
    for i in OPTIONAL.get(command, ()):
        if math.isinf(p[i]):
            return f"{command_name(command)} denied: param{i + 1} {_shown(p[i])} is not a number"
    return None


def position_problem(lat_deg: float, lon_deg: float, alt_amsl_m: float = math.nan) -> str | None:
    """Why a geodetic position is not a place, or None. NaN fields are 'unset' and pass."""
    if math.isinf(lat_deg) or abs(lat_deg) > LAT_LIMIT_DEG:
        return f"latitude {_shown(lat_deg)} out of range"
    if math.isinf(lon_deg) or abs(lon_deg) > LON_LIMIT_DEG:
        return f"longitude {_shown(lon_deg)} out of range"
    if math.isinf(alt_amsl_m) or not (math.isnan(alt_amsl_m) or ALT_AMSL_MIN_M <= alt_amsl_m <= ALT_AMSL_MAX_M):
        return f"altitude {_shown(alt_amsl_m)} m AMSL out of range"
    return None


def speed_problem(speed_mps: float) -> str | None:
    """Why a commanded speed is refused, or None (-1 'no change' and -2 'default' are MAVLink's)."""
    if speed_mps > SPEED_LIMIT_MPS or (speed_mps < 0 and speed_mps not in (-1.0, -2.0)):
        return f"speed {_shown(speed_mps)} m/s out of range"
    return None


def non_finite(fields: Iterable[tuple[str, float]]) -> str | None:
    """The first (name, value) whose value is NaN or infinite, as text, or None."""
    for name, value in fields:
        if not math.isfinite(value):
            return f"{name} {_shown(value)}"
    return None


class RefusalNotices:
    """STATUSTEXT for refused input, at most one per INTERVAL_S for each kind of refusal, so a
    flood of bad frames cannot become a flood of text on the link and in the log (PX4 limits its
    'invalid setpoints' warning to one per 2 s: MulticopterPositionControl generateFailsafeSetpoint).
    The next text after a quiet spell says how many were refused meanwhile."""

    INTERVAL_S = 2.0

    def __init__(self, say: Callable[[int, str], None], clock: Callable[[], float]):
        self._say = say
        self._clock = clock
        self._next_s: dict[str, float] = {}  # kinds are a fixed set in this code: bounded
        self._held: dict[str, int] = {}
        self.refused = 0

    def __call__(self, kind: str, text: str) -> None:
        self.refused += 1
        now = self._clock()
        if now < self._next_s.get(kind, -math.inf):
            self._held[kind] = self._held.get(kind, 0) + 1
            return
        held = self._held.pop(kind, 0)
        self._next_s[kind] = now + self.INTERVAL_S
        self._say(M.MAV_SEVERITY_CRITICAL, text + (f" ({held} more refused)" if held else ""))


SETPOINT_IGNORED = "ignored"
SETPOINT_STOP = "stop"


def setpoint_problem(pos: Iterable[float], vel: Iterable[float], acc: Iterable[float], yaw: float = math.nan,
                     yawrate: float = math.nan) -> tuple[str, str] | None:
    """(SETPOINT_IGNORED or SETPOINT_STOP, why) for an offboard setpoint PX4 does not fly, else None.

    NaN is 'not given' (masked fields arrive as NaN). PX4 drops a setpoint with no finite
    position, velocity or acceleration ("SET_POSITION_TARGET_LOCAL_NED invalid",
    mavlink_receiver.cpp); PositionControl::update fails one whose x and y do not come in pairs,
    an axis with nothing to follow, or an infinite value, and MulticopterPositionControl then flies
    its failsafe, 'stop and wait'. An infinite yaw or yaw rate is refused here too.
    """
    groups = {"position": list(pos), "velocity": list(vel), "acceleration": list(acc)}
    for name, values in (*groups.items(), ("yaw", [yaw, yawrate])):
        bad = next((x for x in values if math.isinf(x)), None)
        if bad is not None:
            return SETPOINT_STOP, f"Offboard setpoint refused: {name} {bad:g} is not a number"
    given = {name: [not math.isnan(x) for x in values] for name, values in groups.items()}
    if not any(any(g) for g in given.values()):
        return SETPOINT_IGNORED, "SET_POSITION_TARGET invalid: no position, velocity or acceleration"
    for name, g in given.items():
        if g[0] != g[1]:
            return SETPOINT_STOP, f"Offboard setpoint refused: {name} x and y must come in pairs"
    for axis, label in ((0, "horizontal"), (2, "vertical")):
        if not any(g[axis] for g in given.values()):
            return SETPOINT_STOP, f"Offboard setpoint refused: nothing {label} to follow"
    return None
