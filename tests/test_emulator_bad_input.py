"""The emulator refuses bad input (issue 12): every datagram of the fuzzing findings, sent to a real
emulator process over UDP loopback, is answered with PX4's refusal and a STATUSTEXT, while the
vehicle keeps streaming at its rates and within its limits, and nothing raises. Then the rules in
process: the peer table, the refusal texts' rate limit, the loopback bind."""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import socket
import time
from collections import Counter
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as m  # noqa: E402

from autopilot_sim import Fleet, FleetConfig, SimError  # noqa: E402
from autopilot_sim import input_checks as checks  # noqa: E402
from autopilot_sim.cli import add_arguments, build_server  # noqa: E402
from autopilot_sim.mavlink_server import Endpoint, SimServer  # noqa: E402
from autopilot_sim.ports import free_port_plan  # noqa: E402
from autopilot_sim.world import MAX_INTRUDERS, World  # noqa: E402
from tests.sitl import Gcs, run_sim  # noqa: E402

OFFBOARD = 6
AUTO, LOITER = 4, 3
NAN, INF = math.nan, math.inf
ACC_ONLY = 0b111111 | 1024 | 2048  # position and velocity ignored, no yaw
VEL_ACC = 0b000111 | 1024 | 2048
POSITION = 0b111111000 | 1024 | 2048


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    with run_sim(tmp_path_factory.mktemp("bad_input")) as sim:
        gcs = Gcs(sim.gcs_port)
        try:
            gcs.wait_heartbeat(1)
            yield gcs, sim
        finally:
            gcs.close()
    assert "Traceback" not in sim.log(), sim.log()


def _text(gcs: Gcs, part: str, timeout_s: float = 5.0):
    return gcs.recv("STATUSTEXT", timeout_s, cond=lambda s: part in s.text)


def _command_int(gcs: Gcs, command: int, params, x: int, y: int, z: float, frame=m.MAV_FRAME_GLOBAL_INT):
    gcs.mav.command_int_send(1, 1, frame, command, 0, 0, *params, x, y, z)
    return gcs.recv("COMMAND_ACK", 10, cond=lambda a: a.command == command)


def _rates(gcs: Gcs, vehicle_s: float = 3.0) -> dict[str, float]:
    """Messages per second of the vehicle's own clock (GLOBAL_POSITION_INT's time_boot_ms): a slow
    machine runs the emulator slower, it does not change what the vehicle streams per its second."""
    counts: Counter[str] = Counter()
    first = last = None
    deadline = time.monotonic() + 20 * vehicle_s
    while time.monotonic() < deadline and (first is None or last - first < vehicle_s * 1000):
        msg = gcs.conn.recv_match(blocking=True, timeout=0.5)
        if msg is None or msg.get_srcSystem() != 1 or msg.get_srcComponent() != 1:
            continue
        counts[msg.get_type()] += 1
        if msg.get_type() == "GLOBAL_POSITION_INT":
            first = msg.time_boot_ms if first is None else first
            last = msg.time_boot_ms
    assert first is not None and last - first >= vehicle_s * 1000, "telemetry stopped"
    return {k: n / ((last - first) / 1000) for k, n in counts.items()}


def _assert_streaming(gcs: Gcs) -> None:
    """Every stream of the GCS link still goes out (the NaN interval had left only
    LOCAL_POSITION_NED). On a loaded machine the emulator catches up several frames per send, so the
    50 Hz streams are compared with each other, not with 50; the 1 Hz ones go out every second."""
    rates = _rates(gcs)
    assert rates.get("HEARTBEAT", 0) >= 0.6, rates
    assert rates.get("SYS_STATUS", 0) >= 0.6, rates
    assert rates.get("GPS_RAW_INT", 0) >= 3, rates  # 5 Hz
    fast = rates.get("LOCAL_POSITION_NED", 0)
    assert fast >= 10, rates
    for name in ("ATTITUDE", "GLOBAL_POSITION_INT"):  # 50 Hz, in the same frames
        assert abs(rates.get(name, 0) - fast) <= 0.1 * fast, rates


