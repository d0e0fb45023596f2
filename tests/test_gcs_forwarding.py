"""MAVLink forwarding (gcs.forwarding) through the real stack: an emulator of 2 vehicles, the real
`uavcluster serve` process with --forward udpin://127.0.0.1:PORT, and a pymavlink "QGroundControl"
on that port. It sees every vehicle's HEARTBEAT and GLOBAL_POSITION_INT, its PARAM_REQUEST_READ is
answered, its PARAM_SET is obeyed and audited with its source; malformed datagrams are counted and
change nothing; on a second, read-only forward port of the same service the PARAM_SET is audited as
dropped and not obeyed while reads still work (--forward-readonly makes every endpoint so)."""

from __future__ import annotations

import argparse
import asyncio
import socket
import time

import httpx
import pytest
from pymavlink.dialects.v20 import common as m

from autopilot_sim.ports import free_port_plan
from bench.api_stack import EmulatorProcess, ServiceProcess, commander_token, free_tcp_port, free_udp_port
from gcs.errors import LinkError
from gcs.forwarding import ForwardSpec, is_command

from .test_gcs_networks import _until

VEHICLES = 2
PARAM = "MPC_XY_VEL_MAX"
DEADLINE_S = 20.0
SPEEDUP = 4.0  # vehicle seconds per wall second: the vehicles get ready (GPS, home) sooner


class FakeQgc:
    """A UDP socket speaking as QGroundControl (system 255) to the service's forward port."""

    def __init__(self, forward_port: int):
        self.addr = ("127.0.0.1", forward_port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.mav = m.MAVLink(None, srcSystem=255, srcComponent=m.MAV_COMP_ID_MISSIONPLANNER)
        self.parser = m.MAVLink(None)
        self.parser.robust_parsing = True

    def send(self, msg) -> None:
        self.sock.sendto(msg.pack(self.mav), self.addr)
        self.mav.seq = (self.mav.seq + 1) % 256

    def heartbeat(self) -> None:
        self.send(m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, m.MAV_STATE_ACTIVE, 3))

    def receive(self) -> list:
        try:
            data = self.sock.recv(65536)
        except TimeoutError:
            return []
        return [msg for msg in self.parser.parse_buffer(data) or [] if msg.get_type() != "BAD_DATA"]

    def until(self, resend, done, what: str):
        """Call resend() every 0.5 s and read until done(msg) is true for a message (returned)."""
        deadline = time.monotonic() + DEADLINE_S
        next_send = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= next_send:
                resend()
                next_send = time.monotonic() + 0.5
            for msg in self.receive():
                if done(msg):
                    return msg
        raise AssertionError(f"no {what} within {DEADLINE_S:.0f} s")

    def param_value(self, sysid: int) -> float:
        request = m.MAVLink_param_request_read_message(sysid, 1, PARAM.encode(), -1)
        answer = self.until(lambda: self.send(request),
                            lambda msg: msg.get_type() == "PARAM_VALUE" and msg.get_srcSystem() == sysid
                            and msg.param_id == PARAM, f"PARAM_VALUE {PARAM} of vehicle {sysid}")
        return answer.param_value

    def close(self) -> None:
        self.sock.close()


def _audit(url: str, token: str) -> list[dict]:
    r = httpx.get(f"{url}/api/v1/audit", headers={"Authorization": f"Bearer {token}"}, timeout=5.0)
    r.raise_for_status()
    return [e for e in r.json() if e["action"] == "mavlink.PARAM_SET"]


def _metric(url: str, token: str, port: int, kind: str) -> float:
    text = httpx.get(f"{url}/metrics", headers={"Authorization": f"Bearer {token}"}, timeout=5.0).text
    for line in text.splitlines():
        if (line.startswith("uavc_mavlink_forward_frames_total{") and f'kind="{kind}"' in line
                and f'forward="udpin://127.0.0.1:{port}"' in line):
            return float(line.rsplit(" ", 1)[1])
    raise AssertionError(f"no forward counter {kind} in /metrics")


def _wait_audit(url: str, token: str, count: int) -> list[dict]:
    deadline = time.monotonic() + DEADLINE_S
    while time.monotonic() < deadline:
        entries = _audit(url, token)
        if len(entries) >= count:
            return entries
        time.sleep(0.1)
    raise AssertionError(f"fewer than {count} PARAM_SET audit entries: {_audit(url, token)}")


