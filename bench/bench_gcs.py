"""`uavcluster bench gcs`: the central loop flying N emulated vehicles over UDP in real time.

For each N the emulator runs as its own process (N vehicles, real time); this process is the
GCS: it takes the fleet off, then flies a grid formation (5 m spacing) north at 2 m/s with
the consensus law and the D-CBF safety filter at 20 Hz, positions requested at 20 Hz.
setpoint_age_ms is the time from a LOCAL_POSITION_NED sample arriving to the setpoint
computed from it leaving. Prints one JSON object last: {"results": [{vehicles, loop_hz,
tick_ms_p99, overruns, setpoint_age_ms_p99, min_separation_m, ...}]}.

--scene crossing (bench/gcs_crossing.py) flies two formations through each other over a cylinder
field while an ADS-B intruder crosses the cluster, with --avoidance filter or mpc; its results
add filter_active_ticks, solves_per_uav_s, fallbacks, plan_age_ms_p99 and emulator_crashes (CRASH
lines in the emulator's log: its collision detector) to the grid scene's keys.

--networks K (grid scene, bench/gcs_networks.py) runs K emulator processes of N vehicles each on K
GCS ports, one MAVLink network each (sysid_offset k*N, so vehicle ids 1..K*N), all flown by one
GCS: each network's vehicles fly their own grid formation through their own loop, concurrently.
Each size reports every key above per network, plus totals.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicles", default="5,20,50")
    p.add_argument("--seconds", type=float, default=None,
                   help="formation flight time per size (grid, default 20); for --scene crossing the time "
                        "after the groups turn (default: the longest path at 5 m/s plus 8 s)")
    p.add_argument("--rate", type=float, default=20.0)
    p.add_argument("--scene", choices=("grid", "crossing"), default="grid",
                   help="grid: a grid formation north at 2 m/s; crossing: two formations through each other "
                        "over a cylinder field with an ADS-B intruder")
    p.add_argument("--avoidance", choices=("filter", "mpc"), default="filter",
                   help="the loop's avoidance (FormationPlan.avoidance)")
    p.add_argument("--networks", type=int, default=1,
                   help="K emulator processes of --vehicles each, on K GCS ports, as K MAVLink networks of one"
                        " ground station (grid scene); reported per network and in total")
    p.add_argument("--streams", choices=("px4", "lean"), default="px4",
                   help="the telemetry rates the ground station asks of every vehicle (gcs.stream_watch): px4 keeps"
                        " PX4 SITL's 50 Hz position and attitude streams; lean is for fleets of a hundred or more")
    p.add_argument("--json", action="store_true")


async def _fly(n: int, gcs_port: int, seconds: float, rate_hz: float, avoidance: str = "filter",
               streams: str = "px4") -> dict:
    from gcs.cli import _takeoff
    from gcs.control.consensus import Leader, Limits
    from gcs.control.formation import Formation
    from gcs.formation_flight import FormationFlight, FormationPlan
    from gcs.frames import FleetFrame
    from gcs.ground_control import GroundControl

    gcs = GroundControl()
    await gcs.connect(f"udpin://127.0.0.1:{gcs_port}", streams=streams)
    try:
        ids = [v.sysid for v in await gcs.wait_for_vehicles(n, 60)][:n]
        await gcs.wait_for_streams(ids, 60.0)  # a stream profile in force before the first command
        await _takeoff(gcs, ids, 12.0, 1.0)
        frame = FleetFrame.at_home_of(gcs.vehicle(ids[0]))
        start = np.array([frame.vehicle_origin(gcs.vehicle(s)) + gcs.vehicle(s).pos_ned_m for s in ids]).mean(axis=0)
        start[2] = -12.0
        vel = np.array([2.0, 0.0, 0.0])
        plan = FormationPlan(Formation.grid(n, 5.0, columns=min(n, 10)), lambda t: Leader(start + vel * t, vel, 0.0),
                             limits=Limits(along_track_min_mps=None, speed_max_mps=5.0), rate_hz=rate_hz,
                             avoidance=avoidance)
        flight = FormationFlight(gcs, ids, plan, frame)
        stats = await flight.run(seconds)
        err = flight.slot_errors_m(seconds)
        await flight.disengage()
        return {"vehicles": n, **stats.summary(),
                "final_formation_error_m": round(float(err.max()), 3) if len(err) else None}
    finally:
        await gcs.close()


async def _fly_crossing(n: int, gcs_port: int, seconds: float | None, rate_hz: float, avoidance: str,
                        streams: str = "px4") -> dict:
    from bench.gcs_crossing import CrossingScene, fly_crossing
    from gcs.ground_control import GroundControl

    gcs = GroundControl()
    await gcs.connect(f"udpin://127.0.0.1:{gcs_port}", streams=streams)
    try:
        ids = [v.sysid for v in await gcs.wait_for_vehicles(n, 60)][:n]
        await gcs.wait_for_streams(ids, 60.0)  # a stream profile in force before the first command
        return await fly_crossing(gcs, ids, CrossingScene.for_fleet(n), rate_hz, avoidance, seconds)
    finally:
        await gcs.close()


def measure(n: int, seconds: float | None, rate_hz: float, scene: str = "grid", avoidance: str = "filter",
            streams: str = "px4") -> dict:
    """One size: an emulator process of n vehicles (its log in a temporary file) and this process's GCS."""
    from autopilot_sim.ports import free_port_plan

    base, gcs_port = free_port_plan(n)
    with tempfile.TemporaryDirectory(prefix="bench-gcs-") as tmp:
        cmd = [sys.executable, "-m", "autopilot_sim", "--vehicles", str(n), "--api-port-base", str(base),
               "--gcs-port", str(gcs_port), "--quiet"]
        if scene == "crossing":
            from bench.gcs_crossing import CrossingScene

            crossing = CrossingScene.for_fleet(n)
            world = Path(tmp) / "crossing.json"
            world.write_text(json.dumps(crossing.world()))
            cmd += ["--world", str(world)]
            fly = _fly_crossing(n, gcs_port, seconds, rate_hz, avoidance, streams)
            budget = (seconds or crossing.crossing_s) + crossing.intruder_period_s + 240
        else:
            seconds = 20.0 if seconds is None else seconds
            fly = _fly(n, gcs_port, seconds, rate_hz, avoidance, streams)
            budget = seconds + 180
        log_path = Path(tmp) / "emulator.log"
        with open(log_path, "w") as log:
            sim = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=log)
        try:
            t0 = time.monotonic()
            result = asyncio.run(asyncio.wait_for(fly, budget))
            result["wall_s"] = round(time.monotonic() - t0, 1)
        finally:
            sim.terminate()
            try:
                sim.wait(timeout=10)
            except subprocess.TimeoutExpired:
                sim.kill()
                sim.wait()
        log_text = log_path.read_text()
        result["emulator_crashes"] = log_text.count("CRASH")
        result["streams"] = streams
        if scene == "crossing":
            result["crash_log"] = [line for line in log_text.splitlines() if "CRASH" in line][:10]
    return result


