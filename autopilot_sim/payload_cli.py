"""`uavcluster payload`: the payload component (191) as its own process, beside a real PX4 SITL.

It joins the vehicle's MAVLink network like a companion computer: PX4 SITL instance k sends its
onboard link from UDP 14580+k to 14540+k and forwards between its links, so
`--connect udpin:0.0.0.0:14540` reaches the vehicle and, through PX4, the GCS on 14550. It
learns the vehicle from its HEARTBEAT (or --sysid), follows GLOBAL_POSITION_INT, HOME_POSITION,
EXTENDED_SYS_STATE and MISSION_ITEM_REACHED, converts the position into the world's frame
(anchored at the world file's home/origin, else at the vehicle's home) and sends what
payload.PayloadComponent decides, exactly as the emulator's in-process payload does.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time

import numpy as np

from .errors import SimError
from .geo import LocalFrame
from .payload import COMPID, SPECS, PayloadComponent
from .world import World

log = logging.getLogger("autopilot_sim.payload")
REACHED_REPEAT_S = 5.0  # the same item reported again within this is one arrival


def _param(text: str) -> tuple[str, float]:
    name, _, value = text.partition("=")
    if name not in SPECS:
        raise argparse.ArgumentTypeError(f"unknown payload parameter {name!r} (known: {', '.join(SPECS)})")
    try:
        return name, float(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--param {name}: {value!r} is not a number") from exc


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--connect", default="udpin:0.0.0.0:14540",
                   help="pymavlink URL of the vehicle's link (PX4 SITL instance k: udpin:0.0.0.0:14540+k)")
    p.add_argument("--world", required=True, help="world JSON file (or 'demo'): PM2.5 field and water sites")
    p.add_argument("--sysid", type=int, default=None,
                   help="the vehicle's system id (default: the first autopilot heard)")
    p.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                   help="initial payload parameter (PLD_PM25_PHASE, PLD_WATER_PERIOD, PLD_PM25_RATE, PLD_SITE_RAD)")
    p.add_argument("--seed", type=int, default=None, help="sensor noise seed")
    p.add_argument("--duration", type=float, default=None, help="stop after this many wall seconds")


class VehicleView:
    """What the payload knows of its vehicle, from the autopilot's own telemetry."""

    def __init__(self, world: World):
        self.world = world
        self.frame: LocalFrame | None = None
        if world.origin is not None:
            self.frame = LocalFrame(world.origin.lat_deg, world.origin.lon_deg, world.origin.alt_m)
        self.pos_ned: np.ndarray | None = None
        self.boot_ms: int | None = None
        self.landed_state: int | None = None
        self.relative_alt_m = 0.0

    def on_home(self, msg) -> None:
        if self.frame is None:
            self.frame = LocalFrame(msg.latitude / 1e7, msg.longitude / 1e7, msg.altitude / 1000.0)

    def on_position(self, msg) -> None:
        self.boot_ms = msg.time_boot_ms
        self.relative_alt_m = msg.relative_alt / 1000.0
        if self.frame is not None:
            self.pos_ned = np.array(self.frame.to_ned(msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000.0))

    @property
    def in_air(self) -> bool:
        from pymavlink.dialects.v20 import common as m

        if self.landed_state is not None and self.landed_state != m.MAV_LANDED_STATE_UNDEFINED:
            return self.landed_state in (m.MAV_LANDED_STATE_IN_AIR, m.MAV_LANDED_STATE_TAKEOFF,
                                         m.MAV_LANDED_STATE_LANDING)
        return self.relative_alt_m > 1.0  # no EXTENDED_SYS_STATE: go by height


def serve(args: argparse.Namespace) -> int:
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as m

    world = World.from_file(args.world)
    conn = mavutil.mavlink_connection(args.connect, source_system=args.sysid or 1, source_component=COMPID,
                                      dialect="common")
    view = VehicleView(world)
    rng = np.random.default_rng(args.seed)
    component = PayloadComponent(args.sysid or 0, world, rng, dict(args.param))
    sysid = args.sysid
    last_reached: tuple[int, float] | None = None
    start = time.monotonic()
    print(json.dumps({"event": "ready", "connect": args.connect, "sysid": sysid, "compid": COMPID}), flush=True)
    while args.duration is None or time.monotonic() - start < args.duration:
        msg = conn.recv_match(blocking=True, timeout=0.02)
        while msg is not None:
            kind = msg.get_type()
            src, comp = msg.get_srcSystem(), msg.get_srcComponent()
            if sysid is None and kind == "HEARTBEAT" and comp == 1 and msg.autopilot != m.MAV_AUTOPILOT_INVALID:
                sysid = component.sysid = src
                conn.mav.srcSystem = src
                print(json.dumps({"event": "vehicle", "sysid": sysid}), flush=True)
            if sysid is not None:
                if src == sysid and comp == 1:
                    if kind == "GLOBAL_POSITION_INT":
                        view.on_position(msg)
                    elif kind == "HOME_POSITION":
                        view.on_home(msg)
                    elif kind == "EXTENDED_SYS_STATE":
                        view.landed_state = msg.landed_state
                    elif kind == "MISSION_ITEM_REACHED":
                        now = time.monotonic()
                        again = last_reached is not None and last_reached[0] == msg.seq
                        if not again or now - last_reached[1] > REACHED_REPEAT_S:
                            for out in component.on_item_reached(msg.seq, view.boot_ms or 0, view.in_air, view.pos_ned):
                                conn.mav.send(out)
                        last_reached = (msg.seq, now)
                elif component.addressed(msg):
                    for _peer, reply in component.handle(msg, None):
                        conn.mav.send(reply)
            msg = conn.recv_match(blocking=False)
        if sysid is None:
            continue
        vehicle_s = (view.boot_ms or 0) / 1000.0
        for out in component.poll(vehicle_s, view.boot_ms or 0, view.in_air, view.pos_ned,
                                  heartbeat_s=time.monotonic() - start):
            conn.mav.send(out)
        for _peer, reply in component.poll_params():
            conn.mav.send(reply)
    conn.close()
    return 0


def run(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        return serve(args)
    except SimError as exc:
        print(f"uavcluster payload: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"uavcluster payload: socket error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="uavcluster payload", description=__doc__)
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
