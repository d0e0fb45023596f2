"""One vehicle's autopilot logic: arming, flight modes, failsafes, mission execution, battery.

This is the commander + navigator half of PX4, for one vehicle. It runs at the fleet's frame
rate and writes that vehicle's row of the controller setpoints; the vectorised controller and
physics in `fleet.py` do the rest. No sockets here: the MAVLink layer calls these methods
and drains `events`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from . import feasibility
from . import mission as mi
from .arming import arming_failure
from .controller import MOTORS_FLYING, MOTORS_IDLE, MOTORS_OFF
from .fence_guard import FenceGuard
from .input_checks import SETPOINT_STOP, RefusalNotices
from .mission_exec import MissionRunner
from .modes import FlightMode
from .params import ParamStore

if TYPE_CHECKING:
    from .fleet import Fleet

ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
DENIED = mavlink.MAV_RESULT_DENIED
TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
FAILED = mavlink.MAV_RESULT_FAILED

SEV_INFO = mavlink.MAV_SEVERITY_INFO
SEV_WARNING = mavlink.MAV_SEVERITY_WARNING
SEV_CRITICAL = mavlink.MAV_SEVERITY_CRITICAL
SEV_EMERGENCY = mavlink.MAV_SEVERITY_EMERGENCY

FLY_MODES = frozenset({FlightMode.TAKEOFF, FlightMode.MISSION, FlightMode.OFFBOARD})
LANDED_AFTER_S = 0.3  # resting on the ground this long = landed (PX4's land detector is similar)


@dataclass(frozen=True)
class Outcome:
    result: int
    reason: str | None = None
    follow_up: tuple = ()  # messages to send after the COMMAND_ACK (e.g. a requested message)

    @property
    def ok(self) -> bool:
        return self.result == ACCEPTED


@dataclass
class OffboardTarget:
    """A SET_POSITION_TARGET_LOCAL_NED in the vehicle's local frame; NaN = ignored by type_mask."""

    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    acc_ned_mps2: np.ndarray
    yaw_rad: float
    yawrate_radps: float
    received_s: float
    attitude_quat: np.ndarray | None = None  # SET_ATTITUDE_TARGET instead
    thrust: float = 0.0


