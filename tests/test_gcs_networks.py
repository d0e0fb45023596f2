"""Several MAVLink networks in one ground station (gcs.networks), without the emulator: the id
mapping at the link, per-network allow-lists and bindings, and the --network specification."""

from __future__ import annotations

import asyncio
import json
import socket

import httpx
import pymap3d
import pytest
from pymavlink.dialects.v20 import common as m

from api.metrics import Metrics
from gcs.ground_control import GroundControl
from gcs.networks import NetworkError, NetworkSpec, check_networks, network_sysid, networks_from_flags, vehicle_id
from gcs.signing import load_or_create_key_file, timestamp_now
from gcs.tlog import read_tlog


class FakeVehicle:
    """A UDP socket speaking as MAVLink system `sysid`: one vehicle of a network."""

    def __init__(self, sysid: int):
        self.mav = m.MAVLink(None, srcSystem=sysid, srcComponent=1)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(5.0)
        self.parser = m.MAVLink(None)
        self.sent = 0

    def send(self, port: int, msg) -> None:
        self.sent += self.sock.sendto(msg.pack(self.mav), ("127.0.0.1", port))

    def heartbeat(self, port: int) -> None:
        self.send(port, m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 1, 0, 3, 3))

    def position(self, port: int, lat_deg: float) -> None:
        self.send(port, m.MAVLink_global_position_int_message(0, int(lat_deg * 1e7), int(120 * 1e7), 10_000, 0,
                                                              0, 0, 0, 0))

    def receive(self, kind: str):
        """The next frame of that type (GCS heartbeats come in between)."""
        while True:
            data, _ = self.sock.recvfrom(4096)
            for msg in self.parser.parse_buffer(data) or []:
                if msg.get_type() == kind:
                    return msg

    def close(self) -> None:
        self.sock.close()


async def _until(predicate, what: str, timeout_s: float = 10.0) -> None:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not predicate():
        assert loop.time() < deadline, f"timed out waiting for {what}"
        await asyncio.sleep(0.01)


async def _two_networks():
    gcs = GroundControl()
    a = await gcs.add_network(NetworkSpec.parse("a=udpin://127.0.0.1:0,allow=1-5"))
    b = await gcs.add_network(NetworkSpec.parse("b=udpin://127.0.0.1:0,sysid_offset=100,allow=1-5"))
    on_a, on_b, stray = FakeVehicle(1), FakeVehicle(1), FakeVehicle(150)
    metrics = Metrics()
    metrics.track_mavlink(gcs)
    try:
        on_a.heartbeat(a.local_port)
        on_a.position(a.local_port, 30.0)
        await _until(lambda: gcs.state.vehicle(1) is not None and gcs.vehicle(1).lat_deg == 30.0, "vehicle 1")
        # Network B's system 1: a vehicle of its own (101), which moves nothing of A's vehicle 1.
        on_b.heartbeat(b.local_port)
        on_b.position(b.local_port, 10.0)
        stray.heartbeat(b.local_port)  # sysid 150 is not on B's allow-list
        await _until(lambda: b.bytes_in >= on_b.sent + stray.sent, "network b's frames")
        await _until(lambda: gcs.state.vehicle(101) is not None and gcs.vehicle(101).lat_deg == 10.0, "vehicle 101")
        # B's sender claiming system 1 on A's own port: A's vehicle 1 is bound elsewhere.
        before = on_b.sent
        on_b.position(a.local_port, -45.0)
        await _until(lambda: a.bytes_in >= on_a.sent + (on_b.sent - before), "the forged frame")
        facts = {
            "ids": [v.sysid for v in gcs.vehicles()],
            "v1": (gcs.vehicle(1).lat_deg, gcs.vehicle(1).link, gcs.vehicle(1).network_sysid),
            "v101": (gcs.vehicle(101).lat_deg, gcs.vehicle(101).link, gcs.vehicle(101).network_sysid),
            "dropped_by_link": dict(gcs.trust.dropped_by_link),
            "snapshot": gcs.vehicle(101).snapshot(),
            "metrics": metrics.render().decode(),
        }
        # What the GCS sends to a vehicle id goes to its network with its own system id.
        gcs.send(101, m.MAVLink_command_long_message(101, 1, m.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0))
        gcs.send(1, m.MAVLink_command_long_message(1, 1, m.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0))
        to_b, to_a = on_b.receive("COMMAND_LONG"), on_a.receive("COMMAND_LONG")
        facts["to_b"] = (to_b.target_system, to_b.command)
        facts["to_a"] = (to_a.target_system, to_a.command)
        return facts
    finally:
        for v in (on_a, on_b, stray):
            v.close()
        await gcs.close()


