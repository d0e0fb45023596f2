"""The GCS believes no forged MAVLink: sender binding, the allow-list, value checks, bounded memory.

The first tests feed a real link's receive path (MavlinkLink.datagram) with frames "from" chosen
addresses and a clock the test moves; the last one runs a real emulator and a forging socket
on UDP loopback, then flies a vehicle.
"""

from __future__ import annotations

import asyncio
import math
import random
import socket
import time

import pytest
from pymavlink.dialects.v20 import common as m

from api.metrics import Metrics
from gcs.ground_control import GroundControl
from gcs.links import MAX_SENDER_PARSERS
from gcs.px4 import mode_numbers
from gcs.state import ADSB_EXPIRY_S, ADSB_MAX_TRACKS
from gcs.trust import REBIND_SILENCE_S, format_vehicle_ids, parse_vehicle_ids
from tests.sitl import run_sim

REAL = ("127.0.0.1", 40001)
FORGER = ("127.0.0.1", 40002)
HOME = (30.2741, 120.1551, 10.0)
KEY = bytes(range(32))


def _custom_mode(name: str) -> int:
    main, sub = mode_numbers(name)
    return (main << 16) | (sub << 24)


def heartbeat(mode: str = "HOLD", armed: bool = False, autopilot: int = m.MAV_AUTOPILOT_PX4,
              custom_mode: int | None = None):
    base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (m.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, autopilot, base,
                                       _custom_mode(mode) if custom_mode is None else custom_mode,
                                       m.MAV_STATE_STANDBY, 3)


def home(lat=HOME[0], lon=HOME[1], alt=HOME[2], xyz=(0.0, 0.0, 0.0)):
    return m.MAVLink_home_position_message(int(lat * 1e7), int(lon * 1e7), int(alt * 1000), *xyz,
                                           [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)


def global_pos(lat=HOME[0], lon=HOME[1], alt=HOME[2], rel=0.0):
    return m.MAVLink_global_position_int_message(0, int(lat * 1e7), int(lon * 1e7), int(alt * 1000),
                                                 int(rel * 1000), 0, 0, 0, 0)


def landed(state: int):
    return m.MAVLink_extended_sys_state_message(m.MAV_VTOL_STATE_UNDEFINED, state)


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


class Feed:
    """Frames into a real link's receive path, each packed by the system it claims to be."""

    def __init__(self, gcs: GroundControl, link, key: bytes | None = None):
        self.gcs, self.link, self.key = gcs, link, key
        self._packers: dict[int, m.MAVLink] = {}

    def frame(self, sysid: int, msg, compid: int = 1, signed: bool = False) -> bytes:
        mav = self._packers.get((sysid, compid, signed))
        if mav is None:
            mav = self._packers[(sysid, compid, signed)] = m.MAVLink(None, srcSystem=sysid, srcComponent=compid)
            if signed:
                mav.signing.secret_key, mav.signing.sign_outgoing = self.key, True
                mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)
        return msg.pack(mav)

    def __call__(self, addr, sysid: int, msg, **kw) -> None:
        self.link.datagram(self.frame(sysid, msg, **kw), addr)


async def _gcs(allowed=(1, 2), key: bytes | None = None):
    clock = Clock()
    gcs = GroundControl(clock=clock, allowed_vehicles=allowed)
    link = await gcs.connect("udpin://127.0.0.1:0", name="radio", signing_key=key)
    alerts: list[tuple[int, str, str]] = []
    gcs.trust.alert_listeners.append(lambda *a: alerts.append(a))
    return gcs, link, Feed(gcs, link, key), clock, alerts


def test_vehicle_id_lists():
    assert parse_vehicle_ids("1-5,8") == frozenset({1, 2, 3, 4, 5, 8})
    assert parse_vehicle_ids(" 7 ") == frozenset({7})
    assert format_vehicle_ids([1, 2, 3, 5, 8, 9]) == "1-3,5,8-9"
    for bad, why in (("0", "outside 1-254"), ("5-3", "backwards"), ("1,x", "not an id"), ("250-255", "outside"),
                     (",", "names no vehicle")):
        with pytest.raises(ValueError, match=why):
            parse_vehicle_ids(bad)


