"""Malformed and forged MAVLink for `bench faults`: what an attacker on the radio link can send.

Every datagram is one of the KINDS below, drawn from a seeded generator, and goes either to the
service's GCS port (forged telemetry: a vehicle that does not exist, a home on the other side of
the planet, a mode no autopilot has) or to a vehicle's MAVLink port (commands and setpoints with
NaN, infinite or absurd values). Nothing here is a valid command with sane values: those a vehicle
must obey unless signing is on (bench faults measures signing separately).
"""

from __future__ import annotations

import math
import os
import random
import socket
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as M  # noqa: E402

BAD_FLOATS = (math.nan, math.inf, -math.inf, 1e9, -1e9, 1e30, 3.4e38)
NON_FINITE = (math.nan, math.inf, -math.inf)
# Values no command field may take. NaN is left out where MAVLink gives it a meaning ("keep the
# current value": DO_REPOSITION's position, NAV_LAND's), which a vehicle rightly obeys.
INVALID_POSITION = (math.inf, -math.inf, 1e9, -1e9, 3.4e38)  # degrees / metres
# Any negative interval switches a stream off in PX4 (as -1 does): a valid command a vehicle obeys
# from anyone while signing is off, so not fuzzing; what no autopilot may store is a non-number.
INVALID_INTERVAL_US = (math.nan, math.inf, -math.inf)
# Replies a vehicle owes the sender of a command (one per command): not amplification.
ANSWERS = frozenset({"COMMAND_ACK", "PARAM_VALUE", "STATUSTEXT"})
# Parameters a forged PARAM_SET tries to poison; read back afterwards.
POISONED_PARAMS = ("MPC_XY_VEL_MAX", "RTL_RETURN_ALT", "MIS_TAKEOFF_ALT", "GF_MAX_HOR_DIST")
TO_GCS = ("random_bytes", "flipped_bytes", "truncated", "bad_crc", "oversized", "phantom_heartbeat",
          "forged_home", "forged_position", "forged_mode", "forged_nan_telemetry", "adsb_flood")
TO_VEHICLE = ("random_bytes", "flipped_bytes", "bad_crc", "command_bad_values", "setpoint_bad_values",
              "param_bad_value", "interval_bad_value", "foreign_target")


@dataclass(frozen=True)
class FuzzTargets:
    gcs_port: int  # the service listens for its vehicles here
    vehicle_ports: dict[int, list[int]]  # sysid -> the UDP ports that vehicle listens on


class _Forger:
    """Valid MAVLink 2 frames from any system id (one encoder per id, so sequence numbers look real)."""

    def __init__(self) -> None:
        self._encoders: dict[tuple[int, int], M.MAVLink] = {}

    def frame(self, msg: M.MAVLink_message, sysid: int, compid: int = 1) -> bytes:
        enc = self._encoders.get((sysid, compid))
        if enc is None:
            enc = self._encoders[(sysid, compid)] = M.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        return bytes(msg.pack(enc, force_mavlink1=False))


def _e7(rng: random.Random) -> int:
    return rng.choice((2**31 - 1, -(2**31), 1214500000, -1921600000, 0))


def _bad(rng: random.Random) -> float:
    return rng.choice(BAD_FLOATS)


