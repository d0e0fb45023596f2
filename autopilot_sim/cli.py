"""`uavcluster sim`: run N simulated PX4 quadrotors, each its own MAVLink system."""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import json
import logging
import sys

from gcs.signing import SigningError, parse_key

from .errors import SimError
from .fleet import Fleet, FleetConfig
from .mavlink_server import API_PORT_BASE, GCS_PORT, SimServer, api_port
from .params import SPECS
from .ports import PX4_LOCAL_PORT_BASE
from .runner import Runner
from .world import Home, World


def _home(text: str) -> Home:
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError("--home wants LAT,LON,ALT (degrees, degrees, metres AMSL)") from exc
    if not (-90 <= lat <= 90 and -180 <= lon <= 180):
        raise argparse.ArgumentTypeError("--home latitude/longitude out of range")
    return Home(lat, lon, alt)


def _param(text: str) -> tuple[str, float]:
    name, _, value = text.partition("=")
    if name not in SPECS:
        raise argparse.ArgumentTypeError(f"unknown parameter {name!r}")
    try:
        return name, float(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--param {name}: {value!r} is not a number") from exc


def _local_ports(text: str) -> tuple[int, int]:
    try:
        parts = [int(x) for x in text.split(",")]
    except ValueError as exc:
        raise argparse.ArgumentTypeError("--local-port-base wants GCS,API (e.g. 18570,14580) or 0") from exc
    if len(parts) == 1 and parts[0] == 0:
        return 0, 0
    if len(parts) != 2 or not all(0 <= x <= 65535 - 256 for x in parts):
        raise argparse.ArgumentTypeError("--local-port-base wants GCS,API (e.g. 18570,14580) or 0")
    return parts[0], parts[1]


def _signing_key(text: str) -> bytes:
    try:
        return parse_key(text)
    except SigningError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicles", type=int, default=1, help="number of quadrotors (at most 250 per emulator)")
    p.add_argument("--sysid-base", type=int, default=1, help="system id of vehicle 0 (default 1)")
    p.add_argument("--spawn-slot-base", type=int, default=0,
                   help="vehicle k stands on the world's spawn slot BASE+k (default 0): a second emulator of the"
                        " same world, on another GCS network, continues the first one's grid")
    p.add_argument("--world", help="world JSON file (obstacles, intruders, PM2.5 field, water sites)")
    p.add_argument("--home", type=_home, help="world origin LAT,LON,ALT (overrides the world file)")
    p.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--gcs-host", default="127.0.0.1", help="where the GCS link sends (default 127.0.0.1)")
    p.add_argument("--bind-host", default="127.0.0.1",
                   help="address the vehicles' UDP sockets bind (default 127.0.0.1: this host only; 0.0.0.0 lets"
                        " other hosts reach them, e.g. a GCS in another container)")
    p.add_argument("--gcs-port", type=int, default=GCS_PORT, help="GCS port (default 14550)")
    p.add_argument("--api-host", default="127.0.0.1", help="where the offboard/API links send")
    p.add_argument("--api-port-base", type=int, default=API_PORT_BASE,
                   help="API port of vehicle 0 (default 14540); see README for the scheme")
    p.add_argument("--local-port-base", type=_local_ports, default=None, metavar="GCS,API",
                   help="local UDP ports: vehicle k binds its GCS link to GCS+k and its offboard link to API+k"
                        " (PX4 SITL's 18570,14580 with the default remote ports; else ephemeral); 0 = ephemeral")
    p.add_argument("--no-payload", action="store_true",
                   help="no payload component (191) in the emulator: run `uavcluster payload` beside it instead")
    p.add_argument("--physics-hz", type=float, default=250.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--noise", action="store_true",
                   help="PX4 SIH-like estimator noise on reported position, velocity (SIM_EST_NOISE=1, --seed)")
    p.add_argument("--wind", default="0,0,0", help="steady wind N,E,D in m/s")
    p.add_argument("--disturbance", type=float, default=None,
                   help="F of the per-axis disturbance F*sin(t) in m/s^2 (paper: 0.6)")
    p.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="set a parameter on every vehicle at start (repeatable)")
    p.add_argument("--signing-key", type=_signing_key, default=None, metavar="HEX|FILE",
                   help="MAVLink 2 signing key of every vehicle (64 hex digits or a key file): frames are signed"
                        " and only signed ones obeyed, like PX4 with a key on its SD card")
    p.add_argument("--signing-dir", default=None, metavar="DIR",
                   help="keep each vehicle's signing key in DIR/<sysid>/mavlink-signing-key.bin (PX4's file), so a"
                        " key set with SETUP_SIGNING survives a restart")
    p.add_argument("--duration", type=float, default=None, help="stop after this many wall seconds")
    p.add_argument("--quiet", action="store_true")


