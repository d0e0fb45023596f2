"""Position streams kept flowing: a stream that stops while its vehicle's heartbeat goes on is asked
for again.

Any peer on a vehicle's link may send SET_MESSAGE_INTERVAL, and PX4 obeys it without signing: an
interval of -1 switches LOCAL_POSITION_NED or GLOBAL_POSITION_INT off on that link. The ground
station's control loop and the mission watchdog then work from a position that no longer moves. So
the rate each watched message arrived at is learned, and a message silent for STALE_S while the
autopilot's HEARTBEAT still arrives is requested again at that rate (at most once per RETRY_S per
message), with a warning in the log. Signing is the defence against the command itself; this is
the repair.

`StreamWatch` is pure bookkeeping: `observe` is fed each autopilot message, `due` says which
requests to send now.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

M = mavlink
WATCHED = {"LOCAL_POSITION_NED": M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
           "GLOBAL_POSITION_INT": M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT}
STALE_S = 2.0  # silent this long (and at least 5 of its own periods) while the heartbeat goes on
HEARTBEAT_FRESH_S = 1.5
RETRY_S = 5.0
MIN_HZ, MAX_HZ = 1.0, 50.0


@dataclass
class _Stream:
    last_s: float
    period_s: float | None = None  # smoothed interval between arrivals
    asked_s: float = -1e9


@dataclass
class StreamWatch:
    streams: dict[tuple[int, str], _Stream] = field(default_factory=dict)
    heartbeats: dict[int, float] = field(default_factory=dict)
    requests: int = 0  # streams asked for again, in all

    def observe(self, vehicle: int, kind: str, now_s: float) -> None:
        if kind == "HEARTBEAT":
            self.heartbeats[vehicle] = now_s
            return
        if kind not in WATCHED:
            return
        s = self.streams.get((vehicle, kind))
        if s is None:
            self.streams[(vehicle, kind)] = _Stream(now_s)
            return
        gap = now_s - s.last_s
        if 0.0 < gap < STALE_S:  # a gap of a stopped stream is not its rate
            s.period_s = gap if s.period_s is None else 0.9 * s.period_s + 0.1 * gap
        s.last_s = now_s

    def due(self, now_s: float) -> list[tuple[int, int, float]]:
        """(vehicle, message id, rate in Hz) of every stream to ask for again now."""
        out = []
        for (vehicle, kind), s in self.streams.items():
            if s.period_s is None or now_s - self.heartbeats.get(vehicle, -1e9) > HEARTBEAT_FRESH_S:
                continue  # rate not known yet, or the vehicle itself is silent (a link loss, not a stream)
            if now_s - s.last_s < max(STALE_S, 5 * s.period_s) or now_s - s.asked_s < RETRY_S:
                continue
            s.asked_s = now_s
            out.append((vehicle, WATCHED[kind], min(max(1.0 / s.period_s, MIN_HZ), MAX_HZ)))
        self.requests += len(out)
        return out

    def forget(self, vehicle: int) -> None:
        for key in [k for k in self.streams if k[0] == vehicle]:
            del self.streams[key]
        self.heartbeats.pop(vehicle, None)