def test_a_frame_from_network_b_claiming_sysid_1_cannot_touch_network_a_vehicle_1():
    facts = asyncio.run(_two_networks())
    assert facts["ids"] == [1, 101]
    assert facts["v1"] == (30.0, "a", 1)  # neither B's vehicle 1 nor B's sender on A's port moved it
    assert facts["v101"] == (10.0, "b", 1)
    assert facts["snapshot"]["sysid"] == 101 and facts["snapshot"]["network_sysid"] == 1
    assert facts["dropped_by_link"][("b", "not_allowed")] == 1  # sysid 150 on B
    assert facts["dropped_by_link"][("a", "foreign_sender")] == 1  # B's sender on A's port
    assert facts["to_b"] == (1, m.MAV_CMD_NAV_LAND)  # vehicle 101 is system 1 on network B
    assert 'uavc_mavlink_network_dropped_total{network="b",reason="not_allowed"} 1.0' in facts["metrics"]
    assert 'uavc_network_vehicles{network="a"} 1.0' in facts["metrics"]
    assert facts["to_a"] == (1, m.MAV_CMD_NAV_TAKEOFF)


async def _signed_and_unsigned_networks(tmp_path):
    key_file = tmp_path / "a.key"
    gcs = GroundControl()
    a = await gcs.add_network(NetworkSpec.parse(f"a=udpin://127.0.0.1:0,allow=1-5,signing_key_file={key_file}"))
    b = await gcs.add_network(NetworkSpec.parse(f"b=udpin://127.0.0.1:0,sysid_offset=100,allow=1-5,"
                                                f"tlog={tmp_path / 'b.tlog'}"))
    signed, unsigned_a, on_b = FakeVehicle(2), FakeVehicle(3), FakeVehicle(2)
    key = load_or_create_key_file(key_file)  # the file add_network created for network a
    signed.mav.signing.secret_key = key
    signed.mav.signing.sign_outgoing = True
    signed.mav.signing.timestamp = timestamp_now()
    try:
        for v, link in ((signed, a), (unsigned_a, a), (on_b, b)):
            v.heartbeat(link.local_port)
        await _until(lambda: a.bytes_in >= signed.sent + unsigned_a.sent and b.bytes_in >= on_b.sent, "frames")
        await _until(lambda: gcs.state.vehicle(102) is not None, "vehicle 102")
        ids = [v.sysid for v in gcs.vehicles()]
        sent_to_b = b.send(102, m.MAVLink_command_long_message(102, 1, m.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0, 0))
        return ids, a.bad_frames, sent_to_b
    finally:
        for v in (signed, unsigned_a, on_b):
            v.close()
        await gcs.close()


def test_each_network_has_its_own_signing_key_and_tlog(tmp_path):
    ids, bad_on_a, sent = asyncio.run(_signed_and_unsigned_networks(tmp_path))
    assert ids == [2, 102]  # a's signed vehicle 2 and b's unsigned one; a's unsigned vehicle 3 refused
    assert bad_on_a == 1 and sent
    parser = m.MAVLink(None)
    frames = [parser.parse_char(packet) for _, packet in read_tlog(tmp_path / "b.tlog")]
    # b's tlog holds its frames as they were on the wire: vehicle 102 is system 2 there, both ways.
    heard = [(f.get_srcSystem(), f.get_type()) for f in frames if f is not None and f.get_srcSystem() != 255]
    assert heard == [(2, "HEARTBEAT")]
    commands = [f for f in frames if f is not None and f.get_type() == "COMMAND_LONG"]
    assert [c.target_system for c in commands] == [2]