async def _forgery_session():
    gcs, link, feed, clock, alerts = await _gcs()
    try:
        feed(REAL, 1, heartbeat("HOLD"))
        feed(REAL, 1, global_pos())
        feed(REAL, 1, home())
        feed(REAL, 1, landed(m.MAV_LANDED_STATE_ON_GROUND))
        v = gcs.vehicle(1)
        before = (v.home_lat_deg, v.home_lon_deg, v.home_alt_m, v.mode, v.lat_deg)
        ack = gcs.expect(1, "COMMAND_ACK")
        # From another address: the forged home, a mode, NaN positions, an acknowledgement.
        feed(FORGER, 1, home(121.45, -192.16, 1.69e6))
        feed(FORGER, 1, home(30.2742, 120.1552, 10.0))  # plausible, but not from vehicle 1's sender
        feed(FORGER, 1, heartbeat(custom_mode=89 << 16))
        feed(FORGER, 1, global_pos(31.0, 121.0, 50.0))
        feed(FORGER, 1, m.MAVLink_command_ack_message(m.MAV_CMD_COMPONENT_ARM_DISARM, m.MAV_RESULT_ACCEPTED))
        forged_ack_resolved = ack.done()
        # New ids, allowed or not, and another ground station.
        for sysid in (3, 42, 250):
            feed(FORGER, sysid, heartbeat())
        feed(FORGER, 2, m.MAVLink_attitude_message(0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0))  # 2 has no heartbeat yet
        gcs_heartbeat = m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
        feed(FORGER, 255, gcs_heartbeat)
        feed(FORGER, 2, gcs_heartbeat)  # a ground station on an allowed id is no vehicle either
        after = (v.home_lat_deg, v.home_lon_deg, v.home_alt_m, v.mode, v.lat_deg)
        feed(REAL, 1, m.MAVLink_command_ack_message(m.MAV_CMD_COMPONENT_ARM_DISARM, m.MAV_RESULT_ACCEPTED))
        metrics = Metrics()
        metrics.track_mavlink(gcs)
        return dict(before=before, after=after, ids=[x.sysid for x in gcs.vehicles()], peers=dict(link.peers),
                    forged_ack_resolved=forged_ack_resolved, real_ack_resolved=ack.done(),
                    dropped=gcs.trust.dropped_by_reason(), alerts=alerts, metrics=metrics.render().decode(),
                    stats=set(link.stats))
    finally:
        await gcs.close()


def test_frames_from_another_sender_change_nothing():
    r = asyncio.run(_forgery_session())
    assert r["after"] == r["before"]
    assert r["before"][3] == "HOLD"
    assert r["ids"] == [1]
    assert r["peers"] == {1: REAL}  # commands for vehicle 1 still go to vehicle 1
    assert r["stats"] == {(1, 1)}
    assert not r["forged_ack_resolved"] and r["real_ack_resolved"]
    assert r["dropped"] == {"foreign_sender": 5, "not_allowed": 3, "unbound": 1, "ground_station": 2}
    kinds = {(sysid, kind) for sysid, kind, _ in r["alerts"]}
    assert {(1, "mavlink_foreign_sender"), (42, "mavlink_not_allowed"), (250, "mavlink_not_allowed")} <= kinds
    assert len([a for a in r["alerts"] if a[1] == "mavlink_foreign_sender"]) == 1  # one per vehicle and minute
    assert 'uavc_mavlink_dropped_total{message="HOME_POSITION",reason="foreign_sender"} 2.0' in r["metrics"]
    assert 'uavc_mavlink_dropped_total{message="HEARTBEAT",reason="not_allowed"} 3.0' in r["metrics"]


