"""The `uavcluster` command: one console script; a subcommand imports only what it needs.

The `sim` subcommand is the launcher of the embedded simulated fleet, and `payload` of the
payload component beside a PX4 SITL vehicle (the places `api` reaches into `autopilot_sim`,
lazily, as DESIGN.md allows for the emulator's launchers).
"""

from __future__ import annotations

import argparse
import importlib
import sys

# bench name -> (module, help). Modules are imported only when that benchmark is asked for.
BENCHMARKS = {
    "sim": ("bench.bench_sim", "emulator throughput in real time"),
    "formation": ("bench.bench_formation", "the paper's Table 1 formation on the emulator plant"),
    "control": ("bench.bench_control", "control tick cost against cluster size"),
    "gcs": ("bench.bench_gcs", "the central loop flying emulated vehicles over UDP"),
    "avoidance": ("bench.bench_avoidance", "the paper's collision-avoidance campaign, methods side by side"),
    "plant": ("bench.bench_plant", "batch plant frame cost, numpy against the numba kernel"),
    "api": ("bench.bench_api", "reads and mission submissions against the running stack"),
    "fidelity": ("bench.bench_fidelity", "emulator against PX4 SIH: takeoff, offboard step, RTL figures"),
    "qp": ("bench.bench_qp", "QP backends (OSQP, DAQP, PIQP) on QPs recorded from the campaign's MPC"),
    "faults": ("bench.bench_faults", "fault campaign: service kills, forged MAVLink, CPU starvation"),
    "console": ("bench.bench_console", "the web console in headless Chromium: first paint, frame rate, latency"),
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="uavcluster", description="uav-cluster: one officer, many UAVs")
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("sim", help="run simulated PX4 quadrotors (MAVLink over UDP)")
    payload = sub.add_parser("payload", help="the PM2.5/water payload component (191) beside a PX4 SITL vehicle")
    gcs = sub.add_parser("gcs", help="fly running vehicles: status, group commands, formation flight")
    serve = sub.add_parser("serve", help="the REST API and the GCS (connects to running vehicles)")
    up = sub.add_parser("up", help="the whole stack: simulated fleet + GCS + API (what `make run` starts)")
    officer = sub.add_parser("officer", help="officers and their tokens")
    evaluate = sub.add_parser("evaluate", help="evaluate measurements from a file")
    mission = sub.add_parser("mission", help="create, watch and read missions of a running service")
    bench = sub.add_parser("bench", help="benchmarks (each prints one JSON object last)")
    bench_sub = bench.add_subparsers(dest="bench", required=True)

    command = argv[0] if argv else None
    if command == "sim":
        from autopilot_sim import cli as sim_cli

        sim_cli.add_arguments(sim)
    if command == "payload":
        from autopilot_sim import payload_cli

        payload_cli.add_arguments(payload)
    if command == "gcs":
        from gcs import cli as gcs_cli

        gcs_cli.add_arguments(gcs)
    if command in ("serve", "up", "officer"):
        from api import serve as serve_cli

        {"serve": serve_cli.add_serve_arguments, "up": serve_cli.add_up_arguments,
         "officer": serve_cli.add_officer_arguments}[command]({"serve": serve, "up": up, "officer": officer}[command])
    if command == "mission":
        from api import client_cli

        client_cli.add_arguments(mission)
    if command == "evaluate":
        from mission import evaluate_cli

        evaluate_cli.add_arguments(evaluate)
    modules = {}
    for name, (module, help_text) in BENCHMARKS.items():
        p = bench_sub.add_parser(name, help=help_text)
        if command == "bench" and len(argv) > 1 and argv[1] == name:
            modules[name] = importlib.import_module(module)
            modules[name].add_arguments(p)

    args = parser.parse_args(argv)
    if args.command == "sim":
        return sim_cli.run(args)
    if args.command == "payload":
        return payload_cli.run(args)
    if args.command == "gcs":
        return gcs_cli.run(args)
    if args.command == "serve":
        return serve_cli.run_serve(args)
    if args.command == "up":
        return serve_cli.run_up(args)
    if args.command == "officer":
        return serve_cli.run_officer(args)
    if args.command == "mission":
        return client_cli.run(args)
    if args.command == "evaluate":
        return evaluate_cli.run(args)
    if args.command == "bench":
        return modules[args.bench].run(args)
    parser.error("unknown command")
    return 2


if __name__ == "__main__":
    sys.exit(main())