def test_network_spec_parsing_and_the_id_scheme():
    spec = NetworkSpec.parse("east=udpin://0.0.0.0:14551,sysid_offset=200,allow=1-3,7,heartbeat_hz=2,tlog=e.tlog")
    assert (spec.name, spec.url, spec.sysid_offset, spec.heartbeat_hz, spec.tlog) == (
        "east", "udpin://0.0.0.0:14551", 200, 2.0, "e.tlog")
    assert spec.allowed == {1, 2, 3, 7} and spec.vehicle_ids() == {201, 202, 203, 207}
    assert spec.streams == "px4" and NetworkSpec.parse("w=udpin://0.0.0.0:1,streams=lean").streams == "lean"
    assert vehicle_id(200, 7) == 207 and network_sysid(200, 207) == 7 and network_sysid(200, 7) is None
    for bad, why in [("east", "NAME=URL"), ("east=udpin://0.0.0.0:1,sysid_offset=x", "invalid literal"),
                     ("east=udpin://0.0.0.0:1,offset=5", "unknown option 'offset'"),
                     ("east=udpin://0.0.0.0:1,sysid_offset=-1", "outside 0-9750"),
                     ("east=udpin://0.0.0.0:1,allow=0-3", "outside 1-254"),
                     ("e st=udpin://0.0.0.0:1", "network name"),
                     ("east=udpin://0.0.0.0:1,streams=fast", "not a stream profile .px4, lean.")]:
        with pytest.raises(NetworkError, match=why):
            NetworkSpec.parse(bad)


def test_networks_must_not_share_vehicle_ids_or_ports():
    a = NetworkSpec.parse("a=udpin://0.0.0.0:14550,allow=1-200")
    check_networks([a, NetworkSpec.parse("b=udpin://0.0.0.0:14551,sysid_offset=200,allow=1-200")])
    with pytest.raises(NetworkError, match="networks a and b both map vehicle id 101"):
        check_networks([a, NetworkSpec.parse("b=udpin://0.0.0.0:14551,sysid_offset=100,allow=1-5")])
    with pytest.raises(NetworkError, match="same URL"):
        check_networks([a, NetworkSpec.parse("b=udpin://0.0.0.0:14550,sysid_offset=200,allow=1-5")])
    with pytest.raises(NetworkError, match="two networks are named"):
        check_networks([a, NetworkSpec.parse("a=udpin://0.0.0.0:14551,sysid_offset=200,allow=1-5")])


def test_serve_flags_make_connect_urls_networks_of_their_own_only_beside_network():
    assert networks_from_flags(["udpin://0.0.0.0:14550"], None, {1, 2}) == []  # one network, as before
    specs = networks_from_flags(["udpin://0.0.0.0:14550"], [NetworkSpec.parse("b=udpin://0.0.0.0:14551,sysid_offset=100")],
                                {1, 2})
    assert [(s.name, s.sysid_offset, sorted(s.vehicle_ids())) for s in specs] == [("link0", 0, [1, 2]),
                                                                                  ("b", 100, [101, 102])]


# -- end to end: two emulators, two networks, one service -----------------------------------------------

