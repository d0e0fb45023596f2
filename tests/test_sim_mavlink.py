"""What MAVSDK does not cover, driven with pymavlink over UDP against real emulator processes."""

from __future__ import annotations

import json
import math
import os
import random
import select
import socket
import struct
import time

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as m  # noqa: E402

from tests.sitl import Gcs, run_sim  # noqa: E402

pytestmark = pytest.mark.sitl
OFFBOARD = 6
AUTO, LOITER, RTL, LAND = 4, 3, 5, 6
POSITION_MASK = 0x9F8
# Linux's SO_TIMESTAMPNS (asm-generic value, also SCM_TIMESTAMPNS); Python's socket module lacks it.
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
VELOCITY_MASK = 0x9C7


@pytest.fixture
def gcs_and_sim(tmp_path, request):
    opts = getattr(request, "param", {})
    with run_sim(tmp_path, vehicles=opts.get("vehicles", 1), speedup=opts.get("speedup", 1.0),
                 extra=opts.get("extra")) as sim:
        gcs = Gcs(sim.gcs_port)
        try:
            gcs.wait_heartbeat(1)
            yield gcs, sim
        finally:
            gcs.close()
    assert "Traceback" not in sim.log(), sim.log()


def stream_setpoints(gcs: Gcs, seconds: float, mask: int, xyz=(0.0, 0.0, -10.0), vel=(0.0, 0.0, 0.0),
                     rate_hz: float = 20.0) -> float:
    """Stream setpoints for `seconds`; returns the wall time the last one was sent."""
    end = time.monotonic() + seconds
    while True:
        gcs.mav.set_position_target_local_ned_send(0, 1, 1, m.MAV_FRAME_LOCAL_NED, mask, *xyz, *vel,
                                                   0, 0, 0, 0, 0)
        sent = time.monotonic()
        # Drain everything queued, so the next read is fresh telemetry and not a stale backlog.
        while gcs.conn.recv_match(blocking=False) is not None:
            pass
        if sent >= end:
            return sent
        time.sleep(1.0 / rate_hz)


def drain(gcs: Gcs, seconds: float) -> list:
    out = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        msg = gcs.conn.recv_match(blocking=True, timeout=0.05)
        if msg is not None:
            out.append(msg)
    return out