class Vehicle:
    def __init__(self, fleet: Fleet, index: int, params: ParamStore):
        self.fleet = fleet
        self.index = index
        self.sysid = int(params["MAV_SYS_ID"])
        self.params = params
        self.armed = False
        self.crashed = False
        self.mode = FlightMode.LOITER
        self.landed = True
        self._rest_s = LANDED_AFTER_S
        self._armed_at_s = 0.0
        self._airborne_since_arm = False
        self._landed_at_s = 0.0
        self.events: list[tuple] = []
        self.refusals = RefusalNotices(self._say, lambda: self.fleet.time_s)  # bad input, said rate-limited
        self.offboard: OffboardTarget | None = None
        self.home_local = np.zeros(3)  # home in the local frame; the local origin is the spawn point
        self._hold_ned: np.ndarray | None = None
        self._hold_speed = math.inf
        self._takeoff_alt_m = 2.5
        self._rtl_phase = ""
        self._rtl_alt_m = 0.0
        self._rtl_timer_s = 0.0
        self._hold_xy = np.zeros(2)
        self._land_xy: np.ndarray | None = None
        # Mission
        self.mission = MissionRunner(self)
        self.fence_items: list[mi.MissionItem] = []
        self.fence = FenceGuard(self)
        self.rally_items: list[mi.MissionItem] = []
        # Link / battery failsafes
        self.gcs_last_heartbeat_s: float | None = None
        self._gcs_lost = False
        self.battery_warning = 0  # 0 none, 1 low, 2 critical, 3 emergency

    # -- state views ---------------------------------------------------------------------------
    @property
    def mission_items(self) -> list[mi.MissionItem]:
        return self.mission.items

    @property
    def mission_current(self) -> int:
        return self.mission.current

    @property
    def mission_finished(self) -> bool:
        return self.mission.finished

    @property
    def now_s(self) -> float:
        return self.fleet.time_s

    @property
    def origin_ned(self) -> np.ndarray:
        return self.fleet.origins_ned[self.index]

    @property
    def pos_local(self) -> np.ndarray:
        return self.fleet.state.pos_ned_m[self.index] - self.origin_ned

    @property
    def vel_ned(self) -> np.ndarray:
        return self.fleet.state.vel_ned_mps[self.index]

    @property
    def alt_rel_m(self) -> float:
        return -float(self.pos_local[2])

    @property
    def in_air(self) -> bool:
        return not self.landed

    def landed_state(self) -> int:
        if self.landed:
            return mavlink.MAV_LANDED_STATE_ON_GROUND
        if self.mode == FlightMode.TAKEOFF:
            return mavlink.MAV_LANDED_STATE_TAKEOFF
        if self.mode == FlightMode.LAND or (self.mode == FlightMode.RTL and self._rtl_phase == "land"):
            return mavlink.MAV_LANDED_STATE_LANDING
        return mavlink.MAV_LANDED_STATE_IN_AIR

    def _say(self, severity: int, text: str) -> None:
        # Whole: PX4 sends a longer text as chunks of one STATUSTEXT id; the link layer splits it.
        self.events.append(("statustext", severity, text))

    def _deny(self, text: str, result: int = DENIED) -> Outcome:
        self._say(SEV_CRITICAL, text)
        return Outcome(result, text)

    # -- geodesy -------------------------------------------------------------------------------
    def to_local(self, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> tuple[float, float, float]:
        n, e, d = self.fleet.frame.to_ned(lat_deg, lon_deg, alt_amsl_m)
        o = self.origin_ned
        return n - o[0], e - o[1], d - o[2]

    @property
    def home_alt_amsl_m(self) -> float:
        return self.fleet.frame.alt_m - float(self.origin_ned[2])

    # -- commands ------------------------------------------------------------------------------
    def preflight_failure(self) -> str | None:
        failure = arming_failure(self)
        return failure[1] if failure else None

    def arm(self, force: bool = False) -> Outcome:
        """`force` (param2 21196) changes nothing: PX4 checks every arming request over MAVLink."""
        if self.armed:
            return Outcome(ACCEPTED)
        failure = arming_failure(self)
        if failure:
            for line in failure[0]:
                self._say(SEV_CRITICAL, line)
            return self._deny(failure[1], TEMPORARILY_REJECTED)
        self.armed = True
        self._armed_at_s = self.now_s
        self._airborne_since_arm = False
        self.fleet.controller.reset(self.index)
        self._say(SEV_INFO, "Armed by external command")
        if self.mode == FlightMode.MISSION:
            self.mission.start()
        return Outcome(ACCEPTED)

    def disarm(self, force: bool = False, reason: str = "Disarmed by external command") -> Outcome:
        if not self.armed:
            return Outcome(ACCEPTED)
        if self.in_air and not force:
            return self._deny("Disarming denied: not landed")
        self.armed = False
        self._say(SEV_INFO, reason)
        return Outcome(ACCEPTED)

    def set_mode(self, mode: FlightMode) -> Outcome:
        if mode == FlightMode.OFFBOARD and not self._offboard_fresh():
            return self._deny("Switching to Offboard rejected: no setpoints")
        if mode == FlightMode.MISSION and not self.mission.valid:
            return self._deny("Switching to Mission is currently not available", TEMPORARILY_REJECTED)
        if mode == FlightMode.TAKEOFF:
            return self.takeoff(math.nan)
        if mode == FlightMode.RTL:
            return self.rtl()
        if mode == FlightMode.LAND:
            return self.land()
        self._enter(mode)
        if mode == FlightMode.MISSION:
            self.mission.start()
        return Outcome(ACCEPTED)

    def takeoff(self, alt_amsl_m: float) -> Outcome:
        """PX4 (navigator/takeoff.cpp): no altitude is too low. NaN climbs MIS_TAKEOFF_ALT above
        where the vehicle is; a target below it is raised to it (and then, on the ground, there
        is no takeoff: the setpoint must be 0.2 m up to trigger one)."""
        if not self.armed:
            return self._deny("Takeoff denied: disarmed")
        if self.in_air and self.mode == FlightMode.TAKEOFF:
            return Outcome(ACCEPTED)
        if math.isnan(alt_amsl_m):
            target = self.alt_rel_m + self.params["MIS_TAKEOFF_ALT"]
            self._say(SEV_INFO, f"Using default takeoff altitude: {self.params['MIS_TAKEOFF_ALT']:.1f} m")
        else:
            target = alt_amsl_m - self.home_alt_amsl_m
        if target < self.alt_rel_m:
            target = self.alt_rel_m
            self._say(SEV_CRITICAL, "Already higher than takeoff altitude")
        self._takeoff_alt_m = float(target)
        p = self.pos_local
        self._hold_ned = np.array([p[0], p[1], -self._takeoff_alt_m])
        self._enter(FlightMode.TAKEOFF, keep_hold=True)
        self._say(SEV_INFO, f"Takeoff to {self._takeoff_alt_m:.1f} meters above home")
        return Outcome(ACCEPTED)

    def land(self) -> Outcome:
        self._enter(FlightMode.LAND)
        if self.in_air:
            self._say(SEV_INFO, "Landing at current position")
        return Outcome(ACCEPTED)

    def rtl(self) -> Outcome:
        if self.landed:
            self._enter(FlightMode.RTL)
            self._rtl_phase = "land"
            return Outcome(ACCEPTED)
        self._enter(FlightMode.RTL)
        p = self.pos_local - self.home_local
        dist_home = float(np.hypot(p[0], p[1]))
        self._rtl_alt_m = max(self.alt_rel_m, self.params["RTL_RETURN_ALT"])
        self._hold_xy = self.pos_local[:2].copy()
        if dist_home > self.params["NAV_ACC_RAD"]:
            self._rtl_phase = "climb"
            self._say(SEV_INFO, f"RTL: climbing to {self._rtl_alt_m:.0f} m")
        else:
            self._begin_rtl_descend()
            self._say(SEV_INFO, "RTL: descending")
        return Outcome(ACCEPTED)

    def hold(self) -> Outcome:
        return self.set_mode(FlightMode.LOITER)

    def reposition(self, lat_deg: float, lon_deg: float, alt_amsl_m: float, speed_mps: float) -> Outcome:
        if not self.in_air:
            return self._deny("Reposition denied: not flying", TEMPORARILY_REJECTED)
        cur = tuple(self.pos_local)
        if math.isnan(lat_deg) or math.isnan(lon_deg):
            n, e = cur[0], cur[1]
        else:
            n, e, _ = self.to_local(lat_deg, lon_deg, self.home_alt_amsl_m)
        d = cur[2] if math.isnan(alt_amsl_m) else -(alt_amsl_m - self.home_alt_amsl_m)
        if not self.fence.allows(n, e, d):
            self._say(SEV_CRITICAL, "Reposition is outside geofence")  # acked, but PX4 holds instead
            self._enter(FlightMode.LOITER)
            return Outcome(ACCEPTED)
        self._hold_ned = np.array([n, e, d])
        self._hold_speed = speed_mps if speed_mps > 0 else self.params["MPC_XY_CRUISE"]
        self._enter(FlightMode.LOITER, keep_hold=True)
        return Outcome(ACCEPTED)

    def change_speed(self, speed_mps: float) -> Outcome:
        if speed_mps > 0:
            self.mission.cruise_mps = float(speed_mps)
            if self.mode == FlightMode.LOITER:
                self._hold_speed = float(speed_mps)
        return Outcome(ACCEPTED)

    def set_offboard_target(self, target: OffboardTarget) -> None:
        self.offboard = target

    def refuse_setpoint(self, action: str, text: str) -> None:
        """A setpoint PX4 would not fly (input_checks.setpoint_problem). 'stop' flies PX4's
        failsafe setpoint instead, zero velocity (MulticopterPositionControl
        generateFailsafeSetpoint); the stream's age is kept, so bad setpoints alone still end in
        the offboard-loss failsafe. Before a first good setpoint there is nothing to stop."""
        self.refusals("setpoint", text)
        old = self.offboard
        if action == SETPOINT_STOP and old is not None:
            nan3 = np.full(3, math.nan)
            self.offboard = OffboardTarget(nan3, np.zeros(3), nan3.copy(), math.nan, math.nan, old.received_s)

    def _offboard_fresh(self) -> bool:
        return self.offboard is not None and self.now_s - self.offboard.received_s <= self.params["COM_OF_LOSS_T"]

    def mission_set_current(self, seq: int) -> Outcome:
        if not self.mission.set_current(seq):
            return self._deny(f"Mission item {seq} does not exist")
        return Outcome(ACCEPTED)

    def set_mission(self, items: list[mi.MissionItem], mission_type: int) -> None:
        if mission_type == mavlink.MAV_MISSION_TYPE_FENCE:
            self.fence_items = items
            self.fence.load(items)
            if self.mission.items:
                self.mission.valid = self._mission_feasible(self.mission.items)  # PX4 re-checks on a new fence
            return
        if mission_type == mavlink.MAV_MISSION_TYPE_RALLY:
            self.rally_items = items
            return
        self.mission.load(items, self._mission_feasible(items))
        if self.mode == FlightMode.MISSION and not items and self.in_air:
            # PX4 stays in Mission mode and its navigator loiters (mission_base.cpp); on the ground
            # the mode stays too, and arming in it is then refused.
            self.hold_here()
            self._say(SEV_CRITICAL, "No valid mission available, loitering")

    def _mission_feasible(self, items: list[mi.MissionItem]) -> bool:
        lat, lon, _ = self.fleet.frame.to_geodetic(self.origin_ned + self.home_local)
        verdict = feasibility.check(items, (float(lat[0]), float(lon[0])), self.home_alt_amsl_m, self.landed,
                                    self.params, feasibility.great_circle_m, self.fence.item_allowed)
        for text in verdict.messages:
            self._say(SEV_CRITICAL, text)
        return verdict.valid

    def set_home(self, use_current: bool, lat_deg: float, lon_deg: float, alt_amsl_m: float) -> Outcome:
        if use_current:
            self.home_local = self.pos_local.copy()
        else:
            if any(math.isnan(x) for x in (lat_deg, lon_deg, alt_amsl_m)):
                return self._deny("Set home denied: position missing", mavlink.MAV_RESULT_DENIED)
            self.home_local = np.array(self.to_local(lat_deg, lon_deg, alt_amsl_m))
        self.events.append(("home",))
        return Outcome(ACCEPTED)

    def note_gcs_heartbeat(self) -> None:
        self.gcs_last_heartbeat_s = self.now_s
        if self._gcs_lost:
            self._gcs_lost = False
            self._say(SEV_INFO, "Data link regained")

    # -- mode machinery ------------------------------------------------------------------------
    def _enter(self, mode: FlightMode, keep_hold: bool = False) -> None:
        if mode != self.mode:
            self.fleet.controller.reset(self.index)
        self.mode = mode
        if not keep_hold:
            self._hold_ned = None
            self._hold_speed = math.inf
        self._land_xy = None

    def hold_here(self) -> None:
        """Hold where the vehicle comes to rest (in the air) or where it stands."""
        self._hold_ned = self._stopping_point() if self.in_air else self.pos_local.copy()

    def _stopping_point(self) -> np.ndarray:
        """Where the vehicle comes to rest if it brakes now (PX4 holds there, not where it was)."""
        v = self.vel_ned
        a = self.params["MPC_ACC_HOR"]
        return self.pos_local + np.array([v[0], v[1], 0.0]) * np.linalg.norm(v[:2]) / (2 * a)

    def _failsafe(self, action: str, why: str) -> None:
        self._say(SEV_CRITICAL, f"Failsafe: {why}, {action}")
        if action == "return":
            self.rtl()
        elif action == "land":
            self.land()
        elif action == "terminate":
            self.disarm(force=True, reason="Flight termination")
        elif action == "disarm":
            self.disarm(force=True, reason="Failsafe disarm")
        else:
            self._enter(FlightMode.LOITER)

    # -- the frame update ----------------------------------------------------------------------
    def update(self, resting: bool) -> None:
        """Advance the logic by one frame. `resting`: physics has the vehicle on the ground."""
        now = self.now_s
        self._update_landed(resting, now)
        self.fence.update(now)
        if self.armed:
            self._check_failsafes(now)
            self._check_auto_disarm(now)
        self._run_mode(now)

    def _update_landed(self, resting: bool, now: float) -> None:
        frame_dt = self.fleet.frame_dt_s
        self._rest_s = self._rest_s + frame_dt if resting else 0.0
        was_landed = self.landed
        self.landed = self._rest_s >= LANDED_AFTER_S
        if was_landed and not self.landed:
            self._airborne_since_arm = True
        if self.landed and not was_landed:
            self._landed_at_s = now
            self._say(SEV_INFO, "Landing detected")

    def _check_auto_disarm(self, now: float) -> None:
        if not self.landed or self.mode in FLY_MODES and not self._airborne_since_arm:
            if self.landed and self.mode in FLY_MODES:
                # Still allowed to take off; the preflight timer runs from arming.
                limit = self.params["COM_DISARM_PRFLT"]
                if limit > 0 and now - self._armed_at_s > limit and self.mode != FlightMode.OFFBOARD:
                    self.disarm(reason="Disarmed: no takeoff")
            return
        if self._airborne_since_arm:
            limit = self.params["COM_DISARM_LAND"]
            since = now - self._landed_at_s
        else:
            limit = self.params["COM_DISARM_PRFLT"]
            since = now - self._armed_at_s
        if limit >= 0 and since > limit:
            self.disarm(reason="Disarmed by auto disarm on land" if self._airborne_since_arm
                        else "Disarmed: no takeoff")

    def _check_failsafes(self, now: float) -> None:
        p = self.params
        if self.mode == FlightMode.OFFBOARD and not self._offboard_fresh():
            action = {0: "hold", 1: "hold", 2: "hold", 3: "return", 4: "land", 5: "hold", 6: "terminate",
                      7: "disarm"}[int(p["COM_OBL_RC_ACT"])]
            self._failsafe(action, "offboard signal lost")
        dll = int(p["NAV_DLL_ACT"])
        if (dll and self.in_air and not self._gcs_lost and self.gcs_last_heartbeat_s is not None
                and now - self.gcs_last_heartbeat_s > p["COM_DL_LOSS_T"]):
            self._gcs_lost = True
            action = {1: "hold", 2: "return", 3: "land", 5: "terminate", 6: "disarm"}.get(dll, "hold")
            self._failsafe(action, "no connection to ground station")
        remaining = float(self.fleet.battery_remaining[self.index])
        level = 0
        if remaining <= p["BAT_EMERGEN_THR"]:
            level = 3
        elif remaining <= p["BAT_CRIT_THR"]:
            level = 2
        elif remaining <= p["BAT_LOW_THR"]:
            level = 1
        if level > self.battery_warning:
            self.battery_warning = level
            act = int(p["COM_LOW_BAT_ACT"])
            name = {1: "low", 2: "critical", 3: "emergency"}[level]
            self._say(SEV_WARNING if level == 1 else SEV_CRITICAL, f"Battery {name}: {remaining * 100:.0f}% left")
            if self.in_air:
                if level == 3 and act in (2, 3):
                    self._failsafe("land", "battery emergency")
                elif level == 2 and act == 3:
                    self._failsafe("return", "battery critical")

    def _write_setpoint(
        self,
        pos: np.ndarray | None = None,
        vel: np.ndarray | None = None,
        acc: np.ndarray | None = None,
        yaw: float = math.nan,
        yawrate: float = math.nan,
        speed_xy: float = math.inf,
        speed_up: float = math.inf,
        speed_dn: float = math.inf,
    ) -> None:
        sp = self.fleet.setpoints
        i = self.index
        sp.pos_ned_m[i] = np.nan if pos is None else pos + self.origin_ned
        sp.vel_ned_mps[i] = np.nan if vel is None else vel
        sp.acc_ned_mps2[i] = np.nan if acc is None else acc
        sp.yaw_rad[i] = yaw
        sp.yawrate_radps[i] = yawrate
        sp.speed_xy_mps[i] = speed_xy
        sp.speed_up_mps[i] = speed_up
        sp.speed_down_mps[i] = speed_dn
        sp.attitude_mode[i] = False

    def _run_mode(self, now: float) -> None:
        sp = self.fleet.setpoints
        i = self.index
        if not self.armed:
            sp.motors[i] = MOTORS_OFF
            self._write_setpoint(pos=self.pos_local.copy())
            return
        wants_air = self.mode in FLY_MODES or (self.mode == FlightMode.RTL and self._rtl_phase != "land")
        if self.landed and not wants_air:
            sp.motors[i] = MOTORS_IDLE
            self._write_setpoint(pos=self.pos_local.copy())
            return
        if self.landed and self.mode == FlightMode.MISSION and self.mission_finished:
            sp.motors[i] = MOTORS_IDLE
            return
        sp.motors[i] = MOTORS_FLYING
        handler = {
            FlightMode.TAKEOFF: self._run_takeoff,
            FlightMode.LAND: self._run_land,
            FlightMode.RTL: self._run_rtl,
            FlightMode.MISSION: self.mission.run,
            FlightMode.OFFBOARD: self._run_offboard,
        }.get(self.mode, self._run_hold)
        handler(now)

    def _run_hold(self, now: float) -> None:
        if self._hold_ned is None:
            self._hold_ned = self._stopping_point()
        self._write_setpoint(pos=self._hold_ned, speed_xy=self._hold_speed)

    def _run_takeoff(self, now: float) -> None:
        p = self.params
        if self.landed and self._takeoff_alt_m - self.alt_rel_m < 0.2:
            self.fleet.setpoints.motors[self.index] = MOTORS_IDLE  # too low to trigger a takeoff
            self._write_setpoint(pos=self.pos_local.copy())
            return
        self._write_setpoint(pos=self._hold_ned, speed_up=p["MPC_TKO_SPEED"])
        radius = p["NAV_MC_ALT_RAD"]
        if 0 < self._takeoff_alt_m < radius:
            radius = self._takeoff_alt_m / 2  # mission_block.cpp: half a low takeoff altitude
        if self.alt_rel_m > self._takeoff_alt_m - radius and not self.landed:
            self._enter(FlightMode.LOITER, keep_hold=True)
            self._say(SEV_INFO, "Takeoff complete")

    def _land_speed(self) -> float:
        p = self.params
        alt = self.alt_rel_m
        fast, slow = p["MPC_Z_VEL_MAX_DN"], p["MPC_LAND_SPEED"]
        hi, lo = p["MPC_LAND_ALT1"], p["MPC_LAND_ALT2"]
        if alt >= hi:
            return fast
        if alt <= lo or hi <= lo:
            return slow
        return slow + (fast - slow) * (alt - lo) / (hi - lo)

    def _run_land(self, now: float) -> None:
        if self._land_xy is None:
            self._land_xy = self._stopping_point()[:2]
        target = np.array([self._land_xy[0], self._land_xy[1], math.nan])
        self._write_setpoint(pos=target, vel=np.array([math.nan, math.nan, self._land_speed()]))
        self.fleet.setpoints.pos_ned_m[self.index, 2] = np.nan

    def _begin_rtl_descend(self) -> None:
        self._rtl_phase = "descend"
        self._rtl_alt_m = min(self.alt_rel_m, self.params["RTL_DESCEND_ALT"])

    def _run_rtl(self, now: float) -> None:
        """PX4's return: climb to the return altitude, fly home, descend, loiter, land."""
        p = self.params
        home = self.home_local
        pos = self.pos_local
        cruise = p["MPC_XY_CRUISE"]
        if self._rtl_phase == "climb":
            self._write_setpoint(pos=np.array([self._hold_xy[0], self._hold_xy[1], -self._rtl_alt_m]))
            if abs(self.alt_rel_m - self._rtl_alt_m) < p["NAV_MC_ALT_RAD"]:
                self._rtl_phase = "return"
                self._say(SEV_INFO, "RTL: returning home")
        elif self._rtl_phase == "return":
            self._write_setpoint(pos=np.array([home[0], home[1], -self._rtl_alt_m]), speed_xy=cruise)
            if np.hypot(pos[0] - home[0], pos[1] - home[1]) < 1.0:
                self._begin_rtl_descend()
        elif self._rtl_phase == "descend":
            self._write_setpoint(pos=np.array([home[0], home[1], -self._rtl_alt_m]), speed_xy=cruise)
            if abs(self.alt_rel_m - self._rtl_alt_m) < p["NAV_MC_ALT_RAD"]:
                self._rtl_phase = "loiter"
                self._rtl_timer_s = now
        elif self._rtl_phase == "loiter":
            self._write_setpoint(pos=np.array([home[0], home[1], -self._rtl_alt_m]))
            delay = p["RTL_LAND_DELAY"]
            if delay >= 0 and now - self._rtl_timer_s >= delay:
                self._rtl_phase = "land"
                self._say(SEV_INFO, "RTL: landing")
        if self._rtl_phase == "land":
            self._write_setpoint(pos=np.array([home[0], home[1], math.nan]),
                                 vel=np.array([math.nan, math.nan, self._land_speed()]))

    def _run_offboard(self, now: float) -> None:
        t = self.offboard
        if t is None:
            self._run_hold(now)
            return
        if t.attitude_quat is not None:
            sp = self.fleet.setpoints
            sp.attitude_mode[self.index] = True
            sp.attitude_quat[self.index] = t.attitude_quat
            sp.attitude_thrust[self.index] = t.thrust
            return
        pos = t.pos_ned_m if not np.isnan(t.pos_ned_m).all() else None
        vel = t.vel_ned_mps if not np.isnan(t.vel_ned_mps).all() else None
        if pos is None and vel is None:
            pos = self._hold_ned if self._hold_ned is not None else self.pos_local.copy()
            self._hold_ned = pos
        acc = t.acc_ned_mps2 if not np.isnan(t.acc_ned_mps2).all() else None
        self._write_setpoint(pos=pos, vel=vel, acc=acc, yaw=t.yaw_rad, yawrate=t.yawrate_radps)