def _refused(gcs: Gcs, result: int, text: str | None, command: int, *params: float) -> None:
    """The command gets `result`, and (the first of its kind in 2 s) the STATUSTEXT saying `text`,
    which follows the ACK: read before the next command's wait skips past it."""
    ack = gcs.command(1, command, *params)
    assert ack is not None and ack.result == result, (command, params, ack)
    if text is not None:
        assert _text(gcs, text) is not None, text


@pytest.mark.sitl
def test_bad_commands_are_refused_as_px4_does_and_said(sim):
    gcs, _ = sim
    denied = m.MAV_RESULT_DENIED
    # The finding: SET_MESSAGE_INTERVAL(HEARTBEAT, NaN) stored NaN and every frame raised after it.
    # Now a NaN interval is DENIED before anything runs, and PX4 never lets a link change its
    # heartbeat at all (mavlink_receiver.cpp set_message_interval: FAILED).
    _refused(gcs, denied, "SET_MESSAGE_INTERVAL denied", 511, m.MAVLINK_MSG_ID_HEARTBEAT, NAN)
    _refused(gcs, m.MAV_RESULT_FAILED, None, 511, m.MAVLINK_MSG_ID_HEARTBEAT, 50_000)
    for interval in (NAN, INF, -INF):
        _refused(gcs, denied, None, 511, m.MAVLINK_MSG_ID_ATTITUDE, interval)
    _refused(gcs, denied, None, 511, NAN, 1000)
    _assert_streaming(gcs)

    # DO_SET_HOME: PX4's Commander denies a non-finite position; a finite one that is no place too.
    _refused(gcs, denied, "Set home denied", 179, 0, 0, 0, 0, INF, 8.5, 400)
    _refused(gcs, denied, None, 179, 0, 0, 0, 0, 1e9, 8.5, 400)
    _refused(gcs, denied, None, 179, 0, 0, 0, 0, 47.4, 8.5, 1e9)
    home = gcs.recv("HOME_POSITION", 10)
    assert home is not None and abs(home.latitude / 1e7) <= 90 and abs(home.altitude / 1000) < 10_000

    # DO_REPOSITION to 1e9 m (COMMAND_LONG degrees; COMMAND_INT degE7 past 180 degrees).
    _refused(gcs, denied, "Reposition denied", 192, -1, 1, 0, NAN, 1e9, 1e9, 1e9)
    assert _command_int(gcs, 192, (-1, 1, 0, NAN), 2_000_000_000, 85_000_000, 20).result == denied

    # The rest of the table: an infinite or NaN parameter a command reads is DENIED.
    _refused(gcs, denied, "NAV_TAKEOFF denied", 22, 0, 0, 0, NAN, NAN, NAN, INF)
    _refused(gcs, denied, "DO_CHANGE_SPEED denied", 178, 1, INF, -1)
    _refused(gcs, denied, "DO_SET_MODE denied", 176, NAN, 4, 3)
    _refused(gcs, denied, None, 224, NAN)  # DO_SET_MISSION_CURRENT
    _refused(gcs, denied, None, 512, INF)  # REQUEST_MESSAGE
    _refused(gcs, denied, "Unsupported ARM_DISARM param", 400, 7)  # Commander: 0 or 1 only
    _refused(gcs, denied, None, 400, NAN)

    # PARAM_SET with NaN or inf: the value is echoed unchanged and the refusal said.
    for k, bad in enumerate((NAN, INF, -INF)):
        echo = gcs.set_param(1, "MPC_XY_VEL_MAX", bad)
        assert echo is not None and echo.param_value == 12.0
        if k == 0:
            assert _text(gcs, "MPC_XY_VEL_MAX") is not None
    _assert_streaming(gcs)
    assert gcs.mode() == (AUTO, LOITER)  # nothing of it armed or moved the vehicle


