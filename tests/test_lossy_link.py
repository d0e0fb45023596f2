"""Missions over a lossy link: the relay (bench.lossy_relay) and the whole stack behind it.

The stack (emulator process, uvicorn service, SQLite) talks through a relay that drops 30 % of
the datagrams each way and delays the rest by 0-100 ms (seeded). A start refused before takeoff
leaves every vehicle disarmed on the ground with its battery as it was; a patrol flies to done.
"""

from __future__ import annotations

import asyncio
import random
import socket
import sqlite3
import struct
import time

import pytest
from pymavlink.dialects.v20 import common as M

from autopilot_sim.payload import COMPID as PAYLOAD
from bench.lossy_relay import TO_SERVICE, TO_VEHICLE, LossyRelay
from gcs.ground_control import GroundControl
from gcs.log_download import fetch_log, list_logs, unpack_readings

from .stack import run_stack, wait_until

LOSS = 0.3
JITTER_S = (0.0, 0.1)
SEED = 12


def _udp() -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.05)
    return s


def _drain(sock: socket.socket, until) -> list[tuple[bytes, tuple[str, int], float]]:
    """Everything sock receives until until() holds after a quiet read (or 20 s pass)."""
    got = []
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        try:
            data, addr = sock.recvfrom(65535)
            got.append((data, addr, time.monotonic()))
        except TimeoutError:
            if until():
                break
    return got


def test_relay_drops_delays_and_routes_replies_per_vehicle():
    service, vehicle_a, vehicle_b = _udp(), _udp(), _udp()
    n = 600
    with LossyRelay(service.getsockname(), LOSS, JITTER_S, seed=SEED) as relay:
        sent_at = {}
        up = relay.stats.directions[TO_SERVICE]
        for k in range(n):  # one direction only, in one order: the loss draws replay from the seed
            sent_at[k] = time.monotonic()
            vehicle_a.sendto(struct.pack("<cI", b"a", k), ("127.0.0.1", relay.port))
            if k % 20 == 19:  # paced, so no socket buffer overflows (that loss would not be the relay's)
                wait_until(lambda k=k: up.received == k + 1, 10.0, 0.001, "the relay to read")
        got = _drain(service, lambda: up.received == n and up.delivered + up.dropped == n)
        replay = random.Random(SEED)
        expect_dropped = 0
        for _ in range(n):
            if replay.random() < LOSS:
                expect_dropped += 1
            else:
                replay.uniform(*JITTER_S)
        assert up.dropped == expect_dropped and len(got) == n - expect_dropped, relay.stats.as_dict()
        # Uniform 0-100 ms: a mean delay of 50 ms (a loaded machine can only add to it).
        delays = [t - sent_at[struct.unpack("<cI", d)[1]] for d, _a, t in got]
        assert sum(delays) / len(delays) > 0.04
        # Two vehicles: two upstream sockets, and each reply goes back to the vehicle it answers.
        vehicle_b.sendto(b"b", ("127.0.0.1", relay.port))
        wait_until(lambda: relay.stats.vehicle_addresses == 2, 5.0, 0.01, "a second upstream socket")
        relay.loss = 0.0
        for _ in range(50):
            vehicle_b.sendto(b"b", ("127.0.0.1", relay.port))
            vehicle_a.sendto(b"a", ("127.0.0.1", relay.port))
        rx = _drain(service, lambda: relay.stats.directions[TO_SERVICE].received == n + 101)
        sources = {data[:1]: addr for data, addr, _t in rx}
        assert set(sources) == {b"a", b"b"} and sources[b"a"] != sources[b"b"]
        for tag, addr in sources.items():
            service.sendto(b"reply-" + tag, addr)
        reply_a = _drain(vehicle_a, lambda: relay.stats.directions[TO_VEHICLE].delivered == 2)
        reply_b = _drain(vehicle_b, lambda: True)
        assert [d for d, _a, _t in reply_a] == [b"reply-a"] and [d for d, _a, _t in reply_b] == [b"reply-b"]
    for s in (service, vehicle_a, vehicle_b):
        s.close()


def _command_long(data: bytes) -> tuple[int, int] | None:
    """(command, target_system) of a COMMAND_LONG frame, else None (MAVLink 2 trims trailing zeros)."""
    if data[:1] == b"\xfd" and len(data) >= 10:
        msgid, payload = int.from_bytes(data[7:10], "little"), data[10:10 + data[1]]
    elif data[:1] == b"\xfe" and len(data) >= 6:
        msgid, payload = data[5], data[6:6 + data[1]]
    else:
        return None
    if msgid != M.MAVLINK_MSG_ID_COMMAND_LONG:
        return None
    payload = payload.ljust(33, b"\x00")
    command, target = struct.unpack_from("<HB", payload, 28)
    return command, target


def _fleet_summary(c) -> list[dict]:
    """What each vehicle is doing and its last words, for a failure's message."""
    return [{k: v[k] for k in ("sysid", "mode", "armed", "in_air", "relative_alt_m", "last_heard_age_s")}
            | {"said": [t["text"] for t in v["messages"]]} for v in c.get("/vehicles").json()]


@pytest.fixture(scope="module")
def lossy(tmp_path_factory):
    def relay(service_port: int) -> LossyRelay:
        return LossyRelay(("127.0.0.1", service_port), LOSS, JITTER_S, seed=SEED)

    with run_stack(tmp_path_factory.mktemp("lossy"), vehicles=3, speedup=4.0, link_relay=relay) as s:
        yield s


