"""Geofence geometry and breach tests, as PX4's navigator evaluates them (pure: numpy only).

PX4 (navigator/geofence.cpp) reads the uploaded fence as zones: a polygon starts at a vertex
item and takes `param1` (vertex count) consecutive items as its vertices, whatever those items
say; a circle is one item with `param1` = radius. A point is inside the fence when it passes
*every* zone (inside each inclusion, outside each exclusion), and, when set, is closer to home
than GF_MAX_HOR_DIST and lower than GF_MAX_VER_DIST above home. Here the tests run in the
vehicle's local NE frame (metres), which for fences of a few kilometres is PX4's answer.

With GF_PREDICT, PX4 tests the point the vehicle would reach if it braked now
(geofence_breach_avoidance.cpp: a jerk-limited stop that starts while still accelerating, plus
one 0.2 s check interval at the current speed), not where it is.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from . import mission as mi

CHECK_INTERVAL_S = 0.2  # GEOFENCE_CHECK_INTERVAL_US
ACTION_NONE, ACTION_WARN, ACTION_HOLD, ACTION_RTL, ACTION_TERMINATE, ACTION_LAND = range(6)
MSG_MAX_DIST = "Geofence: exceeding maximum distance to Home"
MSG_MAX_ALT = "Geofence: exceeding maximum altitude above Home"
MSG_FENCE = "Geofence: approaching or outside geofence"
MSG_NO_HOME = "Geofence invalid, doesn't contain Home position"
MSG_NO_CURRENT = "Geofence invalid, doesn't contain current vehicle position"

ToLocalNE = Callable[[float, float], tuple[float, float]]


@dataclass(frozen=True)
class Zone:
    command: int  # a MAV_CMD_NAV_FENCE_* command
    points_ne: np.ndarray  # (n, 2) polygon vertices, or (1, 2) circle centre, local NE [m]
    radius_m: float = 0.0

    @property
    def inclusion(self) -> bool:
        return self.command in (mi.FENCE_POLYGON_INCLUSION, mi.FENCE_CIRCLE_INCLUSION)

    def contains(self, ne: np.ndarray) -> bool:
        if self.command in (mi.FENCE_CIRCLE_INCLUSION, mi.FENCE_CIRCLE_EXCLUSION):
            d = ne - self.points_ne[0]
            return float(d @ d) < self.radius_m ** 2
        return point_in_polygon(ne, self.points_ne)

    def passes(self, ne: np.ndarray) -> bool:
        return self.contains(ne) == self.inclusion


def point_in_polygon(ne: np.ndarray, poly: np.ndarray) -> bool:
    """Even-odd crossing test (PNPOLY), crossing along east and comparing north as PX4 does."""
    n, e = float(ne[0]), float(ne[1])
    inside = False
    j = len(poly) - 1
    for i in range(len(poly)):
        ni, ei = poly[i]
        nj, ej = poly[j]
        if (ei >= e) != (ej >= e) and n <= (nj - ni) * (e - ei) / (ej - ei) + ni:
            inside = not inside
        j = i
    return inside


def zones_from_items(items: list[mi.MissionItem], to_local_ne: ToLocalNE) -> list[Zone]:
    """The zones PX4 builds from a fence upload (return points and other items are skipped)."""
    zones: list[Zone] = []
    seq = 0
    while seq < len(items):
        it = items[seq]
        if it.command in (mi.FENCE_CIRCLE_INCLUSION, mi.FENCE_CIRCLE_EXCLUSION):
            zones.append(Zone(it.command, np.array([to_local_ne(*it.lat_lon_deg())]), float(it.param1)))
            seq += 1
        elif it.command in (mi.FENCE_POLYGON_INCLUSION, mi.FENCE_POLYGON_EXCLUSION):
            count = int(it.param1 + 0.5)
            vertices = items[seq:seq + count]
            if count == 0 or len(vertices) < count:
                seq += 1  # PX4 skips an empty polygon; a truncated one has no vertices to read
                continue
            zones.append(Zone(it.command, np.array([to_local_ne(*v.lat_lon_deg()) for v in vertices])))
            seq += count
        else:
            seq += 1
    return zones


def inside_zones(zones: list[Zone], ne: np.ndarray) -> bool:
    return all(z.passes(ne) for z in zones)


def braking_distance(speed: float, accel_now: float, accel_max: float, jerk: float) -> float:
    """Distance to stop from `speed` with a jerk-limited deceleration of at most `accel_max`,
    starting while still accelerating at `accel_now`, plus one check interval at `speed`."""
    v0, a0, am, j = abs(speed), accel_now, accel_max, jerk
    peak = min(am, math.sqrt(j * v0 + a0 * a0 / 2.0))  # the deceleration actually reached
    t1 = (a0 + peak) / j  # jerk from +a0 down to -peak
    v1 = v0 + a0 * t1 - j * t1 * t1 / 2.0
    x1 = v0 * t1 + a0 * t1 ** 2 / 2.0 - j * t1 ** 3 / 6.0
    t3 = peak / j  # jerk from -peak back to 0, which takes peak^2 / 2j of speed
    t2 = max((v1 - peak * t3 / 2.0) / peak, 0.0) if peak > 0 else 0.0
    v2 = v1 - peak * t2
    x2 = v1 * t2 - peak * t2 ** 2 / 2.0
    x3 = v2 * t3 - peak * t3 ** 2 / 2.0 + j * t3 ** 3 / 6.0
    return x1 + x2 + x3 + CHECK_INTERVAL_S * v0


@dataclass(frozen=True)
class Breach:
    max_dist: bool = False
    max_alt: bool = False
    fence: bool = False

    @property
    def any(self) -> bool:
        return self.max_dist or self.max_alt or self.fence

    def messages(self) -> list[str]:
        return [text for flag, text in ((self.max_dist, MSG_MAX_DIST), (self.max_alt, MSG_MAX_ALT),
                                        (self.fence, MSG_FENCE)) if flag]


def check_point(zones: list[Zone], ne: np.ndarray, alt_above_home_m: float, home_ne: np.ndarray,
                max_hor_m: float, max_ver_m: float) -> Breach:
    """Which of PX4's three fence conditions a point breaks (limits of 0 are off)."""
    return Breach(
        max_dist=max_hor_m > 0 and float(np.hypot(*(ne - home_ne))) >= max_hor_m,
        max_alt=max_ver_m > 0 and alt_above_home_m >= max_ver_m,
        fence=bool(zones) and not inside_zones(zones, ne),
    )


def predicted_point(pos_ned: np.ndarray, vel_ned: np.ndarray, p) -> tuple[np.ndarray, float]:
    """Where GF_PREDICT tests a multicopter: horizontal NE and altitude change (+ up) if it brakes."""
    v_xy = float(np.hypot(vel_ned[0], vel_ned[1]))
    d_xy = braking_distance(v_xy, max(p["MPC_ACC_HOR"], p["MPC_ACC_HOR_MAX"]), p["MPC_ACC_HOR"], p["MPC_JERK_AUTO"])
    bearing = math.atan2(vel_ned[1], vel_ned[0])
    ne = pos_ned[:2] + d_xy * np.array([math.cos(bearing), math.sin(bearing)])
    climb = -float(vel_ned[2])
    a_stop = p["MPC_ACC_DOWN_MAX"] if climb > 0 else p["MPC_ACC_UP_MAX"]
    d_z = braking_distance(climb, max(p["MPC_ACC_UP_MAX"], p["MPC_ACC_DOWN_MAX"]), a_stop, p["MPC_JERK_AUTO"])
    return ne, math.copysign(d_z, climb) if climb != 0 else 0.0
