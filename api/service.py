"""The service behind the HTTP layer: the GCS connection, missions in flight, persistence, audit.

One asyncio loop runs the GroundControl, every mission task and the HTTP handlers. Database
writes are small and batched (samples are flushed twice a second), so they run inline.
A restart marks whatever was in flight as interrupted; `resume` picks each vehicle up at the last
waypoint it reached, with every sample already stored kept.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import time
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass, field

from sqlalchemy import func, select

from gcs.errors import GcsError
from gcs.frames import FleetFrame
from gcs.ground_control import GroundControl
from gcs.obstacle_map import load_geojson
from gcs.parameters import AUTOPILOT
from mission import geo
from mission.errors import MissionError, MissionValidationError
from mission.evaluate import Evaluation, evaluate_mission
from mission.executor import MissionExecutor
from mission.plan import MissionPlan
from mission.planner import FleetView, MissionLimits, plan_mission
from mission.preflight import PAYLOAD, restore_vehicles
from mission.spec import DustSpec, PatrolSpec, WaterSpec

from .auth import Principal, authenticate, hash_token, revoke_officer
from .db import (
    Artifact,
    AuditEntry,
    Mission,
    MissionResult,
    ParamOriginal,
    Sample,
    make_engine,
    session_factory,
    utcnow,
)
from .errors import ServiceError
from .fleet_commands import fleet_command
from .metrics import Metrics
from .mission_reads import MissionReads, dust_survey_of, mission_or_404, sample_arrays
from .records import DbJournal, DbRecorder, json_safe, warm_up
from .workers import Worker, portable_view, warm_up_planner

log = logging.getLogger("api")
ACTIVE = ("queued", "planning", "flying", "evaluating")
FLUSH_PERIOD_S = 0.5
# A revoked token keeps working at most this long when another process (`uavcluster officer revoke`)
# revoked it; a revocation through this service clears the cache at once.
TOKEN_CACHE_S = 0.5
FLEET_ACTIONS = ("arm", "disarm", "takeoff", "land", "rtl", "hold", "formation")
PARAM_LIST_POLL_S = 2.0  # how often newly heard vehicles are looked for, to fetch their parameter lists
PARAM_LISTS_AT_ONCE = 8  # a large fleet's lists are fetched a few at a time, not all in one burst
RESTORE_SETTLE_S = 0.5  # longer than a datagram stays on a radio link
RESTORE_WAIT_S = 1800.0  # how long after a mission the service waits for its vehicles to land


@dataclass
class ServiceSettings:
    db_url: str = "sqlite:///uavcluster.db"
    gcs_urls: list[str] = field(default_factory=lambda: ["udpin://0.0.0.0:14550"])
    time_scale: float = 1.0  # vehicle seconds per wall second (the emulator's --speedup)
    origin: tuple[float, float, float] | None = None  # fleet frame; default: home of the lowest sysid
    limits: MissionLimits = field(default_factory=MissionLimits)
    obstacle_map: dict | None = None  # GeoJSON FeatureCollection (gcs.obstacle_map), checked and avoided
    geofence: dict | None = None  # GeoJSON Polygon (lon/lat): every mission stays inside it
    signing_key: bytes | None = None  # MAVLink 2 key (gcs.signing): sent frames signed, only signed ones believed
    allowed_vehicles: frozenset[int] | None = None  # system ids that may become vehicles (None: 1-254)


@dataclass
class RunningMission:
    mission_id: int
    sysids: list[int]
    recorder: DbRecorder
    executor: MissionExecutor
    task: asyncio.Task | None = None


class Service:
    def __init__(self, settings: ServiceSettings, gcs: GroundControl | None = None):
        self.settings = settings
        self.engine = make_engine(settings.db_url)
        self.sessions = session_factory(self.engine)
        self.gcs = gcs or GroundControl(allowed_vehicles=settings.allowed_vehicles)
        self.metrics = Metrics()
        self.metrics.track_mavlink(self.gcs)
        # A new system id, a forged sender or a moved vehicle is the officer's business too.
        self.gcs.trust.alert_listeners.append(lambda sysid, kind, message: self.alert(None, sysid, kind, message))
        self.running: dict[int, RunningMission] = {}
        self.formations: dict[int, asyncio.Task] = {}  # sysid -> ad-hoc formation flight
        self._frame: FleetFrame | None = None
        self._limits: MissionLimits | None = None
        self._evaluator = Worker("evaluation")
        self.reads = MissionReads(self.sessions, self._off_loop)
        self._planner = Worker("planning")
        self._submitting = asyncio.Lock()  # one plan at a time: two must not pick the same idle vehicles
        self._principals: dict[str, tuple[float, Principal]] = {}  # token hash -> (expiry, principal)
        self._flusher: asyncio.Task | None = None
        self._param_lists: asyncio.Task | None = None
        self.alerts: deque[dict] = deque(maxlen=1000)  # watchdog alarms, newest last; `seq` orders them
        self._alert_seq = 0
        self._restores: dict[int, asyncio.Task] = {}  # sysid -> putting its fence and parameters back
        self._restoring: dict[int, MissionExecutor] = {}  # sysid -> the mission whose restore that is

    # -- lifecycle ---------------------------------------------------------------------------------
    async def start(self) -> None:
        self.recover()
        self.gcs.params.store = DbJournal(self.sessions)
        with self.sessions() as s:
            self.gcs.params.load_journal((r.sysid, r.component, r.name, r.value, r.param_type)
                                         for r in s.scalars(select(ParamOriginal)).all())
        for k, url in enumerate(self.settings.gcs_urls):
            await self.gcs.connect(url, name=f"link{k}", signing_key=self.settings.signing_key)
        for sysid in self.gcs.params.journaled_vehicles():  # a previous process left them changed
            self._restores[sysid] = asyncio.create_task(self._restore_vehicle(None, sysid, None))
        self._flusher = asyncio.create_task(self._flush_loop())
        self._param_lists = asyncio.create_task(self._fetch_param_lists())
        # Start the workers now: spawning them imports numpy, scipy, shapely and matplotlib (seconds of
        # CPU), better before the first mission than in the middle of the traffic.
        await asyncio.gather(self._evaluator.run(warm_up), self._planner.run(warm_up_planner))

    async def stop(self) -> None:
        for task in list(self._restores.values()):
            task.cancel()
        for run in list(self.running.values()):
            if run.task:
                run.task.cancel()
        for run in list(self.running.values()):
            if run.task:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await run.task
        for task in (self._flusher, self._param_lists):
            if task:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        self.flush()
        await self.gcs.close()
        self._evaluator.shutdown()
        self._planner.shutdown()
        self.engine.dispose()

    def recover(self) -> int:
        """Missions the previous process left in flight are interrupted (their samples are kept)."""
        with self.sessions() as s:
            stale = s.scalars(select(Mission).where(Mission.status.in_(ACTIVE))).all()
            for m in stale:
                m.message = f"the service stopped while the mission was {m.status}; resume or abort it"
                m.status = "interrupted"
            s.commit()
            return len(stale)

    # -- fleet -------------------------------------------------------------------------------------
    def busy(self) -> dict[int, int]:
        out = {s: run.mission_id for run in self.running.values() for s in run.sysids}
        out.update({s: 0 for s in self.formations})
        return out

    def fleet_view(self) -> FleetView:
        return FleetView({v.sysid: v for v in self.gcs.vehicles()}, self.busy(), self.gcs.now())

    def frame(self) -> FleetFrame:
        if self._frame is None:
            if self.settings.origin is not None:
                self._frame = FleetFrame(*self.settings.origin)
            else:
                homed = [v for v in self.gcs.vehicles() if not math.isnan(v.home_lat_deg)]
                if not homed:
                    raise ServiceError(503, "no vehicle has reported a home position yet: the fleet frame is unknown")
                self._frame = FleetFrame.at_home_of(min(homed, key=lambda v: v.sysid))
        return self._frame

    def limits(self) -> MissionLimits:
        """The configured limits with the obstacle map in the fleet frame (known once the frame is)."""
        if self._limits is None:
            obstacles = None
            if self.settings.obstacle_map:
                obstacles = load_geojson(self.settings.obstacle_map, self.frame())
            fence = geo.area_to_local(self.settings.geofence, self.frame()) if self.settings.geofence else None
            self._limits = dataclasses.replace(self.settings.limits, obstacles=obstacles, fence_ne=fence)
        return self._limits

    def safe_return_alt_m(self) -> float:
        """Above the tallest mapped obstacle (its height_m) by 5 m: an unplanned RTL flies straight home."""
        heights = [float(f.get("properties", {}).get("height_m") or 0.0)
                   for f in (self.settings.obstacle_map or {}).get("features", [])]
        return max(heights, default=-5.0) + 5.0

    def vehicle_snapshot(self, sysid: int) -> dict:
        v = self.gcs.state.vehicle(sysid)
        if v is None:
            known = ", ".join(str(s) for s in sorted(x.sysid for x in self.gcs.vehicles())) or "none"
            raise ServiceError(404, f"unknown vehicle {sysid} (known: {known})")
        snap = json_safe(v.snapshot())
        snap["last_heard_age_s"] = round(self.gcs.now() - v.last_heard_s, 3)
        snap["mission_id"] = self.busy().get(sysid)
        snap["messages"] = [{"time_s": round(t, 3), "severity": int(sev), "text": str(text)}
                            for t, sev, text in list(v.statustext)[-5:]]
        return snap

    def vehicles(self) -> list[dict]:
        return [self.vehicle_snapshot(v.sysid) for v in sorted(self.gcs.vehicles(), key=lambda v: v.sysid)]

    def authenticate(self, authorization: str | None) -> Principal:
        """Bearer token -> officer, cached for TOKEN_CACHE_S (a database lookup per request costs more than
        the request); a revoked token stops working within that time."""
        key = hash_token(authorization or "")
        hit = self._principals.get(key)
        now = time.monotonic()
        if hit is not None and hit[0] > now:
            return hit[1]
        with self.sessions() as s:
            who = authenticate(s, authorization)
        if len(self._principals) > 10_000:
            self._principals.clear()
        self._principals[key] = (now + TOKEN_CACHE_S, who)
        return who

    def revoke(self, name: str) -> bool:
        """Revoke an officer's token now: its cached sessions go too, and its open WebSockets close at
        their next check."""
        with self.sessions() as s:
            found = revoke_officer(s, name)
        self._principals = {k: v for k, v in self._principals.items() if v[1].name != name}
        return found

    # -- audit -------------------------------------------------------------------------------------
    def audit(self, who: Principal | str, action: str, target: str, detail: dict, outcome: str) -> None:
        with self.sessions() as s:
            s.add(AuditEntry(officer=who if isinstance(who, str) else who.name, action=action, target=target,
                             detail=json_safe(detail), outcome=outcome))
            s.commit()

    # -- missions ----------------------------------------------------------------------------------
    async def submit(self, spec: PatrolSpec | DustSpec | WaterSpec, who: Principal, submitted_at: float) -> dict:
        async with self._submitting:
            return await self._submit(spec, who, submitted_at)

    async def _submit(self, spec: PatrolSpec | DustSpec | WaterSpec, who: Principal, submitted_at: float) -> dict:
        body = spec.model_dump(mode="json")
        try:
            if isinstance(spec, DustSpec) and spec.compare_with is not None:
                self._check_comparable(spec.compare_with)
            # in the planning worker: a large area takes seconds, which would stall the GCS loop
            plan = await self._planner.run(plan_mission, spec, portable_view(self.fleet_view()), self.frame(),
                                           self.limits())
        except MissionValidationError as exc:
            self.audit(who, "mission.create", spec.type, body, f"rejected: {exc}")
            self.metrics.missions_rejected.inc()
            raise ServiceError(422, str(exc)) from exc
        with self.sessions() as s:
            m = Mission(kind=spec.type, owner=who.name, status="queued", spec=body, plan=plan.to_dict(),
                        vehicle_progress={})
            s.add(m)
            s.commit()
            mission_id = m.id
        self.audit(who, "mission.create", f"mission/{mission_id}", body, "accepted")
        self.metrics.missions_created.labels(spec.type).inc()
        self._launch(mission_id, plan, spec, resume_from=None, submitted_at=submitted_at)
        return self.reads.mission_dict(mission_id)

    def _check_comparable(self, before_id: int) -> None:
        with self.sessions() as s:
            m = s.get(Mission, before_id)
            if m is None:
                raise MissionValidationError(f"compare_with: no mission {before_id}")
            if m.kind != "dust_monitoring" or m.spec.get("phase") != "before":
                raise MissionValidationError(f"compare_with: mission {before_id} is not a 'before' dust survey")

    def _launch(self, mission_id: int, plan: MissionPlan, spec, resume_from: dict | None,
                submitted_at: float) -> None:
        owner_fences = {}
        stopped: list[asyncio.Task] = []
        for sysid in plan.sysids:  # a vehicle taken by this mission: its last mission's restore stops here
            pending = self._restores.pop(sysid, None)
            last = self._restoring.pop(sysid, None)
            if pending is not None:
                pending.cancel()
                stopped.append(pending)
                # The vehicle may still carry the last mission's fence: its owner's fence is the one
                # the last mission kept, to be put back when this mission is over.
                if last is not None and sysid in last.setup.owner_fences:
                    owner_fences[sysid] = last.setup.owner_fences[sysid]
        recorder = DbRecorder(mission_id)
        loop = asyncio.get_running_loop()

        def on_flying() -> None:
            self._set_status(mission_id, "flying", started=True, first_setpoint_ms=(loop.time() - submitted_at) * 1e3)

        with self.sessions() as s:
            last = s.scalar(select(func.max(Sample.time_s)).where(Sample.mission_id == mission_id))
            sampled = s.execute(select(Sample.vehicle_id, Sample.site_id).distinct()
                                .where(Sample.mission_id == mission_id, Sample.site_id.is_not(None))).all()
        executor = MissionExecutor(self.gcs, plan, recorder, time_scale=self.settings.time_scale,
                                   time_offset_s=0.0 if last is None else float(last) + 1.0,
                                   phase=getattr(spec, "phase", None), period=getattr(spec, "period", None),
                                   resume_from=resume_from, on_flying=on_flying, obstacles=self.limits().obstacles,
                                   safe_return_alt_m=self.safe_return_alt_m(),
                                   on_alert=lambda alarm: self.alert(mission_id, alarm.sysid, alarm.kind,
                                                                     alarm.message),
                                   sampled_sites=[(int(v), int(site)) for v, site in sampled])
        executor.setup.owner_fences.update(owner_fences)
        run = RunningMission(mission_id, plan.sysids, recorder, executor)
        self.running[mission_id] = run
        run.task = asyncio.create_task(self._run(run, plan, stopped))

    async def _run(self, run: RunningMission, plan: MissionPlan, stopped_restores: list[asyncio.Task]) -> None:
        mid = run.mission_id
        try:
            self._set_status(mid, "planning")
            if stopped_restores:
                # A stopped restore may have had parameter writes on their way: let them land before
                # this mission writes the same names, or a late one could undo this mission's value.
                await asyncio.wait(stopped_restores)
                await asyncio.sleep(RESTORE_SETTLE_S)
            outcome = await run.executor.run()
            self.flush()
            if not outcome.completed:
                raise MissionError("; ".join(outcome.lost.values()) or "no vehicle completed its work")
            self._set_status(mid, "evaluating", progress=1.0)
            evaluation = await self._evaluate(mid, plan)
            self._store_result(mid, evaluation)
            note = "" if not outcome.lost else "partial: " + "; ".join(outcome.lost.values())
            self._set_status(mid, "done", message=note, finished=True)
            self.metrics.missions_finished.labels(plan.kind, "done").inc()
        except asyncio.CancelledError:
            self.flush()
            raise
        except (MissionError, GcsError, ValueError) as exc:
            log.warning("mission %s failed: %s", mid, exc)
            self.flush()
            self._set_status(mid, "failed", message=str(exc), finished=True)
            self.metrics.missions_finished.labels(plan.kind, "failed").inc()
            with contextlib.suppress(GcsError):  # airborne ones home, the others disarmed where they stand
                await run.executor.stand_down()
        except Exception as exc:  # a bug: keep the service up, say so in the mission
            log.exception("mission %s crashed", mid)
            self.flush()
            self._set_status(mid, "failed", message=f"internal error: {exc!r}", finished=True)
        finally:
            self.running.pop(mid, None)
            for sysid in run.sysids:
                task = asyncio.create_task(self._restore_vehicle(mid, sysid, run.executor))
                self._restores[sysid] = task
                self._restoring[sysid] = run.executor
                task.add_done_callback(self._restore_done)

    def _restore_done(self, task: asyncio.Task) -> None:
        for sysid, t in list(self._restores.items()):
            if t is task:
                del self._restores[sysid]
                self._restoring.pop(sysid, None)

    async def _restore_vehicle(self, mission_id: int | None, sysid: int, executor: MissionExecutor | None) -> None:
        """Once the vehicle is down: its fence and parameters as they were before the mission
        (cancelled if another mission takes the vehicle first: that mission's own restore does it)."""
        try:
            if executor is not None:
                problems = await executor.restore([sysid], RESTORE_WAIT_S)
            else:
                problems = await restore_vehicles(self.gcs, [sysid], RESTORE_WAIT_S)
        except GcsError as exc:
            problems = {sysid: str(exc)}
        for s, why in problems.items():
            self.alert(mission_id, s, "restore", f"vehicle {s}: {why}")

    def alert(self, mission_id: int | None, sysid: int, kind: str, message: str) -> None:
        """An alarm the officer must see: logged, kept for the WebSocket."""
        self._alert_seq += 1
        entry = {"seq": self._alert_seq, "time": utcnow().isoformat(), "mission_id": mission_id,
                 "vehicle": sysid, "kind": kind, "message": message}
        self.alerts.append(entry)
        log.warning("alert (mission %s): %s", mission_id, message)

    def alerts_since(self, seq: int) -> list[dict]:
        return [a for a in self.alerts if a["seq"] > seq]

    async def _off_loop(self, fn, *args):
        """Run pure evaluation in its worker process: map fitting and PNG rendering take hundreds of
        milliseconds, which on the event loop would stall the GCS and every request."""
        return await self._evaluator.run(fn, *args)

    async def _evaluate(self, mission_id: int, plan: MissionPlan) -> Evaluation:
        with self.sessions() as s:
            m = s.get(Mission, mission_id)
            spec = dict(m.spec)
            samples = sample_arrays(s, mission_id)
            before = None
            if m.kind == "dust_monitoring" and spec.get("compare_with"):
                before = dust_survey_of(s, int(spec["compare_with"]))
        return await self._off_loop(evaluate_mission, plan, spec, samples, before)

    def _store_result(self, mission_id: int, ev: Evaluation) -> None:
        with self.sessions() as s:
            s.merge(MissionResult(mission_id=mission_id, result=json_safe(ev.result)))
            for name, (media_type, data) in ev.artifacts.items():
                s.merge(Artifact(mission_id=mission_id, name=name, media_type=media_type, data=data))
            s.commit()

    def _set_status(self, mission_id: int, status: str, message: str | None = None, progress: float | None = None,
                    started: bool = False, finished: bool = False, first_setpoint_ms: float | None = None) -> None:
        with self.sessions() as s:
            m = s.get(Mission, mission_id)
            if m is None:
                return
            m.status = status
            if message is not None:
                m.message = message
            if progress is not None:
                m.progress = progress
            if started and m.started_at is None:
                m.started_at = utcnow()
            if first_setpoint_ms is not None and m.first_setpoint_ms is None:
                m.first_setpoint_ms = round(first_setpoint_ms, 1)
            if finished:
                m.finished_at = utcnow()
            s.commit()

    def flush(self) -> None:
        """Write pending samples and progress of every running mission."""
        runs = list(self.running.values())
        if not runs:
            return
        with self.sessions() as s:
            for run in runs:
                rec = run.recorder
                batch, rec.pending = rec.pending, []
                s.add_all(Sample(mission_id=rec.mission_id, vehicle_id=r.vehicle_id, time_s=r.time_s, name=r.name,
                                 value=r.value, north_m=r.north_m, east_m=r.east_m, down_m=r.down_m,
                                 site_id=r.site_id) for r in batch)
                self.metrics.samples.inc(len(batch))
                m = s.get(Mission, rec.mission_id)
                if m is not None:
                    m.sample_count = (m.sample_count or 0) + len(batch)
                if m is not None and m.status in ACTIVE:
                    m.progress = rec.fraction
                    if rec.vehicle_progress:
                        m.vehicle_progress = dict(rec.vehicle_progress)
            s.commit()

    async def _fetch_param_lists(self) -> None:
        """Every vehicle's parameter lists (autopilot, payload) fetched once it is heard, as QGC does on
        connect: a mission's first parameter write then waits for one exchange, not a whole list
        streamed over a lossy link. A list that did not come whole is tried again."""
        fetching: dict[tuple[int, int], asyncio.Task] = {}
        while True:
            now = self.gcs.now()
            fetching = {key: task for key, task in fetching.items() if not task.done()}
            for v in self.gcs.vehicles():
                for component in (AUTOPILOT, PAYLOAD):
                    key = (v.sysid, component)
                    if (len(fetching) >= PARAM_LISTS_AT_ONCE or key in fetching or self.gcs.params.listed(*key)
                            or (component == PAYLOAD and not v.has_component(PAYLOAD, now))):
                        continue
                    fetching[key] = asyncio.create_task(self.gcs.params.fetch_list(*key))
            await asyncio.sleep(PARAM_LIST_POLL_S)

    async def _flush_loop(self) -> None:
        while True:
            await asyncio.sleep(FLUSH_PERIOD_S)
            try:
                self.flush()
            except Exception:  # the database hiccuped; the samples stay pending for the next flush
                log.exception("flush failed")

    async def abort(self, mission_id: int, who: Principal) -> dict:
        m = self.reads.mission_dict(mission_id)
        if m["status"] not in (*ACTIVE, "interrupted"):
            self.audit(who, "mission.abort", f"mission/{mission_id}", {}, f"refused: {m['status']}")
            raise ServiceError(409, f"mission {mission_id} is {m['status']}; only a queued, flying or interrupted "
                                    "mission can be aborted")
        run = self.running.get(mission_id)
        outcome = "aborted"
        if run is not None and run.task is not None:
            run.task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await run.task
            try:
                await run.executor.abort()
                outcome = "aborted; vehicles returning"
            except GcsError as exc:
                outcome = f"aborted; return failed: {exc}"
        self._set_status(mission_id, "aborted", message=f"aborted by {who.name}", finished=True)
        self.audit(who, "mission.abort", f"mission/{mission_id}", {}, outcome)
        return self.reads.mission_dict(mission_id)

    async def resume(self, mission_id: int, who: Principal, submitted_at: float) -> dict:
        with self.sessions() as s:
            m = mission_or_404(s, mission_id)
            if m.status != "interrupted":
                raise ServiceError(409, f"mission {mission_id} is {m.status}; only an interrupted mission resumes")
            plan = MissionPlan.from_dict(m.plan)
            spec_cls = {"patrol": PatrolSpec, "dust_monitoring": DustSpec, "water_sampling": WaterSpec}[m.kind]
            spec = spec_cls.model_validate(m.spec)
            progress = dict(m.vehicle_progress or {})
        view = self.fleet_view()
        problems = [f"vehicle {s_} is busy with mission {view.busy[s_]}" for s_ in plan.sysids if s_ in view.busy]
        problems += [f"vehicle {s_} is not connected" for s_ in plan.sysids if s_ not in view.vehicles]
        if problems:
            self.audit(who, "mission.resume", f"mission/{mission_id}", {}, "refused: " + "; ".join(problems))
            raise ServiceError(409, "cannot resume: " + "; ".join(problems))
        self._set_status(mission_id, "queued", message="resumed")
        self.audit(who, "mission.resume", f"mission/{mission_id}", {"from": progress}, "resumed")
        self._launch(mission_id, plan, spec, resume_from=progress, submitted_at=submitted_at)
        return self.reads.mission_dict(mission_id)

    # -- fleet commands ------------------------------------------------------------------------------
    async def fleet_command(self, action: str, sysids: Iterable[int], who: Principal, **params) -> dict[int, dict]:
        return await fleet_command(self, action, sysids, who, **params)