def _upload(gcs: Gcs, items) -> int | None:
    """Upload items (a list of callables sending item seq to 1/1); the MISSION_ACK's result."""
    gcs.mav.mission_count_send(1, 1, len(items), 0)
    for seq, send in enumerate(items):
        req = gcs.recv(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], 10)
        if req is None or req.get_type() == "MISSION_ACK":
            return None if req is None else req.type
        assert req.seq == seq
        send(seq)
    ack = gcs.recv("MISSION_ACK", 10)
    return None if ack is None else ack.type


@pytest.mark.sitl
def test_mission_items_that_are_no_place_are_refused_with_their_param(sim):
    gcs, _ = sim
    rel = m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT

    def item_int(lat_e7, lon_e7, z=20.0, p1=0.0):
        return lambda seq: gcs.mav.mission_item_int_send(1, 1, seq, rel, 16, 0, 1, p1, 0, 0, NAN, lat_e7, lon_e7, z, 0)

    def item_float(lat, lon, z=20.0):
        return lambda seq: gcs.mav.mission_item_send(1, 1, seq, m.MAV_FRAME_GLOBAL_RELATIVE_ALT, 16, 0, 1, 0, 0, 0,
                                                     NAN, lat, lon, z, 0)

    good = item_int(473_977_000, 85_456_000)
    assert _upload(gcs, [good, item_int(1_000_000_000, 85_456_000)]) == m.MAV_MISSION_INVALID_PARAM5_X
    assert _text(gcs, "Invalid item") is not None
    assert _upload(gcs, [good, item_int(473_977_000, 2_000_000_000)]) == m.MAV_MISSION_INVALID_PARAM6_Y
    assert _upload(gcs, [good, item_int(473_977_000, 85_456_000, z=INF)]) == m.MAV_MISSION_INVALID_PARAM7
    assert _upload(gcs, [good, item_int(473_977_000, 85_456_000, p1=INF)]) == m.MAV_MISSION_INVALID_PARAM1
    # Legacy float items: inf was an OverflowError inside the handler before.
    assert _upload(gcs, [item_float(INF, 8.5)]) == m.MAV_MISSION_INVALID_PARAM5_X
    assert _upload(gcs, [item_float(47.4, NAN)]) == m.MAV_MISSION_INVALID_PARAM6_Y
    gcs.mav.mission_request_list_send(1, 1, 0)
    count = gcs.recv("MISSION_COUNT", 10)
    assert count is not None and count.count == 0  # nothing of it stored
    assert _upload(gcs, [good]) == m.MAV_MISSION_ACCEPTED  # and a good upload still goes through


class Flight:
    """What a setpoint stream saw: peak horizontal speed, climb and descent rates (LOCAL_POSITION_NED),
    the STATUSTEXTs, and the last mode."""

    def __init__(self):
        self.xy = self.up = self.down = 0.0
        self.texts: list[str] = []
        self.mode: tuple[int, int] | None = None


