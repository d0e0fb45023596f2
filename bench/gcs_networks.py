"""`uavcluster bench gcs --networks K`: K emulator processes, K MAVLink networks, one ground station.

Emulator k flies N vehicles with system ids 1..N, sends to its own GCS port and stands them on
the spawn slots k*N.. (--spawn-slot-base), so the K fleets continue one grid instead of
standing on each other. This process's GCS opens one network per emulator with sysid_offset
k*N (vehicle ids 1..K*N), takes every vehicle off, then each network's vehicles fly their own
grid formation (5 m spacing, 2 m/s north) through their own FormationFlight loop, all loops in
this one event loop at once; network k's formation is placed south of network k-1's. Every key
of the single-network grid scene is reported per network, with the link's received frames and
loss, plus totals (sums of counts, the worst of the p99s and separations, the slowest loop).
"""

from __future__ import annotations

import asyncio
import json
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from autopilot_sim.ports import api_port, free_local_port_plan, free_port_plan
from bench.api_stack import EmulatorProcess

SPACING_M = 5.0
COLUMNS = 10
GAP_M = 10.0  # between two networks' formations
SETUP_COMMAND_TIMEOUT_S = 1.0


def _disjoint_port_plans(n: int, k: int) -> list[tuple[int, int, int, int]]:
    """k (api_port_base, gcs_port, gcs_local_base, api_local_base) plans, no port in two of them.

    The vehicles' local ports are given, not left to the kernel: an ephemeral port can be another
    emulator's API remote port, and the vehicle holding it then forwards that emulator's traffic to
    its own GCS link (seen in a 2 x 200 run as hundreds of frames from foreign senders)."""
    plans: list[tuple[int, int, int, int]] = []
    used: set[int] = set()
    while len(plans) < k:
        base, gcs = free_port_plan(n)
        local_gcs, local_api = free_local_port_plan(n)
        ports = ({api_port(i, base) for i in range(n)} | {gcs} | set(range(local_gcs, local_gcs + n))
                 | set(range(local_api, local_api + n)))
        if len(ports) < 3 * n + 1 or ports & used:
            continue
        used |= ports
        plans.append((base, gcs, local_gcs, local_api))
    return plans


