"""Link-level behaviour without the emulator: signing, subscriptions, the obstacle map."""

from __future__ import annotations

import asyncio
import json
import socket

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m

from gcs.errors import GcsError
from gcs.frames import FleetFrame
from gcs.ground_control import GroundControl
from gcs.links import MavlinkLink
from gcs.obstacle_map import load_geojson
from gcs.signing import timestamp_now

KEY = bytes(range(32))


def _vehicle_heartbeats(port: int, sysid: int, key: bytes | None, count: int = 5) -> int:
    """Send `count` heartbeats as system `sysid`; returns the bytes sent."""
    mav = m.MAVLink(None, srcSystem=sysid, srcComponent=1)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = timestamp_now()  # a stream more than a minute old is refused
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sent = 0
    try:
        for _ in range(count):
            hb = m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 1, 0, 3, 3)
            sent += s.sendto(hb.pack(mav), ("127.0.0.1", port))
    finally:
        s.close()
    return sent


async def _until_link_read(link: MavlinkLink, total_bytes: int, timeout_s: float = 10.0) -> None:
    """Wait until the link has taken in `total_bytes`: a sleep of a fixed length is not enough when
    the machine stalls this process (asyncio reads one datagram per loop turn)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while link.bytes_in < total_bytes:
        assert loop.time() < deadline, f"link read {link.bytes_in} of {total_bytes} bytes"
        await asyncio.sleep(0.01)


async def _signed_session():
    gcs = GroundControl()
    link = await gcs.connect("udpin://127.0.0.1:0", signing_key=KEY)
    seen = []
    unsubscribe = gcs.subscribe(lambda sysid, msg: seen.append((sysid, msg.get_type())))
    try:
        sent = _vehicle_heartbeats(link.local_port, 7, KEY)  # signed with our key: accepted
        sent += _vehicle_heartbeats(link.local_port, 8, None)  # unsigned: refused
        sent += _vehicle_heartbeats(link.local_port, 9, bytes(32))  # another key: refused
        await _until_link_read(link, sent)
        unsubscribe()
        sent += _vehicle_heartbeats(link.local_port, 7, KEY, 1)
        await _until_link_read(link, sent)  # read, but after the unsubscribe
        snaps = gcs.telemetry(rate_hz=50)
        first = await snaps.__anext__()
        await snaps.aclose()
        return [v.sysid for v in gcs.vehicles()], link.bad_frames, seen, first
    finally:
        await gcs.close()


def test_a_signed_link_accepts_only_traffic_signed_with_its_key():
    ids, bad, seen, snapshot = asyncio.run(_signed_session())
    assert ids == [7]
    assert bad >= 10  # the unsigned and the wrongly signed heartbeats
    assert seen == [(7, "HEARTBEAT")] * 5  # the subscription saw exactly the accepted traffic, then stopped
    assert snapshot[0]["sysid"] == 7


def test_geojson_obstacle_map_in_the_fleet_frame(tmp_path):
    frame = FleetFrame(30.0, 120.0, 10.0)
    lat, lon, _ = frame.geodetic(np.array([[100.0, 50.0, 0.0]]))
    square = [[[120.0, 30.0], [120.0003, 30.0], [120.0003, 30.0003], [120.0, 30.0003], [120.0, 30.0]]]
    data = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "geometry": {"type": "Point", "coordinates": [float(lon[0]), float(lat[0])]},
         "properties": {"radius_m": 4.0}},
        {"type": "Feature", "geometry": {"type": "Polygon", "coordinates": square}, "properties": {"margin_m": 2}},
    ]}
    path = tmp_path / "map.geojson"
    path.write_text(json.dumps(data))
    obs = load_geojson(path, frame)
    assert np.allclose(obs.pos_m[0], [100.0, 50.0], atol=1e-6) and obs.radius_m[0] == 4.0
    assert 20 < obs.radius_m[1] < 30  # a ~29 m square: its enclosing circle around the vertex mean
    with pytest.raises(GcsError):
        load_geojson({"type": "FeatureCollection", "features": [{"geometry": {"type": "LineString"}}]}, frame)
    with pytest.raises(GcsError):
        load_geojson({"type": "Feature"}, frame)


@pytest.mark.parametrize("key", [None, KEY])
def test_a_setpoint_packed_on_the_fast_path_is_the_frame_pymavlink_packs(key):
    """send_position_target packs its payload itself (gcs.wire); the bytes must be pymavlink's, signed
    or not, with the vehicle's own system id on its network as target_system."""
    async def scenario() -> tuple[list[bytes], list[bytes]]:
        gcs = GroundControl()
        try:
            link = await gcs.connect("udpin://127.0.0.1:0", signing_key=key, sysid_offset=200, allowed=[7])
            link.peers[207] = ("127.0.0.1", 9)
            sent: list[bytes] = []
            link.send_raw = lambda sysid, frame: sent.append(frame) or True
            reference = m.MAVLink(None, srcSystem=255, srcComponent=m.MAV_COMP_ID_MISSIONPLANNER)
            if key is not None:
                reference.signing.secret_key, reference.signing.sign_outgoing = key, True
                reference.signing.link_id = link.signing.link_id
            expected = []
            for k, (pos, vel, acc, yaw) in enumerate([((1.5, -2.0, -12.0), (0.5, 0.0, 0.0), (0.0, 0.25, 0.0), 0.3),
                                                     ((0.0, 0.0, 0.0), None, None, float("nan"))]):
                link._encoder.seq = reference.seq = 40 + k
                if key is not None:
                    reference.signing.timestamp = link.signing.timestamp
                gcs.send_position_target(207, pos, vel, acc, yaw, time_boot_ms=1234 + k)
                mask = (0 if vel is not None else 0b111000) | (0 if acc is not None else 0b111000000) | 2048
                mask |= 1024 if yaw != yaw else 0
                msg = m.MAVLink_set_position_target_local_ned_message(
                    1234 + k, 7, 1, m.MAV_FRAME_LOCAL_NED, mask, *pos, *(vel or (0.0,) * 3), *(acc or (0.0,) * 3),
                    0.0 if yaw != yaw else yaw, 0.0)
                expected.append(bytes(msg.pack(reference)))
            return sent, expected
        finally:
            await gcs.close()

    sent, expected = asyncio.run(scenario())
    assert len(sent) == len(expected) == 2
    if key is None:
        assert sent == expected
        return
    # Signed: the signature's timestamp follows the clock, so compare what a keyed receiver reads.
    receiver = m.MAVLink(None)
    receiver.signing.secret_key = key
    receiver.robust_parsing = True
    got = [receiver.parse_char(bytearray(frame)) for frame in sent]
    want = [m.MAVLink(None).decode(bytearray(frame)) for frame in expected]
    assert [g.get_type() for g in got] == ["SET_POSITION_TARGET_LOCAL_NED"] * 2
    assert all(g.get_signed() for g in got)
    assert [g.to_dict() for g in got] == [w.to_dict() for w in want]
    assert [g.get_seq() for g in got] == [w.get_seq() for w in want]
