"""A position stream switched off by a peer's SET_MESSAGE_INTERVAL is asked for again (gcs.stream_watch):
the bookkeeping on plain numbers, then an emulated vehicle whose LOCAL_POSITION_NED is switched off."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator

import pytest
from pymavlink.dialects.v20 import common as m

from gcs.ground_control import GroundControl
from gcs.stream_watch import RETRY_S, STREAM_PROFILES, TOO_FAST, StreamWatch
from tests.sitl import run_sim


def _feed(w: StreamWatch, until_s: float, hz: float, kinds=("LOCAL_POSITION_NED",), t0: float = 0.0) -> None:
    t = t0
    while t < until_s:
        for kind in kinds:
            w.observe(3, kind, t)
        if abs((t * 10) % 10) < 1e-9:
            w.observe(3, "HEARTBEAT", t)
        t = round(t + 1.0 / hz, 9)


@contextlib.asynccontextmanager
async def _station(sim, streams: str = "px4", listener=None) -> AsyncIterator[GroundControl]:
    """A ground station on the emulator's GCS port, its one vehicle heard (closed afterwards)."""
    gcs = GroundControl()
    if listener is not None:
        gcs.subscribe(listener)
    try:
        await gcs.connect(f"udpin://127.0.0.1:{sim.gcs_port}", streams=streams)
        await gcs.wait_for_vehicles(1, timeout_s=60.0)
        yield gcs
    finally:
        await gcs.close()


def test_a_stopped_stream_is_asked_for_again_at_its_rate_and_a_silent_vehicle_is_left_alone():
    w = StreamWatch()
    _feed(w, 5.0, 10.0)
    assert w.due(5.0) == []  # flowing
    for t in range(5, 9):  # the position stops, the heartbeat goes on
        w.observe(3, "HEARTBEAT", float(t))
    assert w.due(6.5) == []  # not stale yet
    (vehicle, msgid, hz, stopped), = w.due(8.0)
    assert (vehicle, msgid, stopped) == (3, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, True)
    assert hz == pytest.approx(10.0, rel=0.01)
    assert w.due(8.5) == [] and w.due(8.0 + RETRY_S + 0.1) == []  # at most once per RETRY_S ...
    w.observe(3, "HEARTBEAT", 13.0)
    assert len(w.due(13.2)) == 1  # ... then again while it is still silent

    quiet = StreamWatch()  # the whole vehicle silent: a link loss, not a stream switched off
    _feed(quiet, 5.0, 10.0)
    assert quiet.due(9.0) == []
    assert w.requests == 2


def test_a_stream_far_faster_than_wanted_is_asked_down_and_one_wanted_off_stays_off():
    w = StreamWatch()
    w.want(3, "ATTITUDE", 2.0)
    w.want(3, "LOCAL_POSITION_NED", 0.0)  # this station switched it off itself
    _feed(w, 3.0, 50.0, kinds=("ATTITUDE", "GLOBAL_POSITION_INT"))
    asks = w.due(3.0)
    assert [(a.msgid, a.hz, a.stopped) for a in asks] == [(m.MAVLINK_MSG_ID_ATTITUDE, 2.0, False)]
    assert w.slowdowns == 1 and w.requests == 0
    # Obeyed: 2 Hz is within TOO_FAST of what was asked, so nothing more is asked.
    _feed(w, 12.0, 2.0, kinds=("ATTITUDE", "GLOBAL_POSITION_INT"), t0=3.5)
    assert w.due(12.0) == []
    # Ignored (or a reboot put PX4 back at 50 Hz): asked again, RETRY_S after the last time.
    _feed(w, 16.0, 50.0, kinds=("ATTITUDE", "GLOBAL_POSITION_INT"), t0=12.0)
    assert [a.msgid for a in w.due(16.0)] == [m.MAVLINK_MSG_ID_ATTITUDE]
    assert w.wanted(3, "LOCAL_POSITION_NED") == 0.0 and w.wanted(3, "GLOBAL_POSITION_INT") is None


