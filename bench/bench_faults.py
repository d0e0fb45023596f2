"""`uavcluster bench faults`: the fault campaign of the reliability work, one JSON object last.

Each section starts its own stack (an emulator process, a service process, a SQLite file, on free
loopback ports), injects one kind of fault and measures what the officer would see:

  service_kill    water surveys of the demo river's 20 sites, each SIGKILLed once mid-flight at a
                  seeded random moment, restarted and resumed: missions lost, (site, indicator)
                  samples lost or duplicated, resume success.
  mavlink_fuzz    malformed and forged datagrams (bench/mavlink_fuzz.py) to the service's GCS port and
                  the vehicles' ports: processes alive, phantom vehicles, state fields corrupted, and
                  whether a dust survey still flies afterwards.
  cpu_starvation  a dust survey and a patrol with busy-loop processes beside the fleet: landing distance
                  from home of every vehicle.
  lossy           a dust survey, water sampling and a patrol on a clean link, then through
                  bench/lossy_relay.py (--loss each way, 0..--jitter-ms delay): done, sample ratio
                  against the clean run, first setpoint, minimum separation (sampled from /vehicles).
  signing         an emulated vehicle with a MAVLink 2 signing key: unsigned, forged and replayed
                  ARM commands obeyed (bench/signing_probe.py), a signed ARM as the control.
  api_fuzz        schemathesis against the API (bench/api_fuzz.py, in-process, no vehicles, seeded):
                  cases, server errors and schema violations.

Goals (issue 12): 0 phantom vehicles and 0 corrupted fields; 0 unsigned commands accepted with signing
on; lossy-link missions done with >= 95 % of a clean run's samples and the first setpoint <= 5 s; 0
missions lost and 0 duplicated samples; every landing within 3 m of home; 0 server errors and 0
schema violations from schemathesis.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from . import fault_sections

SECTIONS = ("lossy", "service_kill", "mavlink_fuzz", "signing", "cpu_starvation", "api_fuzz")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sections", default=",".join(SECTIONS), help=f"comma-separated subset of {','.join(SECTIONS)}")
    p.add_argument("--vehicles", type=int, default=5)
    p.add_argument("--speedup", type=float, default=4.0, help="emulator speedup of the sections that fly missions")
    p.add_argument("--kills", type=int, default=5, help="service_kill: SIGKILLs (one per water survey)")
    p.add_argument("--datagrams", type=int, default=20000, help="mavlink_fuzz: datagrams sent")
    p.add_argument("--hogs", type=int, default=2, help="cpu_starvation: busy-loop processes beside the fleet")
    p.add_argument("--loss", type=float, default=0.3, help="lossy: drop probability each way")
    p.add_argument("--jitter-ms", type=float, default=100.0, help="lossy: uniform delay 0..this per datagram")
    p.add_argument("--lossy-missions", default="dust,water,patrol", help="lossy: which missions to fly")
    p.add_argument("--lossy-speedup", type=float, default=2.0,
                   help="lossy: emulator speedup (the link's delays are wall-clock, so they weigh more when faster)")
    p.add_argument("--fuzz-examples", type=int, default=40,
                   help="api_fuzz: generated cases per API operation and generation mode (positive, negative)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--workdir", help="keep the stacks' logs and databases here (default: a temporary directory)")
    p.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    wanted = [s.strip() for s in str(args.sections).split(",") if s.strip()]
    unknown = [s for s in wanted if s not in SECTIONS]
    if not wanted or unknown:
        print(f"bench faults: unknown section(s) {unknown}; choose from {','.join(SECTIONS)}")
        return 2
    with tempfile.TemporaryDirectory(prefix="uavc-faults-") as tmp:
        workdir = Path(args.workdir) if args.workdir else Path(tmp)
        report: dict = {"seed": args.seed}
        t_all = time.monotonic()
        for name in wanted:
            t0 = time.monotonic()
            if name == "service_kill":
                out = fault_sections.service_kill(workdir, args.vehicles, args.speedup, args.kills, args.seed)
            elif name == "lossy":
                out = fault_sections.lossy(workdir, args.vehicles, args.lossy_speedup, args.loss, args.jitter_ms,
                                           args.seed, tuple(k.strip() for k in args.lossy_missions.split(",")))
            elif name == "signing":
                out = fault_sections.signing(workdir, args.seed)
            elif name == "api_fuzz":
                from .api_fuzz import api_fuzz

                out = api_fuzz(workdir / "api_fuzz", args.fuzz_examples, args.seed)
            elif name == "mavlink_fuzz":
                out = fault_sections.mavlink_fuzz(workdir, args.vehicles, args.speedup, args.datagrams, args.seed)
            else:
                out = fault_sections.cpu_starvation(workdir, args.vehicles, args.speedup, args.hogs,
                                                    ("dust", "patrol"))
            out["section_wall_s"] = round(time.monotonic() - t0, 1)
            report[name] = out
            if not args.json:
                print(f"{name}: {json.dumps(out)[:400]}", file=sys.stderr)
        report["wall_s"] = round(time.monotonic() - t_all, 1)
    print(json.dumps(report))
    return 0