@pytest.mark.sitl
@pytest.mark.timeout(600)
def test_two_emulators_on_two_networks_fly_one_mission_and_one_group_command(tmp_path):
    """Two emulator processes of 5 vehicles each, both with system ids 1-5, on two GCS ports: the
    service's networks link0 (--connect, offset 0) and b (offset 100) make them vehicles 1-5 and
    101-105. A dust survey flown by vehicles of both networks finishes done, and one takeoff/land
    command spanning both is obeyed by each vehicle."""
    from .sitl import run_sim
    from .stack import WORLD, Service, free_tcp_port, officer_token, wait_until, world_home

    speedup = 4.0
    db_url = f"sqlite:///{tmp_path / 'uavcluster.db'}"
    token = officer_token(db_url, "alice", "commander")
    common = ["--world", str(WORLD), "--param", f"COM_OF_LOSS_T={speedup:g}"]
    with run_sim(tmp_path, 5, speedup, extra=common) as sim_a, \
            run_sim(tmp_path, 5, speedup, extra=[*common, "--spawn-slot-base", "5"]) as sim_b:
        service = Service(free_tcp_port(), db_url, sim_a.gcs_port, speedup, tmp_path / "service.log",
                          ["--allow-vehicles", "1-5",
                           "--network", f"b=udpin://127.0.0.1:{sim_b.gcs_port},sysid_offset=100,allow=1-5"])
        try:
            service.start(10, timeout_s=180.0)  # two emulators and the workers starting on a loaded machine
            c = httpx.Client(base_url=service.url + "/api/v1", headers={"Authorization": f"Bearer {token}"},
                             timeout=30.0)
            vehicles = {v["sysid"]: v for v in c.get("/vehicles").json()}
            assert sorted(vehicles) == [1, 2, 3, 4, 5, 101, 102, 103, 104, 105]
            assert (vehicles[1]["link"], vehicles[1]["network_sysid"]) == ("link0", 1)
            assert (vehicles[101]["link"], vehicles[101]["network_sysid"]) == ("b", 1)
            from websockets.sync.client import connect

            ws_url = service.url.replace("http", "ws") + f"/api/v1/telemetry?token={token}&rate_hz=5"
            with connect(ws_url) as ws:
                frame = json.loads(ws.recv(timeout=10))
            assert {(v["sysid"], v["network_sysid"]) for v in frame["vehicles"] if v["sysid"] % 100 == 1} == {
                (1, 1), (101, 1)}  # the WebSocket names them as the API does

            # One mission over both networks: vehicle 1 of each.
            home = world_home()

            def lonlat(north_m, east_m):
                lat, lon, _ = pymap3d.ned2geodetic(north_m, east_m, 0.0, *home)
                return [float(lon), float(lat)]

            ring = [lonlat(n, e) for n, e in ((-40, 0), (-40, 30), (0, 30), (0, 0), (-40, 0))]  # clear of obstacles
            r = c.post("/missions", json={"type": "dust_monitoring", "vehicles": [1, 101], "altitude_m": 12,
                                          "speed_mps": 10, "spacing_m": 20, "phase": "before",
                                          "area": {"type": "Polygon", "coordinates": [ring]}})
            assert r.status_code == 201, r.text
            mission_id = r.json()["id"]
            assert sorted(r.json()["vehicles"]) == [1, 101]
            done = wait_until(lambda: (m := c.get(f"/missions/{mission_id}").json())["status"] in
                              ("done", "failed", "aborted") and m, 240, 0.25, "the mission")
            assert done["status"] == "done", done["message"]
            assert done["samples"] > 0

            # One group command over both networks: each vehicle climbs, then lands.
            group = [3, 103]
            r = c.post("/fleet/commands", json={"action": "takeoff", "vehicles": group, "altitude_m": 8})
            assert r.status_code == 200, r.text
            assert all(r.json()["outcomes"][str(s)]["ok"] for s in group), r.json()
            wait_until(lambda: all(c.get(f"/vehicles/{s}").json()["relative_alt_m"] > 6 for s in group), 60, 0.2,
                       "vehicles 3 and 103 airborne")
            idle = (2, 4, 5, 102, 104, 105)
            assert not any(c.get(f"/vehicles/{s}").json()["in_air"] for s in idle)  # nobody else moved
            r = c.post("/fleet/commands", json={"action": "land", "vehicles": group})
            assert all(o["ok"] for o in r.json()["outcomes"].values()), r.json()
            wait_until(lambda: not any(c.get(f"/vehicles/{s}").json()["in_air"] for s in group), 90, 0.2,
                       "vehicles 3 and 103 landed")
        finally:
            service.stop()


def test_up_networks_and_serve_network_flags():
    import argparse

    from api.serve import add_serve_arguments, add_up_arguments, up_networks

    up = argparse.ArgumentParser()
    add_up_arguments(up)
    specs = up_networks(up.parse_args(["--vehicles", "200", "--networks", "2"]))
    assert [(s.name, s.url, s.sysid_offset, min(s.vehicle_ids()), max(s.vehicle_ids())) for s in specs] == [
        ("net0", "udpin://0.0.0.0:14550", 0, 1, 200), ("net1", "udpin://0.0.0.0:14551", 200, 201, 400)]
    small = up_networks(up.parse_args(["--vehicles", "5", "--networks", "3"]))
    assert [s.sysid_offset for s in small] == [0, 100, 200]
    assert {s.streams for s in specs} == {"lean"} and {s.streams for s in small} == {"px4"}  # 100 or more: lean

    serve = argparse.ArgumentParser()
    add_serve_arguments(serve)
    with pytest.raises(SystemExit):  # argparse says what is wrong with the spec and exits 2
        serve.parse_args(["--network", "b=udpin://0.0.0.0:14551,sysid_offset=lots"])


def test_a_second_emulator_continues_the_first_ones_spawn_grid():
    from autopilot_sim.world import World

    first, _ = World().spawn_positions(12)
    second, _ = World().spawn_positions(3, first_slot=12)
    assert second.tolist() == World().spawn_positions(15)[0][12:].tolist()
    assert min(float(abs(a - b).sum()) for a in first for b in second) > 3.9  # nobody stands on anybody