def datagrams(rng: random.Random, sysids: list[int]) -> Iterator[tuple[str, str, bytes, int]]:
    """Endless (destination "gcs"|"vehicle", kind, bytes, sysid addressed or claimed)."""
    forge = _Forger()
    heartbeat = M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, 0x81, 0, M.MAV_STATE_ACTIVE, 3)
    while True:
        to_gcs = rng.random() < 0.5
        kind = rng.choice(TO_GCS if to_gcs else TO_VEHICLE)
        real = rng.choice(sysids)
        valid = forge.frame(heartbeat, real)
        if kind == "random_bytes":
            data = rng.randbytes(rng.randint(1, 300))
        elif kind == "flipped_bytes":
            buf = bytearray(valid)
            for _ in range(rng.randint(1, 4)):
                buf[rng.randrange(len(buf))] ^= 1 << rng.randrange(8)
            data = bytes(buf)
        elif kind == "truncated":
            data = valid[:rng.randrange(1, len(valid))]
        elif kind == "bad_crc":
            data = valid[:-2] + bytes([valid[-2] ^ 0xFF, valid[-1]])
        elif kind == "oversized":
            data = b"\xfd" + bytes([255]) + rng.randbytes(rng.randint(300, 4000))
        elif kind == "phantom_heartbeat":
            data = forge.frame(heartbeat, rng.randint(1, 250), rng.choice((1, 1, 191, 0)))
        elif kind == "forged_home":
            data = forge.frame(M.MAVLink_home_position_message(_e7(rng), _e7(rng), rng.randint(-2**31, 2**31 - 1),
                                                               0, 0, 0, [1, 0, 0, 0], 0, 0, 0), real)
        elif kind == "forged_position":
            alt, rel = rng.randint(-2**31, 2**31 - 1), rng.randint(-2**31, 2**31 - 1)
            data = forge.frame(M.MAVLink_global_position_int_message(0, _e7(rng), _e7(rng), alt, rel, 0, 0, 0, 0), real)
        elif kind == "forged_mode":
            data = forge.frame(M.MAVLink_heartbeat_message(rng.randint(0, 40), rng.randint(0, 20), rng.randint(0, 255),
                                                           rng.randint(0, 2**32 - 1), rng.randint(0, 8), 3), real)
        elif kind == "forged_nan_telemetry":
            data = forge.frame(rng.choice((
                M.MAVLink_local_position_ned_message(0, _bad(rng), _bad(rng), _bad(rng), _bad(rng), 0, 0),
                M.MAVLink_attitude_message(0, _bad(rng), _bad(rng), _bad(rng), 0, 0, 0),
                M.MAVLink_named_value_float_message(0, b"PM25", _bad(rng)),
            )), real, rng.choice((1, 191)))
        elif kind == "adsb_flood":
            data = forge.frame(M.MAVLink_adsb_vehicle_message(rng.randint(1, 2**24), _e7(rng), _e7(rng), 0,
                                                              rng.randint(-2**31, 2**31 - 1), 0, 0, 0, b"FUZZ", 0, 1,
                                                              0, 0), rng.randint(1, 250))
        elif kind == "command_bad_values":
            cmd = rng.choice((M.MAV_CMD_DO_SET_HOME, M.MAV_CMD_DO_REPOSITION, M.MAV_CMD_DO_CHANGE_SPEED,
                              M.MAV_CMD_SET_MESSAGE_INTERVAL))
            params = [0.0] * 7
            if cmd in (M.MAV_CMD_DO_SET_HOME, M.MAV_CMD_DO_REPOSITION):  # param 5-7: latitude, longitude, altitude
                params[0] = -1.0 if cmd == M.MAV_CMD_DO_REPOSITION else 0.0
                params[4 + rng.randrange(3)] = rng.choice(INVALID_POSITION)
            elif cmd == M.MAV_CMD_DO_CHANGE_SPEED:
                params[:3] = [1.0, rng.choice((math.nan, math.inf, 1e30, -1e9)), -1.0]
            else:
                params[:2] = [rng.choice((0, 30, 32, 33, 245)), rng.choice(INVALID_INTERVAL_US)]
            data = forge.frame(M.MAVLink_command_long_message(real, 1, cmd, 0, *params), 255, 190)
        elif kind == "setpoint_bad_values":
            v = [_bad(rng) if rng.random() < 0.5 else 0.0 for _ in range(9)]
            data = forge.frame(M.MAVLink_set_position_target_local_ned_message(0, real, 1, M.MAV_FRAME_LOCAL_NED,
                                                                               rng.choice((0, 0xDF8, 0xC3F, 0xE38)),
                                                                               *v, _bad(rng), 0.0), 255, 190)
        elif kind == "param_bad_value":
            name = rng.choice(POISONED_PARAMS).encode()
            data = forge.frame(M.MAVLink_param_set_message(real, 1, name, rng.choice(NON_FINITE),
                                                           M.MAV_PARAM_TYPE_REAL32), 255, 190)
        elif kind == "interval_bad_value":
            data = forge.frame(M.MAVLink_command_long_message(real, 1, M.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                              rng.choice((0, 30, 32, 33)),
                                                              rng.choice(INVALID_INTERVAL_US), 0, 0, 0, 0, 0),
                               255, 190)
        else:  # foreign_target: a valid request addressed to a system that is not this vehicle
            data = forge.frame(M.MAVLink_param_request_list_message(rng.randint(100, 250), 1), 255, 190)
        yield ("gcs" if to_gcs else "vehicle"), kind, data, real


