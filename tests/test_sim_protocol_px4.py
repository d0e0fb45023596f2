"""PX4 SITL's link details in the emulator: per-link stream sets, SYSTEM_TIME, MAVLink FTP,
PX4's fixed local ports and forwarding between links (each checked against PX4's source; see
autopilot_sim/streams.py and ftp.py for the file:line references)."""

from __future__ import annotations

import os
import socket
import struct
import time
from collections import Counter

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as m  # noqa: E402

from autopilot_sim import ftp  # noqa: E402
from autopilot_sim import telemetry as tm  # noqa: E402
from autopilot_sim.fleet import Fleet, FleetConfig  # noqa: E402
from autopilot_sim.mavlink_server import SimServer  # noqa: E402
from autopilot_sim.ports import free_local_port_plan, free_port_plan  # noqa: E402
from autopilot_sim.streams import HOT  # noqa: E402
from gcs.wire import frame_v2  # noqa: E402


def _sock(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    s.setblocking(False)
    return s


def _drain(sock: socket.socket, parser) -> list:
    out = []
    while True:
        try:
            data, _ = sock.recvfrom(65535)
        except BlockingIOError:
            return out
        out.extend(parser.parse_buffer(data) or [])


@pytest.fixture
def server():
    base, gcs_port = free_port_plan(1)
    api, gcs = _sock(base), _sock(gcs_port)
    srv = SimServer(Fleet(FleetConfig(vehicles=1)), gcs_port=gcs_port, api_port_base=base)
    try:
        yield srv, api, gcs
    finally:
        srv.close()
        api.close()
        gcs.close()


def _fly_frames(srv: SimServer, seconds: float, *socks: socket.socket) -> list[list]:
    """Frames of physics and telemetry; what each socket received (read every frame, so the
    kernel's receive buffer never drops a datagram)."""
    parsers = [m.MAVLink(None) for _ in socks]
    got: list[list] = [[] for _ in socks]
    for _ in range(int(round(seconds / srv.fleet.frame_dt_s))):
        for _ in range(srv.fleet.steps_per_frame):
            srv.fleet.step()
        srv.after_frame()
        for k, sock in enumerate(socks):
            got[k] += _drain(sock, parsers[k])
    return got


def test_hot_frames_are_byte_for_byte_what_pymavlink_packs():
    fleet = Fleet(FleetConfig(vehicles=3))
    fleet.start_airborne(fleet.state.pos_ned_m + [[1.5, -2.25, -12.0]], [[1.234, -0.5, 0.01]] * 3)
    fleet.run(0.37)
    snap = tm.FrameSnapshot.take(fleet)
    enc = m.MAVLink(None, srcSystem=2, srcComponent=1)
    for v in fleet.vehicles:
        for msgid, builder in ((m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, tm.local_position_ned),
                               (m.MAVLINK_MSG_ID_ATTITUDE, tm.attitude),
                               (m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, tm.global_position_int)):
            enc.seq = 17 + v.index
            expected = builder(v, snap).pack(enc)
            got = frame_v2(snap.hot.get(msgid, v.index), msgid, HOT[msgid], enc.seq, 2, 1)
            assert got == expected, (v.index, msgid)


def test_each_link_streams_its_px4_mode_defaults(server):
    srv, api, gcs = server
    received = _fly_frames(srv, 4.0, api, gcs)
    counts = {name: Counter(x.get_type() for x in msgs if x.get_srcComponent() == 1)
              for name, msgs in zip(("api", "gcs"), received, strict=True)}

    def hz(link, kind):
        return counts[link][kind] / 4.0

    # GCS link: mode normal plus px4-rc.mavlink's 50 Hz for positions and attitude.
    assert hz("gcs", "LOCAL_POSITION_NED") == pytest.approx(50, abs=1)
    assert hz("gcs", "GLOBAL_POSITION_INT") == pytest.approx(50, abs=1)
    assert hz("gcs", "ATTITUDE") == pytest.approx(50, abs=1)
    assert hz("gcs", "GPS_RAW_INT") == pytest.approx(5, abs=0.5)
    assert hz("gcs", "SYS_STATUS") == pytest.approx(1, abs=0.5)
    assert hz("gcs", "VFR_HUD") == pytest.approx(4, abs=0.5)
    assert counts["gcs"]["SYSTEM_TIME"] == 0 and counts["gcs"]["TIMESYNC"] == 0  # not in mode normal
    # Offboard link: mode onboard.
    assert hz("api", "LOCAL_POSITION_NED") == pytest.approx(30, abs=1)
    assert hz("api", "GLOBAL_POSITION_INT") == pytest.approx(50, abs=1)
    assert hz("api", "ATTITUDE") == pytest.approx(50, abs=1)  # 100 Hz asked, once per 50 Hz frame
    assert hz("api", "SYS_STATUS") == pytest.approx(5, abs=0.5)
    assert hz("api", "EXTENDED_SYS_STATE") == pytest.approx(5, abs=0.5)
    assert hz("api", "VFR_HUD") == pytest.approx(10, abs=0.5)
    assert hz("api", "GPS_RAW_INT") == pytest.approx(8, abs=0.5)
    assert hz("api", "SYSTEM_TIME") == pytest.approx(1, abs=0.5)
    assert hz("api", "TIMESYNC") == pytest.approx(10, abs=0.5)
    assert hz("api", "HEARTBEAT") == hz("gcs", "HEARTBEAT") == pytest.approx(1, abs=0.5)


def test_system_time_carries_unix_time_and_boot_time(server):
    srv, api, _gcs = server
    (msgs,) = _fly_frames(srv, 1.1, api)
    st = [x for x in msgs if x.get_type() == "SYSTEM_TIME"]
    assert st, "no SYSTEM_TIME on the onboard link"
    assert abs(st[-1].time_unix_usec / 1e6 - time.time()) < 5
    assert 0 <= st[-1].time_boot_ms <= srv.fleet.time_s * 1000 + 1


def test_set_message_interval_acts_on_its_own_link(server):
    srv, api, gcs = server
    link = srv.links[0]
    api_ep, gcs_ep = link.endpoints
    out = srv.commands.execute(link, gcs_ep, 511, [m.MAVLINK_MSG_ID_SYSTEM_TIME, 500_000, 0, 0, 0, 0, 0], 0)
    assert out.result == m.MAV_RESULT_ACCEPTED
    assert gcs_ep.interval_s[m.MAVLINK_MSG_ID_SYSTEM_TIME] == 0.5
    assert api_ep.interval_s[m.MAVLINK_MSG_ID_SYSTEM_TIME] == 1.0
    srv.commands.execute(link, gcs_ep, 511, [m.MAVLINK_MSG_ID_SYSTEM_TIME, 0, 0, 0, 0, 0, 0], 0)
    assert gcs_ep.interval_s[m.MAVLINK_MSG_ID_SYSTEM_TIME] == 0.0  # back to mode normal's default: off


def test_fixed_local_ports_as_px4_sitl_and_never_a_destination():
    gcs_local, api_local = free_local_port_plan(3)
    srv = SimServer(Fleet(FleetConfig(vehicles=3)), *(), local_port_base=(gcs_local, api_local),
                    gcs_port=free_port_plan(3)[1], api_port_base=free_port_plan(3)[0])
    try:
        for k, link in enumerate(srv.links):
            api_ep, gcs_ep = link.endpoints
            assert (gcs_ep.local_port, api_ep.local_port) == (gcs_local + k, api_local + k)
    finally:
        srv.close()
    # Vehicle 0's offboard port is also vehicle 30's destination with the default plan: ephemeral.
    base, gcs_port = free_port_plan(31)
    srv = SimServer(Fleet(FleetConfig(vehicles=31)), gcs_port=gcs_port, api_port_base=base,
                    local_port_base=(0, base + 40))
    try:
        assert srv.links[0].endpoints[0].local_port != base + 40
        assert srv.links[1].endpoints[0].local_port == base + 41
    finally:
        srv.close()


def _ftp(opcode: int, seq: int = 0, session: int = 0, offset: int = 0, data: bytes = b"", size: int | None = None):
    head = ftp.HEADER.pack(seq, session, opcode, len(data) if size is None else size, 0, 0, 0, offset)
    return (head + data).ljust(ftp.PAYLOAD_LEN, b"\0")


def _reply(raw: bytes):
    seq, session, opcode, size, req, burst_complete, _pad, offset = ftp.HEADER.unpack_from(raw)
    return seq, opcode, req, raw[ftp.HEADER.size:ftp.HEADER.size + size], burst_complete, offset


def test_ftp_answers_every_opcode_with_px4s_ack_or_nak():
    server = ftp.FtpServer({"/etc/info.txt": b"x" * 600})
    seq = 0

    def ask(opcode, **kw):
        nonlocal seq
        seq += 1
        (raw,) = server.handle(_ftp(opcode, seq=seq, **kw))
        got = _reply(raw)
        assert got[0] == seq + 1 and got[2] == opcode  # seq + 1, the request's opcode echoed
        return got

    assert ask(ftp.NONE)[1] == ftp.ACK
    assert ask(ftp.RESET)[1] == ftp.ACK
    assert ask(ftp.TERMINATE)[1:4] == (ftp.NAK, ftp.TERMINATE, bytes([ftp.ERR_SESSION]))
    assert ask(ftp.READ, size=10)[3] == bytes([ftp.ERR_SESSION])
    assert ask(ftp.LIST, data=b"/nowhere")[3] == bytes([ftp.ERR_NOT_FOUND])
    listing = ask(ftp.LIST, data=b"/")
    assert listing[1] == ftp.ACK and listing[3] == b"Detc\0"
    assert ask(ftp.LIST, data=b"/etc")[3] == b"Finfo.txt\t600\0"
    assert ask(ftp.LIST, data=b"/etc", offset=1)[3] == bytes([ftp.ERR_EOF])
    assert ask(ftp.OPEN_RO, data=b"/missing")[3] == bytes([ftp.ERR_NOT_FOUND])
    opened = ask(ftp.OPEN_RO, data=b"/etc/info.txt")
    assert opened[1] == ftp.ACK and struct.unpack("<I", opened[3]) == (600,)
    assert ask(ftp.OPEN_RO, data=b"/etc/info.txt")[3] == bytes([ftp.ERR_NO_SESSIONS])
    assert ask(ftp.READ, size=100, offset=550)[3] == b"x" * 50
    assert ask(ftp.READ, size=100, offset=600)[3] == bytes([ftp.ERR_EOF])
    assert ask(ftp.CRC32, data=b"/etc/info.txt")[1] == ftp.ACK
    for writing in sorted(ftp.WRITING):
        assert ask(writing, data=b"/etc/new")[3] == bytes([ftp.ERR_PROTECTED])
    assert ask(42)[3] == bytes([ftp.ERR_UNKNOWN])
    assert ask(ftp.READ, size=250)[3] == bytes([ftp.ERR_DATA_SIZE])
    assert ask(ftp.TERMINATE)[1] == ftp.ACK


def test_ftp_burst_streams_to_a_nak_eof_and_a_repeated_request_gets_the_same_reply():
    server = ftp.FtpServer({"/f": bytes(range(256)) * 3})
    server.handle(_ftp(ftp.OPEN_RO, seq=1, data=b"/f"))
    chunks = [_reply(r) for r in server.handle(_ftp(ftp.BURST, seq=2))]
    while chunks[-1][1] == ftp.ACK:
        chunks += [_reply(r) for r in server.poll()]
    data = b"".join(c[3] for c in chunks[:-1])
    assert data == bytes(range(256)) * 3
    assert [c[0] for c in chunks] == list(range(3, 3 + len(chunks)))
    assert chunks[-1][1:4] == (ftp.NAK, ftp.BURST, bytes([ftp.ERR_EOF]))
    first = server.handle(_ftp(ftp.TERMINATE, seq=9))
    assert server.handle(_ftp(ftp.TERMINATE, seq=9)) == first  # a lost ACK: the same answer again
    for garbage in (b"", b"\xff" * 3, b"\xff" * 300):
        assert len(server.handle(garbage)) <= 1  # malformed requests get a NAK or nothing, never a crash


def test_ftp_over_the_wire_and_forwarding_between_links(server):
    srv, api, gcs = server
    link = srv.links[0]
    api_ep, gcs_ep = link.endpoints
    client = m.MAVLink(None, srcSystem=255, srcComponent=190)
    req = m.MAVLink_file_transfer_protocol_message(0, 1, 1, list(_ftp(ftp.OPEN_RO, seq=5, data=b"/nope")))
    link.on_datagram(gcs_ep, req.pack(client), gcs.getsockname())
    parser = m.MAVLink(None)
    replies = [x for x in _drain(gcs, parser) if x.get_type() == "FILE_TRANSFER_PROTOCOL"]
    assert replies and (replies[0].target_system, replies[0].target_component) == (255, 190)
    assert _reply(bytes(replies[0].payload))[1:4] == (ftp.NAK, ftp.OPEN_RO, bytes([ftp.ERR_NOT_FOUND]))
    # A companion on the offboard link is heard; then a GCS message for it crosses over, one for
    # the autopilot alone does not.
    companion = m.MAVLink(None, srcSystem=1, srcComponent=191)
    hb = m.MAVLink_heartbeat_message(m.MAV_TYPE_ONBOARD_CONTROLLER, m.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
    link.on_datagram(api_ep, hb.pack(companion), api.getsockname())
    _drain(api, parser)
    _drain(gcs, parser)
    for target in (191, 1):
        msg = m.MAVLink_param_request_list_message(1, target)
        link.on_datagram(gcs_ep, msg.pack(client), gcs.getsockname())
    crossed = [x for x in _drain(api, m.MAVLink(None)) if x.get_type() == "PARAM_REQUEST_LIST"]
    assert [x.target_component for x in crossed] == [191]