@pytest.mark.sitl
@pytest.mark.timeout(120)
def test_the_lean_profile_slows_an_emulated_vehicles_streams(tmp_path):
    with run_sim(tmp_path, vehicles=1) as sim:
        async def scenario() -> dict[str, float]:
            counts: dict[str, int] = {}

            def count(_s, msg) -> None:
                counts[msg.get_type()] = counts.get(msg.get_type(), 0) + 1

            async with _station(sim, streams="lean", listener=count) as gcs:
                deadline = gcs.now() + 20.0
                while gcs.streams.slowdowns < len(STREAM_PROFILES["lean"]):
                    assert gcs.now() < deadline, f"only {gcs.streams.slowdowns} streams asked down"
                    await asyncio.sleep(0.1)
                await asyncio.sleep(1.0)  # the requests' acknowledgements
                counts.clear()
                t0 = gcs.now()
                await asyncio.sleep(4.0)
                return {kind: n / (gcs.now() - t0) for kind, n in counts.items()}

        rates = asyncio.run(scenario())
    for kind, hz in STREAM_PROFILES["lean"].items():
        assert rates.get(kind, 0.0) < TOO_FAST * hz + 0.5, (kind, rates)  # PX4 SITL sends ATTITUDE etc. at 50 Hz
    assert rates["LOCAL_POSITION_NED"] > 0.5 * STREAM_PROFILES["lean"]["LOCAL_POSITION_NED"], rates
    assert rates.get("HEARTBEAT", 0) > 0.5  # the rest keep PX4's rates


@pytest.mark.sitl
@pytest.mark.timeout(120)
def test_local_position_switched_off_comes_back(tmp_path):
    with run_sim(tmp_path, vehicles=1) as sim:
        async def scenario() -> tuple[float, int]:
            async with _station(sim) as gcs:
                v = gcs.vehicle(1)
                deadline = gcs.now() + 10.0
                while gcs.streams.streams.get((1, "LOCAL_POSITION_NED")) is None or \
                        gcs.streams.streams[(1, "LOCAL_POSITION_NED")].period_s is None:
                    assert gcs.now() < deadline, "no LOCAL_POSITION_NED rate learned"
                    await asyncio.sleep(0.1)
                # What a peer on the link can do unsigned, and PX4 obeys: the stream off (sent as a bare
                # command: set_message_rate would make 'off' this station's own wish).
                await gcs.command(1, m.MAV_CMD_SET_MESSAGE_INTERVAL, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, -1)
                await asyncio.sleep(0.5)
                stopped_at = v.local_time_s
                deadline = gcs.now() + 30.0
                while v.local_time_s <= stopped_at + 1.0 or gcs.now() - v.local_time_s > 0.5:
                    assert gcs.now() < deadline, "LOCAL_POSITION_NED did not come back"
                    await asyncio.sleep(0.1)
                return gcs.now() - stopped_at, gcs.streams.requests

        gap_s, requests = asyncio.run(scenario())
    assert requests >= 1
    print(f"LOCAL_POSITION_NED back {gap_s:.1f} s after it stopped ({requests} request(s))")


def test_a_vehicle_is_settled_once_its_wanted_streams_arrive_at_about_their_rates():
    w = StreamWatch()
    w.want(3, "ATTITUDE", 2.0)
    w.want(3, "VFR_HUD", 1.0)  # never sent by this vehicle: does not hold it up
    _feed(w, 3.0, 50.0, kinds=("ATTITUDE",))
    assert not w.settled(3)
    assert len(w.due(3.0)) == 1  # asked down: its rate is learned afresh
    _feed(w, 3.1, 50.0, kinds=("ATTITUDE",), t0=3.0)  # frames sent before the vehicle obeyed
    _feed(w, 5.1, 2.0, kinds=("ATTITUDE",), t0=3.5)
    assert not w.settled(3)  # the first window still holds the fast frames
    _feed(w, 9.0, 2.0, kinds=("ATTITUDE",), t0=5.5)
    assert w.settled(3) and w.settled(4)  # a vehicle with no wanted rates is settled