async def _fly_networks(n: int, gcs_ports: list[int], seconds: float, rate_hz: float, avoidance: str,
                        streams: str) -> dict:
    from gcs.cli import _takeoff
    from gcs.control.consensus import Leader, Limits
    from gcs.control.formation import Formation
    from gcs.errors import GcsError
    from gcs.formation_flight import FormationFlight, FormationPlan
    from gcs.frames import FleetFrame
    from gcs.ground_control import GroundControl
    from gcs.networks import NetworkSpec, check_networks

    specs = [NetworkSpec(f"net{k}", f"udpin://127.0.0.1:{port}", sysid_offset=k * n, allowed=frozenset(range(1, n + 1)),
                         streams=streams) for k, port in enumerate(gcs_ports)]
    check_networks(specs)
    gcs = GroundControl()
    # Two emulator processes of a few hundred vehicles on a loaded machine answer commands seconds late
    # (they step before they read): the setup's commands wait 1 s per attempt instead of 0.35 s, 15 s in
    # all. This is the takeoff and the OFFBOARD switch, not what the loop's figures measure.
    gcs.command_timeout_s = SETUP_COMMAND_TIMEOUT_S
    try:
        links = [await gcs.add_network(spec) for spec in specs]
        groups = [sorted(spec.vehicle_ids()) for spec in specs]
        everyone = [s for ids in groups for s in ids]
        t0 = time.monotonic()
        try:
            await gcs.wait_for_vehicles(everyone, timeout_s=60.0 + 0.3 * len(everyone))
        except GcsError as exc:
            return _not_flown(specs, links, groups, gcs, f"not every vehicle was ready: {exc}"[:300])
        ready_s = round(time.monotonic() - t0, 1)
        try:
            await gcs.wait_for_streams(everyone, timeout_s=60.0)
        except GcsError as exc:
            return _not_flown(specs, links, groups, gcs, str(exc), ready_s)
        streams_s = round(time.monotonic() - t0, 1)
        try:
            await _takeoff(gcs, everyone, 12.0, 1.0)
        except GcsError as exc:  # reported with what each network's link carried, not raised
            return _not_flown(specs, links, groups, gcs, _short(str(exc)), ready_s)
        frame = FleetFrame.at_home_of(gcs.vehicle(everyone[0]))

        def centroid(ids: list[int]) -> np.ndarray:
            return np.array([frame.vehicle_origin(gcs.vehicle(s)) + gcs.vehicle(s).pos_ned_m for s in ids]).mean(axis=0)

        first = centroid(groups[0])
        rows = math.ceil(n / COLUMNS)
        vel = np.array([2.0, 0.0, 0.0])
        flights = []
        for k, ids in enumerate(groups):
            start = first - np.array([k * ((rows - 1) * SPACING_M + GAP_M + SPACING_M), 0.0, 0.0])
            start[2] = -12.0
            plan = FormationPlan(Formation.grid(n, SPACING_M, columns=min(n, COLUMNS)),
                                 lambda t, s=start: Leader(s + vel * t, vel, 0.0),
                                 limits=Limits(along_track_min_mps=None, speed_max_mps=5.0), rate_hz=rate_hz,
                                 avoidance=avoidance)
            flights.append(FormationFlight(gcs, ids, plan, frame))
        # Engaging a few hundred vehicles (position rates, OFFBOARD) can take a minute on a loaded
        # machine, so the flight phase has its own deadline and is reported.
        flight_budget_s = seconds + 60.0 + 1.0 * n
        try:
            stats = await asyncio.wait_for(asyncio.gather(*(f.run(seconds) for f in flights)), flight_budget_s)
        except (GcsError, TimeoutError) as exc:  # a rate request or OFFBOARD switch never acknowledged, or late
            for flight in flights:
                flight.stop()  # the emulators are stopped next: nothing is left flying
            why = _short(str(exc)) if isinstance(exc, GcsError) else (
                f"engaging and flying the formations did not finish within {flight_budget_s:.0f} s")
            return _not_flown(specs, links, groups, gcs, why, ready_s)
        per_network = []
        for spec, link, ids, flight, st in zip(specs, links, groups, flights, stats, strict=True):
            err = flight.slot_errors_m(seconds)
            per_network.append({"network": spec.name, "sysid_offset": spec.sysid_offset,
                                "vehicle_ids": f"{ids[0]}-{ids[-1]}", "vehicles": len(ids), **st.summary(),
                                "final_formation_error_m": round(float(err.max()), 3) if len(err) else None,
                                **_link_figures(link, ids)})
        for flight in flights:
            await flight.disengage()
        return {"flown": True, "ready_s": ready_s, "streams_settled_s": streams_s, "per_network": per_network,
                "total": _totals(per_network, stats)}
    finally:
        await gcs.close()


def _link_figures(link, ids: list[int]) -> dict:
    wanted = set(ids)
    streams = [st for key, st in link.stats.items() if key[0] in wanted]
    received = sum(x.received for x in streams)
    lost = sum(x.lost for x in streams)
    return {"mavlink_received": received,
            "mavlink_loss_fraction": round(lost / (received + lost), 4) if received else None}


def _short(error: str) -> str:
    """A takeoff error names every failed vehicle; keep how many and the first reason."""
    failed = error.count("vehicle ")
    return f"{failed} vehicle(s) failed, e.g. {error[:200]}" if failed > 1 else error[:300]


