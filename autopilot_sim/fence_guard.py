"""The vehicle's geofence: loading an uploaded fence and acting on a breach, as PX4 does.

Geometry and the breach tests are in geofence.py; this is the navigator + commander glue.
- Loading (navigator/geofence.cpp _updateFence): a zone that home does not pass is dropped
  ("Geofence invalid, doesn't contain Home position"), and so is one the vehicle, flying with
  GF_ACTION set, is already outside of.
- Checking (navigator_main.cpp geofence_breach_check): every 0.2 s unless GF_ACTION is 0, at
  the position or, with GF_PREDICT, at the braking point.
- Reporting and acting (commander: geofenceCheck.cpp, failsafe.cpp fromGfActParam): each
  newly broken condition says its "Geofence: ..." line; on the breach an armed, flying vehicle
  warns (1), holds (2: at the position where the breach was seen, or the braking point with
  GF_PREDICT), returns (3), terminates (4) or lands (5), saying "Failsafe activated".
  The action is taken once per breach: switching mode away from it is the pilot's way out.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from . import geofence as gf
from . import mission as mi
from .modes import FlightMode

if TYPE_CHECKING:
    from .vehicle import Vehicle

SEV_CRITICAL = mavlink.MAV_SEVERITY_CRITICAL


class FenceGuard:
    def __init__(self, vehicle: Vehicle):
        self.v = vehicle
        self.zones: list[gf.Zone] = []
        self.breach = gf.Breach()
        self._next_check_s = 0.0

    @property
    def action(self) -> int:
        return int(self.v.params["GF_ACTION"])

    def _ne(self, lat: float, lon: float) -> tuple[float, float]:
        n, e, _ = self.v.to_local(lat, lon, self.v.home_alt_amsl_m)
        return n, e

    def load(self, items: list[mi.MissionItem]) -> None:
        v = self.v
        home_ne = v.home_local[:2]
        kept = []
        for zone in gf.zones_from_items(items, self._ne):
            if not zone.passes(home_ne):
                v._say(SEV_CRITICAL, gf.MSG_NO_HOME)
            elif self.action != gf.ACTION_NONE and v.in_air and not zone.passes(v.pos_local[:2]):
                v._say(SEV_CRITICAL, gf.MSG_NO_CURRENT)
            else:
                kept.append(zone)
        self.zones = kept

    def check(self, ne: np.ndarray, alt_above_home_m: float) -> gf.Breach:
        p = self.v.params
        return gf.check_point(self.zones, np.asarray(ne, dtype=float), alt_above_home_m, self.v.home_local[:2],
                              p["GF_MAX_HOR_DIST"], p["GF_MAX_VER_DIST"])

    def _alt_above_home(self, down_m: float) -> float:
        return -(down_m - float(self.v.home_local[2]))

    def item_allowed(self, item: mi.MissionItem) -> bool:
        """A mission item's position passes every fence (the feasibility check; any GF_ACTION)."""
        v = self.v
        cur = tuple(float(x) for x in v.pos_local)
        n, e, d = mi.item_local_target(item, v.to_local, v.home_alt_amsl_m, cur)
        return not self.check(np.array([n, e]), self._alt_above_home(d)).any

    def allows(self, north: float, east: float, down: float) -> bool:
        """May a reposition go there? (PX4 lets anything through with GF_ACTION none or warn.)"""
        if self.action in (gf.ACTION_NONE, gf.ACTION_WARN):
            return True
        return not self.check(np.array([north, east]), self._alt_above_home(down)).any

    def breach_now(self) -> gf.Breach | None:
        """The breach an arming request is refused for (None: none, or GF_ACTION is 0)."""
        if self.action == gf.ACTION_NONE:
            return None
        b = self.check(self.v.pos_local[:2], self._alt_above_home(float(self.v.pos_local[2])))
        return b if b.any else None

    def update(self, now: float) -> None:
        v = self.v
        if self.action == gf.ACTION_NONE:
            self.breach = gf.Breach()
            return
        if now < self._next_check_s:
            return
        self._next_check_s = now + gf.CHECK_INTERVAL_S
        pos, vel = v.pos_local, v.vel_ned
        ne, alt = pos[:2].copy(), self._alt_above_home(float(pos[2]))
        if v.params["GF_PREDICT"]:
            ne, dz = gf.predicted_point(pos, vel, v.params)
            alt += dz
        new = self.check(ne, alt)
        old, self.breach = self.breach, new
        for flag, text in ((new.max_dist and not old.max_dist, gf.MSG_MAX_DIST),
                           (new.max_alt and not old.max_alt, gf.MSG_MAX_ALT),
                           (new.fence and not old.fence, gf.MSG_FENCE)):
            if flag:
                v._say(SEV_CRITICAL, text)
        if new.any and not old.any and v.armed and v.in_air:
            self._act()

    def _act(self) -> None:
        v = self.v
        action = self.action
        if action == gf.ACTION_WARN:
            return
        v._say(SEV_CRITICAL, "Failsafe activated")
        if action == gf.ACTION_HOLD:
            hold = v.pos_local.copy()
            if v.params["GF_PREDICT"] and float(np.hypot(*v.vel_ned[:2])) > 0.5:
                hold[:2], _ = gf.predicted_point(v.pos_local, v.vel_ned, v.params)
            v._enter(FlightMode.LOITER)
            v._hold_ned = hold
        elif action == gf.ACTION_RTL:
            v.rtl()
        elif action == gf.ACTION_TERMINATE:
            v.disarm(force=True, reason="Flight termination")
        elif action == gf.ACTION_LAND:
            v.land()