async def _implausible_session():
    gcs, link, feed, clock, alerts = await _gcs()
    try:
        feed(REAL, 1, heartbeat("HOLD"))
        feed(REAL, 1, global_pos())
        feed(REAL, 1, home())
        feed(REAL, 1, m.MAVLink_local_position_ned_message(0, 1.0, 2.0, -3.0, 0.0, 0.0, 0.0))
        feed(REAL, 1, m.MAVLink_attitude_message(0, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0))
        feed(REAL, 1, landed(m.MAV_LANDED_STATE_IN_AIR))
        v = gcs.vehicle(1)
        snap = repr((v.snapshot(), v.home_ned_m.tolist(), len(v.payload)))  # repr: NaN fields compare equal
        nan, inf = math.nan, math.inf
        bad = [
            m.MAVLink_local_position_ned_message(0, nan, 0.0, 0.0, 0.0, 0.0, 0.0),
            m.MAVLink_local_position_ned_message(0, 1.0, 2.0, -3.0, inf, 0.0, 0.0),
            m.MAVLink_local_position_ned_message(0, 1e30, 2.0, -3.0, 0.0, 0.0, 0.0),
            m.MAVLink_attitude_message(0, nan, 0.0, 0.0, 0.0, 0.0, 0.0),
            global_pos(91.0, 120.0, 10.0),
            global_pos(30.0, -181.0, 10.0),
            global_pos(30.0, 120.0, 1.69e6),
            home(121.45, -192.16, 1.69e6),
            home(xyz=(nan, 0.0, 0.0)),
            home(30.2841, 120.1551, 10.0),  # 1.1 km north while flying: PX4 would not move home there
            m.MAVLink_sys_status_message(0, 0, 0, 0, 12000, -1, 127, 0, 0, 0, 0, 0, 0),
            landed(9),
            m.MAVLink_named_value_float_message(0, b"PM25", nan),
        ]
        for msg in bad:
            feed(REAL, 1, msg)
        unchanged = repr((v.snapshot(), v.home_ned_m.tolist(), len(v.payload))) == snap
        dropped = gcs.trust.dropped_by_reason()
        # On the ground where the new home is, PX4 re-homes (armed there, or carried while disarmed).
        feed(REAL, 1, landed(m.MAV_LANDED_STATE_ON_GROUND))
        feed(REAL, 1, global_pos(30.2841, 120.1551, 11.0))
        feed(REAL, 1, home(30.2841, 120.1551, 11.0))
        rehomed = v.home_lat_deg
        # An implausible first heartbeat makes no vehicle.
        feed(REAL, 2, m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 1, 0, 200, 3))
        no_vehicle = gcs.state.vehicle(2) is None
        # Another autopilot's custom_mode means nothing to us: its base mode is shown.
        feed(REAL, 2, heartbeat(autopilot=m.MAV_AUTOPILOT_ARDUPILOTMEGA, custom_mode=89 << 16))
        return unchanged, dropped, rehomed, no_vehicle, gcs.vehicle(2).mode
    finally:
        await gcs.close()


def test_implausible_values_are_dropped_and_counted():
    unchanged, dropped, rehomed, no_vehicle, generic_mode = asyncio.run(_implausible_session())
    assert unchanged and no_vehicle
    assert dropped == {"non_finite": 5, "out_of_range": 7, "home_jump": 1}
    assert rehomed == pytest.approx(30.2841)
    assert generic_mode == "GENERIC"  # base_mode has only the custom-mode flag


async def _rebind_session():
    gcs, link, feed, clock, alerts = await _gcs()
    try:
        feed(REAL, 1, heartbeat("HOLD"))
        clock.t += REBIND_SILENCE_S / 2
        feed(FORGER, 1, heartbeat("RTL"))  # the real sender is still talking: refused
        refused = gcs.vehicle(1).mode
        clock.t += REBIND_SILENCE_S  # the old sender silent for longer than REBIND_SILENCE_S
        feed(FORGER, 1, heartbeat("LAND"))
        moved = (gcs.vehicle(1).mode, link.peers[1])
        feed(REAL, 1, heartbeat("HOLD"))  # now the old address is the foreign one
        return refused, moved, gcs.vehicle(1).mode, [a[1] for a in alerts]
    finally:
        await gcs.close()


def test_a_vehicle_is_rebound_only_after_its_sender_fell_silent():
    refused, moved, after, alert_kinds = asyncio.run(_rebind_session())
    assert refused == "HOLD"
    assert moved == ("LAND", FORGER)
    assert after == "LAND"
    assert alert_kinds == ["mavlink_foreign_sender", "mavlink_rebound"]