def send_fuzz(targets: FuzzTargets, count: int, seed: int, burst: int = 200, pause_s: float = 0.05,
              on_progress: Callable[[int], None] | None = None) -> dict:
    """Send `count` datagrams in bursts (a pause between bursts lets the receivers read them instead of
    the kernel dropping them). Returns what was sent, per destination and kind, and what came back."""
    rng = random.Random(seed)
    sysids = sorted(targets.vehicle_ports)
    sent: Counter = Counter()
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    echoed = 0
    parser = M.MAVLink(None)
    parser.robust_parsing = True
    back: Counter = Counter()
    try:
        gen = datagrams(rng, sysids)
        for k in range(count):
            dest, kind, data, sysid = next(gen)
            port = targets.gcs_port if dest == "gcs" else rng.choice(targets.vehicle_ports[sysid])
            try:
                sock.sendto(data, ("127.0.0.1", port))
                sent[f"{dest}.{kind}"] += 1
            except OSError:  # a full send buffer: the datagram is lost, as on the air
                sent["send_failed"] += 1
            if (k + 1) % burst == 0:
                echoed += _drain(sock, parser, back)
                time.sleep(pause_s)
                if on_progress is not None:
                    on_progress(burst)
        time.sleep(0.5)
        echoed += _drain(sock, parser, back)
    finally:
        sock.close()
    telemetry = sum(n for kind, n in back.items() if kind not in ANSWERS and kind != "unparsed")
    return {"datagrams": count, "seed": seed, "sent": dict(sorted(sent.items())),
            "datagrams_back_to_fuzzer": echoed, "messages_back": dict(sorted(back.items())),
            "telemetry_messages_back": telemetry}


def _drain(sock: socket.socket, parser: M.MAVLink, kinds: Counter) -> int:
    n = 0
    while True:
        try:
            data = sock.recv(65535)
        except (BlockingIOError, OSError):
            return n
        n += 1
        try:
            for msg in parser.parse_buffer(data) or []:
                kind = msg.get_type()
                kinds["unparsed" if kind.startswith("UNKNOWN") or kind == "BAD_DATA" else kind] += 1
        except M.MAVError:
            kinds["unparsed"] += 1


def corrupted_fields(before: dict[int, dict], after: dict[int, dict]) -> list[str]:
    """What changed in the service's picture of each real vehicle that a fuzzer must not be able to
    change: its home, a decodable mode, a plausible position, its armed state. `before`/`after` are
    /vehicles snapshots keyed by sysid, taken with the fleet landed and idle."""
    bad = []
    for sysid, b in before.items():
        a = after.get(sysid)
        if a is None:
            bad.append(f"vehicle {sysid}: gone")
            continue
        for key in ("lat_deg", "lon_deg", "alt_m"):
            hb, ha = b["home"][key], a["home"][key]
            tol = 1.0 if key == "alt_m" else 1e-5
            if not (isinstance(ha, (int, float)) and math.isfinite(ha)) or abs(ha - hb) > tol:
                bad.append(f"vehicle {sysid}: home {key} {hb} -> {ha}")
        if str(a["mode"]).startswith("UNKNOWN") or a["mode"] != b["mode"]:
            bad.append(f"vehicle {sysid}: mode {b['mode']} -> {a['mode']}")
        if a["armed"] != b["armed"]:
            bad.append(f"vehicle {sysid}: armed {b['armed']} -> {a['armed']}")
        lat, lon = a["lat_deg"], a["lon_deg"]
        if not (isinstance(lat, (int, float)) and -90 <= lat <= 90 and -180 <= lon <= 180) \
                or abs(lat - b["lat_deg"]) > 1e-3 or abs(lon - b["lon_deg"]) > 1e-3:
            bad.append(f"vehicle {sysid}: position {b['lat_deg']},{b['lon_deg']} -> {lat},{lon}")
    return bad


def read_params(port: int, sysid: int, names: tuple[str, ...] = POISONED_PARAMS, timeout_s: float = 10.0) -> dict:
    """The vehicle's values of `names`, asked on the link that sends to UDP `port` (its API link)."""
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=246, source_component=190,
                                      dialect="common")
    values: dict[str, float | None] = {}
    try:
        deadline = time.monotonic() + timeout_s
        if conn.recv_match(type="HEARTBEAT", blocking=True, timeout=timeout_s) is None:
            return {n: None for n in names}
        for name in names:
            values[name] = None
            for _attempt in range(5):
                conn.mav.param_request_read_send(sysid, 1, name.encode(), -1)
                m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=1.0,
                                    condition=f"PARAM_VALUE.param_id == '{name}'")
                if m is not None:
                    values[name] = float(m.param_value)
                    break
                if time.monotonic() > deadline:
                    break
    finally:
        conn.close()
    return values
