"""Flying a MissionPlan over the GCS and recording what the UAVs measure.

Survey and sampling legs are uploaded as PX4 missions and flown in AUTO.MISSION: the vehicles
carry on if the service goes away, and the recorder learns progress from MISSION_CURRENT.
Before they fly, every vehicle gets a geofence and its mission settings (mission.preflight); a
progress watchdog (mission.watchdog) stops a vehicle that is not doing its mission and fails the
mission with the reason. Readings come from each vehicle's payload component.
Patrols fly in formation under the central consensus law with the safety filter
(gcs.formation_flight), along the plan's route at the requested speed.

Everything measured goes to a `Recorder` (the API persists it as it arrives), so an interrupted
mission keeps its samples and can resume from each vehicle's last reached waypoint.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from gcs.cli import formation_for
from gcs.control.barrier import Obstacles
from gcs.control.consensus import Leader, Limits
from gcs.errors import GcsError
from gcs.formation_flight import FormationFlight, FormationPlan
from gcs.frames import FleetFrame
from gcs.ground_control import GroundControl, MissionItem

from .errors import MissionError
from .log_recovery import LiveReadings, fetch_flight_log, missing_pm25, missing_water_samples, work_path_test
from .plan import REL_ALT, MissionPlan, VehicleLeg
from .preflight import PAYLOAD, VehicleSetup
from .watchdog import Alarm, ItemTarget, ProgressWatchdog
from .water_eval import INDICATORS as WATER_INDICATORS

M = mavlink
log = logging.getLogger("mission")
TRACK_PERIOD_S = 0.5
PATROL_RADIUS_M = 1.5


@dataclass
class SampleRecord:
    vehicle_id: int
    time_s: float
    name: str  # PM25, pH, COD, TP, NH3N, DO, TRACK, INTRUDER
    value: float
    north_m: float
    east_m: float
    down_m: float
    site_id: int | None = None


class Recorder(Protocol):
    def sample(self, record: SampleRecord) -> None: ...
    def progress(self, fraction: float, vehicle_progress: dict[str, int]) -> None: ...


@dataclass
class RunOutcome:
    completed: list[int] = field(default_factory=list)  # vehicles that finished their work
    lost: dict[int, str] = field(default_factory=dict)  # vehicle -> why its work is incomplete


class MissionExecutor:
    def __init__(self, gcs: GroundControl, plan: MissionPlan, recorder: Recorder, *, time_scale: float = 1.0,
                 phase: str | None = None, period: str | None = None,
                 resume_from: dict[str, int] | None = None, on_flying: Callable[[], None] | None = None,
                 obstacles: Obstacles | None = None, time_offset_s: float = 0.0, safe_return_alt_m: float = 0.0,
                 on_alert: Callable[[Alarm], None] | None = None,
                 sampled_sites: Iterable[tuple[int, int]] = ()):
        self.gcs, self.plan, self.recorder = gcs, plan, recorder
        self.frame: FleetFrame = plan.frame
        self.time_scale = max(time_scale, 1e-3)
        self.phase, self.period = phase, period
        self.resume_from = {int(k): int(v) for k, v in (resume_from or {}).items()}
        self.on_flying = on_flying
        self.obstacles = obstacles  # the known map: the formation's safety filter keeps clear of it
        self.safe_return_alt_m = safe_return_alt_m  # an unplanned return (abort) climbs above the map first
        self.reached: dict[int, int] = dict(self.resume_from)  # sysid -> waypoints completed in the leg
        self._origins: dict[int, np.ndarray] = {}
        self._pending_water: dict[int, dict] = {}
        self._live_pm25: dict[int, LiveReadings] = {}  # readings kept from the live stream, by vehicle
        self._payload_clock: dict[int, LiveReadings] = {}  # any live payload reading: its time_boot_ms -> mission time
        # (vehicle, site) whose readings are stored: by this run, or (sampled_sites) by the run a
        # resume continues. A resumed vehicle re-flies from its last recorded item, which may be a site
        # it had already sampled: its second reading would be a duplicate.
        self._sampled: set[tuple[int, int]] = {(int(v), int(site)) for v, site in sampled_sites}
        self._site_items: dict[int, set[int]] = {}  # vehicle -> indices of its site hovers (NAV_LOITER_TIME)
        self._on_item: dict[int, tuple[int, float]] = {}  # vehicle -> (current item, GCS time it began)
        self._item_to_wp: dict[int, list[int]] = {}
        self._unsubscribe: Callable[[], None] | None = None
        self._flight: FormationFlight | None = None
        self._t0 = gcs.now()
        self._time_offset_s = time_offset_s  # a resumed run continues the clock after the samples already stored
        self.setup = VehicleSetup(gcs, plan, self.frame, return_floor_m=safe_return_alt_m)
        self.watchdog = ProgressWatchdog()
        self.on_alert = on_alert

    # -- common -----------------------------------------------------------------------------------
    @property
    def formation_flight(self) -> FormationFlight | None:
        """The patrol's formation loop while it flies (its LoopStats are the service's loop metrics)."""
        return self._flight

    def mission_time_s(self) -> float:
        """Seconds of vehicle time since the run started (the GCS clock times the emulator's speedup):
        one clock for every vehicle, so tracks of different vehicles line up."""
        return (self.gcs.now() - self._t0) * self.time_scale + self._time_offset_s
    def _fleet_pos(self, sysid: int) -> np.ndarray:
        v = self.gcs.vehicle(sysid)
        if sysid not in self._origins:
            self._origins[sysid] = self.frame.vehicle_origin(v)
        return self._origins[sysid] + v.pos_ned_m

    def _on_message(self, sysid: int, msg) -> None:
        """Readings from the vehicle's payload component (any component but the autopilot's)."""
        if (sysid not in self.plan.sysids or msg.get_type() != "NAMED_VALUE_FLOAT"
                or msg.get_srcComponent() == M.MAV_COMP_ID_AUTOPILOT1):
            return
        name = msg.name.rstrip("\x00") if isinstance(msg.name, str) else msg.name.decode().rstrip("\x00")
        try:
            pos = self._fleet_pos(sysid)
        except GcsError:
            return
        now = self.mission_time_s()
        self._payload_clock.setdefault(sysid, LiveReadings()).add(msg.time_boot_ms, now)
        if name == "PM25" and self.plan.kind == "dust_monitoring":
            if self._working(sysid):
                self.recorder.sample(SampleRecord(sysid, now, "PM25", float(msg.value), *map(float, pos)))
                self._live_pm25.setdefault(sysid, LiveReadings()).add(msg.time_boot_ms, now)
        elif name == "SITE":
            site = int(round(msg.value))
            if (sysid, site) in self._sampled:
                return  # a sampler that reports a site twice (PX4 repeats MISSION_ITEM_REACHED) counts once
            v = self.gcs.vehicle(sysid)
            hovers = self._site_items.get(sysid, set())
            # The hover's MISSION_ITEM_REACHED and MISSION_CURRENT may reach the GCS after the payload's
            # forwarded readings (PX4 sends them on each link separately): a vehicle that has hovered
            # on the site item for most of the hover counts too.
            seq, since = self._on_item.get(sysid, (-1, math.inf))
            hovered = seq in hovers and self.gcs.now() - since >= 0.5 * self.plan.leg(sysid).hover_s / self.time_scale
            if v.mission_reached not in hovers and v.mission_seq - 1 not in hovers and not hovered:
                log.info("vehicle %d: site %d reading outside a site hover (item %d) ignored", sysid, site,
                         v.mission_seq)
                return  # e.g. a transit waypoint above the site: the sample belongs to the hover
            self._pending_water[sysid] = {"site": site, "pos": pos, "values": {}, "boot_ms": msg.time_boot_ms}
        elif name in WATER_INDICATORS and sysid in self._pending_water:
            pending = self._pending_water[sysid]
            if pending["boot_ms"] != msg.time_boot_ms:
                return  # another sample's reading (its SITE was lost): never mixed into this site's
            pending["values"][name] = float(msg.value)
            if len(pending["values"]) == len(WATER_INDICATORS):
                p = pending["pos"]
                for k, value in pending["values"].items():
                    self.recorder.sample(SampleRecord(sysid, now, k, value, *map(float, p), site_id=pending["site"]))
                self._sampled.add((sysid, pending["site"]))
                del self._pending_water[sysid]

    def _working(self, sysid: int) -> bool:
        """The vehicle is on its work path (past the descent to work altitude, before RTL)."""
        v = self.gcs.vehicle(sysid)
        wp = self._item_to_wp.get(sysid)
        if wp is None or v.mode != "MISSION" or self._current_item(sysid) is None:
            return False
        leg = self.plan.leg(sysid)
        return 0 <= wp[v.mission_seq] < len(leg.waypoints_ne) and wp[v.mission_seq - 1] >= 0

    # -- survey and sampling legs (AUTO.MISSION) ----------------------------------------------------
    def _position(self, sysid: int) -> np.ndarray:
        """Fleet-frame north, east and altitude above home."""
        p = self._fleet_pos(sysid)
        rel = self.gcs.vehicle(sysid).relative_alt_m
        return np.array([p[0], p[1], -p[2] if math.isnan(rel) else rel])

    def _targets(self, items: list[MissionItem]) -> list[ItemTarget | None]:
        out: list[ItemTarget | None] = []
        for it in items:
            if it.frame != REL_ALT or math.isnan(it.lat_deg) or it.command == M.MAV_CMD_DO_CHANGE_SPEED:
                out.append(None)
                continue
            n, e, _ = np.atleast_1d(self.frame.ned(it.lat_deg, it.lon_deg, self.frame.alt_m))
            hold = it.param1 if it.command == M.MAV_CMD_NAV_LOITER_TIME else 0.0
            out.append(ItemTarget(float(n), float(e), float(it.alt_m), float(hold)))
        return out

    async def _upload(self, leg: VehicleLeg) -> None:
        first = self.resume_from.get(leg.sysid, 0)
        if self.gcs.vehicle(leg.sysid).in_air:
            # An airborne vehicle may be moving: one resumed after a restart flies its uploaded mission
            # on (even with nothing recorded as reached yet). Stop it before planning from where it is,
            # or it is metres further on (tens at a simulator's speed-up) by the time the new mission
            # starts, outside the watchdog's first corridor.
            await self.gcs.hold(leg.sysid)
            await self._until_slow(leg.sysid)
        here = self._position(leg.sysid)
        items, self._item_to_wp[leg.sysid] = leg.build(self.frame, first_waypoint=first, start_ne=here[:2])
        await self.gcs.upload_mission(leg.sysid, items, max_distance_m=self.setup.extent_m(leg.sysid))
        self.watchdog.watch(leg.sysid, self._targets(items), leg.speed_mps, here)
        self._site_items[leg.sysid] = {k for k, it in enumerate(items) if it.command == M.MAV_CMD_NAV_LOITER_TIME}
        await self._accepted_by_autopilot(leg.sysid, len(items))
        v = self.gcs.vehicle(leg.sysid)
        if not v.in_air and not v.armed:
            # On the ground and disarmed, Mission mode starts nothing: PX4 takes off on its mission when
            # it is armed in it. Switching now leaves one exchange (the arm) after every vehicle is ready.
            await self.gcs.set_mode(leg.sysid, "MISSION")

    async def _start(self, leg: VehicleLeg) -> None:
        v = self.gcs.vehicle(leg.sysid)
        if not v.armed:
            await self.gcs.arm(leg.sysid)
        if v.mode != "MISSION":
            await self.gcs.set_mode(leg.sysid, "MISSION")

    async def _until_slow(self, sysid: int, speed_mps: float = 0.5, timeout_s: float = 10.0) -> None:
        """Until the vehicle has nearly stopped (HOLD brakes it), at most timeout_s of vehicle time."""
        deadline = self.gcs.now() + timeout_s / self.time_scale
        while self.gcs.now() < deadline:
            vel = self.gcs.vehicle(sysid).vel_ned_mps
            if np.all(np.isfinite(vel)) and float(np.linalg.norm(vel)) < speed_mps:
                return
            await asyncio.sleep(0.05)

    async def _each(self, legs: list[VehicleLeg], step, failure: str) -> None:
        """step(leg) on every leg at once; MissionError naming every vehicle that failed."""
        results = await asyncio.gather(*(step(leg) for leg in legs), return_exceptions=True)
        bad = {leg.sysid: str(r) for leg, r in zip(legs, results, strict=True) if isinstance(r, BaseException)}
        if bad:
            # The errors already name their vehicle ("vehicle 2: ..."): no second prefix.
            raise MissionError(f"{failure}: {'; '.join(bad.values())}")

    async def stand_down(self, sysids: list[int] | None = None) -> dict[int, str]:
        """After a failed or aborted start: a vehicle still on the ground is disarmed where it is (no
        RTL, no takeoff: its battery stays as it was); those in the air come home on their cluster-RTL
        layers. Returns sysid -> what could not be done."""
        ids = list(self.plan.sysids if sysids is None else sysids)
        problems: dict[int, str] = {}

        async def settle(s: int) -> bool:
            """True if the vehicle is on the ground and disarmed now."""
            v = self.gcs.state.vehicle(s)
            if v is None or v.in_air:
                return False
            if v.armed:
                try:
                    await self.gcs.disarm(s)
                except GcsError as exc:  # PX4 refuses "not landed": it has left the ground, bring it home
                    problems[s] = str(exc)
                    return False
            if v.mode == "MISSION":
                # Switched there before the start failed: out of it, so that arming it later (from a
                # radio, say) does not launch the mission that was not started.
                try:
                    await self.gcs.set_mode(s, "HOLD")
                except GcsError as exc:
                    log.warning("vehicle %d: left in Mission mode on the ground (%s)", s, exc)
            return True

        grounded = await asyncio.gather(*(settle(s) for s in ids))
        flying = [s for s, down in zip(ids, grounded, strict=True) if not down]
        if flying:
            for s, out in (await self.gcs.cluster_rtl(flying, min_alt_m=self.safe_return_alt_m)).items():
                if out.ok:
                    problems.pop(s, None)
                else:
                    problems[s] = out.error or "return refused"
        return problems

    def _current_item(self, sysid: int) -> int | None:
        """The vehicle's current item of the mission uploaded here, or None while MISSION_CURRENT still
        describes the mission before it (PX4 reports the old one for a moment after an upload)."""
        wp = self._item_to_wp.get(sysid)
        v = self.gcs.vehicle(sysid)
        if wp is None or v.mission_total != len(wp) or not 0 <= v.mission_seq < len(wp):
            return None
        return v.mission_seq

    def _vehicle_time_s(self, sysid: int) -> float:
        """The vehicle's own clock (time since boot of its last position): the watchdog's time bounds
        hold in flight time even when a simulator runs slower than its nominal speed-up."""
        boot_ms = self.gcs.vehicle(sysid).local_time_boot_ms
        return boot_ms / 1000.0 if boot_ms > 0 else self.mission_time_s()

    async def _accepted_by_autopilot(self, sysid: int, count: int, timeout_s: float = 10.0) -> None:
        """PX4 acknowledges an upload before its feasibility check; the verdict is MISSION_CURRENT's
        mission_state (NO_MISSION: refused). Wait for it, and say why if it was refused."""
        since = self.gcs.now()
        deadline = since + timeout_s
        while self.gcs.now() < deadline:
            v = self.gcs.vehicle(sysid)
            if v.mission_total == count and v.mission_state != M.MISSION_STATE_NO_MISSION:  # 0: not reported
                return
            await asyncio.sleep(0.1)
        v = self.gcs.vehicle(sysid)
        said = [str(text).strip() for t, _sev, text in v.statustext if t >= since]
        why = next((t for t in reversed(said) if "rejected" in t.lower() or "violation" in t.lower()), None)
        raise MissionError(f"vehicle {sysid}: the autopilot did not accept the uploaded mission"
                           + (f": {why}" if why else f" (mission state {v.mission_state}, {v.mission_total} items)"))

    def _fence_report(self, sysid: int) -> str | None:
        """What the autopilot said about the geofence since the run started: a breach ("Geofence:
        approaching or outside geofence", "... maximum altitude above Home") or a fence it dropped as
        invalid ("Geofence invalid, doesn't contain Home position"): either way the mission's fence
        no longer protects the vehicle."""
        for t, _sev, text in self.gcs.vehicle(sysid).statustext:
            said = str(text).lower()
            # "Geofence violation for waypoint N" is the feasibility check on a mission, not a breach
            if t >= self._t0 and said.startswith("geofence") and not said.startswith("geofence violation"):
                return str(text).strip()
        return None

    async def _recall(self, alarm: Alarm) -> None:
        """Stop the vehicle where it is, then bring it home on its own layer."""
        log.warning("mission watchdog: %s", alarm.message)
        if self.on_alert is not None:
            self.on_alert(alarm)
        s = alarm.sysid
        with contextlib.suppress(GcsError):
            await self.gcs.hold(s)
        with contextlib.suppress(GcsError):
            await self.gcs.rtl(s)  # RTL_RETURN_ALT is this vehicle's layer (set in preflight)

    async def _watch_legs(self, legs: list[VehicleLeg]) -> RunOutcome:
        outcome = RunOutcome()
        total_wp = sum(len(leg.waypoints_ne) for leg in self.plan.legs)
        active = {leg.sysid: leg for leg in legs if self.resume_from.get(leg.sysid, 0) < len(leg.waypoints_ne)}
        outcome.completed = [leg.sysid for leg in legs if leg.sysid not in active]
        loop = asyncio.get_running_loop()
        last_move = {s: loop.time() for s in active}
        while active:
            await asyncio.sleep(0.2)
            for s, leg in list(active.items()):
                v = self.gcs.vehicle(s)
                wp = self._item_to_wp[s]
                breach = self._fence_report(s)
                seq = self._current_item(s)
                if v.mode == "MISSION" or breach:
                    with contextlib.suppress(GcsError):
                        alarm = self.watchdog.update(s, self._vehicle_time_s(s), -1 if seq is None else seq,
                                                     self._position(s), fence_breach=breach)
                        if alarm is not None:
                            await self._recall(alarm)
                            raise MissionError(f"{alarm.message}; it was stopped and sent home")
                if seq is not None and self._on_item.get(s, (None,))[0] != seq:
                    self._on_item[s] = (seq, self.gcs.now())
                if v.mode == "MISSION" and seq is not None:
                    done_wp = max(wp[seq], 0)  # the waypoint it flies towards: those before are done
                    if done_wp > self.reached.get(s, 0):
                        self.reached[s] = done_wp
                        last_move[s] = loop.time()
                if self.reached.get(s, 0) >= len(leg.waypoints_ne) or (
                        v.mode in ("RTL", "LAND") and seq is not None and seq >= len(wp) - 1):
                    self.reached[s] = len(leg.waypoints_ne)
                    outcome.completed.append(s)
                    self.watchdog.forget(s)
                    del active[s]
                elif v.mode == "EMERGENCY" or (self.gcs.now() - v.last_heard_s) > 10.0:
                    silent = self.gcs.now() - v.last_heard_s
                    outcome.lost[s] = f"vehicle {s} lost (mode {v.mode}, last heard {silent:.0f} s ago)"
                    del active[s]
                elif v.mode not in ("MISSION", "TAKEOFF") and loop.time() - last_move[s] > 30.0 / self.time_scale + 5:
                    outcome.lost[s] = f"vehicle {s} left the mission (mode {v.mode})"
                    del active[s]
            done = sum(self.reached.get(leg.sysid, 0) for leg in self.plan.legs)
            self.recorder.progress(done / max(total_wp, 1), {str(k): v for k, v in self.reached.items()})
        return outcome

    def _build_fence(self) -> None:
        self.setup.build_fence({s: self._position(s) for s in self.plan.sysids})
        self.watchdog.fence_ne = self.setup.fence_ne

    def _settings(self) -> dict[str, str | None]:
        return {"phase": self.phase, "period": self.period}

    async def _fly_legs(self) -> RunOutcome:
        """Each vehicle gets its fence and parameters, then its mission, on its own (a slow link holds
        up only its own chain); every mission is uploaded and accepted before any vehicle arms, so a
        vehicle that refuses its mission (or whose link gives up) fails the start with all of them on
        the ground."""
        self._build_fence()
        legs = [leg for leg in self.plan.legs if self.resume_from.get(leg.sysid, 0) < len(leg.waypoints_ne)]
        to_fly = {leg.sysid for leg in legs}

        async def ready(leg: VehicleLeg) -> None:
            await self.setup.prepare_vehicle(leg, self._settings())
            if leg.sysid in to_fly:
                await self._upload(leg)

        await self._each(self.plan.legs, ready, "could not start the mission")
        self._log_stage("fences, parameters and missions on every vehicle")
        await self._each(legs, self._start, "could not start the mission")
        self._log_stage("vehicles armed and in Mission mode")
        if self.on_flying:
            self.on_flying()
        outcome = await self._watch_legs(legs)
        if self.plan.kind in ("dust_monitoring", "water_sampling"):
            await self._recover_readings(legs)
        return outcome

    async def _recover_readings(self, legs: list[VehicleLeg]) -> None:
        """What the link lost of the payload's readings, from each payload's onboard log, all at once."""
        await asyncio.gather(*(self._recover_vehicle(leg) for leg in legs if leg.sysid in self._origins))

    async def _recover_vehicle(self, leg: VehicleLeg) -> None:
        s, origin = leg.sysid, self._origins[leg.sysid]
        if self.plan.kind == "dust_monitoring" and not self._live_pm25.get(s, LiveReadings()).times:
            return  # no survey span to fill
        if self.plan.kind == "water_sampling" and all((s, site) in self._sampled for site in leg.site_ids):
            return  # every site of the leg is stored already
        heard = self._payload_clock.get(s, LiveReadings()).times
        readings = await fetch_flight_log(self.gcs, s, PAYLOAD, heard=set(heard))
        if self.plan.kind == "dust_monitoring":
            on_path = work_path_test(leg.waypoints_ne, leg.work_alt_m, (float(origin[0]), float(origin[1])))
            found = missing_pm25(readings, self._live_pm25[s], on_path)
            for t, r in found:
                self.recorder.sample(SampleRecord(s, t, "PM25", float(r.value), *map(float, origin + r.ned)))
        else:
            sites = {int(k): (float(p[0]), float(p[1])) for k, p in self.plan.extra.get("sites", {}).items()}
            sampled = {site for v, site in self._sampled if v == s}
            found = missing_water_samples(readings, set(leg.site_ids), sampled, sites, (origin[0], origin[1]))
            clock = self._payload_clock.get(s, LiveReadings())
            for sample in found:
                t = clock.mission_time(sample.boot_ms)
                t = self.mission_time_s() if t is None else t
                where = origin + np.asarray(sample.ned)
                for name, value in sample.values.items():
                    self.recorder.sample(SampleRecord(s, t, name, float(value), *map(float, where),
                                                      site_id=sample.site))
                self._sampled.add((s, sample.site))
        log.info("vehicle %d: %d %s the link lost taken from the payload's log", s, len(found),
                 "readings" if self.plan.kind == "dust_monitoring" else "water samples")

    def _log_stage(self, stage: str) -> None:
        """How long the start has taken so far: on a lossy link, which step holds the first setpoint up."""
        log.info("mission start: %s after %.2f s", stage, self.gcs.now() - self._t0)

    # -- patrol (formation flight) -------------------------------------------------------------------
    async def _arm_for_takeoff(self, leg: VehicleLeg) -> None:
        v = self.gcs.vehicle(leg.sysid)
        if not v.armed and v.mode != "HOLD":  # as arm_and_takeoff: never arm in Mission mode
            await self.gcs.set_mode(leg.sysid, "HOLD")
        await self.gcs.arm(leg.sysid)

    def _route_reference(self, route: np.ndarray, alt_m: float, speed: float, start_s: float, wait_s: float):
        seg = np.diff(route, axis=0)
        seg_len = np.linalg.norm(seg, axis=1)
        keep = seg_len > 1e-6
        seg, seg_len, pts = seg[keep], seg_len[keep], route[:-1][keep]
        cum = np.concatenate([[0.0], np.cumsum(seg_len)])
        total = float(cum[-1])

        def at(t: float) -> Leader:
            s = min(start_s + speed * max(t - wait_s, 0.0), total)
            k = int(min(np.searchsorted(cum, s, side="right") - 1, len(seg) - 1))
            direction = seg[k] / seg_len[k]
            p = pts[k] + direction * (s - cum[k])
            moving = wait_s <= t and s < total
            vel = np.append(direction * speed, 0.0) if moving else np.zeros(3)
            return Leader(np.append(p, -alt_m), vel, math.atan2(direction[1], direction[0]))

        return at, total

    async def _fly_patrol(self) -> RunOutcome:
        ids = self.plan.sysids
        extra = self.plan.extra
        alt = self.plan.legs[0].work_alt_m
        speed = self.plan.legs[0].speed_mps
        self._build_fence()
        await self.setup.prepare(self.plan.legs, self._settings())
        airborne = [s for s in ids if self.gcs.vehicle(s).in_air]
        grounded = [leg for leg in self.plan.legs if leg.sysid not in airborne]
        # Every vehicle armed before any takes off: one that refuses fails the start on the ground.
        # arm_and_takeoff re-arms one that PX4 disarmed meanwhile (COM_DISARM_PRFLT); re-arming an
        # armed vehicle is accepted and changes nothing.
        self._log_stage("fences and parameters set")
        await self._each(grounded, self._arm_for_takeoff, "arming failed")
        self._log_stage("vehicles armed")
        await self._each(grounded, lambda leg: self.gcs.arm_and_takeoff(leg.sysid, leg.transit_alt_m),
                         "takeoff failed")
        self._log_stage("takeoffs accepted")
        if self.on_flying:
            self.on_flying()
        loop = asyncio.get_running_loop()
        # Vehicles already flying (e.g. still returning from the last mission) are taken over as
        # they are: the formation's reference brings them to the patrol altitude.
        took_off = [s for s in ids if s not in airborne]
        deadline = loop.time() + 60.0 / self.time_scale + 20.0
        retried: dict[int, int] = {}
        while not all(self.gcs.vehicle(s).relative_alt_m > alt - 2.0 for s in took_off):
            if loop.time() > deadline:
                raise MissionError("patrol: the vehicles did not reach their altitude in time")
            for s in took_off:
                v = self.gcs.vehicle(s)
                if v.mode == "TAKEOFF" and not v.armed and not v.in_air and retried.get(s, 0) < 2:
                    # Its takeoff was accepted, then PX4 disarmed it on the ground (COM_DISARM_PRFLT counts
                    # from its arm, which waited for the slowest vehicle's): arm and take off again.
                    retried[s] = retried.get(s, 0) + 1
                    log.warning("vehicle %d: disarmed on the ground after its takeoff was accepted: again", s)
                    with contextlib.suppress(GcsError):
                        await self.gcs.arm_and_takeoff(s, self.plan.leg(s).transit_alt_m)
            await asyncio.sleep(0.1)
        route = np.asarray(self.plan.route_ne, dtype=float)
        formation = formation_for(extra["formation"], len(ids), extra["spacing_m"])
        pos = np.array([self._fleet_pos(s) for s in ids])
        join_s = float(np.max(np.linalg.norm(pos[:, :2] - route[0], axis=1))) / speed + 5.0
        done_m = float(self.resume_from.get(0, 0))
        reference, total_m = self._route_reference(route, alt, speed, done_m, join_s)
        limits = Limits(along_track_min_mps=None, speed_max_mps=max(1.5 * speed, speed + 3.0))
        # 1.5 m radius per UAV: the safety filter keeps at least ~3 m between airframes.
        self._flight = FormationFlight(self.gcs, ids, FormationPlan(formation, reference, limits=limits,
                                                                    obstacles=self.obstacles,
                                                                    vehicle_radius_m=PATROL_RADIUS_M,
                                                                    avoidance=extra.get("avoidance", "filter")),
                                       self.frame, time_scale=self.time_scale)
        duration_s = (join_s + (total_m - done_m) / speed + 5.0) / self.time_scale

        async def track() -> None:
            t0 = loop.time()
            while True:
                now = self.mission_time_s()
                for s in ids:
                    with contextlib.suppress(GcsError):
                        p = self._fleet_pos(s)
                        if np.all(np.isfinite(p)):
                            self.recorder.sample(SampleRecord(s, now, "TRACK", 0.0, *map(float, p)))
                for icao, tr in list(self.gcs.state.adsb.items()):
                    p = np.atleast_1d(self.frame.ned(tr.lat_deg, tr.lon_deg, tr.alt_m))
                    self.recorder.sample(SampleRecord(int(icao), now, "INTRUDER", float(tr.speed_mps), *map(float, p)))
                t_mission = (loop.time() - t0) * self.time_scale
                s_now = min(done_m + speed * max(t_mission - join_s, 0.0), total_m)
                self.recorder.progress(s_now / max(total_m, 1e-9), {"0": int(s_now)})
                await asyncio.sleep(TRACK_PERIOD_S / self.time_scale)

        tracker = asyncio.create_task(track())
        try:
            stats = await self._flight.run(duration_s)
        finally:
            tracker.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await tracker
        self.recorder.progress(1.0, {"0": int(total_m)})
        await self._flight.disengage()
        await self.gcs.cluster_rtl(ids, min_alt_m=self.safe_return_alt_m)
        out = RunOutcome(completed=[s for s in ids if s not in stats.dropped])
        out.lost = {s: f"vehicle {s} dropped out of the formation" for s in stats.dropped}
        return out

    # -- entry points -------------------------------------------------------------------------------
    async def run(self) -> RunOutcome:
        self._unsubscribe = self.gcs.subscribe(self._on_message, all_components=True)
        try:
            if self.plan.kind == "patrol":
                return await self._fly_patrol()
            return await self._fly_legs()
        finally:
            if self._unsubscribe:
                self._unsubscribe()

    async def restore(self, sysids: list[int], timeout_s: float) -> dict[int, str]:
        """After the vehicles have landed: clear their fences, put back the parameters the mission set."""
        return await self.setup.restore(sysids, timeout_s)

    async def abort(self) -> None:
        """Bring the cluster home on its altitude layers, disarm those still on the ground (the caller
        cancels run())."""
        if self._flight is not None:
            self._flight.stop()
            with contextlib.suppress(GcsError):
                await self._flight.disengage()
        await self.stand_down()