def _not_flown(specs, links, groups, gcs, error: str, ready_s: float | None = None) -> dict:
    """What each network carried when the fleet could not be taken off: the loop did not keep up."""
    rows = []
    for spec, link, ids in zip(specs, links, groups, strict=True):
        heard = [s for s in ids if gcs.state.vehicle(s) is not None]
        rows.append({"network": spec.name, "sysid_offset": spec.sysid_offset, "vehicle_ids": f"{ids[0]}-{ids[-1]}",
                     "vehicles": len(ids), "vehicles_heard": len(heard),
                     "vehicles_airborne": sum(1 for s in heard if gcs.vehicle(s).in_air), **_link_figures(link, ids)})
    total = {"vehicles": sum(r["vehicles"] for r in rows), "vehicles_heard": sum(r["vehicles_heard"] for r in rows),
             "vehicles_airborne": sum(r["vehicles_airborne"] for r in rows),
             "mavlink_received": sum(r["mavlink_received"] for r in rows)}
    return {"flown": False, "error": error, "ready_s": ready_s, "per_network": rows, "total": total}


def _totals(per_network: list[dict], stats: list) -> dict:
    def p99(samples: list[float]) -> float | None:
        return round(float(np.percentile(samples, 99)), 3) if samples else None

    def least(key: str) -> float | None:
        values = [r[key] for r in per_network if r.get(key) is not None]
        return min(values) if values else None

    return {
        "vehicles": sum(r["vehicles"] for r in per_network),
        "ticks": sum(r["ticks"] for r in per_network),
        "loop_hz_min": least("loop_hz"),
        "overruns": sum(r["overruns"] for r in per_network),
        "late_telemetry": sum(r["late_telemetry"] for r in per_network),
        "tick_ms_p99": p99([x for s in stats for x in s.tick_ms]),
        "setpoint_age_ms_p99": p99([x for s in stats for x in s.setpoint_age_ms]),
        "min_separation_m": least("min_separation_m"),  # within each network's formation
        "final_formation_error_m": max((r["final_formation_error_m"] for r in per_network
                                        if r["final_formation_error_m"] is not None), default=None),
        "dropped": sum(len(r["dropped"]) for r in per_network),
        "mavlink_received": sum(r["mavlink_received"] for r in per_network),
    }


def measure_networks(n: int, networks: int, seconds: float | None, rate_hz: float, avoidance: str = "filter",
                     streams: str = "px4") -> dict:
    """`networks` emulator processes of n vehicles each (logs in a temporary directory) and this GCS."""
    seconds = 20.0 if seconds is None else seconds
    with tempfile.TemporaryDirectory(prefix="bench-gcs-networks-") as tmp:
        world = Path(tmp) / "open_field.json"
        world.write_text(json.dumps({}))  # no obstacles, no intruders: the grid scene's world
        sims = []
        try:
            for k, (base, gcs_port, local_gcs, local_api) in enumerate(_disjoint_port_plans(n, networks)):
                sim = EmulatorProcess(n, 1.0, gcs_port, base, Path(tmp) / f"emulator{k}.log", world,
                                      extra_args=["--spawn-slot-base", str(k * n),
                                                  "--local-port-base", f"{local_gcs},{local_api}"])
                sim.start()
                sims.append(sim)
            t0 = time.monotonic()
            fly = _fly_networks(n, [s.gcs_port for s in sims], seconds, rate_hz, avoidance, streams)
            result = asyncio.run(asyncio.wait_for(fly, seconds + 600 + 1.0 * n * networks))
            wall_s = round(time.monotonic() - t0, 1)
        finally:
            for sim in sims:
                sim.stop()
        for row, sim in zip(result["per_network"], sims, strict=True):
            row["emulator_crashes"] = sim.log().count("CRASH")
    result["total"]["emulator_crashes"] = sum(r["emulator_crashes"] for r in result["per_network"])
    return {"vehicles": n * networks, "networks": networks, "vehicles_per_network": n, "streams": streams,
            "wall_s": wall_s, **result}
