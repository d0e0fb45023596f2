"""`uavcluster serve` (the API + GCS), `uavcluster up` (the whole stack) and `uavcluster officer`.

`up` is what `make run` calls: it launches the simulated fleet as a separate process (the one
place the api package starts the emulator, as DESIGN.md allows), creates a commander token,
prints how to use it, and serves the API until Ctrl-C.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

from .settings import UavClusterSettings, parse_origin, parse_vehicle_ids

DEFAULT_PORT = UavClusterSettings.model_fields["port"].default
# Without --allow-vehicles, `serve` admits the cluster `make run` and the compose file start (ids
# 1-5), never whatever ids datagrams claim; `up` admits exactly the fleet it launches.
DEFAULT_ALLOWED_VEHICLES = "1-5"


def _origin(text: str) -> tuple[float, float, float]:
    try:
        return parse_origin(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _vehicle_ids(text: str) -> frozenset[int]:
    try:
        return parse_vehicle_ids(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _network(text: str):
    from gcs.networks import NetworkError, NetworkSpec

    try:
        return NetworkSpec.parse(text)
    except NetworkError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def _forward(text: str):
    from gcs.errors import LinkError
    from gcs.forwarding import ForwardSpec

    try:
        return ForwardSpec.parse(text)
    except LinkError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from exc


def add_serve_arguments(p: argparse.ArgumentParser) -> None:
    # Every default is None: a flag left out is taken from UAVCLUSTER_<NAME> or UavClusterSettings'
    # default (UavClusterSettings.from_args), so the three sources are merged in one place.
    p.add_argument("--host", default=None, help="address to serve on (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help=f"(default {DEFAULT_PORT})")
    p.add_argument("--db", default=None,
                   help="SQLAlchemy URL (default sqlite:///uavcluster.db; postgresql+psycopg://... works too)")
    p.add_argument("--connect", action="append", default=None, metavar="URL",
                   help="MAVLink link(s) to the vehicles (default udpin://0.0.0.0:14550)")
    p.add_argument("--network", action="append", type=_network, default=None,
                   metavar="NAME=URL[,sysid_offset=N][,allow=IDS][,signing_key_file=PATH][,heartbeat_hz=X][,tlog=PATH]",
                   help="a MAVLink network of its own (repeatable): its vehicles' ids are sysid_offset + their system"
                        " ids; beside it each --connect URL is a network too (offset 0)")
    p.add_argument("--forward", action="append", type=_forward, default=None, metavar="URL[,network=NAME][,readonly]",
                   help="also relay the vehicles' MAVLink to udpout://HOST:PORT or udpin://0.0.0.0:PORT (to every "
                        "peer that sent there), e.g. for QGroundControl, and its frames to the vehicles (repeatable;"
                        " one network each, default the first; readonly: its commands are dropped)")
    p.add_argument("--forward-readonly", action="store_true", default=None,
                   help="every --forward endpoint read-only: forwarded GCSs may read (heartbeats, parameter and "
                        "mission reads) but their commands are dropped (still audited)")
    p.add_argument("--time-scale", type=float, default=None,
                   help="vehicle seconds per wall second (match the emulator's --speedup; default 1)")
    p.add_argument("--origin", type=_origin, default=None,
                   help="fleet frame origin LAT,LON,ALT (default: home of the lowest vehicle id)")
    p.add_argument("--map", default=None, metavar="GEOJSON",
                   help="known obstacles (FeatureCollection of Points with radius_m, or Polygons): missions are "
                        "checked against them and formations avoid them; world:demo takes a bundled world's")
    p.add_argument("--geofence", default=None, metavar="GEOJSON",
                   help="a Polygon (lon/lat) every mission must stay inside")
    p.add_argument("--signing-key-file", default=None, metavar="PATH",
                   help="MAVLink 2 signing key (created with mode 0600 if missing): the GCS signs what it sends and "
                        "believes only frames signed with it; `uavcluster gcs signing setup` gives it to vehicles")
    p.add_argument("--allow-vehicles", type=_vehicle_ids, default=None, metavar="IDS",
                   help="system ids that may become vehicles, e.g. 1-250 or 1,2,5-8 (serve: "
                        f"{DEFAULT_ALLOWED_VEHICLES}; up: 1..--vehicles); a frame from any other id is dropped "
                        "and raises an alert")
    p.add_argument("--max-range-m", type=float, default=None,
                   help="no mission or fleet command flies farther than this from a vehicle's home (default 3000)")
    p.add_argument("--max-body-bytes", type=int, default=None,
                   help="request bodies above this get a 413 before they are parsed (default 1 MiB)")
    p.add_argument("--cors-origin", action="append", default=None, metavar="ORIGIN",
                   help="a browser origin allowed to call the API (repeat for more; default: none, CORS off)")
    p.add_argument("--metrics-token", default=None, metavar="TOKEN",
                   help="a scrape token that also opens /metrics (for Prometheus' bearer_token), besides officers'")
    p.add_argument("--tiles", default=None, metavar="URL",
                   help="an XYZ tile URL, e.g. https://tiles.example/{z}/{x}/{y}.png, that the web console adds "
                        "under its offline base map (default: none, the console draws only what the service knows)")
    p.add_argument("--log-level", default=None, help="(default warning)")


def add_up_arguments(p: argparse.ArgumentParser) -> None:
    add_serve_arguments(p)
    p.add_argument("--vehicles", type=int, default=5)
    p.add_argument("--world", default="demo")
    p.add_argument("--speedup", type=float, default=1.0)
    p.add_argument("--gcs-port", type=int, default=14550)
    p.add_argument("--networks", type=int, default=1,
                   help="K emulator processes of --vehicles each, emulator k on GCS port --gcs-port+k as network "
                        "net<k> (sysid_offset k*100 per started hundred of --vehicles; default 1: one emulator)")
    p.add_argument("--officer", default="commander", help="name of the officer whose token is printed")
    p.add_argument("--battery-mah", type=float, default=10000.0,
                   help="battery capacity of the simulated quadrotors (BAT1_CAPACITY; 10 Ah flies ~30 min)")


def add_officer_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="officer_action", required=True)
    add = sub.add_parser("add", help="create an officer (or renew its token) and print the token")
    add.add_argument("name")
    add.add_argument("--role", choices=("commander", "observer"), required=True)
    revoke = sub.add_parser("revoke", help="revoke an officer's token")
    revoke.add_argument("name")
    sub.add_parser("list", help="list officers")
    for q in (add, revoke, sub.choices["list"]):
        q.add_argument("--db", default=None, help="SQLAlchemy URL (default $UAVCLUSTER_DB or sqlite:///uavcluster.db)")


def _settings(args: argparse.Namespace, obstacle_map: dict | None = None):
    """The service's settings from the flags (over UAVCLUSTER_* and the defaults): the map and the
    fence read and checked, so a bad one stops the service at start, not at the first mission."""
    import json

    from mission.planner import MissionLimits

    from .service import ServiceSettings

    config = UavClusterSettings.from_args(args)
    if config.map and config.map.startswith("world:"):  # the obstacles of one of the emulator's bundled worlds
        obstacle_map = world_obstacle_map(config.map.removeprefix("world:"))
    elif config.map:
        obstacle_map = json.loads(Path(config.map).read_text())
    fence = json.loads(Path(config.geofence).read_text()) if config.geofence else None
    if fence is not None:
        from mission.geo import parse_area

        parse_area(fence)
    allowed = config.allow_vehicles or parse_vehicle_ids(DEFAULT_ALLOWED_VEHICLES)
    from gcs.networks import networks_from_flags

    networks = networks_from_flags(args.connect, getattr(args, "network", None), allowed)  # NetworkError: a ValueError
    forwards = list(getattr(args, "forward", None) or [])
    names = [n.name for n in networks] or [f"link{k}" for k in range(len(config.connect))]
    for forward in forwards:  # checked here so that a typo stops `serve` with its message, not in the lifespan
        if forward.network is not None and forward.network not in names:
            raise ValueError(f"--forward {forward}: no network {forward.network!r} (known: {', '.join(names)})")
    return ServiceSettings(db_url=config.db, signing_key=signing_key(config), gcs_urls=list(config.connect),
                           time_scale=config.time_scale, origin=config.origin, obstacle_map=obstacle_map,
                           geofence=fence, allowed_vehicles=allowed, networks=networks,
                           limits=MissionLimits(max_range_m=config.max_range_m),
                           cors_origins=tuple(config.cors_origin), metrics_token=config.metrics_token,
                           tiles_url=config.tiles, forwards=forwards,
                           forward_readonly=bool(getattr(args, "forward_readonly", None)))


def signing_key(args) -> bytes | None:
    """The key of --signing-key-file (args: the flags or UavClusterSettings), created on first use;
    None without the flag."""
    if not getattr(args, "signing_key_file", None):
        return None
    from gcs.signing import load_or_create_key_file

    return load_or_create_key_file(args.signing_key_file)


def world_path(world: str) -> Path:
    """A world name of the emulator's bundled worlds ("demo") or a file."""
    bundled = Path(__file__).resolve().parent.parent / "autopilot_sim" / "worlds" / f"{world}.json"
    return bundled if bundled.exists() else Path(world)


