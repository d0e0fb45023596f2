"""Several MAVLink networks in one ground station (gcs.networks), without the emulator: the id
mapping at the link, per-network allow-lists and bindings, and the --network specification."""

from __future__ import annotations

import asyncio
import socket

import pytest
from pymavlink.dialects.v20 import common as m

from gcs.ground_control import GroundControl
from gcs.networks import NetworkError, NetworkSpec, check_networks, network_sysid, vehicle_id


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
    assert facts["to_a"] == (1, m.MAV_CMD_NAV_TAKEOFF)


def test_network_spec_parsing_and_the_id_scheme():
    spec = NetworkSpec.parse("east=udpin://0.0.0.0:14551,sysid_offset=200,allow=1-3,7,heartbeat_hz=2,tlog=e.tlog")
    assert (spec.name, spec.url, spec.sysid_offset, spec.heartbeat_hz, spec.tlog) == (
        "east", "udpin://0.0.0.0:14551", 200, 2.0, "e.tlog")
    assert spec.allowed == {1, 2, 3, 7} and spec.vehicle_ids() == {201, 202, 203, 207}
    assert vehicle_id(200, 7) == 207 and network_sysid(200, 207) == 7 and network_sysid(200, 7) is None
    for bad, why in [("east", "NAME=URL"), ("east=udpin://0.0.0.0:1,sysid_offset=x", "invalid literal"),
                     ("east=udpin://0.0.0.0:1,offset=5", "unknown option 'offset'"),
                     ("east=udpin://0.0.0.0:1,sysid_offset=-1", "outside 0-9750"),
                     ("east=udpin://0.0.0.0:1,allow=0-3", "outside 1-254"),
                     ("e st=udpin://0.0.0.0:1", "network name")]:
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