@pytest.mark.sitl
@pytest.mark.timeout(600)
def test_a_start_refused_before_takeoff_leaves_the_fleet_on_the_ground(lossy):
    """Vehicle 2 never hears an arm command: the patrol fails with vehicles 1 and 3 armed, and they
    are disarmed where they stand (before, each vehicle took off on its own, then all flew home)."""
    c = lossy.client(lossy.commander)
    before = {v["sysid"]: v for v in c.get("/vehicles").json()}
    assert sorted(before) == [1, 2, 3] and all(not v["armed"] and not v["in_air"] for v in before.values())
    arm = M.MAV_CMD_COMPONENT_ARM_DISARM
    lossy.relay.block = lambda direction, data: direction == TO_VEHICLE and _command_long(data) == (arm, 2)
    route = {"type": "LineString", "coordinates": [lossy.lonlat(-20, 10), lossy.lonlat(-20, 50)]}
    r = c.post("/missions", json={"type": "patrol", "vehicles": 3, "route": route, "laps": 1, "altitude_m": 15,
                                  "speed_mps": 5, "formation": "line", "spacing_m": 8})
    assert r.status_code == 201, r.text
    seen_armed: set[int] = set()

    def failed():
        for v in c.get("/vehicles").json():
            assert not v["in_air"], f"vehicle {v['sysid']} left the ground: {v}"
            if v["armed"]:
                seen_armed.add(v["sysid"])
        m = c.get(f"/missions/{r.json()['id']}").json()
        return m if m["status"] not in ("queued", "planning", "flying") else None

    m = wait_until(failed, 240, 0.25, "the patrol to fail")
    lossy.relay.block = None
    assert m["status"] == "failed" and "vehicle 2" in m["message"], m
    assert 2 not in seen_armed  # the filter held: vehicle 2 never armed
    lossy.wait_idle(c, 120)
    after = {v["sysid"]: v for v in c.get("/vehicles").json()}
    for s, v in after.items():
        assert not v["in_air"] and not v["armed"]
        assert abs(v["battery_remaining"] - before[s]["battery_remaining"]) <= 0.01, (s, before[s], v)
    print(f"refused start: vehicles seen armed {sorted(seen_armed)}; batteries "
          f"{[after[s]['battery_remaining'] for s in sorted(after)]}")


@pytest.mark.sitl
@pytest.mark.timeout(600)
def test_patrol_flies_to_done_over_a_lossy_link(lossy):
    c = lossy.client(lossy.commander)
    lossy.wait_idle(c, 120)
    route = {"type": "LineString", "coordinates": [lossy.lonlat(-20, 10), lossy.lonlat(-20, 50)]}
    r = c.post("/missions", json={"type": "patrol", "vehicles": 3, "route": route, "laps": 1, "altitude_m": 15,
                                  "speed_mps": 5, "formation": "line", "spacing_m": 8})
    assert r.status_code == 201, r.text
    m = lossy.wait_mission(c, r.json()["id"], ("done", "failed"), 400)
    assert m["status"] == "done", (m["message"], _fleet_summary(c))
    stats = lossy.relay.stats.as_dict()
    print(f"patrol over the lossy link: first setpoint {m['first_setpoint_ms']} ms after submission; relay {stats}")
    for direction in (TO_SERVICE, TO_VEHICLE):  # the link really was lossy, both ways
        d = stats[direction]
        assert d["dropped"] > 0.25 * d["received"], stats
    lossy.wait_idle(c, 120)


def _logged_readings(port: int, sysid: int, stored: set[float]) -> list[float]:
    """The PM2.5 values of the vehicle's latest flight log holding a stored value (a bounce on landing
    starts a log of its own), read over its own lossless API link."""
    async def read() -> list[float]:
        gcs = GroundControl()
        try:
            await gcs.connect(f"udpin://127.0.0.1:{port}")
            await gcs.wait_for_vehicles(1, timeout_s=30.0)
            logs = await list_logs(gcs, sysid, PAYLOAD)
            for log_id in sorted(logs, reverse=True):
                values = [r.value for r in unpack_readings(await fetch_log(gcs, sysid, PAYLOAD, log_id, logs[log_id]))
                          if r.name == "PM25"]
                if stored.intersection(values):
                    return values
            return []
        finally:
            await gcs.close()

    return asyncio.run(read())


@pytest.mark.sitl
@pytest.mark.timeout(600)
def test_a_dust_survey_keeps_its_readings_over_a_lossy_link(lossy):
    """The survey's readings are the payload's: every reading the payload logged between the first and
    the last one the service stored is stored too (the live stream alone keeps about 70 %)."""
    c = lossy.client(lossy.commander)
    lossy.wait_idle(c, 120)
    r = c.post("/missions", json={"type": "dust_monitoring", "vehicles": 2, "area": lossy.polygon(-90, 0, 0, 60),
                                  "altitude_m": 20, "speed_mps": 10, "spacing_m": 20, "phase": "before"})
    assert r.status_code == 201, r.text
    m = lossy.wait_mission(c, r.json()["id"], ("done", "failed"), 400)
    assert m["status"] == "done", (m["message"], _fleet_summary(c))
    db = sqlite3.connect(lossy.service.db_url.removeprefix("sqlite:///"))
    try:
        rows = db.execute("SELECT vehicle_id, value FROM samples WHERE mission_id = ? AND name = 'PM25'",
                          (m["id"],)).fetchall()
    finally:
        db.close()
    for sysid in m["vehicles"]:
        stored = [value for v, value in rows if v == sysid]
        kept = set(stored)
        logged = _logged_readings(lossy.sim.api_port(sysid - 1), sysid, kept)
        at = [k for k, value in enumerate(logged) if value in kept]  # float32 values, exactly as sent
        span = logged[at[0]:at[-1] + 1]
        print(f"vehicle {sysid}: {len(stored)} readings stored, {len(span)} logged in the survey span")
        assert len(stored) >= 0.95 * len(span) and len(span) > 20, (len(stored), len(span))
    lossy.wait_idle(c, 120)