def world_obstacle_map(world: str) -> dict:
    """The simulated world's obstacles as the GeoJSON map an operator would load for a real site."""
    import json

    import pymap3d

    data = json.loads(world_path(world).read_text())
    home = data.get("home", {})
    lat0, lon0, alt0 = home.get("lat_deg", 30.2741), home.get("lon_deg", 120.1551), home.get("alt_m", 10.0)
    features = []
    for k, ob in enumerate(data.get("obstacles", [])):
        lat, lon, _ = pymap3d.ned2geodetic(ob["north_m"], ob["east_m"], 0.0, lat0, lon0, alt0)
        features.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [float(lon), float(lat)]},
                         "properties": {"name": f"obstacle {k + 1}", "radius_m": ob["radius_m"],
                                        "height_m": ob.get("height_m")}})
    return {"type": "FeatureCollection", "features": features}


def _uvicorn(args: argparse.Namespace, settings) -> int:
    import uvicorn

    from .app import create_app

    config = UavClusterSettings.from_args(args)
    logging.basicConfig(level=config.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    uvicorn.run(create_app(settings, max_body_bytes=config.max_body_bytes), host=config.host, port=config.port,
                log_level=config.log_level, access_log=False)
    return 0


def run_serve(args: argparse.Namespace) -> int:
    os.environ.setdefault("MAVLINK20", "1")
    try:
        settings = _settings(args)
    except (OSError, ValueError) as exc:  # unreadable or invalid --map / --geofence, a bad UAVCLUSTER_* value
        print(f"uavcluster serve: {exc}", file=sys.stderr)
        return 2
    return _uvicorn(args, settings)


def run_officer(args: argparse.Namespace) -> int:
    from sqlalchemy import select

    from .auth import add_officer, revoke_officer
    from .db import Officer, make_engine, session_factory

    engine = make_engine(UavClusterSettings.from_args(args).db)
    with session_factory(engine)() as s:
        if args.officer_action == "add":
            try:
                token = add_officer(s, args.name, args.role)
            except ValueError as exc:
                print(f"uavcluster officer: {exc}", file=sys.stderr)
                return 2
            print(token)
        elif args.officer_action == "revoke":
            if not revoke_officer(s, args.name):
                print(f"uavcluster officer: no officer {args.name!r}", file=sys.stderr)
                return 1
            print(f"revoked {args.name}")
        else:
            for o in s.scalars(select(Officer).order_by(Officer.name)):
                print(f"{o.name}\t{o.role}\t{'revoked' if o.revoked else 'active'}\t{o.created_at:%Y-%m-%d %H:%M}")
    engine.dispose()
    return 0


def up_allowed_vehicles(args: argparse.Namespace) -> frozenset[int]:
    """`up` admits the ids of the fleet it launches (the emulator numbers them 1..--vehicles)."""
    return args.allow_vehicles or frozenset(range(1, args.vehicles + 1))


def up_networks(args: argparse.Namespace) -> list:
    """`up --networks K`: emulator k's network (gcs.networks.NetworkSpec), listening on --gcs-port + k with
    sysid_offset k * 100 per started hundred of --vehicles (5 vehicles: ids 1-5, 101-105; 200: 1-200, 201-400).
    Networks of 100 vehicles or more ask for the lean stream profile: PX4's 50 Hz streams of a few hundred
    vehicles are more than one service can read (gcs.stream_watch)."""
    from gcs.networks import NetworkSpec

    step = 100 * math.ceil(args.vehicles / 100)
    streams = "lean" if args.vehicles >= 100 else "px4"
    return [NetworkSpec(f"net{k}", f"udpin://0.0.0.0:{args.gcs_port + k}", k * step,
                        frozenset(range(1, args.vehicles + 1)), streams=streams) for k in range(args.networks)]


def run_up(args: argparse.Namespace) -> int:
    os.environ.setdefault("MAVLINK20", "1")
    from .auth import add_officer
    from .db import make_engine, session_factory

    if not 1 <= args.networks <= 8 or (args.networks > 1 and (args.network or args.connect)):
        print("uavcluster up: --networks wants 1 to 8, and starts its own networks (no --network or --connect)",
              file=sys.stderr)
        return 2
    networks = up_networks(args) if args.networks > 1 else []
    args.network = networks or None
    args.connect = None if networks else (args.connect or [f"udpin://0.0.0.0:{args.gcs_port}"])
    args.allow_vehicles = up_allowed_vehicles(args)
    if args.time_scale is None and args.speedup != 1.0:
        args.time_scale = args.speedup
    try:
        config = UavClusterSettings.from_args(args)
        key = signing_key(config)  # before the emulator starts: it reads the same file
    except ValueError as exc:
        print(f"uavcluster up: {exc}", file=sys.stderr)
        return 2
    engine = make_engine(config.db)
    with session_factory(engine)() as s:
        token = add_officer(s, args.officer, "commander")
    engine.dispose()
    sim_cmd = [sys.executable, "-m", "autopilot_sim", "--vehicles", str(args.vehicles), "--world", args.world,
               "--speedup", str(args.speedup), "--param", f"BAT1_CAPACITY={args.battery_mah:g}", "--quiet"]
    if key is not None:
        sim_cmd += ["--signing-key", str(Path(config.signing_key_file).expanduser().resolve())]
    # Emulator k sends to GCS port --gcs-port + k (inside the gap 14550-14559 that the first emulator's API
    # ports skip), its vehicles stand on the spawn slots after emulator k-1's, and its API ports start
    # 1000 above the previous emulator's.
    sims = [subprocess.Popen([*sim_cmd, "--gcs-port", str(args.gcs_port + k), *(
        ["--spawn-slot-base", str(k * args.vehicles), "--api-port-base", str(14540 + 1000 * k)] if k else [])],
        cwd=Path(__file__).resolve().parent.parent) for k in range(args.networks)]
    base = f"http://{config.host}:{config.port}"
    gcs_ports = (f"UDP {args.gcs_port}" if not networks else
                 "UDP " + ", ".join(f"{n.url.rsplit(':', 1)[1]} (network {n.name}, vehicles "
                                    f"{n.sysid_offset + 1}-{n.sysid_offset + args.vehicles})" for n in networks))
    headline = (f"uav-cluster is starting: {args.vehicles * args.networks} simulated quadrotors (world {args.world!r}),"
                f" GCS on {gcs_ports},")
    print(f"""
{headline}
API on {base} (OpenAPI: {base}/docs), database {config.db}.

Token of officer {args.officer!r} (commander):
  export TOKEN={token}

First mission (a PM2.5 survey of the demo area, before sprinkling):
  curl -s -X POST {base}/api/v1/missions -H "Authorization: Bearer $TOKEN" \\
       -H 'Content-Type: application/json' -d @examples/dust_before.json
""", flush=True)
    try:
        return _uvicorn(args, _settings(args, None if args.map else world_obstacle_map(args.world)))
    finally:
        for sim in sims:
            sim.send_signal(signal.SIGTERM)
        for sim in sims:
            try:
                sim.wait(timeout=10)
            except subprocess.TimeoutExpired:
                sim.kill()
