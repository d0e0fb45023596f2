"""The central control loop: formation law + safety filter, streamed as offboard setpoints.

Every period (>= 20 Hz) the loop reads the fleet state, advances each UAV's consensus chain
(gcs.control.consensus), corrects the chain's acceleration with the D-CBF safety filter
against the other UAVs, the known obstacles and the ADS-B intruders, and sends each vehicle a
SET_POSITION_TARGET_LOCAL_NED in its own local frame. OFFBOARD is entered the PX4 way:
setpoints stream first, then the mode switch; leaving puts the vehicles in HOLD. Loop
overruns are counted, never absorbed silently. A vehicle whose telemetry stops is dropped from
the formation (its own offboard-loss failsafe takes over) and the rest fly on.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .control.barrier import Obstacles
from .control.consensus import ConsensusFormation, ConsensusGains, Leader, Limits, ReferenceState
from .control.formation import Formation
from .control.geometry import nearest_distance
from .control.graph import Graph
from .control.safety import SafetyConfig, SafetyFilter
from .control.tracking import TrackingIntegrator
from .errors import GcsError
from .frames import FleetFrame
from .ground_control import GroundControl
from .live_mpc import LiveMpc, MpcRecord

M = mavlink
STALE_S = 1.0
# Every vehicle silent at once is the link's (or the emulator host's) hiccup more often than a
# fleet-wide failure: wait this long before giving the whole formation up.
FLEET_SILENCE_S = 3.0
WARMUP_S = 0.5  # setpoints stream this long before OFFBOARD is requested
AVOIDANCE_MODES = ("filter", "mpc")
BATCH_WINDOW = 0.5  # after the first sample of a cycle, wait at most this many periods for the rest
ADSB_TIMEOUT_S = 10.0  # a track not heard from for this long (vehicle seconds) is no longer avoided
INTRUDER_LOOKAHEAD_S = 5.0  # an intruder's vertical band stretches along its climb this far ahead
# A sample older than this (vehicle seconds) is not extrapolated further: past it the velocity says
# little about where the vehicle is, and the stale-vehicle logic takes over.
MAX_EXTRAPOLATION_S = 0.5


def stale_vehicles(now_s: float, last_seen_s: np.ndarray, active: np.ndarray, loop_gap_s: float) -> np.ndarray:
    """Which active vehicles to drop from the formation: silent for more than STALE_S, unless
    the loop itself just stalled (loop_gap_s, wall seconds since its last tick, above STALE_S / 2:
    the datagrams that arrived meanwhile are still unread, so silence says nothing yet) or every
    active vehicle went silent at once less than FLEET_SILENCE_S ago (a link or host hiccup)."""
    stale = (now_s - last_seen_s > STALE_S) & active
    if loop_gap_s > 0.5 * STALE_S:
        return np.zeros_like(stale)
    if stale.any() and stale[active].all() and now_s - last_seen_s[active].max() <= FLEET_SILENCE_S:
        return np.zeros_like(stale)
    return stale


def within_vertical_band(track_down_m: np.ndarray, climb_mps: np.ndarray, cluster_down_m: np.ndarray,
                         band_m: float, lookahead_s: float | None = None) -> np.ndarray:
    """Which intruders share the cluster's heights: track k's band is its down coordinate +-
    band_m, stretched along its climb (climb_mps up, so down falls) over lookahead_s, and it
    counts when that band overlaps [min, max] of the cluster's down coordinates."""
    lookahead_s = INTRUDER_LOOKAHEAD_S if lookahead_s is None else lookahead_s
    later = track_down_m - climb_mps * lookahead_s
    lo = np.minimum(track_down_m, later) - band_m
    hi = np.maximum(track_down_m, later) + band_m
    return (hi >= np.min(cluster_down_m)) & (lo <= np.max(cluster_down_m))


def _finite(x: float) -> float | None:
    return round(x, 3) if math.isfinite(x) else None  # JSON has no infinity


