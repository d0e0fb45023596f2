"""Group commands for a chosen set of vehicles, as the officer sends them over HTTP.

Each vehicle gets its own outcome (one refusing never stalls the others); every command is
audited. `formation` starts an ad-hoc formation flight of vehicles already in the air.
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Iterable
from typing import TYPE_CHECKING

import numpy as np

from gcs.control.consensus import Leader, Limits
from gcs.errors import GcsError
from gcs.formation_flight import FormationFlight, FormationPlan

from .auth import Principal

if TYPE_CHECKING:
    from .service import Service

log = logging.getLogger("api")


async def fleet_command(svc: Service, action: str, sysids: Iterable[int], who: Principal, **params
                        ) -> dict[int, dict]:
    from .service import ServiceError

    ids = list(dict.fromkeys(int(s) for s in sysids))
    known = {v.sysid for v in svc.gcs.vehicles()}
    unknown = [s for s in ids if s not in known]
    if unknown:
        raise ServiceError(404, f"unknown vehicle {', '.join(map(str, unknown))} "
                                f"(known: {', '.join(map(str, sorted(known))) or 'none'})")
    if action == "formation":
        outcomes = await start_formation(svc, ids, **params)
    else:
        kwargs = {"alt_m": params["altitude_m"]} if action == "takeoff" and params.get("altitude_m") else {}
        raw = await svc.gcs.group(ids, "arm_takeoff" if action == "takeoff" else action, **kwargs)
        outcomes = {s: {"ok": o.ok, "error": o.error or None} for s, o in raw.items()}
    summary = ", ".join(f"{s}:{'ok' if o['ok'] else o['error']}" for s, o in outcomes.items())
    svc.audit(who, f"fleet.{action}", ",".join(map(str, ids)), params, summary)
    svc.metrics.commands.labels(action).inc()
    return outcomes


async def start_formation(svc: Service, ids: list[int], shape: str = "wedge", spacing_m: float = 8.0,
                          heading_deg: float = 0.0, speed_mps: float = 3.0, duration_s: float = 30.0,
                          altitude_m: float | None = None, avoidance: str = "filter") -> dict[int, dict]:
    from gcs.cli import formation_for

    busy = svc.busy()
    out = {s: {"ok": False, "error": f"busy with mission {busy[s]}"} for s in ids if s in busy}
    if out:
        return {s: out.get(s, {"ok": False, "error": "not started: another vehicle is busy"}) for s in ids}
    not_flying = [s for s in ids if not svc.gcs.vehicle(s).in_air]
    if not_flying:
        return {s: {"ok": s not in not_flying, "error": "not flying: take off first" if s in not_flying
                    else "not started: another vehicle is on the ground"} for s in ids}
    frame = svc.frame()
    pos = np.array([frame.vehicle_origin(svc.gcs.vehicle(s)) + svc.gcs.vehicle(s).pos_ned_m for s in ids])
    start = pos.mean(axis=0)
    if altitude_m:
        start[2] = -altitude_m
    heading = math.radians(heading_deg)
    vel = speed_mps * np.array([math.cos(heading), math.sin(heading), 0.0])
    plan = FormationPlan(formation_for(shape, len(ids), spacing_m),
                         lambda t: Leader(start + vel * t, vel, heading),
                         limits=Limits(along_track_min_mps=None, speed_max_mps=max(2 * speed_mps, 5.0)),
                         obstacles=svc.limits().obstacles, avoidance=avoidance)
    flight = FormationFlight(svc.gcs, ids, plan, frame, time_scale=svc.settings.time_scale)

    async def fly() -> None:
        try:
            await flight.run(duration_s / svc.settings.time_scale)
            await flight.disengage()
        except GcsError as exc:
            log.warning("formation %s failed: %s", ids, exc)
        finally:
            for s in ids:
                svc.formations.pop(s, None)

    task = asyncio.create_task(fly())
    for s in ids:
        svc.formations[s] = task
    return {s: {"ok": True, "error": None} for s in ids}