def test_forward_spec_parsing():
    spec = ForwardSpec.parse("udpin://0.0.0.0:14560,network=b")
    assert (spec.url.scheme, spec.url.port, spec.network) == ("udpin", 14560, "b")
    assert ForwardSpec.parse("udpout://10.0.0.5:14550").network is None
    assert ForwardSpec.parse("udpin://0.0.0.0:14560,readonly").readonly
    for bad in ("serial:///dev/ttyUSB0:57600", "udpin://0.0.0.0:14560,net=b", "udpin://0.0.0.0:1,readonly=no",
                "tcp://x:1", "udpout://h:0"):
        with pytest.raises(LinkError):
            ForwardSpec.parse(bad)
    assert is_command(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0))
    assert not is_command(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_REQUEST_MESSAGE, 0, 33, 0, 0, 0, 0, 0, 0))
    assert not is_command(m.MAVLink_param_request_read_message(1, 1, b"X", -1))
    ftp = [0, 0, 0, 5] + [0] * 247  # seq, session, opcode ReadFile
    assert not is_command(m.MAVLink_file_transfer_protocol_message(0, 1, 1, ftp))
    ftp[3] = 7  # WriteFile
    assert is_command(m.MAVLink_file_transfer_protocol_message(0, 1, 1, ftp))


def test_a_forward_belongs_to_one_network_and_relays_verbatim():
    """In process, two networks whose vehicles are both system 1 (vehicles 1 and 101): a forward on
    network b relays b's frames byte for byte and none of a's, its PARAM_REQUEST_READ for system 1
    reaches b's vehicle only, its garbage is counted, and its commands reach the hook."""
    from gcs.forwarding import Forwarder, network_links
    from gcs.ground_control import GroundControl
    from gcs.networks import NetworkSpec

    async def scenario() -> None:
        gcs = GroundControl()
        a = await gcs.add_network(NetworkSpec.parse("a=udpin://127.0.0.1:0,allow=1-5"))
        b = await gcs.add_network(NetworkSpec.parse("b=udpin://127.0.0.1:0,sysid_offset=100,allow=1-5"))
        commands = []
        spec = ForwardSpec.parse("udpin://127.0.0.1:0,network=b")
        forwarder = Forwarder(spec, network_links(gcs.links, spec.network, ["a", "b"]),
                              on_command=lambda *args: commands.append(args))
        await forwarder.open()
        vehicles = {}
        for name, link in (("a", a), ("b", b)):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", 0))
            sock.setblocking(False)
            vehicles[name] = (sock, link.local_port, m.MAVLink(None, srcSystem=1, srcComponent=1))
        qgc = FakeQgc(forwarder.local_port)
        qgc.sock.setblocking(False)
        loop = asyncio.get_running_loop()
        try:
            qgc.heartbeat()
            await _until(lambda: forwarder._peers, "the forward to learn its GCS")  # noqa: SLF001
            frames = {}
            for name, (sock, port, mav) in vehicles.items():  # a distinct sequence number on each network
                mav.seq = 7 if name == "a" else 42
                frames[name] = m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 1, 0, 3,
                                                           3).pack(mav)
                sock.sendto(frames[name], ("127.0.0.1", port))
            await _until(lambda: gcs.state.vehicle(1) and gcs.state.vehicle(101), "vehicles 1 and 101")
            got = await loop.sock_recv(qgc.sock, 4096)
            assert got == frames["b"]  # verbatim: system 1, b's sequence number
            assert forwarder.stats.frames_out == 1  # a's frame was not relayed

            qgc.send(m.MAVLink_param_request_read_message(1, 1, PARAM.encode(), -1))
            sock_b = vehicles["b"][0]
            request = await _receive(sock_b, "PARAM_REQUEST_READ")  # the GCS's own heartbeats come between
            assert (request.get_srcSystem(), request.target_system, request.param_id) == (255, 1, PARAM)
            with pytest.raises(BlockingIOError):  # sent in the same call as b's copy: a's would be here now
                while True:
                    frame = vehicles["a"][0].recv(4096)
                    assert m.MAVLink(None).parse_buffer(frame)[0].get_type() == "HEARTBEAT"  # the GCS's own

            qgc.sock.sendto(b"\xfd\x05not mavlink", qgc.addr)
            qgc.send(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_DO_SET_MODE, 0, 1, 4, 0, 0, 0, 0, 0))
            await _receive(sock_b, "COMMAND_LONG")
            assert forwarder.stats.malformed >= 1
            assert [(c[1], c[2].get_type(), c[3]) for c in commands] == [(101, "COMMAND_LONG", False)]
            assert commands[0][0].startswith(f"forward {forwarder.name} 127.0.0.1:")
        finally:
            qgc.close()
            for sock, _port, _mav in vehicles.values():
                sock.close()
            forwarder.close()
            await gcs.close()

    asyncio.run(scenario())