async def _signed_session():
    gcs, link, feed, clock, alerts = await _gcs(allowed=(7,), key=KEY)
    try:
        first = feed.frame(7, heartbeat("HOLD"), signed=True)
        link.datagram(first, REAL)
        feed(FORGER, 7, heartbeat("RTL"))  # unsigned on a signed link: no parser accepts it
        unsigned = gcs.vehicle(7).mode
        feed(FORGER, 7, heartbeat("LAND"), signed=True)  # signed with the network's key: it moved
        link.datagram(first, ("127.0.0.1", 40003))  # a recorded signed frame replayed from a new port
        return unsigned, gcs.vehicle(7).mode, link.peers[7], link.bad_frames
    finally:
        await gcs.close()


def test_a_signed_frame_from_a_new_sender_moves_the_binding_a_replay_does_not():
    unsigned, signed, peer, bad = asyncio.run(_signed_session())
    assert unsigned == "HOLD"
    assert (signed, peer) == ("LAND", FORGER)  # and the replay changed neither
    assert bad == 2  # the unsigned frame and the replay


async def _bounded_session():
    gcs, link, feed, clock, alerts = await _gcs()
    try:
        rng = random.Random(5)
        for k in range(3 * MAX_SENDER_PARSERS):  # one fuzzer, many source ports
            link.datagram(rng.randbytes(40), ("127.0.0.1", 20000 + k))
        parsers = len(link._parsers)
        feed(REAL, 1, heartbeat())
        for icao in range(4 * ADSB_MAX_TRACKS):
            feed(REAL, 1, m.MAVLink_adsb_vehicle_message(icao, int(30.28e7), int(120.16e7), 0, 60_000, 9000, 1000,
                                                         0, b"INTRUDER", 0, 1, 0, 0))
            clock.t += 0.01
        tracks = len(gcs.state.adsb)
        newest_kept = 4 * ADSB_MAX_TRACKS - 1 in gcs.state.adsb
        clock.t += ADSB_EXPIRY_S + 1
        feed(REAL, 1, heartbeat())
        return parsers, tracks, newest_kept, len(gcs.state.adsb), len(gcs.trust.alert_listeners)
    finally:
        await gcs.close()


def test_parsers_and_adsb_tracks_are_bounded():
    parsers, tracks, newest_kept, after_expiry, _ = asyncio.run(_bounded_session())
    assert parsers == MAX_SENDER_PARSERS
    assert tracks == ADSB_MAX_TRACKS and newest_kept
    assert after_expiry == 0


# -- against a real emulator ----------------------------------------------------------------------
def _fuzz_datagrams(rng: random.Random, templates: list[bytes], count: int) -> tuple[list[bytes], dict]:
    """Forged frames for the real vehicles and for new ids, plus corrupt bytes of every kind; also
    how many well-formed frames claimed a real vehicle's id and how many a new one."""
    forge = {s: m.MAVLink(None, srcSystem=s, srcComponent=1) for s in range(1, 251)}
    nan, inf = math.nan, math.inf
    out = []
    claims = {"real": 0, "new": 0}
    for k in range(count):
        choice = k % 10
        sysid = rng.choice((1, 2)) if choice < 5 and rng.random() < 0.5 else rng.randrange(3, 251)
        if choice < 6:
            claims["real" if sysid <= 2 else "new"] += 1
        mav = forge[sysid]
        if choice == 0:
            out.append(home(rng.uniform(-214, 214), rng.uniform(-214, 214), rng.uniform(-1e4, 2e6)).pack(mav))
        elif choice == 1:
            out.append(heartbeat(custom_mode=rng.randrange(1 << 32)).pack(mav))
        elif choice == 2:
            out.append(m.MAVLink_local_position_ned_message(0, nan, inf, -inf, 1e30, nan, 0.0).pack(mav))
        elif choice == 3:
            out.append(m.MAVLink_command_long_message(sysid, 1, m.MAV_CMD_NAV_TAKEOFF, 0, nan, inf, -inf,
                                                      1e30, nan, nan, nan).pack(mav))
        elif choice == 4:
            out.append(m.MAVLink_set_position_target_local_ned_message(
                0, sysid, 1, m.MAV_FRAME_LOCAL_NED, 0, 1e9, nan, inf, nan, 1e30, 0, 0, 0, 0, nan, 0).pack(mav))
        elif choice == 5:
            out.append(heartbeat().pack(mav))  # a new id
        elif choice == 6:
            out.append(rng.randbytes(rng.randrange(1, 300)))
        else:
            frame = bytearray(rng.choice(templates))
            if choice == 7:
                frame[rng.randrange(len(frame))] ^= 1 << rng.randrange(8)  # a flipped bit
            elif choice == 8:
                frame = frame[: rng.randrange(1, len(frame))]  # truncated
            else:
                frame = frame * rng.randrange(20, 60) + rng.randbytes(rng.randrange(0, 9000))  # oversized
            out.append(bytes(frame))
    return out, claims


