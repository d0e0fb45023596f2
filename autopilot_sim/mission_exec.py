"""Flying a stored mission, item by item, as PX4's navigator does (AUTO.MISSION).

The runner owns the mission's progress (current item, finished, the item's target and hold
timer, the cruise speed from DO_CHANGE_SPEED, DO_JUMP counters); the vehicle owns the mode
machine and writes the setpoints the runner asks for.

PX4 behaviours kept here (navigator/mission.cpp, mission_base.cpp, mission_block.cpp):
- On activation, if the next position item is higher than the vehicle by more than
  NAV_MC_ALT_RAD, it first climbs straight up to that item's altitude ("Climb to ... above
  home"), on the ground as a takeoff; then it flies to the item itself. A NAV_TAKEOFF item is
  then a waypoint: the vehicle goes to its latitude/longitude, 0°N 0°E included.
- MISSION_ITEM_REACHED comes once the item's time inside has passed: for NAV_LOITER_TIME (and a
  multicopter's NAV_WAYPOINT) after holding param1 seconds at the item, not on arrival.
- Commands without a position complete at once; NAV_DELAY holds param1 seconds where it is.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from . import mission as mi

if TYPE_CHECKING:
    from .vehicle import Vehicle

INSTANT_ITEMS_PER_FRAME = 8


class MissionRunner:
    def __init__(self, vehicle: Vehicle):
        self.v = vehicle
        self.items: list[mi.MissionItem] = []
        self.valid = False  # PX4's feasibility verdict on the stored mission
        self.current = 0
        self.finished = False
        self.cruise_mps = math.nan
        self._started = False  # the current item's target is computed
        self._climb_check = False  # activation: climb to the next item's altitude first?
        self._climbing = False
        self._target: np.ndarray | None = None
        self._hold_until: float | None = None
        self._jumps: dict[int, int] = {}  # DO_JUMP seq -> jumps done

    def _changed(self) -> None:
        self.v.events.append(("mission_current",))

    def load(self, items: list[mi.MissionItem], valid: bool = True) -> None:
        self.items = items
        self.valid = valid and bool(items)
        self.current = next((it.seq for it in items if it.current), 0) if items else 0
        self.finished = False
        self.cruise_mps = math.nan
        self._started = False
        self._jumps = {}
        self._changed()

    def set_current(self, seq: int) -> bool:
        if not 0 <= seq < max(len(self.items), 1):
            return False
        self.current = seq
        self.finished = False
        self._started = False
        self._changed()
        return True

    def start(self) -> None:
        if self.finished or self.current >= len(self.items):
            self.current = 0
            self.finished = False
            self._jumps = {}
        self._started = False
        self._climb_check = True
        self._changed()

    def advance(self, reached: bool = True) -> None:
        v = self.v
        if reached:
            v.events.append(("item_reached", self.current))
        self._started = False
        self._hold_until = None
        if self.current + 1 >= len(self.items):
            self._finish()
        else:
            self.current += 1
        self._changed()

    def _finish(self) -> None:
        v = self.v
        self.finished = True
        v.hold_here()
        v._say(mavlink.MAV_SEVERITY_INFO, "Mission finished, loitering" if v.in_air else "Mission finished")

    # -- the frame update ----------------------------------------------------------------------
    def run(self, now: float) -> None:
        v = self.v
        if self.finished or not self.items:
            v._run_hold(now)
            return
        if not self._run_instant_items(now):
            return
        item = self.items[self.current]
        if not self._started:
            self._target = self._target_of(item)
            self._started = True
            self._hold_until = None
        self._fly_to(item, self._target, now)

    def _run_instant_items(self, now: float) -> bool:
        """Process non-flying items (a bounded number per frame). False: this frame is used up."""
        v = self.v
        for _ in range(INSTANT_ITEMS_PER_FRAME):
            item = self.items[self.current]
            if item.command in mi.POSITION_COMMANDS:
                return True
            if item.command == mi.DO_CHANGE_SPEED:
                if item.param2 > 0:
                    self.cruise_mps = float(item.param2)
                self.advance()
            elif item.command == mi.NAV_RETURN_TO_LAUNCH:
                self.advance()
                v.rtl()
                return False
            elif item.command == mi.NAV_DELAY:
                if self._hold_until is None:
                    self._hold_until = now + max(item.param1, 0.0)
                    v.hold_here()
                if now < self._hold_until:
                    v._run_hold(now)
                    return False
                self.advance()
            elif item.command == mi.DO_JUMP:
                self._jump(item)
            else:
                self.advance()  # accepted items for hardware this airframe does not carry
            if self.finished:
                v._run_hold(now)
                return False
        return True

    def _jump(self, item: mi.MissionItem) -> None:
        """PX4: jump to param1 while fewer than param2 jumps were made, else go on."""
        target, done = int(item.param1), self._jumps.get(item.seq, 0)
        if not 0 <= target < len(self.items):
            self._finish()  # PX4 stops on an out-of-bounds jump target
            self._changed()
            return
        if done < int(item.param2):
            self._jumps[item.seq] = done + 1
            self.current = target
            self._started = False
            self._changed()
        else:
            self.advance(reached=False)

    def _target_of(self, item: mi.MissionItem) -> np.ndarray:
        v = self.v
        cur = tuple(float(x) for x in v.pos_local)
        target = np.array(mi.item_local_target(item, v.to_local, v.home_alt_amsl_m, cur))
        self._climbing = False
        if self._climb_check:
            self._climb_check = False
            if item.command != mi.NAV_LAND and -target[2] - v.alt_rel_m > v.params["NAV_MC_ALT_RAD"]:
                self._climbing = True
                v._say(mavlink.MAV_SEVERITY_INFO, f"Climb to {-target[2]:.1f} meters above home")
                return np.array([cur[0], cur[1], target[2]])
        return target

    def _fly_to(self, item: mi.MissionItem, target: np.ndarray, now: float) -> None:
        v = self.v
        p = v.params
        cruise = self.cruise_mps if not math.isnan(self.cruise_mps) else p["MPC_XY_CRUISE"]
        if item.command == mi.NAV_LAND and not self._climbing:
            if float(np.hypot(*(target[:2] - v.pos_local[:2]))) > 1.0 and not v.landed:
                v._write_setpoint(pos=np.array([target[0], target[1], v.pos_local[2]]), speed_xy=cruise)
                return
            v._write_setpoint(pos=np.array([target[0], target[1], math.nan]),
                              vel=np.array([math.nan, math.nan, v._land_speed()]))
            if v.landed and v._airborne_since_arm:
                self.advance()
            return
        yaw_deg = item.param4 if item.command in (mi.NAV_WAYPOINT, mi.NAV_LOITER_TIME) else math.nan
        yaw = math.radians(yaw_deg) if not (math.isnan(yaw_deg) or self._climbing) else math.nan
        climbing = self._climbing or v.alt_rel_m < 1.0
        v._write_setpoint(pos=target, yaw=yaw, speed_xy=cruise, speed_up=p["MPC_TKO_SPEED"] if climbing else math.inf)
        if v.landed:
            return
        d_xy = float(np.hypot(*(target[:2] - v.pos_local[:2])))
        d_z = abs(float(target[2] - v.pos_local[2]))
        if self._climbing:
            if d_z < p["NAV_MC_ALT_RAD"]:
                self._started = False  # climbed: now head for the item itself
            return
        # Fly-through waypoints use the acceptance radius; the last item is reached properly.
        acceptance = item.param2 if item.command == mi.NAV_WAYPOINT and item.param2 > 0 else p["NAV_ACC_RAD"]
        is_final = self.current + 1 >= len(self.items)
        radius = min(acceptance, 1.0) if is_final or item.command != mi.NAV_WAYPOINT else acceptance
        if not (d_xy < radius and d_z < p["NAV_MC_ALT_RAD"]):
            return
        if item.command == mi.NAV_LOITER_UNLIM:
            return
        hold = max(item.param1, 0.0) if item.command in (mi.NAV_WAYPOINT, mi.NAV_LOITER_TIME) else 0.0
        if self._hold_until is None:
            self._hold_until = now + hold
        if now >= self._hold_until and item.autocontinue:
            self.advance()
