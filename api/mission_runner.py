"""The missions' lifecycle: submitted, planned in a worker, flown, evaluated, stored; aborted or
resumed on the officer's word; each vehicle's fence and parameters put back once it is down.

One asyncio loop runs this, the GroundControl and the HTTP handlers. Database writes are small
and batched (samples are flushed twice a second), so they run inline. A restart marks whatever
was in flight as interrupted; `resume` picks each vehicle up at the last waypoint it reached, with
every sample already stored kept.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

from sqlalchemy import func, select

from gcs.errors import GcsError
from mission.errors import MissionError, MissionValidationError
from mission.evaluate import Evaluation, evaluate_mission
from mission.executor import MissionExecutor
from mission.plan import MissionPlan
from mission.planner import plan_mission
from mission.preflight import restore_vehicles
from mission.spec import DustSpec, PatrolSpec, WaterSpec

from .audit import AuditLog
from .auth import Principal
from .db import Artifact, Mission, MissionResult, Sample, utcnow
from .errors import Conflict, Rejected
from .mission_reads import MissionReads, dust_survey_of, mission_or_404, sample_arrays
from .records import DbRecorder, json_safe, warm_up
from .status import ACTIVE, MissionStatus
from .workers import Worker, portable_view, warm_up_planner

if TYPE_CHECKING:
    from .service import Service

log = logging.getLogger("api")
FLUSH_PERIOD_S = 0.5
RESTORE_SETTLE_S = 0.5  # longer than a datagram stays on a radio link
RESTORE_WAIT_S = 1800.0  # how long after a mission the service waits for its vehicles to land


@dataclass
class RunningMission:
    mission_id: int
    sysids: list[int]
    recorder: DbRecorder
    executor: MissionExecutor
    task: asyncio.Task | None = None


class MissionRunner:
    """fleet: the service's fleet state (frame, limits, the fleet view, alerts)."""

    def __init__(self, fleet: Service, audit: AuditLog, reads: MissionReads):
        self.fleet, self.audit, self.reads = fleet, audit, reads
        self.gcs, self.sessions, self.settings, self.metrics = fleet.gcs, fleet.sessions, fleet.settings, fleet.metrics
        self.running: dict[int, RunningMission] = {}
        self._evaluator = Worker("evaluation")
        self._planner = Worker("planning")
        self._submitting = asyncio.Lock()  # one plan at a time: two must not pick the same idle vehicles
        self._flusher: asyncio.Task | None = None
        self._restores: dict[int, asyncio.Task] = {}  # sysid -> putting its fence and parameters back
        self._restoring: dict[int, MissionExecutor] = {}  # sysid -> the mission whose restore that is

    async def start(self) -> None:
        """After the GCS links are up: vehicles a previous process left changed are restored, and the
        workers are started now (spawning them imports numpy, scipy, shapely and matplotlib, seconds
        of CPU: better before the first mission than in the middle of the traffic)."""
        for sysid in self.gcs.params.journaled_vehicles():
            self._restores[sysid] = asyncio.create_task(self._restore_vehicle(None, sysid, None))
        self._flusher = asyncio.create_task(self._flush_loop())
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
        if self._flusher:
            self._flusher.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._flusher
        self.flush()
        self._evaluator.shutdown()
        self._planner.shutdown()

    def busy_vehicles(self) -> dict[int, int]:
        """sysid -> the mission it flies."""
        return {s: run.mission_id for run in self.running.values() for s in run.sysids}

    def progress(self) -> dict[int, float]:
        """mission id -> fraction done, of the missions in flight."""
        return {mid: run.recorder.fraction for mid, run in self.running.items()}

    async def off_loop(self, fn, *args):
        """Run pure evaluation in its worker process: map fitting and PNG rendering take hundreds of
        milliseconds, which on the event loop would stall the GCS and every request."""
        return await self._evaluator.run(fn, *args)

    def recover(self) -> int:
        """Missions the previous process left in flight are interrupted (their samples are kept)."""
        with self.sessions() as s:
            stale = s.scalars(select(Mission).where(Mission.status.in_(ACTIVE))).all()
            for m in stale:
                m.message = f"the service stopped while the mission was {m.status}; resume or abort it"
                m.status = MissionStatus.INTERRUPTED
            s.commit()
            return len(stale)

    async def submit(self, spec: PatrolSpec | DustSpec | WaterSpec, who: Principal, submitted_at: float) -> dict:
        async with self._submitting:
            return await self._submit(spec, who, submitted_at)

    async def _submit(self, spec: PatrolSpec | DustSpec | WaterSpec, who: Principal, submitted_at: float) -> dict:
        body = spec.model_dump(mode="json")
        try:
            if isinstance(spec, DustSpec) and spec.compare_with is not None:
                self._check_comparable(spec.compare_with)
            # in the planning worker: a large area takes seconds, which would stall the GCS loop
            plan = await self._planner.run(plan_mission, spec, portable_view(self.fleet.fleet_view()),
                                           self.fleet.frame(), self.fleet.limits())
        except MissionValidationError as exc:
            self.audit.record(who, "mission.create", spec.type, body, f"rejected: {exc}")
            self.metrics.missions_rejected.inc()
            raise Rejected(str(exc)) from exc
        with self.sessions() as s:
            m = Mission(kind=spec.type, owner=who.name, status=MissionStatus.QUEUED, spec=body, plan=plan.to_dict(),
                        vehicle_progress={})
            s.add(m)
            s.commit()
            mission_id = m.id
        self.audit.record(who, "mission.create", f"mission/{mission_id}", body, "accepted")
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
            self._set_status(mission_id, MissionStatus.FLYING, started=True,
                             first_setpoint_ms=(loop.time() - submitted_at) * 1e3)

        with self.sessions() as s:
            last = s.scalar(select(func.max(Sample.time_s)).where(Sample.mission_id == mission_id))
            sampled = s.execute(select(Sample.vehicle_id, Sample.site_id).distinct()
                                .where(Sample.mission_id == mission_id, Sample.site_id.is_not(None))).all()
        executor = MissionExecutor(self.gcs, plan, recorder, time_scale=self.settings.time_scale,
                                   time_offset_s=0.0 if last is None else float(last) + 1.0,
                                   phase=getattr(spec, "phase", None), period=getattr(spec, "period", None),
                                   resume_from=resume_from, on_flying=on_flying,
                                   obstacles=self.fleet.limits().obstacles,
                                   safe_return_alt_m=self.fleet.safe_return_alt_m(),
                                   on_alert=lambda alarm: self.fleet.alert(mission_id, alarm.sysid, alarm.kind,
                                                                     alarm.message),
                                   sampled_sites=[(int(v), int(site)) for v, site in sampled])
        executor.setup.owner_fences.update(owner_fences)
        run = RunningMission(mission_id, plan.sysids, recorder, executor)
        self.running[mission_id] = run
        run.task = asyncio.create_task(self._run(run, plan, stopped))

    async def _run(self, run: RunningMission, plan: MissionPlan, stopped_restores: list[asyncio.Task]) -> None:
        mid = run.mission_id
        try:
            self._set_status(mid, MissionStatus.PLANNING)
            if stopped_restores:
                # A stopped restore may have had parameter writes on their way: let them land before
                # this mission writes the same names, or a late one could undo this mission's value.
                await asyncio.wait(stopped_restores)
                await asyncio.sleep(RESTORE_SETTLE_S)
            outcome = await run.executor.run()
            self.flush()
            if not outcome.completed:
                raise MissionError("; ".join(outcome.lost.values()) or "no vehicle completed its work")
            self._set_status(mid, MissionStatus.EVALUATING, progress=1.0)
            evaluation = await self._evaluate(mid, plan)
            self._store_result(mid, evaluation)
            note = "" if not outcome.lost else "partial: " + "; ".join(outcome.lost.values())
            self._set_status(mid, MissionStatus.DONE, message=note, finished=True)
            self.metrics.missions_finished.labels(plan.kind, MissionStatus.DONE).inc()
        except asyncio.CancelledError:
            self.flush()
            raise
        except (MissionError, GcsError, ValueError) as exc:
            log.warning("mission %s failed: %s", mid, exc)
            self.flush()
            self._set_status(mid, MissionStatus.FAILED, message=str(exc), finished=True)
            self.metrics.missions_finished.labels(plan.kind, MissionStatus.FAILED).inc()
            with contextlib.suppress(GcsError):  # airborne ones home, the others disarmed where they stand
                await run.executor.stand_down()
        except Exception as exc:  # a bug: keep the service up, say so in the mission
            log.exception("mission %s crashed", mid)
            self.flush()
            self._set_status(mid, MissionStatus.FAILED, message=f"internal error: {exc!r}", finished=True)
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
            self.fleet.alert(mission_id, s, "restore", f"vehicle {s}: {why}")

    async def _evaluate(self, mission_id: int, plan: MissionPlan) -> Evaluation:
        with self.sessions() as s:
            m = s.get(Mission, mission_id)
            spec = dict(m.spec)
            samples = sample_arrays(s, mission_id)
            before = None
            if m.kind == "dust_monitoring" and spec.get("compare_with"):
                before = dust_survey_of(s, int(spec["compare_with"]))
        return await self.off_loop(evaluate_mission, plan, spec, samples, before)

    def _store_result(self, mission_id: int, ev: Evaluation) -> None:
        with self.sessions() as s:
            s.merge(MissionResult(mission_id=mission_id, result=json_safe(ev.result)))
            for name, (media_type, data) in ev.artifacts.items():
                s.merge(Artifact(mission_id=mission_id, name=name, media_type=media_type, data=data))
            s.commit()

    def _set_status(self, mission_id: int, status: MissionStatus, message: str | None = None,
                    progress: float | None = None, started: bool = False, finished: bool = False,
                    first_setpoint_ms: float | None = None) -> None:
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

    async def _flush_loop(self) -> None:
        while True:
            await asyncio.sleep(FLUSH_PERIOD_S)
            try:
                self.flush()
            except Exception:  # the database hiccuped; the samples stay pending for the next flush
                log.exception("flush failed")

    async def abort(self, mission_id: int, who: Principal) -> dict:
        m = self.reads.mission_dict(mission_id)
        if m["status"] not in (*ACTIVE, MissionStatus.INTERRUPTED):
            self.audit.record(who, "mission.abort", f"mission/{mission_id}", {}, f"refused: {m['status']}")
            raise Conflict(f"mission {mission_id} is {m['status']}; only a queued, flying or interrupted "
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
        self._set_status(mission_id, MissionStatus.ABORTED, message=f"aborted by {who.name}", finished=True)
        self.audit.record(who, "mission.abort", f"mission/{mission_id}", {}, outcome)
        return self.reads.mission_dict(mission_id)

    async def resume(self, mission_id: int, who: Principal, submitted_at: float) -> dict:
        with self.sessions() as s:
            m = mission_or_404(s, mission_id)
            if m.status != MissionStatus.INTERRUPTED:
                raise Conflict(f"mission {mission_id} is {m.status}; only an interrupted mission resumes")
            plan = MissionPlan.from_dict(m.plan)
            spec_cls = {"patrol": PatrolSpec, "dust_monitoring": DustSpec, "water_sampling": WaterSpec}[m.kind]
            spec = spec_cls.model_validate(m.spec)
            progress = dict(m.vehicle_progress or {})
        view = self.fleet.fleet_view()
        problems = [f"vehicle {s_} is busy with mission {view.busy[s_]}" for s_ in plan.sysids if s_ in view.busy]
        problems += [f"vehicle {s_} is not connected" for s_ in plan.sysids if s_ not in view.vehicles]
        if problems:
            self.audit.record(who, "mission.resume", f"mission/{mission_id}", {}, "refused: " + "; ".join(problems))
            raise Conflict("cannot resume: " + "; ".join(problems))
        self._set_status(mission_id, MissionStatus.QUEUED, message="resumed")
        self.audit.record(who, "mission.resume", f"mission/{mission_id}", {"from": progress}, "resumed")
        self._launch(mission_id, plan, spec, resume_from=progress, submitted_at=submitted_at)
        return self.reads.mission_dict(mission_id)