def test_offboard_needs_a_setpoint_stream_and_its_loss_triggers_the_failsafe_on_time(gcs_and_sim):
    gcs, _ = gcs_and_sim
    gcs.arm_and_takeoff(1, 8.0)
    ack = gcs.set_mode(1, OFFBOARD)
    assert ack.result == m.MAV_RESULT_DENIED  # no setpoints yet
    assert gcs.recv("STATUSTEXT", 10, cond=lambda s: "Offboard" in s.text) is not None
    # 2 s (not PX4's default 1 s): a 1 s stall of this process mid-stream must not look like a loss,
    # and a vehicle ignoring the parameter (failing after its default 1 s) fails the lower bound.
    gcs.set_param(1, "COM_OF_LOSS_T", 2.0)
    gcs.set_param(1, "COM_OBL_RC_ACT", 5, int32=True)  # hold
    # PX4 keeps the heartbeat at its fixed rate (SET_MESSAGE_INTERVAL for it fails), so the moment of
    # the mode change is timed by the failsafe's STATUSTEXT, sent as the mode changes.
    assert gcs.command(1, 511, m.MAVLINK_MSG_ID_HEARTBEAT, 50_000).result == m.MAV_RESULT_FAILED
    stream_setpoints(gcs, 0.5, POSITION_MASK, (0.0, 0.0, -8.0))
    assert gcs.set_mode(1, OFFBOARD).result == m.MAV_RESULT_ACCEPTED
    last_setpoint = stream_setpoints(gcs, 2.0, POSITION_MASK, (0.0, 0.0, -8.0))
    assert gcs.mode() == (OFFBOARD, 0)
    lost = gcs.recv("STATUSTEXT", 10, cond=lambda s: "offboard signal lost" in s.text)
    lost_after = time.monotonic() - last_setpoint
    assert lost is not None
    hb = gcs.recv("HEARTBEAT", 10, cond=lambda h: (h.custom_mode >> 16) & 0xFF != OFFBOARD)
    assert hb is not None
    assert ((hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF) == (AUTO, LOITER)
    # COM_OF_LOSS_T is 2 s of vehicle time, timed from the last send (not from a later read, which a
    # stall of this process would delay). A stall can only make the loss late, and the sim's
    # catch-up burst (<= 0.2 s) early, so the lower side is tight and only the upper side has room.
    assert 1.7 <= lost_after <= 4.0, lost_after


@pytest.mark.parametrize("gcs_and_sim", [{"speedup": 4.0}], indirect=True)
def test_offboard_loss_action_land_from_parameter(gcs_and_sim):
    gcs, _ = gcs_and_sim
    gcs.arm_and_takeoff(1, 6.0)
    gcs.set_param(1, "COM_OBL_RC_ACT", 4, int32=True)  # land
    # At 4x the default 1 s loss timeout is 0.25 s of wall time: a stall of this process between
    # the stream and the mode switch would have the switch denied. 4 s of sim is 1 s of wall.
    gcs.set_param(1, "COM_OF_LOSS_T", 4.0)
    stream_setpoints(gcs, 0.3, POSITION_MASK, (0.0, 0.0, -6.0))
    assert gcs.set_mode(1, OFFBOARD).result == m.MAV_RESULT_ACCEPTED
    stream_setpoints(gcs, 0.5, POSITION_MASK, (0.0, 0.0, -6.0))
    hb = gcs.recv("HEARTBEAT", 15, cond=lambda h: (h.custom_mode >> 16) & 0xFF != OFFBOARD)
    assert hb is not None
    assert ((hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF) == (AUTO, LAND)
    landed = gcs.recv("EXTENDED_SYS_STATE", 30, cond=lambda e: e.landed_state == m.MAV_LANDED_STATE_ON_GROUND)
    assert landed is not None


@pytest.mark.parametrize("gcs_and_sim", [{"speedup": 4.0}], indirect=True)
def test_parameter_set_changes_behaviour(gcs_and_sim):
    gcs, _ = gcs_and_sim
    echo = gcs.set_param(1, "MPC_XY_VEL_MAX", 3.0)
    assert echo.param_value == pytest.approx(3.0) and echo.param_type == m.MAV_PARAM_TYPE_REAL32
    # At 4x the default 1 s setpoint timeout is 0.25 s of wall time; a stall of this process that
    # long would drop the vehicle to HOLD before it reached the limit. 8 s of sim is 2 s of wall.
    gcs.set_param(1, "COM_OF_LOSS_T", 8.0)
    gcs.arm_and_takeoff(1, 8.0)
    stream_setpoints(gcs, 0.3, VELOCITY_MASK, vel=(8.0, 0.0, 0.0))
    assert gcs.set_mode(1, OFFBOARD).result == m.MAV_RESULT_ACCEPTED
    speeds = []
    # SIH's airframe (1 N/(m/s) of drag) reaches the 3 m/s limit only through the velocity loop's
    # integrator, as PX4 SIH does: up to 6 s of wall (24 s of sim), until it is there.
    end = time.monotonic() + 6.0
    while time.monotonic() < end and not (speeds and max(speeds) > 2.9):
        gcs.mav.set_position_target_local_ned_send(0, 1, 1, m.MAV_FRAME_LOCAL_NED, VELOCITY_MASK, 0, 0, 0,
                                                   8.0, 0, 0, 0, 0, 0, 0, 0)
        lp = gcs.recv("LOCAL_POSITION_NED", 0.2)
        if lp is not None:
            speeds.append(math.hypot(lp.vx, lp.vy))
    assert max(speeds) <= 3.1
    assert max(speeds) > 2.8  # it flew at the new limit
    # An INT32 parameter round-trips with PX4's bytewise encoding.
    echo = gcs.set_param(1, "NAV_DLL_ACT", 2, int32=True)
    assert echo.param_type == m.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", echo.param_value))[0] == 2


def _upload(gcs: Gcs, items: list, mission_type: int = 0) -> int:
    gcs.mav.mission_count_send(1, 1, len(items), mission_type)
    while True:
        msg = gcs.recv(["MISSION_REQUEST_INT", "MISSION_ACK"], 10)
        assert msg is not None, "upload stalled"
        if msg.get_type() == "MISSION_ACK":
            return msg.type
        it = items[msg.seq]
        gcs.mav.mission_item_int_send(1, 1, msg.seq, it["frame"], it["command"], int(msg.seq == 0), 1,
                                      it["p1"], it["p2"], it["p3"], it["p4"], it["x"], it["y"], it["z"],
                                      mission_type)


def _download(gcs: Gcs, mission_type: int = 0) -> list:
    gcs.mav.mission_request_list_send(1, 1, mission_type)
    count = gcs.recv("MISSION_COUNT", 10)
    got = []
    for seq in range(count.count):
        gcs.mav.mission_request_int_send(1, 1, seq, mission_type)
        item = gcs.recv("MISSION_ITEM_INT", 10, cond=lambda i, s=seq: i.seq == s)
        got.append(item)
    gcs.mav.mission_ack_send(1, 1, m.MAV_MISSION_ACCEPTED, mission_type)
    return got


def _mission_items(home_lat: float, home_lon: float) -> list:
    def wp(dn, de, alt, cmd=m.MAV_CMD_NAV_WAYPOINT, p1=0.0, p2=1.0):
        lat = home_lat + dn / 111_320.0
        lon = home_lon + de / (111_320.0 * math.cos(math.radians(home_lat)))
        return {"frame": m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, "command": cmd, "p1": p1, "p2": p2, "p3": 0.0,
                "p4": math.nan, "x": int(round(lat * 1e7)), "y": int(round(lon * 1e7)), "z": alt}

    speed = {"frame": m.MAV_FRAME_MISSION, "command": m.MAV_CMD_DO_CHANGE_SPEED, "p1": 1.0, "p2": 8.0,
             "p3": -1.0, "p4": 0.0, "x": 0, "y": 0, "z": math.nan}
    return [wp(0, 0, 12, m.MAV_CMD_NAV_TAKEOFF, p2=0.0), speed, wp(25, 0, 12), wp(25, 20, 15, p1=1.0),
            wp(0, 20, 12, m.MAV_CMD_NAV_LOITER_TIME, p1=2.0), wp(0, 0, 0, m.MAV_CMD_NAV_LAND, p2=0.0)]


@pytest.mark.parametrize("gcs_and_sim", [{"speedup": 5.0}], indirect=True)
def test_mission_download_equals_upload_and_flies_to_landing(gcs_and_sim):
    gcs, _ = gcs_and_sim
    home = gcs.recv("HOME_POSITION", 10)
    items = _mission_items(home.latitude / 1e7, home.longitude / 1e7)
    assert _upload(gcs, items) == m.MAV_MISSION_ACCEPTED
    down = _download(gcs)
    assert len(down) == len(items)
    for up, d in zip(items, down, strict=True):
        assert (d.frame, d.command, d.x, d.y) == (up["frame"], up["command"], up["x"], up["y"])
        for key, field in (("p1", "param1"), ("p2", "param2"), ("p3", "param3"), ("p4", "param4"), ("z", "z")):
            a, b = up[key], getattr(d, field)
            assert (math.isnan(a) and math.isnan(b)) or a == pytest.approx(b)
    # A fence upload lives beside the mission and does not replace it.
    fence = [{"frame": m.MAV_FRAME_GLOBAL_INT, "command": m.MAV_CMD_NAV_FENCE_CIRCLE_INCLUSION, "p1": 500.0,
              "p2": 0.0, "p3": 0.0, "p4": 0.0, "x": home.latitude, "y": home.longitude, "z": 0.0}]
    assert _upload(gcs, fence, m.MAV_MISSION_TYPE_FENCE) == m.MAV_MISSION_ACCEPTED
    assert len(_download(gcs)) == len(items)

    assert gcs.command(1, 400, 1).result == m.MAV_RESULT_ACCEPTED
    assert gcs.set_mode(1, AUTO, 4).result == m.MAV_RESULT_ACCEPTED
    reached = set()
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(reached) < len(items):
        msg = gcs.recv("MISSION_ITEM_REACHED", 1)
        if msg is not None:
            reached.add(msg.seq)
    assert reached == set(range(len(items)))
    done = gcs.recv("MISSION_CURRENT", 10, cond=lambda c: c.mission_state == m.MISSION_STATE_COMPLETE)
    assert done is not None
    disarmed = gcs.recv("HEARTBEAT", 20, cond=lambda h: not h.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED)
    assert disarmed is not None


def test_unsupported_mission_command_is_refused_and_nothing_is_stored(gcs_and_sim):
    gcs, _ = gcs_and_sim
    # MAV_CMD_USER_1: stock PX4's mission manager parses no user command (DO_JUMP it does).
    bad = [{"frame": m.MAV_FRAME_MISSION, "command": m.MAV_CMD_USER_1, "p1": 3, "p2": 0, "p3": 0, "p4": 0,
            "x": 0, "y": 0, "z": 0}]
    assert _upload(gcs, bad) == m.MAV_MISSION_UNSUPPORTED
    assert _download(gcs) == []


def _recv_kernel_stamped(gcs: Gcs, msg_type: str, timeout_s: float) -> tuple[object, float] | None:
    """The next `msg_type` from system 1 with the time the kernel received its datagram.

    The kernel's stamp is taken on arrival, so it does not move when this process is descheduled
    before reading the socket (a time.monotonic() after recv() does).
    """
    sock = gcs.conn.port
    parser = m.MAVLink(None)
    parser.robust_parsing = True
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        if not select.select([sock], [], [], left)[0]:
            continue
        data, ancillary, _flags, _addr = sock.recvmsg(65535, socket.CMSG_SPACE(16))
        stamps = [struct.unpack("qq", d[:16]) for level, kind, d in ancillary
                  if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS]
        for msg in parser.parse_buffer(data) or []:
            if msg.get_type() == msg_type and msg.get_srcSystem() == 1 and stamps:
                return msg, stamps[0][0] + stamps[0][1] * 1e-9
    return None


def test_mission_upload_retries_after_silence(gcs_and_sim):
    gcs, _ = gcs_and_sim
    gcs.conn.port.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    gcs.mav.mission_count_send(1, 1, 2, 0)
    first = _recv_kernel_stamped(gcs, "MISSION_REQUEST_INT", 10)
    again = _recv_kernel_stamped(gcs, "MISSION_REQUEST_INT", 10)
    assert first is not None and again is not None, "no re-request after silence"
    assert first[0].seq == again[0].seq == 0
    # The emulator re-requests after 0.25 s of silence (PX4 main) on its monotonic clock (exact timing of the
    # state machine: test_autopilot_logic). Its retry poll runs after each frame, so a stall of the
    # sim can only delay the re-request; arrival stamps are immune to stalls of this process.
    # Hence a tight lower bound (not an early duplicate) and room on the upper side only.
    waited = again[1] - first[1]
    assert 0.22 <= waited <= 2.5, waited


def test_message_interval_changes_the_rate(gcs_and_sim):
    gcs, _ = gcs_and_sim
    assert gcs.command(1, 511, m.MAVLINK_MSG_ID_ATTITUDE, 20_000).result == m.MAV_RESULT_ACCEPTED
    drain(gcs, 0.3)
    # Two seconds of *vehicle* time at most 20 s of wall: a fixed count in a wall-clock window
    # comes up short when CI stalls the sim.
    fast: list[int] = []
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and (len(fast) < 2 or fast[-1] - fast[0] < 2000):
        att = gcs.recv("ATTITUDE", 1)
        if att is not None:
            fast.append(att.time_boot_ms)
    assert len(fast) >= 50, len(fast)
    # The rate in vehicle time: wall-clock counts flake when CI stalls the sim for a moment.
    rate_hz = (len(fast) - 1) / ((fast[-1] - fast[0]) / 1000.0)
    assert 45.0 <= rate_hz <= 55.0, rate_hz  # 50 Hz asked for
    assert gcs.command(1, 511, m.MAVLINK_MSG_ID_ATTITUDE, -1).result == m.MAV_RESULT_ACCEPTED
    # Silent for 1.5 s of vehicle time (the position stream's clock), however slow the sim runs.
    quiet = []
    first_ms = last_ms = None
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline and (first_ms is None or last_ms - first_ms < 1500):
        msg = gcs.recv(["ATTITUDE", "LOCAL_POSITION_NED"], 1)
        if msg is None:
            continue
        if msg.get_type() == "ATTITUDE":
            quiet.append(msg)
        else:
            last_ms = msg.time_boot_ms
            first_ms = last_ms if first_ms is None else first_ms
    assert first_ms is not None and last_ms - first_ms >= 1500, "vehicle time did not advance"
    assert quiet == []
    ack = gcs.command(1, 511, 9999, 1000)
    assert ack.result == m.MAV_RESULT_UNSUPPORTED
    # REQUEST_MESSAGE answers with the message, after an ACK addressed to the requester.
    ack = gcs.command(1, 512, m.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert ack.result == m.MAV_RESULT_ACCEPTED and (ack.target_system, ack.target_component) == (255, 190)
    ver = gcs.recv("AUTOPILOT_VERSION", 10)
    assert ver.capabilities & m.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert gcs.command(1, 12345).result == m.MAV_RESULT_UNSUPPORTED


def _world_file(tmp_path, data: dict) -> str:
    path = tmp_path / "world.json"
    path.write_text(json.dumps(data))
    return str(path)


def test_collision_with_an_obstacle_crashes_the_vehicle(tmp_path):
    world = _world_file(tmp_path, {"obstacles": [{"north_m": 20.0, "east_m": 0.0, "radius_m": 3.0,
                                                  "height_m": 50.0}]})
    with run_sim(tmp_path, speedup=4.0, extra=["--world", world]) as sim:
        gcs = Gcs(sim.gcs_port)
        try:
            gcs.wait_heartbeat()
            # At 4x the default 1 s setpoint timeout is 0.25 s of wall time; a stall of this process
            # that long would drop it to HOLD short of the obstacle. 8 s of sim is 2 s of wall.
            gcs.set_param(1, "COM_OF_LOSS_T", 8.0)
            gcs.arm_and_takeoff(1, 8.0)
            stream_setpoints(gcs, 0.3, POSITION_MASK, (40.0, 0.0, -8.0))
            assert gcs.set_mode(1, OFFBOARD).result == m.MAV_RESULT_ACCEPTED
            crash = None
            end = time.monotonic() + 15
            while crash is None and time.monotonic() < end:
                gcs.mav.set_position_target_local_ned_send(0, 1, 1, 1, POSITION_MASK, 40.0, 0, -8.0,
                                                           0, 0, 0, 0, 0, 0, 0, 0)
                crash = gcs.recv("STATUSTEXT", 0.1, cond=lambda s: "CRASH" in s.text)
            assert crash is not None and "obstacle 1" in crash.text
            hb = gcs.recv("HEARTBEAT", 10)
            assert not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
            assert hb.system_status == m.MAV_STATE_EMERGENCY
            assert gcs.command(1, 400, 1).result != m.MAV_RESULT_ACCEPTED  # a wreck cannot arm
        finally:
            gcs.close()
        # The emulator also logs the crash, which is what other tests check is absent.
        assert "CRASH vehicle 1: Collision with obstacle 1" in sim.log()


@pytest.mark.parametrize("gcs_and_sim", [{"speedup": 5.0}], indirect=True)
def test_low_battery_returns_home(gcs_and_sim):
    gcs, _ = gcs_and_sim
    gcs.set_param(1, "BAT1_CAPACITY", 150.0)  # mAh: about 30 s of hover
    gcs.set_param(1, "BAT_EMERGEN_THR", 0.03)
    gcs.set_param(1, "RTL_RETURN_ALT", 12.0)
    gcs.arm_and_takeoff(1, 10.0)
    warn = gcs.recv("STATUSTEXT", 60, cond=lambda s: "Battery critical" in s.text)
    assert warn is not None
    failsafe = gcs.recv("STATUSTEXT", 10, cond=lambda s: "Failsafe" in s.text)
    assert failsafe is not None and "return" in failsafe.text
    hb = gcs.recv("HEARTBEAT", 10, cond=lambda h: (h.custom_mode >> 24) & 0xFF == RTL)
    assert hb is not None
    status = gcs.recv("BATTERY_STATUS", 10)
    assert status.charge_state >= m.MAV_BATTERY_CHARGE_STATE_CRITICAL


def test_garbage_datagrams_and_foreign_messages_are_ignored(gcs_and_sim):
    gcs, sim = gcs_and_sim
    hb = gcs.wait_heartbeat()
    assert hb.autopilot == m.MAV_AUTOPILOT_PX4 and hb.type == m.MAV_TYPE_QUADROTOR
    # Find the vehicle's GCS-link address from a received datagram, then attack it directly.
    target = next(iter(gcs.conn.clients))  # pymavlink udpin keeps the peers it heard from
    rng = random.Random(7)
    foreign = m.MAVLink(None, srcSystem=255, srcComponent=190)
    good = m.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(foreign)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for _ in range(300):
            s.sendto(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))), target)
        s.sendto(good[:7], target)  # truncated
        corrupt = bytearray(good)
        corrupt[-1] ^= 0xFF  # bad CRC
        s.sendto(bytes(corrupt), target)
        s.sendto(b"\xfd" * 1000, target)
        # Addressed to system 99: must be ignored, not acted on.
        other = m.MAVLink_command_long_message(99, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(foreign)
        s.sendto(other, target)
    finally:
        s.close()
    assert gcs.recv("COMMAND_ACK", 1.0) is None  # nothing above was a valid command for us
    hb = gcs.wait_heartbeat()
    assert not hb.base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED
    gcs.mav.param_request_read_send(1, 1, b"MPC_XY_CRUISE", -1)
    value = gcs.recv("PARAM_VALUE", 10)
    assert value is not None and value.param_value == pytest.approx(5.0)
    assert sim.proc.poll() is None


def test_parameter_list_streams_every_parameter_once(gcs_and_sim):
    gcs, _ = gcs_and_sim
    gcs.mav.param_request_list_send(1, 1)
    seen = {}
    deadline = time.monotonic() + 30  # the loop ends as soon as every parameter came
    total = None
    while time.monotonic() < deadline and (total is None or len(seen) < total):
        msg = gcs.recv("PARAM_VALUE", 1)
        if msg is not None:
            total = msg.param_count
            seen[msg.param_index] = msg.param_id
    assert total is not None and len(seen) == total == len(set(seen.values()))
    assert "MPC_XY_VEL_MAX" in seen.values() and "COM_OF_LOSS_T" in seen.values()
    gcs.mav.param_request_read_send(1, 1, b"", 3)  # by index
    by_index = gcs.recv("PARAM_VALUE", 10)
    assert by_index.param_index == 3 and by_index.param_id == seen[3]
