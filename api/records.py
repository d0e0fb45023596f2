"""The shapes the service stores and answers with: a mission's recorder (samples and progress,
flushed by the service), the parameter journal's database store, and the JSON of a mission.
"""

from __future__ import annotations

import datetime as dt
import math

import numpy as np
from sqlalchemy.orm import sessionmaker

from mission.executor import SampleRecord

from .db import Mission, ParamOriginal


class DbRecorder:
    """Collects a mission's samples and progress; the service flushes them to the database."""

    def __init__(self, mission_id: int):
        self.mission_id = mission_id
        self.pending: list[SampleRecord] = []
        self.fraction = 0.0
        self.vehicle_progress: dict[str, int] = {}
        self.first_sample_at: float | None = None

    def sample(self, record: SampleRecord) -> None:
        self.pending.append(record)

    def progress(self, fraction: float, vehicle_progress: dict[str, int]) -> None:
        self.fraction = float(min(max(fraction, 0.0), 1.0))
        self.vehicle_progress = dict(vehicle_progress)


class DbJournal:
    """The parameter journal's originals in the database, so a restarted service still restores them."""

    def __init__(self, sessions: sessionmaker):
        self.sessions = sessions

    def saved(self, sysid: int, component: int, name: str, value: float | int, param_type: int) -> None:
        with self.sessions() as s:
            s.merge(ParamOriginal(sysid=sysid, component=component, name=name, value=float(value),
                                  param_type=int(param_type)))
            s.commit()

    def restored(self, sysid: int, component: int, name: str) -> None:
        with self.sessions() as s:
            row = s.get(ParamOriginal, (sysid, component, name))
            if row is not None:
                s.delete(row)
                s.commit()


GEOMETRY_FIELDS = ("area", "route", "sites")


def mission_json(m: Mission, sample_count: int | None, brief: bool = False) -> dict:
    """brief (listings): the spec without its geometry, which can be hundreds of points."""
    def iso(t: dt.datetime | None) -> str | None:
        return None if t is None else t.isoformat()

    out = {"id": m.id, "type": m.kind, "owner": m.owner, "status": m.status, "progress": round(m.progress, 4),
           "message": m.message, "vehicles": [leg["sysid"] for leg in (m.plan or {}).get("legs", [])],
           "spec": {k: v for k, v in m.spec.items() if k not in GEOMETRY_FIELDS} if brief else m.spec,
           "vehicle_progress": m.vehicle_progress, "created_at": iso(m.created_at),
           "started_at": iso(m.started_at), "finished_at": iso(m.finished_at),
           "first_setpoint_ms": m.first_setpoint_ms}
    if sample_count is not None:
        out["samples"] = sample_count
    return out


def warm_up() -> bool:
    import mission.evaluate  # noqa: F401 - the import is the point

    return True


def json_safe(x):
    """NaN/inf become None (JSON has no NaN); numpy scalars become Python numbers."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    if isinstance(x, np.ndarray):
        return json_safe(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x