async def _emulator_session(sim):
    gcs = GroundControl(allowed_vehicles=[1, 2])
    link = await gcs.connect(f"udpin://127.0.0.1:{sim.gcs_port}", name="sim")
    alerts = []
    gcs.trust.alert_listeners.append(lambda *a: alerts.append(a))
    try:
        await gcs.wait_for_vehicles([1, 2], timeout_s=30)
        before = {s: (gcs.vehicle(s).home_lat_deg, gcs.vehicle(s).home_lon_deg, gcs.vehicle(s).home_alt_m,
                      gcs.vehicle(s).mode) for s in (1, 2)}
        peers = dict(link.peers)
        real_traffic_dropped = gcs.trust.dropped_by_reason()  # before the forger: only pre-heartbeat frames
        forger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        forger.bind(("127.0.0.1", 0))
        forger_addr = forger.getsockname()
        read_from_forger = [0]
        receive = link.datagram

        def counting(data: bytes, addr: tuple) -> None:
            if addr == forger_addr:
                read_from_forger[0] += len(data)
            receive(data, addr)

        link.datagram = counting
        rng = random.Random(2026)
        templates = [heartbeat().pack(m.MAVLink(None, srcSystem=1, srcComponent=1)), home().pack(
            m.MAVLink(None, srcSystem=2, srcComponent=1))]
        datagrams, claims = _fuzz_datagrams(rng, templates, 3000)
        sent = 0
        loop = asyncio.get_running_loop()
        try:
            for start in range(0, len(datagrams), 100):  # paced by what the GCS has read: nothing is lost
                for d in datagrams[start:start + 100]:
                    sent += forger.sendto(d, (("127.0.0.1", sim.gcs_port)))
                deadline = loop.time() + 30
                while read_from_forger[0] < sent:
                    assert loop.time() < deadline, f"GCS read {read_from_forger[0]} of {sent} forged bytes"
                    await asyncio.sleep(0.005)
        finally:
            forger.close()
            link.datagram = receive
        after = {s: (gcs.vehicle(s).home_lat_deg, gcs.vehicle(s).home_lon_deg, gcs.vehicle(s).home_alt_m,
                     gcs.vehicle(s).mode) for s in (1, 2)}
        metrics = Metrics()
        metrics.track_mavlink(gcs)
        facts = dict(ids=[v.sysid for v in gcs.vehicles()], before=before, after=after, peers_before=peers,
                     peers_after=dict(link.peers), dropped=gcs.trust.dropped_by_reason(), bad=link.bad_frames,
                     alerts={a[1] for a in alerts}, metrics=metrics.render().decode(), claims=claims,
                     real_traffic_dropped=real_traffic_dropped)
        # The real vehicles still fly: vehicle 1 takes off, and both land.
        await gcs.arm_and_takeoff(1, 5.0)
        deadline = loop.time() + 60
        while gcs.vehicle(1).relative_alt_m < 4.0:
            assert loop.time() < deadline, "vehicle 1 did not climb after the fuzzing"
            await asyncio.sleep(0.1)
        await gcs.land(1)
        deadline = loop.time() + 90
        while gcs.vehicle(1).armed:
            assert loop.time() < deadline, "vehicle 1 did not land and disarm"
            await asyncio.sleep(0.1)
        facts["flew"] = True
        # Forged frames never reach the value checks (they fail at the sender), so any value drop
        # would be the real vehicles' own telemetry during the flight, the home reset at arming included.
        facts["value_drops"] = {k: n for k, n in gcs.trust.dropped_by_reason().items()
                                if k in ("non_finite", "out_of_range", "home_jump")}
        return facts
    finally:
        await gcs.close()