@dataclass
class LoopStats:
    ticks: int = 0
    overruns: int = 0
    tick_ms: list[float] = field(default_factory=list)
    setpoint_age_ms: list[float] = field(default_factory=list)
    min_separation_m: float = math.inf
    min_obstacle_clearance_m: float = math.inf
    filter_active_ticks: int = 0
    fallbacks: int = 0  # vehicle-ticks the MPC handed to the safety filter (a failed or late plan)
    filter_brakes: int = 0  # ticks the safety filter's QP failed and every vehicle braked
    uav_seconds: float = 0.0  # vehicle seconds flown, summed over the formation
    mpc: MpcRecord | None = None
    dropped: list[int] = field(default_factory=list)
    late_telemetry: int = 0  # ticks that ran before every vehicle had reported
    wall_s: float = 0.0

    def summary(self) -> dict:
        def p99(x):
            return round(float(np.percentile(x, 99)), 3) if x else None

        return {"ticks": self.ticks, "loop_hz": round(self.ticks / self.wall_s, 2) if self.wall_s else None,
                "overruns": self.overruns, "late_telemetry": self.late_telemetry, "tick_ms_p99": p99(self.tick_ms),
                "setpoint_age_ms_p99": p99(self.setpoint_age_ms),
                "min_separation_m": _finite(self.min_separation_m),
                "min_obstacle_clearance_m": _finite(self.min_obstacle_clearance_m),
                "filter_active_ticks": self.filter_active_ticks, "fallbacks": self.fallbacks,
                "filter_brakes": self.filter_brakes, "dropped": self.dropped,
                "avoidance": "filter" if self.mpc is None else "mpc",
                "solves_per_uav_s": (round(self.mpc.uav_solves / self.uav_seconds, 3)
                                     if self.mpc is not None and self.uav_seconds else None),
                "plan_age_ms_p99": p99(self.mpc.plan_age_ms) if self.mpc is not None else None,
                "mpc_step_ms_p99": p99([x * 1e3 for x in self.mpc.solve_wall_s]) if self.mpc is not None else None,
                "mpc_errors": self.mpc.errors if self.mpc is not None else None}


@dataclass
class FormationPlan:
    formation: Formation
    reference: Callable[[float], Leader]  # fleet-frame leader at time t (s since the start)
    limits: Limits = field(default_factory=Limits)
    gains: ConsensusGains = field(default_factory=lambda: ConsensusGains.pole_placed(1.0, velocity_share=0.3))
    rate_hz: float = 20.0
    vehicle_radius_m: float = 0.5
    safety: bool = True
    # "filter": the consensus law through the D-CBF safety filter (eq 31-34). "mpc": the
    # event-triggered DCBF-MPC (eq 35-38) plans each UAV along the law's chain; the filter guards
    # every tick, and a UAV whose plan failed or came late flies the law through it.
    avoidance: str = "filter"
    mpc_in_process: bool = False  # plan in the loop's thread (deterministic, but a slow solve holds the tick)
    obstacles: Obstacles | None = None  # static, fleet frame, 2-D
    intruder_radius_m: float = 1.5
    intruder_band_m: float = 10.0  # vertical half-height of an intruder's protected band
    use_adsb: bool = True


