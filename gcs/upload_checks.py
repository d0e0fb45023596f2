"""Checks every mission item must pass before it leaves the ground station.

PX4 takes an item's latitude/longitude literally: a takeoff written at 0,0 sends the vehicle
towards 0° N 0° E, and PX4 only warns about it. So the uploader, not the autopilot, is the
last line that can refuse such a mission: no item that flies somewhere may sit at 0,0 (or carry
no position at all), and none may lie farther from home than the mission itself reaches.
Pure functions; the distances are geodesic (pymap3d), not flat-earth trig.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import pymap3d
from pymavlink.dialects.v20 import common as mavlink

from .errors import GcsError

M = mavlink
# Items that carry a position the vehicle flies to (their x/y are latitude/longitude).
NAV_POSITION_COMMANDS = frozenset({
    M.MAV_CMD_NAV_WAYPOINT, M.MAV_CMD_NAV_LOITER_UNLIM, M.MAV_CMD_NAV_LOITER_TURNS, M.MAV_CMD_NAV_LOITER_TIME,
    M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LOITER_TO_ALT, M.MAV_CMD_NAV_VTOL_TAKEOFF,
    M.MAV_CMD_NAV_VTOL_LAND,
})
FENCE_COMMANDS = frozenset({
    M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, M.MAV_CMD_NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
    M.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, M.MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION, M.MAV_CMD_NAV_FENCE_RETURN_POINT,
})
NULL_ISLAND_DEG = 1e-7  # one degE7 step: anything closer to 0,0 is 0,0 on the wire


class UploadRefused(GcsError):
    """A mission the ground station refuses to send, with the item and the reason."""

    def __init__(self, sysid: int, seq: int, command: int, reason: str):
        self.sysid, self.seq, self.command = sysid, seq, command
        entry = M.enums["MAV_CMD"].get(command)
        name = entry.name if entry is not None else str(command)
        super().__init__(f"vehicle {sysid}: mission item {seq} ({name}) refused before upload: {reason}")


class PositionedItem(Protocol):
    command: int
    lat_deg: float
    lon_deg: float


def distance_m(lat_a: float, lon_a: float, lat_b: float, lon_b: float) -> float:
    """Horizontal distance on the WGS84 ellipsoid's local tangent plane at a (metres)."""
    n, e, _ = pymap3d.geodetic2ned(lat_b, lon_b, 0.0, lat_a, lon_a, 0.0)
    return float(math.hypot(n, e))


def has_position(command: int) -> bool:
    return command in NAV_POSITION_COMMANDS or command in FENCE_COMMANDS


def check_items(sysid: int, items: Sequence[PositionedItem], home_lat_deg: float, home_lon_deg: float,
                max_distance_m: float | None) -> None:
    """Raise UploadRefused for the first item that flies to 0,0, has no position, or lies farther
    than max_distance_m from home (None: no distance bound, the 0,0 rule still holds)."""
    for seq, it in enumerate(items):
        if not has_position(it.command):
            continue
        lat, lon = it.lat_deg, it.lon_deg
        if not (math.isfinite(lat) and math.isfinite(lon)):
            raise UploadRefused(sysid, seq, it.command, "it has no position, and PX4 would read 0,0 literally")
        if abs(lat) < NULL_ISLAND_DEG and abs(lon) < NULL_ISLAND_DEG:
            raise UploadRefused(sysid, seq, it.command, "its position is 0,0 (0° N 0° E), not a place of this mission")
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise UploadRefused(sysid, seq, it.command, f"latitude/longitude {lat:.7f},{lon:.7f} out of range")
        if max_distance_m is None:
            continue
        if not (math.isfinite(home_lat_deg) and math.isfinite(home_lon_deg)):
            raise UploadRefused(sysid, seq, it.command,
                                "the vehicle's home is unknown, so its distance cannot be checked")
        d = distance_m(home_lat_deg, home_lon_deg, lat, lon)
        if d > max_distance_m:
            raise UploadRefused(sysid, seq, it.command,
                                f"it is {d:.0f} m from home, beyond the mission's extent of {max_distance_m:.0f} m")
