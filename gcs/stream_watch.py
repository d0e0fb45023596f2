"""Telemetry streams kept at the rates the ground station wants: a stream that stops while its
vehicle's heartbeat goes on is asked for again, and one that arrives much faster than asked is
asked down.

Any peer on a vehicle's link may send SET_MESSAGE_INTERVAL, and PX4 obeys it without signing: an
interval of -1 switches LOCAL_POSITION_NED or GLOBAL_POSITION_INT off on that link. The ground
station's control loop and the mission watchdog then work from a position that no longer moves. So
the rate each watched message arrives at is learned, and a message silent for STALE_S while the
autopilot's HEARTBEAT still arrives is requested again (at the rate this station asked for, else
the learned one; at most once per RETRY_S per message), with a warning in the log. Signing is the
defence against the command itself; this is the repair.

A large fleet needs the other direction too. PX4 SITL sends ATTITUDE, LOCAL_POSITION_NED and
GLOBAL_POSITION_INT at 50 Hz on its GCS link, about 165 frames per vehicle per second in all: 400
vehicles are 66,000 frames a second, more than one Python process can parse, and the socket then
drops command acknowledgements along with the telemetry. A network can therefore carry a stream
profile (STREAM_PROFILES, `--network ...,streams=lean`): the rate this station wants for each
message, asked of every vehicle when it is first heard and again whenever the vehicle sends the
message more than TOO_FAST times faster (after a reboot PX4 is back at its defaults). What
`GroundControl.set_message_rate` asks (the formation loop's position rate) becomes the wanted rate.

`StreamWatch` is pure bookkeeping: `want` records a wanted rate, `observe` is fed each autopilot
message, `due` says which requests to send now.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

from pymavlink.dialects.v20 import common as mavlink

M = mavlink
WATCHED = {"LOCAL_POSITION_NED": M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
           "GLOBAL_POSITION_INT": M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT}
STALE_S = 2.0  # silent this long (and at least 5 of its own periods) while the heartbeat goes on
HEARTBEAT_FRESH_S = 1.5
RETRY_S = 5.0
TOO_FAST = 1.5  # arriving this many times faster than wanted: asked down again
MIN_HZ, MAX_HZ = 0.2, 50.0

# Rates (Hz) per message a ground station wants; messages not named keep the autopilot's default.
# "lean" is what this station reads: positions for the loop and the map, attitude for the console's
# heading, GPS and HUD for the fix and the speed readout. The formation loop raises
# LOCAL_POSITION_NED to its own rate when it engages.
STREAM_PROFILES: dict[str, dict[str, float]] = {
    "px4": {},
    "lean": {"LOCAL_POSITION_NED": 10.0, "GLOBAL_POSITION_INT": 4.0, "ATTITUDE": 2.0, "GPS_RAW_INT": 1.0,
             "VFR_HUD": 1.0},
}


def stream_profile(name: str) -> dict[str, float]:
    """The wanted rates of a STREAM_PROFILES entry (ValueError naming the known ones if there is none)."""
    try:
        return STREAM_PROFILES[name]
    except KeyError:
        raise ValueError(f"no stream profile {name!r} (known: {', '.join(STREAM_PROFILES)})") from None


def message_id(kind: str) -> int:
    """The MAVLink id of a common-dialect message name (ValueError if there is none)."""
    msgid = getattr(M, f"MAVLINK_MSG_ID_{kind}", None)
    if msgid is None:
        raise ValueError(f"no MAVLink message {kind!r}")
    return msgid


class StreamRequest(NamedTuple):
    vehicle: int
    msgid: int
    hz: float
    stopped: bool  # True: the stream stopped; False: it came far faster than wanted


RATE_WINDOW_S = 2.0  # a stream's rate is its arrivals over windows this long (it follows a change at once)


@dataclass
class _Stream:
    last_s: float | None = None  # None: not heard yet
    period_s: float | None = None  # mean interval between arrivals over the last whole window
    window_start_s: float | None = None
    window_count: int = 0
    asked_s: float = -1e9
    wanted_hz: float | None = None  # what this station asked for (0: off); None: the autopilot's default


@dataclass
class StreamWatch:
    streams: dict[tuple[int, str], _Stream] = field(default_factory=dict)
    heartbeats: dict[int, float] = field(default_factory=dict)
    wanted_by_vehicle: dict[int, dict[str, _Stream]] = field(default_factory=dict)  # the streams with a wanted rate
    requests: int = 0  # streams asked for again (stopped ones), in all
    slowdowns: int = 0  # streams asked down to their wanted rate, in all

    def want(self, vehicle: int, kind: str, hz: float) -> None:
        """This station wants `kind` from `vehicle` at `hz` (0: off)."""
        message_id(kind)
        s = self.streams.setdefault((vehicle, kind), _Stream())
        s.wanted_hz = max(hz, 0.0)
        self.wanted_by_vehicle.setdefault(vehicle, {})[kind] = s

    def wanted(self, vehicle: int, kind: str) -> float | None:
        s = self.streams.get((vehicle, kind))
        return None if s is None else s.wanted_hz

    def settled(self, vehicle: int) -> bool:
        """Every stream this station set a rate for arrives at no more than TOO_FAST times that rate
        (a stream not heard at all counts as settled: the vehicle may not send it)."""
        for s in self.wanted_by_vehicle.get(vehicle, {}).values():
            if not s.wanted_hz or s.last_s is None:
                continue
            if s.period_s is None or 1.0 / s.period_s > TOO_FAST * s.wanted_hz:
                return False
        return True

    def observe(self, vehicle: int, kind: str, now_s: float) -> None:
        if kind == "HEARTBEAT":
            self.heartbeats[vehicle] = now_s
            return
        s = self.streams.get((vehicle, kind))
        if s is None:
            if kind in WATCHED:
                self.streams[(vehicle, kind)] = _Stream(now_s)
            return
        if s.last_s is None or s.window_start_s is None or now_s - s.last_s >= STALE_S:
            s.window_start_s, s.window_count = now_s, 0  # a gap of a stopped stream is not its rate
        else:
            s.window_count += 1
            span = now_s - s.window_start_s
            if span >= RATE_WINDOW_S:
                s.period_s = span / s.window_count
                s.window_start_s, s.window_count = now_s, 0
        s.last_s = now_s

    def due(self, now_s: float) -> list[StreamRequest]:
        """Every stream to ask for now: stopped ones (counted in `requests`) and ones far faster than
        wanted (counted in `slowdowns`)."""
        out = []
        for (vehicle, kind), s in self.streams.items():
            if s.period_s is None or s.last_s is None or now_s - s.asked_s < RETRY_S:
                continue  # rate not known yet (or just asked: it is being learned again)
            if now_s - self.heartbeats.get(vehicle, -1e9) > HEARTBEAT_FRESH_S:
                continue  # the vehicle itself is silent: a link loss, not a stream
            stopped = now_s - s.last_s >= max(STALE_S, 5 * s.period_s)
            if stopped and s.wanted_hz != 0.0:
                hz = s.wanted_hz or 1.0 / s.period_s
                self.requests += 1
            elif not stopped and s.wanted_hz and 1.0 / s.period_s > TOO_FAST * s.wanted_hz:
                hz = s.wanted_hz
                self.slowdowns += 1
            else:
                continue
            s.asked_s = now_s
            if not stopped:  # learn the new rate afresh, not from arrivals before the request
                s.period_s, s.window_start_s = None, None
            out.append(StreamRequest(vehicle, message_id(kind), min(max(hz, MIN_HZ), MAX_HZ), stopped))
        return out

    def forget(self, vehicle: int) -> None:
        for key in [k for k in self.streams if k[0] == vehicle]:
            del self.streams[key]
        self.heartbeats.pop(vehicle, None)
        self.wanted_by_vehicle.pop(vehicle, None)