async def _receive(sock: socket.socket, kind: str, timeout_s: float = 10.0):
    parser = m.MAVLink(None)
    async with asyncio.timeout(timeout_s):
        while True:
            data = await asyncio.get_running_loop().sock_recv(sock, 4096)
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == kind:
                    return msg


def test_forward_readonly_flag_makes_every_endpoint_readonly():
    from api.serve import _settings, add_serve_arguments

    parser = argparse.ArgumentParser()
    add_serve_arguments(parser)
    args = parser.parse_args(["--forward", "udpin://127.0.0.1:14560", "--forward-readonly"])
    settings = _settings(args)
    assert settings.forward_readonly and [str(f) for f in settings.forwards] == ["udpin://127.0.0.1:14560"]
    assert not _settings(parser.parse_args(["--forward", "udpout://127.0.0.1:14570"])).forward_readonly
    with pytest.raises(ValueError, match="no network 'b'"):
        _settings(parser.parse_args(["--forward", "udpin://127.0.0.1:14560,network=b"]))


def test_qgc_on_a_forward_port_watches_reads_and_commands(tmp_path):
    """One service, two forward ports: a read-write one and a read-only one (the same Forwarder
    setting that --forward-readonly gives every endpoint)."""
    db_url = f"sqlite:///{tmp_path / 'uavcluster.db'}"
    token = commander_token(db_url)
    base, gcs_port = free_port_plan(VEHICLES)
    sim = EmulatorProcess(VEHICLES, SPEEDUP, gcs_port, base, tmp_path / "sim.log")
    sim.start()
    port, readonly_port = free_udp_port(), free_udp_port()
    forward = ["--forward", f"udpin://127.0.0.1:{port}", "--forward", f"udpin://127.0.0.1:{readonly_port},readonly"]
    service = ServiceProcess(free_tcp_port(), db_url, gcs_port, SPEEDUP, tmp_path / "service.log", VEHICLES, forward)
    qgc, observer = FakeQgc(port), FakeQgc(readonly_port)
    try:
        service.start()
        service.wait_ready(VEHICLES, 60.0, {"emulator": sim})
        seen: set[tuple[str, int]] = set()
        wanted = {(kind, s) for kind in ("HEARTBEAT", "GLOBAL_POSITION_INT") for s in range(1, VEHICLES + 1)}

        def note(msg) -> bool:
            seen.add((msg.get_type(), msg.get_srcSystem()))
            return wanted <= seen

        qgc.until(qgc.heartbeat, note, f"HEARTBEAT and GLOBAL_POSITION_INT of vehicles 1-{VEHICLES}")
        assert qgc.param_value(2) == pytest.approx(12.0)  # the emulator's default

        qgc.send(m.MAVLink_param_set_message(2, 1, PARAM.encode(), 9.5, m.MAV_PARAM_TYPE_REAL32))
        entry = _wait_audit(service.url, token, 1)[0]
        assert entry["officer"].startswith(f"forward udpin://127.0.0.1:{port} 127.0.0.1:")
        assert (entry["target"], entry["outcome"], entry["detail"]["param_value"]) == ("vehicle/2", "forwarded", 9.5)
        deadline = time.monotonic() + DEADLINE_S
        while qgc.param_value(2) != pytest.approx(9.5):  # the vehicle obeyed (its PARAM_VALUE may come first)
            assert time.monotonic() < deadline, "PARAM_SET from the forward port not obeyed"

        for junk in (b"\xfd\x09\x00\x00garbage", b"\x00" * 40, b"\xfe" + bytes(range(60))):
            qgc.sock.sendto(junk, qgc.addr)
        deadline = time.monotonic() + DEADLINE_S
        while _metric(service.url, token, port, "malformed") < 1:
            assert time.monotonic() < deadline, "malformed datagrams not counted"
            time.sleep(0.1)
        assert qgc.param_value(1) == pytest.approx(12.0)  # still forwarding, vehicle 1 untouched

        observer.send(m.MAVLink_param_set_message(2, 1, PARAM.encode(), 7.0, m.MAV_PARAM_TYPE_REAL32))
        newest = _wait_audit(service.url, token, 2)[0]
        assert newest["officer"].startswith(f"forward udpin://127.0.0.1:{readonly_port} 127.0.0.1:")
        assert (newest["detail"]["param_value"], newest["outcome"]) == (7.0, "dropped: read-only forward")
        assert observer.param_value(2) == pytest.approx(9.5)  # read through, the dropped write never arrived
        assert _metric(service.url, token, readonly_port, "readonly_dropped") == 1
        assert service.alive()
    finally:
        qgc.close()
        observer.close()
        service.stop()
        sim.stop()
