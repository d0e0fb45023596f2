"""The payload's onboard reading log (autopilot_sim.payload_log) over MAVLink's log protocol, and the
ground station's download of it (gcs.log_download) through a link that loses 30 % each way."""

from __future__ import annotations

import asyncio

import numpy as np
from pymavlink.dialects.v20 import common as m

from autopilot_sim.payload import COMPID, PayloadComponent
from autopilot_sim.world import World
from gcs.log_download import CHUNK, READING_RECORD, fetch_log, list_logs

from .test_payload_component import WORLD


def _component() -> PayloadComponent:
    return PayloadComponent(3, World.from_dict(WORLD), np.random.default_rng(1), {"PLD_PM25_RATE": 2.0})


def _fly(p: PayloadComponent, seconds: float, t0: float = 0.0) -> list[float]:
    """Poll the payload in the air for `seconds` of vehicle time; the PM2.5 values it sent."""
    sent = []
    for k in range(int(seconds * 10)):
        t = t0 + k / 10
        for msg in p.poll(t, int(t * 1000), True, np.array([1.0 * k, 2.0, -20.0])):
            if msg.get_type() == "NAMED_VALUE_FLOAT":
                sent.append(msg.value)
    p.poll(t0 + seconds, int((t0 + seconds) * 1000), False, np.zeros(3))  # landed
    return sent


def test_every_reading_sent_is_in_the_flight_log_and_served_in_chunks():
    p = _component()
    first = _fly(p, 30.0)
    second = _fly(p, 10.0, t0=100.0)
    assert len(first) == 60 and len(second) == 20
    entries = p.handle(m.MAVLink_log_request_list_message(3, COMPID, 0, 0xFFFF), "gcs")
    sizes = {e.id: e.size for _peer, e in entries}
    assert sizes == {0: 60 * READING_RECORD.size, 1: 20 * READING_RECORD.size}
    assert all(e.num_logs == 2 and e.last_log_num == 1 for _peer, e in entries)

    assert p.handle(m.MAVLink_log_request_data_message(3, COMPID, 0, 0, sizes[0]), "gcs") == []
    chunks = []
    while out := p.poll_params():
        chunks += [msg for _peer, msg in out]
    assert [c.ofs for c in chunks] == list(range(0, sizes[0], CHUNK))
    data = b"".join(bytes(c.data[:c.count]) for c in chunks)
    records = [READING_RECORD.unpack_from(data, k) for k in range(0, len(data), READING_RECORD.size)]
    assert [r[1] for r in records] == [np.float32(v) for v in first]  # the values sent live, in order
    assert records[3][0] == 1500 and records[3][2:] == (15.0, 2.0, -20.0)  # time and position logged

    # A new request replaces the one being served; an unknown log gets nothing.
    p.handle(m.MAVLink_log_request_data_message(3, COMPID, 0, 0, sizes[0]), "gcs")
    p.handle(m.MAVLink_log_request_data_message(3, COMPID, 1, 180, 90), "gcs")
    assert [(msg.id, msg.ofs, msg.count) for _peer, msg in p.poll_params()] == [(1, 180, 90)]
    assert p.handle(m.MAVLink_log_request_data_message(3, COMPID, 7, 0, 90), "gcs") == []
    assert p.poll_params() == []


class _LossyPayloadLink:
    """A GroundControl stand-in whose messages reach a PayloadComponent over a link that loses a
    fraction each way (seeded): just what gcs.log_download uses."""

    def __init__(self, p: PayloadComponent, loss: float, seed: int):
        self.p, self.loss, self.rng = p, loss, np.random.default_rng(seed)
        self.listeners = []
        self.command_timeout_s = 0.05
        self.sent = 0

    def now(self) -> float:
        return asyncio.get_running_loop().time()

    def subscribe(self, callback, all_components=True):
        self.listeners.append(callback)
        return lambda: self.listeners.remove(callback)

    def _deliver(self, replies) -> None:
        for _peer, msg in replies:
            if self.rng.random() >= self.loss:
                msg._header = m.MAVLink_header(msg.id, srcSystem=3, srcComponent=COMPID)
                for cb in list(self.listeners):
                    cb(3, msg)

    def send(self, sysid: int, msg) -> None:
        self.sent += 1
        if self.rng.random() >= self.loss:
            self._deliver(self.p.handle(msg, "gcs"))

    async def serve(self) -> None:
        while True:
            self._deliver(self.p.poll_params())
            await asyncio.sleep(0.005)


def test_the_ground_station_gets_the_whole_log_through_a_lossy_link():
    p = _component()
    sent = _fly(p, 120.0)
    link = _LossyPayloadLink(p, 0.3, seed=4)

    async def download():
        server = asyncio.create_task(link.serve())
        try:
            logs = await list_logs(link, 3, COMPID)
            return logs, await fetch_log(link, 3, COMPID, 0, logs[0], timeout_s=60.0)
        finally:
            server.cancel()

    logs, data = asyncio.run(download())
    assert logs == {0: len(sent) * READING_RECORD.size}
    values = [READING_RECORD.unpack_from(data, k)[1] for k in range(0, len(data), READING_RECORD.size)]
    assert values == [np.float32(v) for v in sent]
    assert link.sent > 3  # the loss was made up by requests again, not by luck
