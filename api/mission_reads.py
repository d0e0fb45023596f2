"""The read side of the service: what the API answers about missions (their state, results,
artefacts and plans, dust comparisons, watershed evaluations). Nothing here
changes a mission; the evaluation of a comparison runs in the service's worker (off_loop)."""

from __future__ import annotations

from collections.abc import Awaitable, Callable
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from mission.errors import MissionError
from mission.evaluate import Evaluation, evaluate_mission, evaluate_watershed_samples
from mission.plan import MissionPlan

from .db import Artifact, Mission, MissionResult, Sample
from .errors import Conflict, NotFound, Rejected
from .records import mission_json
from .status import MissionStatus


class MissionReads:
    def __init__(self, sessions: sessionmaker, off_loop: Callable[..., Awaitable[Any]]):
        self.sessions = sessions
        self._off_loop = off_loop

    def mission_dict(self, mission_id: int) -> dict:
        with self.sessions() as s:
            m = mission_or_404(s, mission_id)
            return mission_json(m, m.sample_count or 0)

    def list_missions(self, status: str | None, kind: str | None, limit: int, offset: int) -> list[dict]:
        with self.sessions() as s:
            q = select(Mission).order_by(Mission.id.desc()).limit(limit).offset(offset)
            if status:
                q = q.where(Mission.status == status)
            if kind:
                q = q.where(Mission.kind == kind)
            return [mission_json(m, m.sample_count or 0, brief=True) for m in s.scalars(q).all()]

    def result(self, mission_id: int) -> dict:
        m = self.mission_dict(mission_id)
        with self.sessions() as s:
            r = s.get(MissionResult, mission_id)
            if r is None:
                error = Conflict if m["status"] != MissionStatus.DONE else NotFound
                raise error(f"mission {mission_id} has no result yet (status {m['status']})")
            return {"mission": m, **r.result}

    def artifact(self, mission_id: int, name: str) -> tuple[str, bytes]:
        m = self.mission_dict(mission_id)
        with self.sessions() as s:
            a = s.get(Artifact, (mission_id, name))
            if a is None:
                error = Conflict if m["status"] != MissionStatus.DONE else NotFound
                raise error(f"mission {mission_id} has no {name} (status {m['status']})")
            return a.media_type, a.data

    def plan(self, mission_id: int) -> MissionPlan:
        with self.sessions() as s:
            m = mission_or_404(s, mission_id)
            return MissionPlan.from_dict(m.plan)

    async def dust_comparison(self, before_id: int, after_id: int) -> Evaluation:
        with self.sessions() as s:
            for mid, phase in ((before_id, "before"), (after_id, "after")):
                m = mission_or_404(s, mid)
                if m.kind != "dust_monitoring" or m.spec.get("phase") != phase:
                    raise Rejected(f"mission {mid} is not a '{phase}' dust survey")
                if m.status != MissionStatus.DONE:
                    raise Conflict(f"mission {mid} is {m.status}, not done")
            after = s.get(Mission, after_id)
            before = dust_survey_of(s, before_id)
            args = (MissionPlan.from_dict(after.plan), dict(after.spec), sample_arrays(s, after_id), before)
        try:
            return await self._off_loop(evaluate_mission, *args)
        except MissionError as exc:
            raise Rejected(str(exc)) from exc

    def watershed(self, name: str) -> dict:
        with self.sessions() as s:
            missions = [m for m in s.scalars(select(Mission).where(Mission.kind == "water_sampling",
                                                                   Mission.status == MissionStatus.DONE)).all()
                        if m.spec.get("watershed") == name]
            if not missions:
                raise NotFound(f"no finished water-sampling mission for watershed {name!r}")
            per_mission = [(m.id, m.spec.get("period", "normal"), m.spec.get("waterbody", "river"),
                            sample_arrays(s, m.id)) for m in missions]
        return evaluate_watershed_samples(name, per_mission)


def dust_survey_of(s: Session, mission_id: int) -> tuple[dict, MissionPlan, dict] | None:
    """A survey's spec, plan and samples, as a dust comparison's "before" (None: no such survey)."""
    m = s.get(Mission, mission_id)
    if m is None or m.plan is None:
        return None
    return dict(m.spec), MissionPlan.from_dict(m.plan), sample_arrays(s, mission_id)

def sample_arrays(s: Session, mission_id: int) -> dict[str, np.ndarray]:
    """A mission's samples as the column arrays the evaluation takes."""
    rows = s.execute(select(Sample.vehicle_id, Sample.time_s, Sample.name, Sample.value, Sample.north_m,
                            Sample.east_m, Sample.down_m, Sample.site_id)
                     .where(Sample.mission_id == mission_id).order_by(Sample.id)).all()
    if not rows:
        return {"vehicle": np.empty(0, int), "time_s": np.empty(0), "name": np.empty(0, dtype=object),
                "value": np.empty(0), "ned_m": np.empty((0, 3)), "site": np.empty(0, int)}
    cols = list(zip(*rows, strict=True))
    return {"vehicle": np.array(cols[0], dtype=int), "time_s": np.array(cols[1], dtype=float),
            "name": np.array(cols[2], dtype=object), "value": np.array(cols[3], dtype=float),
            "ned_m": np.column_stack([cols[4], cols[5], cols[6]]).astype(float),
            "site": np.array([-1 if x is None else x for x in cols[7]], dtype=int)}


def mission_or_404(s: Session, mission_id: int) -> Mission:
    m = s.get(Mission, mission_id)
    if m is None:
        raise NotFound(f"no mission {mission_id}")
    return m