def test_forged_and_corrupt_datagrams_leave_a_flying_fleet_unchanged(tmp_path):
    with run_sim(tmp_path, vehicles=2, speedup=4.0) as sim:
        r = asyncio.run(_emulator_session(sim))
    assert set(r["real_traffic_dropped"]) <= {"unbound"}, r["real_traffic_dropped"]  # the emulator's values pass
    assert r["ids"] == [1, 2]  # no phantom among ~1,000 forged new-id frames
    for s in (1, 2):
        lat, lon, alt, mode = r["after"][s]
        lat0, lon0, alt0, mode0 = r["before"][s]
        assert mode == mode0 == "HOLD"
        assert abs(lat - lat0) < 1e-5 and abs(lon - lon0) < 1e-5 and abs(alt - alt0) < 1.0
    assert r["peers_after"] == r["peers_before"]
    d = r["dropped"]
    assert d.get("foreign_sender", 0) >= r["claims"]["real"] > 500, (d, r["claims"])
    assert d.get("not_allowed", 0) >= r["claims"]["new"] > 500, (d, r["claims"])
    assert r["bad"] > 0
    assert {"mavlink_foreign_sender", "mavlink_not_allowed"} <= r["alerts"]
    assert 'uavc_mavlink_dropped_total{message="HOME_POSITION",reason="foreign_sender"}' in r["metrics"]
    assert r["flew"]
    assert r["value_drops"] == {}, r["value_drops"]


def test_serve_and_up_admit_a_configured_fleet_only(capsys):
    import argparse

    from api.serve import _settings, add_serve_arguments, add_up_arguments, up_allowed_vehicles

    def settings(add, argv):
        p = argparse.ArgumentParser()
        add(p)
        args = p.parse_args(argv)
        if add is add_up_arguments:
            args.allow_vehicles = up_allowed_vehicles(args)
        return _settings(args, {"type": "FeatureCollection", "features": []}).allowed_vehicles

    assert settings(add_serve_arguments, []) == frozenset(range(1, 6))
    assert settings(add_serve_arguments, ["--allow-vehicles", "1-3,7"]) == frozenset({1, 2, 3, 7})
    assert settings(add_up_arguments, ["--vehicles", "8"]) == frozenset(range(1, 9))
    with pytest.raises(SystemExit):
        settings(add_serve_arguments, ["--allow-vehicles", "0-3"])
    assert "outside 1-254" in capsys.readouterr().err


async def _service_session(tmp_path):
    import httpx

    from api.app import create_app
    from api.auth import add_officer
    from api.service import Service, ServiceSettings

    settings = ServiceSettings(db_url=f"sqlite:///{tmp_path / 'service.db'}", allowed_vehicles=frozenset({1}))
    svc = Service(settings)
    with svc.sessions() as s:
        token = add_officer(s, "watcher", "observer")
    link = await svc.gcs.connect("udpin://127.0.0.1:0", name="link0")
    try:
        feed = Feed(svc.gcs, link)
        feed(REAL, 1, heartbeat())
        feed(FORGER, 1, home(121.45, -192.16, 1.69e6))
        feed(FORGER, 9, heartbeat())
        link.datagram(b"\xfd\x09garbage", REAL)
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=create_app(settings, svc)),
                                     base_url="http://service") as client:
            metrics = (await client.get("/metrics", headers={"Authorization": f"Bearer {token}"})).text
        return metrics, [(a["vehicle"], a["kind"]) for a in svc.alerts], [v.sysid for v in svc.gcs.vehicles()]
    finally:
        await svc.gcs.close()
        svc.engine.dispose()


def test_the_service_shows_drops_in_metrics_and_raises_alerts(tmp_path):
    metrics, alerts, ids = asyncio.run(_service_session(tmp_path))
    assert ids == [1]
    assert 'uavc_mavlink_dropped_total{message="HOME_POSITION",reason="foreign_sender"} 1.0' in metrics
    assert 'uavc_mavlink_dropped_total{message="HEARTBEAT",reason="not_allowed"} 1.0' in metrics
    assert 'uavc_mavlink_dropped_total{message="",reason="bad_frame"} 1.0' in metrics
    assert alerts == [(1, "mavlink_foreign_sender"), (9, "mavlink_not_allowed")]