def _fly(gcs: Gcs, seconds: float, mask: int, pos=(0.0, 0.0, 0.0), vel=(0.0, 0.0, 0.0), acc=(0.0, 0.0, 0.0),
         until=None) -> Flight:
    """Stream one setpoint at 20 Hz for `seconds` of the vehicle's clock (LOCAL_POSITION_NED's
    time_boot_ms: a slow machine slows the vehicle, not what it does per its second), or until
    until(flight) holds."""
    seen = Flight()
    first = last = None
    wall_end = time.monotonic() + 20 * seconds
    next_send = 0.0
    while time.monotonic() < wall_end and not (until and until(seen)) and (
            first is None or last - first < seconds * 1000):
        if time.monotonic() >= next_send:
            gcs.mav.set_position_target_local_ned_send(0, 1, 1, m.MAV_FRAME_LOCAL_NED, mask, *pos, *vel, *acc, 0, 0)
            next_send = time.monotonic() + 0.05
        msg = gcs.conn.recv_match(type=["LOCAL_POSITION_NED", "STATUSTEXT", "HEARTBEAT"], blocking=True,
                                  timeout=0.05)
        if msg is None or msg.get_srcSystem() != 1 or msg.get_srcComponent() != 1:
            continue
        if msg.get_type() == "LOCAL_POSITION_NED":
            first = msg.time_boot_ms if first is None else first
            last = msg.time_boot_ms
            seen.xy, seen.up, seen.down = max(seen.xy, math.hypot(msg.vx, msg.vy)), max(seen.up, -msg.vz), \
                max(seen.down, msg.vz)
        elif msg.get_type() == "STATUSTEXT":
            seen.texts.append(msg.text)
        else:
            seen.mode = ((msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF)
    return seen


def _position(gcs: Gcs):
    return gcs.recv("LOCAL_POSITION_NED", 10)


@pytest.mark.sitl
def test_setpoints_stay_within_the_limits_and_bad_ones_stop_the_vehicle(sim):
    gcs, _ = sim
    gcs.set_param(1, "MPC_XY_VEL_MAX", 5.0)  # a limit the tilt can exceed: the test can fail
    gcs.set_param(1, "COM_OF_LOSS_T", 6.0)  # a stall of this process must not end offboard
    gcs.arm_and_takeoff(1, 12.0)
    here = _position(gcs)
    _fly(gcs, 0.5, POSITION, pos=(here.x, here.y, -12.0))
    assert gcs.set_mode(1, OFFBOARD).result == m.MAV_RESULT_ACCEPTED

    # The finding: an acceleration setpoint of 1e30 flew at 19.5 m/s against the 12 m/s limit.
    seen = _fly(gcs, 4.0, ACC_ONLY, acc=(1e30, 3e29, 0.0))
    assert seen.xy <= 5.5, seen.xy
    seen = _fly(gcs, 6.0, VEL_ACC, vel=(5.0, 0.0, 0.0), acc=(1e30, 0.0, 0.0))
    assert 2.0 <= seen.xy <= 5.5, seen.xy  # it flies, towards MPC_XY_VEL_MAX and a few tenths past at most
    seen = _fly(gcs, 3.0, VEL_ACC, vel=(0.0, 0.0, -3.0), acc=(0.0, 0.0, -1e30))
    assert 2.0 <= seen.up <= 3.5, seen.up  # MPC_Z_VEL_MAX_UP
    assert seen.mode == (OFFBOARD, 0)

    # An infinite setpoint: PX4's position controller fails it and stops (zero velocity), said once.
    _fly(gcs, 1.5, VEL_ACC, vel=(5.0, 0.0, 0.0))
    seen = _fly(gcs, 3.0, POSITION, pos=(INF, 0.0, -12.0))
    assert any("setpoint refused" in t for t in seen.texts), seen.texts
    after = _position(gcs)
    assert math.hypot(after.vx, after.vy) < 1.0, after
    assert seen.mode == (OFFBOARD, 0)  # COM_OF_LOSS_T (6 s) not reached yet

    # A finite target 1e9 m away: PX4 flies towards it at the velocity limit (PositionControl), the
    # fence bounds it. GF_MAX_HOR_DIST 20 m beyond where the vehicle is: it holds there (GF_ACTION 2).
    gcs.set_param(1, "GF_MAX_HOR_DIST", math.hypot(after.x, after.y) + 20.0)
    seen = _fly(gcs, 40.0, POSITION, pos=(1e9, 0.0, -12.0), until=lambda f: f.mode not in (None, (OFFBOARD, 0)))
    assert 3.0 <= seen.xy <= 5.3, seen.xy
    assert seen.mode == (AUTO, LOITER), seen.mode
    assert any("Geofence" in t for t in seen.texts), seen.texts
    _assert_streaming(gcs)


@pytest.mark.sitl
def test_a_flood_of_bad_setpoints_says_so_rate_limited(sim):
    gcs, _ = sim
    time_boot = gcs.recv("ATTITUDE", 10).time_boot_ms
    for _ in range(300):
        gcs.mav.set_position_target_local_ned_send(0, 1, 1, m.MAV_FRAME_LOCAL_NED, POSITION, INF, 0, -12, 0, 0, 0,
                                                   0, 0, 0, 0, 0)
    texts, last = 0, time_boot
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and last - time_boot < 3000:
        msg = gcs.conn.recv_match(type=["STATUSTEXT", "ATTITUDE"], blocking=True, timeout=0.5)
        if msg is None:
            continue
        if msg.get_type() == "ATTITUDE":
            last = msg.time_boot_ms
        elif "setpoint refused" in msg.text:
            texts += 1
    assert last - time_boot >= 3000
    assert 1 <= texts <= 2, texts  # one per RefusalNotices.INTERVAL_S (2 s), not 300
    _assert_streaming(gcs)


def _datagrams(sock: socket.socket, seconds: float, first: bool = False) -> int:
    """Datagrams arriving at sock within `seconds` (or until the first one)."""
    got = 0
    end = time.monotonic() + seconds
    while time.monotonic() < end and not (first and got):
        with contextlib.suppress(TimeoutError):
            got += len(sock.recv(65535)) > 0
    return got


@pytest.mark.sitl
def test_a_frame_for_another_system_makes_no_peer(sim):
    gcs, proc = sim
    vehicle = next(iter(gcs.conn.clients))  # the vehicle's GCS link, as the ground station heard it
    fuzzer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fuzzer.bind(("127.0.0.1", 0))
    fuzzer.settimeout(0.2)
    encoder = m.MAVLink(None, srcSystem=200, srcComponent=1)
    try:
        for _ in range(50):  # valid frames, addressed to system 99: dropped, and no telemetry back
            fuzzer.sendto(encoder.command_long_encode(99, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(encoder), vehicle)
        assert _datagrams(fuzzer, 2.0) == 0
        fuzzer.sendto(encoder.heartbeat_encode(6, 8, 0, 0, 4).pack(encoder), vehicle)  # for everyone
        got = _datagrams(fuzzer, 10.0, first=True)
        assert got  # a heartbeat to all makes its sender a peer, as before
    finally:
        fuzzer.close()
    assert "Traceback" not in proc.log()


# -- the rules, in process ----------------------------------------------------------------------------------

def test_peers_are_bounded_the_remote_kept_and_the_longest_silent_goes():
    now = [0.0]
    ep = Endpoint("gcs", 1, ("127.0.0.1", 9), "127.0.0.1", clock=lambda: now[0])
    try:
        assert ep.sock.getsockname()[0] == "127.0.0.1"
        ep.heard_from(ep.default_remote)
        assert ep.peers == {}
        for port in range(20000, 20020):
            now[0] += 1.0
            ep.heard_from(("127.0.0.1", port))
        assert len(ep.peers) == Endpoint.MAX_PEERS
        assert set(ep.peers) == {("127.0.0.1", p) for p in range(20012, 20020)}  # the newest 8
        assert ep._destinations[0] == ep.default_remote and len(ep._destinations) == 1 + Endpoint.MAX_PEERS
        now[0] += 1.0
        ep.heard_from(("127.0.0.1", 20012))  # heard again: now the newest, 20013 the longest silent
        ep.heard_from(("127.0.0.1", 30000))
        assert ("127.0.0.1", 20012) in ep.peers and ("127.0.0.1", 20013) not in ep.peers
        now[0] += Endpoint.PEER_TIMEOUT_S + 1.0
        ep.expire_peers()
        assert ep.peers == {} and ep._destinations == [ep.default_remote]
        for k in range(40):
            ep.note_component(k, 1)
        assert len(ep.seen) == Endpoint.MAX_SEEN
    finally:
        ep.close()


def test_only_frames_for_this_system_make_a_peer():
    base, gcs_port = free_port_plan(1)
    server = SimServer(Fleet(FleetConfig(vehicles=1), World()), gcs_port=gcs_port, api_port_base=base)
    try:
        link = server.links[0]
        ep = link.endpoints[1]
        enc = m.MAVLink(None, srcSystem=255, srcComponent=190)
        link.on_datagram(ep, enc.command_long_encode(42, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(enc), ("127.0.0.1", 1))
        assert ep.peers == {} and not link.vehicle.armed
        link.on_datagram(ep, enc.param_request_read_encode(1, 1, b"MPC_XY_P", -1).pack(enc), ("127.0.0.1", 2))
        assert ("127.0.0.1", 2) in ep.peers
        assert all(e.sock.getsockname()[0] == "127.0.0.1" for e in link.endpoints)  # the default bind
    finally:
        server.close()


def test_refusal_notices_say_one_per_interval_per_kind():
    said, now = [], [0.0]
    notices = checks.RefusalNotices(lambda sev, text: said.append(text), lambda: now[0])
    for _ in range(100):
        notices("setpoint", "bad setpoint")
    notices("DO_SET_HOME", "bad home")
    assert said == ["bad setpoint", "bad home"]
    now[0] += checks.RefusalNotices.INTERVAL_S
    notices("setpoint", "bad setpoint")
    assert said[-1] == "bad setpoint (99 more refused)" and notices.refused == 102


@pytest.mark.parametrize(("pos", "vel", "acc", "verdict"), [
    ((1e9, 0, -10), (NAN,) * 3, (NAN,) * 3, None),  # far but finite: flown, as PX4 does
    ((NAN,) * 3, (NAN,) * 3, (1e30, 0, 0), None),
    ((INF, 0, -10), (NAN,) * 3, (NAN,) * 3, checks.SETPOINT_STOP),
    ((NAN,) * 3, (5, -INF, 0), (NAN,) * 3, checks.SETPOINT_STOP),
    ((NAN, 0, -10), (NAN,) * 3, (NAN,) * 3, checks.SETPOINT_STOP),  # x and y unpaired
    ((0, 0, NAN), (NAN,) * 3, (NAN,) * 3, checks.SETPOINT_STOP),  # nothing vertical
    ((NAN,) * 3, (NAN,) * 3, (NAN,) * 3, checks.SETPOINT_IGNORED),  # PX4: "... invalid"
])
def test_setpoint_rules(pos, vel, acc, verdict):
    problem = checks.setpoint_problem(pos, vel, acc)
    assert (problem[0] if problem else None) == verdict


def test_positions_that_are_no_place():
    assert checks.position_problem(47.4, 8.5, 400.0) is None
    assert checks.position_problem(NAN, NAN) is None  # unset: keep where it is
    assert "latitude" in checks.position_problem(90.5, 8.5)
    assert "longitude" in checks.position_problem(47.4, -180.5)
    assert "altitude" in checks.position_problem(47.4, 8.5, 1.69e6)
    assert "altitude" in checks.position_problem(47.4, 8.5, -INF)


def test_commanded_speeds_beyond_any_multicopter_are_refused():
    assert checks.speed_problem(10.0) is None
    assert checks.speed_problem(-1.0) is None and checks.speed_problem(-2.0) is None  # no change / default
    assert "out of range" in checks.speed_problem(1e30)  # it outlived the command into the next mission
    assert "out of range" in checks.speed_problem(-1e9)


def test_loopback_bind_refuses_a_remote_it_cannot_reach():
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    base, gcs_port = free_port_plan(1)
    plan = ["--api-port-base", str(base), "--gcs-port", str(gcs_port)]
    with pytest.raises(SimError, match="--bind-host 0.0.0.0"):
        build_server(parser.parse_args([*plan, "--gcs-host", "192.0.2.7"]))
    server = build_server(parser.parse_args([*plan, "--gcs-host", "192.0.2.7", "--bind-host", "0.0.0.0"]))
    try:
        assert server.links[0].endpoints[0].sock.getsockname()[0] == "0.0.0.0"
    finally:
        server.close()


def test_simulated_adsb_traffic_is_bounded():
    one = {"waypoints": [[0, 0, 20], [50, 0, 20]]}
    assert len(World.from_dict({"intruders": [one] * MAX_INTRUDERS}).intruders) == MAX_INTRUDERS
    with pytest.raises(SimError, match="intruders"):
        World.from_dict({"intruders": [one] * (MAX_INTRUDERS + 1)})


def _fly_acceleration_setpoints(backend: str) -> list:
    """Two vehicles in OFFBOARD 12 s: one at 5 m/s (MPC_XY_VEL_MAX 5) pushed by a 1e30 m/s^2
    setpoint, one climbing at 3 m/s (MPC_Z_VEL_MAX_UP) pushed up by one. States after every frame."""
    import numpy as np

    from autopilot_sim.modes import FlightMode
    from autopilot_sim.vehicle import OffboardTarget

    fleet = Fleet(FleetConfig(vehicles=2, plant_backend=backend, param_overrides={"MPC_XY_VEL_MAX": 5.0}),
                  World(spawn=[{"north_m": 0.0, "east_m": 0.0}, {"north_m": 0.0, "east_m": 30.0}]))
    for v in fleet.vehicles:
        assert v.arm().ok and v.takeoff(v.home_alt_amsl_m + 10.0).ok
    while fleet.time_s < 12.0:
        fleet.run_frame()
    nan3 = np.full(3, np.nan)
    pushes = [((5.0, 0.0, 0.0), (1e30, 0.0, 0.0)), ((0.0, 0.0, -3.0), (0.0, 0.0, -1e30))]
    out = []
    for _ in range(600):
        for v, (vel, acc) in zip(fleet.vehicles, pushes, strict=True):
            v.set_offboard_target(OffboardTarget(nan3, np.array(vel), np.array(acc), NAN, NAN, fleet.time_s))
            if v.mode != FlightMode.OFFBOARD:
                assert v.set_mode(FlightMode.OFFBOARD).ok
        fleet.run_frame()
        out.append(np.hstack([fleet.state.pos_ned_m, fleet.state.vel_ned_mps]))
    return out


def test_acceleration_setpoints_hold_the_velocity_limits_in_both_plants():
    ref, fast = _fly_acceleration_setpoints("numpy"), _fly_acceleration_setpoints("numba")
    assert max(float(abs(a - b).max()) for a, b in zip(ref, fast, strict=True)) <= 1e-9
    horizontal = max(math.hypot(s[0, 3], s[0, 4]) for s in ref)
    climb = max(-s[1, 5] for s in ref)
    # The pushing part fades over 0.5 m/s centred on the limit: a few tenths of a m/s past it at most.
    assert 3.0 <= horizontal <= 5.4, horizontal  # before: 9.8 m/s, at the tilt limit
    assert 2.5 <= climb <= 3.4, climb  # before: 9.1 m/s


def test_an_ephemeral_vehicle_port_is_never_one_of_the_fleets_destinations():
    """A vehicle bound to another vehicle's API port hears its offboard traffic and forwards it to its
    own GCS link (seen as frames from foreign senders): ephemeral binds skip the fleet's destinations.
    Half of the kernel's ephemeral range is forbidden here, so 40 unguarded binds would hit it."""
    low, high = (int(x) for x in Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
    forbidden = frozenset(range(low + (low % 2), high + 1, 2))  # every even port
    endpoints = [Endpoint("gcs", 1, ("127.0.0.1", 9), "127.0.0.1", avoid_ports=forbidden) for _ in range(40)]
    try:
        ports = [ep.sock.getsockname()[1] for ep in endpoints]
    finally:
        for ep in endpoints:
            ep.sock.close()
    assert not set(ports) & forbidden and len(set(ports)) == 40
