"""Group commands for a chosen set of vehicles, as the officer sends them over HTTP.

Each vehicle gets its own outcome (one refusing never stalls the others); every command is
audited. `formation` starts an ad-hoc formation flight of vehicles already in the air; `goto` moves
flying vehicles to a point, each keeping its offset from the group's centre. Both are checked
before anything is sent, as missions are: every path stays inside the geofence and within the
range limit of each vehicle's home (a formation once flew 297 m past an 80 m fence edge).
"""

from __future__ import annotations

import asyncio
import logging
import math
from collections.abc import Iterable
from typing import TYPE_CHECKING

import numpy as np

from gcs.control.consensus import Leader, Limits
from gcs.errors import CommandError, GcsError
from gcs.formation_flight import FormationFlight, FormationPlan
from mission import geo
from mission.errors import MissionValidationError

from .auth import Principal
from .errors import NotFound, Rejected

if TYPE_CHECKING:
    from .service import Service

log = logging.getLogger("api")


class FleetCommands:
    """The officer's group commands; `formations` holds the ad-hoc flights (their vehicles are busy)."""

    def __init__(self, svc: Service):
        self.svc = svc
        self.formations: dict[int, asyncio.Task] = {}  # sysid -> ad-hoc formation flight
        self.flights: dict[int, FormationFlight] = {}  # sysid -> its loop (its LoopStats go to /metrics)

    async def command(self, action: str, sysids: Iterable[int], who: Principal, **params) -> dict[int, dict]:
        """Each vehicle's outcome {ok, error}; NotFound for an unknown vehicle, Rejected for a
        formation or goto that would leave the fence or the range limit."""
        svc = self.svc
        ids = list(dict.fromkeys(int(s) for s in sysids))
        known = {v.sysid for v in svc.gcs.vehicles()}
        unknown = [s for s in ids if s not in known]
        if unknown:
            raise NotFound(f"unknown vehicle {', '.join(map(str, unknown))} "
                           f"(known: {', '.join(map(str, sorted(known))) or 'none'})")
        try:
            if action == "formation":
                outcomes = await start_formation(svc, ids, **params)
            elif action == "goto":
                outcomes = await goto_group(svc, ids, **params)
        except MissionValidationError as exc:
            svc.audit.record(who, f"fleet.{action}", ",".join(map(str, ids)), params, f"refused: {exc}")
            raise Rejected(str(exc)) from exc
        if action not in ("formation", "goto"):
            kwargs = {"alt_m": params["altitude_m"]} if action == "takeoff" and params.get("altitude_m") else {}
            raw = await svc.gcs.group(ids, "arm_takeoff" if action == "takeoff" else action, **kwargs)
            outcomes = {s: {"ok": o.ok, "error": o.error or None} for s, o in raw.items()}
        summary = ", ".join(f"{s}:{'ok' if o['ok'] else o['error']}" for s, o in outcomes.items())
        svc.audit.record(who, f"fleet.{action}", ",".join(map(str, ids)), params, summary)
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
    formation = formation_for(shape, len(ids), spacing_m)
    slots = start + formation.offsets_ned(heading)
    # each vehicle joins the formation, then every slot flies the leader's straight line
    check_paths(svc, {s: [pos[k], start, slots[k], slots[k] + vel * duration_s] for k, s in enumerate(ids)},
                "formation")
    plan = FormationPlan(formation,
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
                svc.fleet.formations.pop(s, None)
                svc.fleet.flights.pop(s, None)

    task = asyncio.create_task(fly())
    for s in ids:
        svc.fleet.formations[s] = task
        svc.fleet.flights[s] = flight
    return {s: {"ok": True, "error": None} for s in ids}


def check_paths(svc: Service, paths: dict[int, list[np.ndarray]], what: str) -> None:
    """MissionValidationError unless each vehicle's polyline (fleet frame NED or NE) stays inside the
    geofence and within the range limit of its home."""
    limits, frame = svc.limits(), svc.frame()
    for sysid, path in paths.items():
        line = np.asarray([np.asarray(p, dtype=float)[:2] for p in path])
        if not np.all(np.isfinite(line)):
            raise MissionValidationError(f"vehicle {sysid}: its position is unknown, so its {what} cannot be checked")
        geo.check_inside_fence(line, limits.fence_ne, what=f"vehicle {sysid}'s {what} path")
        v = svc.gcs.vehicle(sysid)
        home = (frame.vehicle_origin(v) + v.home_ned_m)[:2]
        far = float(np.max(np.hypot(*(line - home).T)))
        if not far <= limits.max_range_m:  # a NaN home is refused too
            raise MissionValidationError(f"vehicle {sysid}'s {what} reaches {far:.0f} m from its home, above the "
                                         f"{limits.max_range_m:g} m range limit")


async def goto_group(svc: Service, ids: list[int], latitude_deg: float, longitude_deg: float,
                     altitude_m: float | None = None, speed_mps: float = -1.0) -> dict[int, dict]:
    """Fly the group so that its centre reaches the point; each vehicle keeps its offset from the
    centre (they never converge on one spot). altitude_m: above each vehicle's home (None: as now)."""
    busy = svc.busy()
    if any(s in busy for s in ids):
        return {s: {"ok": False, "error": f"busy with mission {busy[s]}" if s in busy else "not started: another "
                    "vehicle is busy"} for s in ids}
    not_flying = [s for s in ids if not svc.gcs.vehicle(s).in_air]
    if not_flying:
        return {s: {"ok": s not in not_flying, "error": "not flying: take off first" if s in not_flying
                    else "not started: another vehicle is on the ground"} for s in ids}
    frame = svc.frame()
    pos = {s: frame.vehicle_origin(svc.gcs.vehicle(s)) + svc.gcs.vehicle(s).pos_ned_m for s in ids}
    centre = np.mean(list(pos.values()), axis=0)
    target = np.asarray(frame.ned(latitude_deg, longitude_deg, frame.alt_m), dtype=float).reshape(3)
    targets = {s: target + (pos[s] - centre) for s in ids}
    check_paths(svc, {s: [pos[s], targets[s]] for s in ids}, "goto")

    async def one(sysid: int) -> dict:
        v = svc.gcs.vehicle(sysid)
        lat, lon, _ = frame.geodetic(targets[sysid])
        alt_amsl = v.alt_m if altitude_m is None else v.home_alt_m + altitude_m
        try:
            await svc.gcs.goto(sysid, float(np.squeeze(lat)), float(np.squeeze(lon)), float(alt_amsl), speed_mps)
            return {"ok": True, "error": None}
        except CommandError as exc:
            return {"ok": False, "error": str(exc)}

    results = await asyncio.gather(*(one(s) for s in ids))
    return dict(zip(ids, results, strict=True))
