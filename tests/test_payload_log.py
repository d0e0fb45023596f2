"""The payload's onboard reading log (autopilot_sim.payload_log) over MAVLink's log protocol, and the
ground station's download of it (gcs.log_download) through a link that loses 30 % each way."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as m

from autopilot_sim.payload import COMPID, PayloadComponent
from autopilot_sim.world import World
from gcs.log_download import CHUNK, READING_RECORD, LoggedReading, fetch_log, list_logs, unpack_readings
from mission.log_recovery import LiveReadings, logged_water_samples, missing_pm25, missing_water_samples, work_path_test
from mission.water_eval import INDICATORS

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
    records = unpack_readings(data)
    assert [r.value for r in records] == [np.float32(v) for v in first]  # the values sent live, in order
    assert {r.name for r in records} == {"PM25"}
    assert records[3].boot_ms == 1500 and records[3].ned == (15.0, 2.0, -20.0)  # time and position logged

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
    assert [r.value for r in unpack_readings(data)] == [np.float32(v) for v in sent]
    assert link.sent > 3  # the loss was made up by requests again, not by luck


def test_water_samples_are_logged_and_the_lost_ones_chosen_from_the_log():
    """A water sample's six readings share one time in the log, so the ground station can take a
    sample the link lost from it; a site stored live, or not on the vehicle's leg, is left alone,
    and a site the payload sampled twice keeps the reading taken nearest the site."""
    p = _component()
    p.poll(0.0, 0, True, np.array([0.0, 0.0, -5.0]))  # takeoff starts the flight's log
    sent = p.on_item_reached(2, 4000, True, np.array([5.0, 1.0, -5.0]))  # 1.4 m from site 4
    again = p.on_item_reached(3, 9000, True, np.array([6.2, 0.1, -4.0]))  # 0.2 m: the better sample
    log = p.log.logs[-1]
    records = unpack_readings(bytes(log))
    water = [r for r in records if r.name != "PM25"]
    assert [r.name for r in water] == ["SITE", "pH", "COD", "TP", "NH3N", "DO"] * 2
    live = {x.name: x.value for x in sent if x.get_type() == "NAMED_VALUE_FLOAT"}
    assert {r.name: r.value for r in water[:6]} == {k: np.float32(v) for k, v in live.items()}

    samples = logged_water_samples(records)
    assert [(s.site, s.boot_ms) for s in samples] == [(4, 4000), (4, 9000)]
    site_ne = {4: (16.0, 10.0)}  # the vehicle's local origin sits at (10, 10) in the fleet frame
    chosen = missing_water_samples(records, {4}, set(), site_ne, (10.0, 10.0))
    assert [(s.site, s.boot_ms) for s in chosen] == [(4, 9000)]
    assert set(chosen[0].values) == set(INDICATORS)
    assert missing_water_samples(records, {4}, {4}, site_ne, (10.0, 10.0)) == []  # stored live already
    assert missing_water_samples(records, {5, 6}, set(), site_ne, (10.0, 10.0)) == []  # another vehicle's site
    assert again  # (the second sample was really taken)

    # A sample cut short (its last indicator never logged) or mixed with another time is no sample.
    torn = records[:-1] + [LoggedReading(9001, "DO", 6.5, (6.2, 0.1, -4.0))]
    assert [(s.site, s.boot_ms) for s in logged_water_samples(torn)] == [(4, 4000)]


def test_pm25_readings_lost_live_are_taken_from_the_log_within_the_live_span():
    p = _component()
    _fly(p, 10.0)
    records = unpack_readings(bytes(p.log.logs[-1]))
    assert len(records) == 20
    live = LiveReadings()
    for k in (2, 3, 5, 9, 14):  # what the link let through, at mission times 100 s + 0.5 s steps
        live.add(records[k].boot_ms, 100.0 + 0.5 * (k - 2))
    found = missing_pm25(records, live)
    assert [r.boot_ms for _t, r in found] == [records[k].boot_ms for k in (4, 6, 7, 8, 10, 11, 12, 13)]
    assert found[0][0] == pytest.approx(101.0)  # on the live readings' clock


def test_readings_on_the_work_path_beyond_the_live_span_are_taken_too():
    """The link may lose the survey's first and last live readings: a logged reading outside their
    span counts when it was taken on the work path at work altitude, and only then."""
    on = work_path_test([[10.0, 0.0], [10.0, 100.0]], 20.0, (5.0, 0.0))  # the vehicle's origin at north 5
    assert on((5.0, 50.0, -20.0)) and on((8.0, 0.5, -21.0))  # on the lane (fleet north 10, 13)
    assert not on((5.0, 50.0, -24.0))  # above it, on a transit layer
    assert not on((5.0, 120.0, -20.0)) and not on((-10.0, 50.0, -20.0))  # off its ends, beside it
    logged = [LoggedReading(1000 * k, "PM25", 40.0 + k, (5.0, 10.0 * k, -20.0 if k < 8 else -30.0))
              for k in range(10)]
    # ... then home, beside the lane's start, descending through the work altitude to land there
    logged += [LoggedReading(1000 * k, "PM25", 40.0 + k, (5.0, 0.0, -20.0)) for k in (10, 11)]
    live = LiveReadings()
    live.add(3000, 3.0)
    live.add(5000, 5.0)
    within = [r.boot_ms for _t, r in missing_pm25(logged, live)]
    assert within == [4000]
    wider = [r.boot_ms for _t, r in missing_pm25(logged, live, on)]
    # 8000 and 9000 were climbing away at 30 m, which ends the run: the landing at 10 and 11 s is not work
    assert wider == [0, 1000, 2000, 4000, 6000, 7000]
