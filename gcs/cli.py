"""`uavcluster gcs`: fly running vehicles from the shell.

  uavcluster gcs status    [--connect URL]
  uavcluster gcs command   arm|disarm|takeoff|land|rtl|hold --vehicles 1,2,3 [--alt 10] [--allow-vehicles 1-5]
  uavcluster gcs signing   setup --signing-key-file PATH [--vehicles 5]
  uavcluster gcs formation [--vehicles 5] [--shape table1|wedge|line|column|circle|grid] [--spacing 8]
                           [--speed 3] [--heading 0] [--alt 15] [--duration 60] [--time-scale 1]
                           [--map obstacles.geojson] [--avoidance filter|mpc]

`formation` takes off every selected vehicle that is on the ground, flies the formation along a
straight reference (heading in degrees, clockwise from north) and brings the cluster home with a
layered RTL. It prints one JSON summary line at the end.

With --signing-key-file every command is signed and only signed frames are believed; `signing
setup` gives that key to vehicles that have none yet (gcs/signing_setup.py says why it is a
command of its own).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys

import numpy as np

from .control.consensus import Leader, Limits
from .control.formation import Formation
from .errors import GcsError
from .formation_flight import AVOIDANCE_MODES, FormationFlight, FormationPlan
from .frames import FleetFrame
from .ground_control import GroundControl
from .networks import NetworkError, NetworkSpec, check_networks
from .obstacle_map import load_geojson
from .signing import SigningError, load_or_create_key_file
from .trust import parse_vehicle_ids

TABLE1_ANGLES = (0.0, math.pi / 6, math.pi / 9, -math.pi / 6, -math.pi / 9)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=["status", "command", "formation", "signing"])
    p.add_argument("verb", nargs="?", help="for `command`: arm, disarm, takeoff, land, rtl, hold; for `signing`: setup")
    p.add_argument("--signing-key-file", default=None, metavar="PATH",
                   help="MAVLink 2 signing key (created with mode 0600 if missing), as `uavcluster serve` takes it")
    p.add_argument("--connect", default="udpin://0.0.0.0:14550", help="MAVLink URL (default udpin://0.0.0.0:14550)")
    p.add_argument("--network", action="append", default=None, metavar="NAME=URL[,sysid_offset=N][,allow=IDS]...",
                   help="a MAVLink network instead of --connect (repeatable, as `uavcluster serve --network`; without"
                        " allow=, any of its system ids 1-250): --vehicles then names vehicle ids, offset + sysid")
    p.add_argument("--vehicles", default="5", help="a count (the first N heard) or a list of system ids: 1,2,5-8")
    p.add_argument("--allow-vehicles", default=None, metavar="IDS",
                   help="system ids that may become vehicles (default: the --vehicles list; with a count, any"
                        " of 1-254, each bound to the sender it was first heard from)")
    p.add_argument("--shape", default="table1", choices=["table1", "wedge", "line", "column", "circle", "grid"])
    p.add_argument("--spacing", type=float, default=8.0, help="formation spacing [m]")
    p.add_argument("--speed", type=float, default=3.0, help="reference speed [m/s]")
    p.add_argument("--heading", type=float, default=0.0, help="reference heading [deg, from north]")
    p.add_argument("--alt", type=float, default=15.0, help="altitude above home [m]")
    p.add_argument("--duration", type=float, default=60.0, help="formation flight time [s, wall clock]")
    p.add_argument("--time-scale", type=float, default=1.0, help="vehicle seconds per wall second (emulator --speedup)")
    p.add_argument("--rate", type=float, default=20.0, help="control loop rate [Hz]")
    p.add_argument("--no-land", action="store_true", help="leave the formation hovering in HOLD")
    p.add_argument("--avoidance", choices=list(AVOIDANCE_MODES), default="filter",
                   help="filter: the consensus law through the D-CBF safety filter; mpc: the event-triggered "
                        "DCBF-MPC plans each UAV, the filter guarding it")
    p.add_argument("--map", help="GeoJSON obstacle map (Points with radius_m, Polygons) for the safety filter")
    p.add_argument("--tlog", help="record all MAVLink traffic to this .tlog file (--network: each one's tlog=)")
    p.add_argument("--timeout", type=float, default=20.0, help="seconds to wait for the vehicles")


def formation_for(shape: str, n: int, spacing: float) -> Formation:
    if shape == "table1":
        if n != 5:
            raise GcsError("the Table 1 formation has 5 UAVs; use --vehicles 5 or another --shape")
        return Formation.from_bearings(TABLE1_ANGLES, [0, spacing, 2 * spacing, spacing, 2 * spacing], "table1")
    make = {"wedge": Formation.wedge, "line": Formation.line, "column": Formation.column,
            "circle": lambda k, s: Formation.circle(k, max(s * k / (2 * math.pi), s)), "grid": Formation.grid}
    return make[shape](n, spacing)


def _id_list(spec: str) -> list[int] | None:
    """The --vehicles list (None for a count)."""
    if spec.strip().isdigit():
        return None
    try:
        return sorted(parse_vehicle_ids(spec))
    except ValueError as exc:
        raise GcsError(str(exc)) from exc


def _allowed(args: argparse.Namespace) -> frozenset[int] | None:
    if args.allow_vehicles is not None:
        try:
            return parse_vehicle_ids(args.allow_vehicles)
        except ValueError as exc:
            raise GcsError(str(exc)) from exc
    ids = _id_list(args.vehicles)
    return None if ids is None else frozenset(ids)


async def _select(gcs: GroundControl, spec: str, timeout_s: float) -> list[int]:
    ids = _id_list(spec)
    if ids is not None:
        await gcs.wait_for_vehicles(ids, timeout_s)
        return ids
    vs = await gcs.wait_for_vehicles(int(spec), timeout_s)
    return [v.sysid for v in vs][: int(spec)]


async def _takeoff(gcs: GroundControl, ids: list[int], alt: float, time_scale: float) -> None:
    on_ground = [s for s in ids if not gcs.vehicle(s).in_air]
    if not on_ground:
        return
    out = await gcs.group(on_ground, "arm_takeoff", alt_m=alt)
    bad = {s: o.error for s, o in out.items() if not o.ok}
    if bad:
        raise GcsError(f"takeoff failed: {bad}")
    deadline = asyncio.get_running_loop().time() + 60.0 / max(time_scale, 0.1) + 30.0
    while not all(gcs.vehicle(s).relative_alt_m > alt - 1.0 for s in ids):
        if asyncio.get_running_loop().time() > deadline:
            raise GcsError("takeoff did not reach altitude in time")
        await asyncio.sleep(0.1)


async def _formation(gcs: GroundControl, args: argparse.Namespace) -> dict:
    ids = await _select(gcs, args.vehicles, args.timeout)
    formation = formation_for(args.shape, len(ids), args.spacing)
    await _takeoff(gcs, ids, args.alt, args.time_scale)
    frame = FleetFrame.at_home_of(gcs.vehicle(ids[0]))
    start = np.array([frame.vehicle_origin(gcs.vehicle(s)) + gcs.vehicle(s).pos_ned_m for s in ids]).mean(axis=0)
    start[2] = -args.alt
    heading = math.radians(args.heading)
    vel = args.speed * np.array([math.cos(heading), math.sin(heading), 0.0])
    limits = Limits(along_track_min_mps=None, speed_max_mps=max(2 * args.speed, 5.0))
    obstacles = load_geojson(args.map, frame) if args.map else None
    plan = FormationPlan(formation, lambda t: Leader(start + vel * t, vel, heading), limits=limits,
                         rate_hz=args.rate, obstacles=obstacles, avoidance=args.avoidance)
    flight = FormationFlight(gcs, ids, plan, frame, time_scale=args.time_scale)
    stats = await flight.run(args.duration)
    pos, _, _ = flight.measured()
    active = [k for k, s in enumerate(ids) if s not in stats.dropped]
    slots = flight.controller.slots(plan.reference(args.duration * args.time_scale))
    err = np.linalg.norm(pos[active] - slots, axis=1)
    await flight.disengage()
    restored = None
    if not args.no_land:
        await gcs.cluster_rtl(ids)
        restored = await _restore_after_landing(gcs, ids, 300.0 / max(args.time_scale, 0.1) + 60.0)
    return {"vehicles": ids, "formation": formation.name, "final_error_m": round(float(err.max()), 3),
            "parameters_restored": restored, **stats.summary()}


async def _restore_after_landing(gcs: GroundControl, ids: list[int], timeout_s: float) -> bool:
    """The RTL layers were set for this flight only: put the old values back once everyone is down."""
    deadline = asyncio.get_running_loop().time() + timeout_s
    while any(gcs.vehicle(s).armed for s in ids):
        if asyncio.get_running_loop().time() > deadline:
            print(f"uavcluster gcs: still flying after {timeout_s:.0f} s; RTL parameters left as set",
                  file=sys.stderr)
            return False
        await asyncio.sleep(0.5)
    failed = {s: await gcs.restore_params(s) for s in ids}
    return not any(failed.values())


async def _signing(args: argparse.Namespace, key: bytes | None) -> int:
    from .signing_setup import provision

    if args.verb != "setup" or key is None:
        print("uavcluster gcs signing: say `setup --signing-key-file PATH`", file=sys.stderr)
        return 2
    ids = _id_list(args.vehicles)
    done = await provision(args.connect, key, int(args.vehicles) if ids is None else ids, args.timeout,
                           allowed_vehicles=_allowed(args))
    print(json.dumps({"signing_set_up": done}))
    return 0 if all(done.values()) else 1


async def _main(args: argparse.Namespace) -> int:
    try:
        key = load_or_create_key_file(args.signing_key_file) if args.signing_key_file else None
    except SigningError as exc:
        raise GcsError(str(exc)) from exc
    if args.action == "signing":
        return await _signing(args, key)
    gcs = GroundControl(allowed_vehicles=_allowed(args))
    if args.network:
        try:
            specs = [NetworkSpec.parse(text).with_default_allowed(range(1, 251)) for text in args.network]
            check_networks(specs)
        except NetworkError as exc:
            raise GcsError(str(exc)) from exc
        for spec in specs:
            await gcs.add_network(spec, signing_key=key)
    else:
        await gcs.connect(args.connect, tlog_path=args.tlog, signing_key=key)
    try:
        if args.action == "status":
            await asyncio.sleep(2.0)
            for v in gcs.vehicles():
                print(json.dumps(v.snapshot()))
            print(json.dumps(gcs.link_health()))
        elif args.action == "command":
            if args.verb not in ("arm", "disarm", "takeoff", "land", "rtl", "hold"):
                print("uavcluster gcs command: say arm, disarm, takeoff, land, rtl or hold", file=sys.stderr)
                return 2
            ids = await _select(gcs, args.vehicles, args.timeout)
            kwargs = {"alt_m": args.alt} if args.verb == "takeoff" else {}
            out = await gcs.group(ids, args.verb, **kwargs)
            print(json.dumps({s: {"ok": o.ok, "error": o.error} for s, o in out.items()}))
            return 0 if all(o.ok for o in out.values()) else 1
        else:
            print(json.dumps(await _formation(gcs, args)))
    finally:
        await gcs.close()
    return 0


def run(args: argparse.Namespace) -> int:
    try:
        return asyncio.run(_main(args))
    except GcsError as exc:
        print(f"uavcluster gcs: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