def _check_reachable(bind_host: str, *remotes: str) -> None:
    """A socket bound to loopback cannot send to another host: say so before a silent fleet."""
    try:
        if not ipaddress.ip_address(bind_host).is_loopback:
            return
    except ValueError:
        return  # a host name: the bind itself says whether it works
    for host in remotes:
        try:
            loopback = ipaddress.ip_address(host).is_loopback
        except ValueError:
            loopback = host == "localhost"
        if not loopback:
            raise SimError(f"--bind-host {bind_host} cannot reach {host}: bind --bind-host 0.0.0.0 (or an address"
                           f" of this host on that network) to talk to other hosts")


def build_server(args: argparse.Namespace) -> SimServer:
    world = World.from_file(args.world) if args.world else World()
    if args.home:
        world.home = args.home
    try:
        wind = tuple(float(x) for x in args.wind.split(","))
        assert len(wind) == 3
    except (ValueError, AssertionError) as exc:
        raise SimError("--wind wants N,E,D in m/s") from exc
    config = FleetConfig(
        vehicles=args.vehicles, sysid_base=args.sysid_base, physics_hz=args.physics_hz, seed=args.seed,
        spawn_slot_base=getattr(args, "spawn_slot_base", 0),
        wind_ned_mps=wind,
        disturbance_mps2=args.disturbance,
        param_overrides={**({"SIM_EST_NOISE": 1.0} if getattr(args, "noise", False) else {}), **dict(args.param)},
    )
    local = args.local_port_base
    if local is None:
        # PX4's fixed local ports with PX4's remote ports; a moved plan (tests, benchmarks,
        # several emulators side by side) binds ephemeral ports so emulators never collide.
        px4_plan = args.api_port_base == API_PORT_BASE and args.gcs_port == GCS_PORT
        local = PX4_LOCAL_PORT_BASE if px4_plan else (0, 0)
    _check_reachable(args.bind_host, args.gcs_host, args.api_host)
    return SimServer(Fleet(config, world), gcs_host=args.gcs_host, gcs_port=args.gcs_port, bind_host=args.bind_host,
                     api_host=args.api_host, api_port_base=args.api_port_base, local_port_base=local,
                     payload=not args.no_payload, signing_key=getattr(args, "signing_key", None),
                     signing_dir=getattr(args, "signing_dir", None))


def connection_help(server: SimServer, args: argparse.Namespace) -> str:
    n = server.fleet.count
    h = server.fleet.world.home
    gcs_local = server.links[0].endpoints[1].local_port
    api_local = server.links[0].endpoints[0].local_port
    lines = [
        f"uav-cluster emulator: {n} PX4-like quadrotor(s), sysid {args.sysid_base}..{args.sysid_base + n - 1},"
        f" home {h.lat_deg:.6f},{h.lon_deg:.6f}"
        f" {h.alt_m:.1f} m AMSL, speedup {args.speedup:g}",
        f"  GCS link: every vehicle -> udp {args.gcs_host}:{args.gcs_port} (QGroundControl listens there)",
        f"  local ports of vehicle 0: GCS link {gcs_local}, offboard link {api_local}"
        + ("" if args.no_payload else "; payload component 191 on both links"),
        "  MAVLink 2 signing: " + ("on (only signed frames are obeyed)" if server.links[0].signing.active
                                   else "off (a SETUP_SIGNING turns it on)"),
    ]
    shown = min(n, 3)
    for k in range(shown):
        port = api_port(k, args.api_port_base)
        lines.append(f"  vehicle {k} (sysid {args.sysid_base + k}) API link -> udp {args.api_host}:{port}")
    if n > shown:
        lines.append(f"  ... vehicle k -> {args.api_port_base}+k for k<10, {args.api_port_base}+10+k from k=10")
    lines += [
        "Connect with:",
        f"  MAVSDK:     await mavsdk.add_any_connection('udpin://0.0.0.0:{api_port(0, args.api_port_base)}')",
        f"  MAVProxy:   mavproxy.py --master=udpin:0.0.0.0:{args.gcs_port}",
        f"  QGroundControl: start it; it listens on UDP {args.gcs_port} and shows all {n} vehicle(s)",
        "Ctrl-C stops.",
    ]
    return "\n".join(lines)


async def _serve(args: argparse.Namespace) -> int:
    server = build_server(args)
    runner = Runner(server, speedup=args.speedup)
    runner.install_signal_handlers()
    if not args.quiet:
        print(connection_help(server, args), flush=True)
    print(json.dumps({"event": "ready", "vehicles": server.fleet.count, "gcs_port": args.gcs_port}), flush=True)
    try:
        stats = await runner.run(duration_s=args.duration)
    finally:
        server.close()
    if not args.quiet:
        print(f"stopped after {stats.sim_s:.1f} s simulated, realtime factor {stats.realtime_factor:.3f}",
              flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="uavcluster sim", description=__doc__)
    add_arguments(parser)
    args = parser.parse_args(argv)
    return run(args)


def run(args: argparse.Namespace) -> int:
    # Crashes and handler faults go to stderr, so a supervisor (or a test) can see them.
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return asyncio.run(_serve(args))
    except SimError as exc:
        print(f"uavcluster sim: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"uavcluster sim: socket error: {exc}", file=sys.stderr)
        return 2
