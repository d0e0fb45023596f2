"""A position stream switched off by a peer's SET_MESSAGE_INTERVAL is asked for again (gcs.stream_watch):
the bookkeeping on plain numbers, then an emulated vehicle whose LOCAL_POSITION_NED is switched off."""

from __future__ import annotations

import asyncio

import pytest
from pymavlink.dialects.v20 import common as m

from gcs.ground_control import GroundControl
from gcs.stream_watch import RETRY_S, StreamWatch
from tests.sitl import run_sim


def _feed(w: StreamWatch, until_s: float, hz: float, kinds=("LOCAL_POSITION_NED",), t0: float = 0.0) -> None:
    t = t0
    while t < until_s:
        for kind in kinds:
            w.observe(3, kind, t)
        if abs((t * 10) % 10) < 1e-9:
            w.observe(3, "HEARTBEAT", t)
        t = round(t + 1.0 / hz, 9)


def test_a_stopped_stream_is_asked_for_again_at_its_rate_and_a_silent_vehicle_is_left_alone():
    w = StreamWatch()
    _feed(w, 5.0, 10.0)
    assert w.due(5.0) == []  # flowing
    for t in range(5, 9):  # the position stops, the heartbeat goes on
        w.observe(3, "HEARTBEAT", float(t))
    assert w.due(6.5) == []  # not stale yet
    (vehicle, msgid, hz), = w.due(8.0)
    assert (vehicle, msgid) == (3, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED) and hz == pytest.approx(10.0, rel=0.01)
    assert w.due(8.5) == [] and w.due(8.0 + RETRY_S + 0.1) == []  # at most once per RETRY_S ...
    w.observe(3, "HEARTBEAT", 13.0)
    assert len(w.due(13.2)) == 1  # ... then again while it is still silent

    quiet = StreamWatch()  # the whole vehicle silent: a link loss, not a stream switched off
    _feed(quiet, 5.0, 10.0)
    assert quiet.due(9.0) == []
    assert w.requests == 2


@pytest.mark.sitl
@pytest.mark.timeout(120)
def test_local_position_switched_off_comes_back(tmp_path):
    with run_sim(tmp_path, vehicles=1) as sim:
        async def scenario() -> tuple[float, int]:
            gcs = GroundControl()
            try:
                await gcs.connect(f"udpin://127.0.0.1:{sim.gcs_port}")
                await gcs.wait_for_vehicles(1, timeout_s=60.0)
                v = gcs.vehicle(1)
                deadline = gcs.now() + 10.0
                while gcs.streams.streams.get((1, "LOCAL_POSITION_NED")) is None or \
                        gcs.streams.streams[(1, "LOCAL_POSITION_NED")].period_s is None:
                    assert gcs.now() < deadline, "no LOCAL_POSITION_NED rate learned"
                    await asyncio.sleep(0.1)
                # What a peer on the link can do unsigned, and PX4 obeys: the stream off.
                await gcs.set_message_rate(1, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0)
                await asyncio.sleep(0.5)
                stopped_at = v.local_time_s
                deadline = gcs.now() + 30.0
                while v.local_time_s <= stopped_at + 1.0 or gcs.now() - v.local_time_s > 0.5:
                    assert gcs.now() < deadline, "LOCAL_POSITION_NED did not come back"
                    await asyncio.sleep(0.1)
                return gcs.now() - stopped_at, gcs.streams.requests
            finally:
                await gcs.close()

        gap_s, requests = asyncio.run(scenario())
    assert requests >= 1
    print(f"LOCAL_POSITION_NED back {gap_s:.1f} s after it stopped ({requests} request(s))")