class FormationFlight:
    def __init__(self, gcs: GroundControl, sysids: list[int], plan: FormationPlan, frame: FleetFrame | None = None,
                 time_scale: float = 1.0):
        """time_scale: vehicle seconds per wall second (1 for real vehicles; the emulator's --speedup)."""
        if plan.rate_hz < 1:
            raise GcsError("the control loop needs at least 1 Hz")
        if len(sysids) != plan.formation.n:
            raise GcsError(f"{len(sysids)} vehicles for a formation of {plan.formation.n}")
        if plan.avoidance not in AVOIDANCE_MODES:
            raise GcsError(f"avoidance must be one of {AVOIDANCE_MODES}, got {plan.avoidance!r}")
        if plan.avoidance == "mpc" and not plan.safety:
            raise GcsError("avoidance 'mpc' needs the safety filter: it flies the UAVs whose plans fail")
        self.gcs = gcs
        self.sysids = list(sysids)
        self.plan = plan
        self.frame = frame or FleetFrame.at_home_of(gcs.vehicle(self.sysids[0]))
        self.time_scale = time_scale
        self.stats = LoopStats(mpc=MpcRecord() if plan.avoidance == "mpc" else None)
        self._origins = np.array([self.frame.vehicle_origin(gcs.vehicle(s)) for s in self.sysids])
        self._active = np.ones(len(self.sysids), dtype=bool)
        self.mpc: LiveMpc | None = None  # started by run(): planning lives as long as the flight
        self._build()
        self._stop = asyncio.Event()

    def _build(self) -> None:
        idx = np.flatnonzero(self._active)
        off = self.plan.formation.offsets_m[idx]
        n = len(idx)
        graph = Graph.complete(n) if n <= 20 else Graph.k_nearest(off, 6)
        self.controller = ConsensusFormation(graph, Formation.custom(off, self.plan.formation.name), self.plan.gains,
                                             self.plan.limits, check_stability=n <= 50)
        self.tracker = TrackingIntegrator(n)
        dt = 1.0 / self.plan.rate_hz * self.time_scale
        lim = self.plan.limits
        self.safety = SafetyFilter(SafetyConfig(dt_s=dt, a_max_mps2=lim.horizontal_acc_max_mps2,
                                                v_max_mps=lim.speed_max_mps), dim=2) if self.plan.safety else None

    def slot_errors_m(self, t_s: float) -> np.ndarray:
        """How far each vehicle still in the formation is from its slot at reference time t_s (the
        controller keeps only those: a silent vehicle is dropped)."""
        pos, _, _ = self.measured()
        return np.linalg.norm(pos[self._active] - self.controller.slots(self.plan.reference(t_s)), axis=1)

    def measured(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Fleet-frame positions (n, 3), velocities (n, 3), telemetry arrival times (n,)."""
        pos, vel, t = [], [], []
        for k, s in enumerate(self.sysids):
            v = self.gcs.vehicle(s)
            pos.append(self._origins[k] + v.pos_ned_m)
            vel.append(v.vel_ned_mps)
            t.append(v.local_time_s)
        return np.array(pos), np.array(vel), np.array(t)

    def obstacles(self, cluster_down_m: np.ndarray | None = None) -> Obstacles | None:
        """The map's obstacles plus the ADS-B intruders at the cluster's height, fleet frame, 2-D.

        cluster_down_m: the active vehicles' down coordinates; an intruder counts only while its
        vertical band (plan.intruder_band_m either side, widened along its climb over
        INTRUDER_LOOKAHEAD_S) overlaps the cluster's heights. Without it every track counts."""
        parts = [] if self.plan.obstacles is None else [self.plan.obstacles]
        if self.plan.use_adsb and self.gcs.state.adsb:
            now = self.gcs.now()
            tracks = [t for t in self.gcs.state.adsb.values() if (now - t.time_s) * self.time_scale <= ADSB_TIMEOUT_S]
        else:
            tracks = []
        if tracks:
            p = np.atleast_2d(self.frame.ned([t.lat_deg for t in tracks], [t.lon_deg for t in tracks],
                                             [t.alt_m for t in tracks]))
            hdg = np.radians([t.heading_deg for t in tracks])
            spd = np.array([t.speed_mps for t in tracks])
            climb = np.array([t.climb_mps for t in tracks])
            vel = np.column_stack([spd * np.cos(hdg), spd * np.sin(hdg), -climb])
            # A transponder reports at a couple of hertz: move each track on by its age (half a
            # second at 4 m/s is 2 m), as the vehicles' own samples are.
            age_s = np.array([(now - t.time_s) * self.time_scale for t in tracks])
            p = p + vel * np.clip(age_s, 0.0, None)[:, None]
            near = (np.ones(len(tracks), dtype=bool) if cluster_down_m is None or len(cluster_down_m) == 0
                    else within_vertical_band(p[:, 2], climb, cluster_down_m, self.plan.intruder_band_m))
            if near.any():
                parts.append(Obstacles(p[near, :2], np.full(int(near.sum()), self.plan.intruder_radius_m),
                                       vel_mps=vel[near, :2]))
        return Obstacles.merge(parts) if parts else None

    # -- entering and leaving offboard -------------------------------------------------------------------
    def _send(self, idx: np.ndarray, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, yaw: float) -> None:
        for j, k in enumerate(idx):
            local = pos[j] - self._origins[k]
            self.gcs.send_position_target(self.sysids[k], local, vel[j], acc[j], yaw)

    async def engage(self) -> None:
        """Ask for positions at the loop rate, stream 'stay here' setpoints, then switch to OFFBOARD."""
        hz = self.plan.rate_hz / self.time_scale
        await asyncio.gather(*(self.gcs.set_message_rate(s, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, hz)
                               for s in self.sysids))
        pos, vel, _ = self.measured()
        idx = np.arange(len(self.sysids))
        hold = pos.copy()

        async def stream() -> None:
            while True:
                self._send(idx, hold, np.zeros_like(vel), np.zeros_like(vel), math.nan)
                await asyncio.sleep(1.0 / self.plan.rate_hz)

        # Keep streaming until every vehicle has answered: a lost DO_SET_MODE is resent a second
        # later, and PX4 refuses OFFBOARD if the setpoints stopped meanwhile.
        streaming = asyncio.create_task(stream())
        try:
            await asyncio.sleep(WARMUP_S)
            outcomes = await self.gcs.group(self.sysids, "set_mode", mode="OFFBOARD")
        finally:
            streaming.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await streaming
        failed = [s for s, o in outcomes.items() if not o.ok]
        if failed:
            raise GcsError(f"OFFBOARD refused by {failed}: {[outcomes[s].error for s in failed]}")

    async def disengage(self) -> dict:
        return await self.gcs.group([s for k, s in enumerate(self.sysids) if self._active[k]], "hold")

    def stop(self) -> None:
        self._stop.set()

    # -- the loop ------------------------------------------------------------------------------------------
    async def run(self, duration_s: float, engage: bool = True) -> LoopStats:
        """Fly for duration_s (wall seconds).

        A tick runs as soon as every vehicle in the formation has reported a new position (so
        setpoints leave milliseconds after the samples they come from), at the latest half a
        period after the first of them (a straggler keeps its previous sample), and in
        any case 1.5 periods after the previous tick.
        """
        if self.plan.avoidance == "mpc" and self.mpc is None:
            # The planner process takes a second or two to import its solvers: not on the event loop.
            self.mpc = await asyncio.to_thread(LiveMpc, len(self.sysids), self.plan.limits, self.stats.mpc,
                                               self.plan.mpc_in_process)
        if engage:
            await self.engage()
        loop = asyncio.get_running_loop()
        period = 1.0 / self.plan.rate_hz
        pos, vel, _ = self.measured()
        chain = ReferenceState(pos[self._active], vel[self._active])
        fresh = asyncio.Event()  # every vehicle has reported
        first = asyncio.Event()  # the first vehicle of this cycle has reported
        waiting: set[int] = set()

        def on_message(sysid: int, msg) -> None:
            if sysid in waiting and msg.get_type() == "LOCAL_POSITION_NED":
                waiting.discard(sysid)
                first.set()
                if not waiting:
                    fresh.set()

        self.gcs.state.listeners.append(on_message)
        start = last = loop.time()
        try:
            while not self._stop.is_set() and loop.time() - start < duration_s:
                waiting.clear()
                waiting.update(s for k, s in enumerate(self.sysids) if self._active[k])
                fresh.clear()
                first.clear()
                deadline = last + 1.5 * period
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(first.wait(), max(deadline - loop.time(), 0.0))
                # The fleet's samples come in a burst; a straggler is not worth delaying the rest.
                window_end = min(deadline, loop.time() + BATCH_WINDOW * period)
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(fresh.wait(), max(window_end - loop.time(), 0.0))
                if waiting:
                    self.stats.late_telemetry += 1
                tick_start = loop.time()
                chain = self._tick(chain, (tick_start - start) * self.time_scale,
                                   (tick_start - last) * self.time_scale, loop_gap_s=tick_start - last)
                spent = loop.time() - tick_start
                self.stats.tick_ms.append(spent * 1e3)
                self.stats.ticks += 1
                if spent > period or tick_start - last > 2 * period:
                    self.stats.overruns += 1  # the loop itself could not keep its rate
                last = tick_start
        finally:
            self.gcs.state.listeners.remove(on_message)
            if self.mpc is not None:
                self.mpc.close()
                self.mpc = None
        self.stats.wall_s = loop.time() - start
        return self.stats

    def _tick(self, chain: ReferenceState, t_s: float, dt_s: float, loop_gap_s: float = 0.0) -> ReferenceState:
        loop_now = self.gcs.now()
        pos, vel, seen = self.measured()
        stale = stale_vehicles(loop_now, seen, self._active, loop_gap_s)
        if stale.any():
            for k in np.flatnonzero(stale):
                self.stats.dropped.append(self.sysids[k])
            keep = ~stale[self._active]
            self._active &= ~stale
            if not self._active.any():
                raise GcsError("every vehicle of the formation has stopped reporting")
            chain = ReferenceState(chain.pos_m[keep], chain.vel_mps[keep], chain.acc_mps2[keep], chain.jerk_mps3[keep])
            self._build()
        idx = np.flatnonzero(self._active)
        measured_p, v = pos[idx], vel[idx]
        # Where each vehicle is now, not when its sample left: a sample that waited in the socket
        # (a loaded host, a straggler keeping last cycle's sample) is older by a period or more,
        # metres at cruise speed, which the one-step barrier would otherwise never see.
        age_s = np.clip((loop_now - seen[idx]) * self.time_scale, 0.0, MAX_EXTRAPOLATION_S)
        p = measured_p + v * age_s[:, None]
        far = self.tracker.needs_reseed(chain.pos_m, p)
        chain.pos_m[far], chain.vel_mps[far] = p[far], v[far]
        self.tracker.update(chain.pos_m, p, max(dt_s, 1e-3))
        dt = max(dt_s, 1e-3)
        chain = self.controller.advance(chain, self.plan.reference, t_s, dt, substeps=max(1, round(dt / 0.02)))
        sp_pos, sp_vel, sp_acc = chain.pos_m + self.tracker.offset_m, chain.vel_mps.copy(), chain.acc_mps2.copy()
        obstacles = self.obstacles(p[:, 2])
        self._avoid(t_s, idx, p, v, chain, obstacles, sp_pos, sp_vel, sp_acc)
        self.stats.uav_seconds += len(idx) * dt
        heading = self.plan.reference(t_s).heading_rad
        self._send(idx, sp_pos, sp_vel, sp_acc, heading)
        sent = self.gcs.now()
        self.stats.setpoint_age_ms.extend(((sent - seen[idx]) * 1e3).tolist())
        # The record is of measured positions (each at its own sample time), not of the extrapolation.
        self.stats.min_separation_m = min(self.stats.min_separation_m, nearest_distance(measured_p[:, :2]))
        if obstacles is not None:
            clearance = (np.linalg.norm(measured_p[:, None, :2] - obstacles.pos_m[None, :, :2], axis=2)
                         - obstacles.radius_m)
            self.stats.min_obstacle_clearance_m = min(self.stats.min_obstacle_clearance_m, float(clearance.min()))
        return chain

    def _avoid(self, t_s: float, idx: np.ndarray, p: np.ndarray, v: np.ndarray, chain: ReferenceState,
               obstacles: Obstacles | None, sp_pos: np.ndarray, sp_vel: np.ndarray, sp_acc: np.ndarray) -> None:
        """Make this tick's setpoints (updated in place) safe: the MPC's plans where it has them,
        the formation law elsewhere, and the safety filter over all of them."""
        nominal = chain.acc_mps2[:, :2]
        if self.mpc is not None:
            # The planner keeps every vehicle of the formation; dropped ones are left out as inactive.
            full = [np.zeros((len(self.sysids), 2)) for _ in range(4)]
            for arr, part in zip(full, (p, v, chain.pos_m, chain.vel_mps), strict=True):
                arr[idx] = part[:, :2]
            step = self.mpc.tick(t_s, *full, self.plan.vehicle_radius_m, obstacles, self._active)
            on = step.planned[idx]
            sp_pos[on, :2], sp_vel[on, :2], sp_acc[on, :2] = (step.pos_m[idx][on], step.vel_mps[idx][on],
                                                              step.acc_mps2[idx][on])
            # The filter guards the plans too: a plan is checked every 0.2 s against predictions
            # (an intruder that turns, a neighbour that fell back); the filter sees every tick's
            # measured state. Where it overrides a plan the vehicle leaves it, and the planner's
            # state-deviation trigger re-plans from where the vehicle is.
            nominal = np.where(on[:, None], step.acc_mps2[idx], nominal)
            self.stats.fallbacks += int((~on).sum())
        if self.safety is None:
            return
        res = self.safety.solve(p[:, :2], v[:, :2], nominal, self.plan.vehicle_radius_m, obstacles)
        self.stats.filter_brakes += int(res.fallback)
        changed = np.linalg.norm(res.u_mps2 - nominal, axis=1) > 1e-3
        if changed.any():
            # The filter overrides the formation (or the plan): command the safe acceleration from
            # where the vehicle is, and restart its chain there so the formation resumes smoothly.
            self.stats.filter_active_ticks += 1
            u = res.u_mps2[changed]
            h = 1.0 / self.plan.rate_hz * self.time_scale
            sp_acc[changed, :2] = u
            sp_vel[changed, :2] = v[changed, :2] + u * h
            sp_pos[changed, :2] = p[changed, :2] + v[changed, :2] * h + 0.5 * u * h * h
            chain.pos_m[changed, :2], chain.vel_mps[changed, :2] = sp_pos[changed, :2], sp_vel[changed, :2]
            chain.acc_mps2[changed, :2] = u
            self.tracker.offset_m[changed] = 0.0