def run(args: argparse.Namespace) -> int:
    sizes = [int(x) for x in str(args.vehicles).split(",") if x.strip()]
    if not sizes or min(sizes) < 1 or max(sizes) > 250:
        print("bench gcs: --vehicles wants sizes between 1 and 250, e.g. 5,20,50", file=sys.stderr)
        return 2
    if args.scene == "crossing" and min(sizes) < 2:
        print("bench gcs: --scene crossing needs at least 2 vehicles (two formations)", file=sys.stderr)
        return 2

    if not 1 <= args.networks <= 8:
        print("bench gcs: --networks wants 1 to 8", file=sys.stderr)
        return 2
    if args.networks > 1 and args.scene != "grid":
        print("bench gcs: --networks flies the grid scene only", file=sys.stderr)
        return 2

    results = []
    for n in sizes:
        if not args.json:
            print(f"flying {n} vehicles on {args.networks} network(s) ...", file=sys.stderr, flush=True)
        if args.networks > 1:
            from bench.gcs_networks import measure_networks

            results.append(measure_networks(n, args.networks, args.seconds, args.rate, args.avoidance, args.streams))
        else:
            results.append(measure(n, args.seconds, args.rate, args.scene, args.avoidance, args.streams))
    print(json.dumps({"results": results}))
    return 0
