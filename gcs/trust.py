"""Which MAVLink senders the ground station believes: the allow-list, sender binding, drop counts.

A vehicle is admitted only if its system id is allowed (configuration, never a datagram), and
it is bound to the link and address its autopilot's first HEARTBEAT came from (trust on first
use). A frame that claims a bound system id from another sender is dropped, unless pymavlink
verified its MAVLink 2 signature with the link's key (then the binding moves to that sender).
A vehicle's other components (payload, camera) share its binding: PX4 forwards their traffic
from its own address.

A vehicle that legitimately moves (a serial radio reconnects, a companion restarts its router
on a new port) is re-bound once its old sender has been silent for `rebind_silence_s` and the
autopilot's HEARTBEAT arrives from the new one; this is logged and raised as an alert. A forger
therefore cannot take over a vehicle that is still talking; one that fell silent can be taken
over unsigned, which is what signing is for.

With several networks (gcs.networks) each link has its own allow-list of vehicle ids
(`allow_on`), so a frame is admitted only for an id its own network may carry; links without
one use the service-wide list. Ids reach this gate already mapped (offset + system id).

Every dropped frame is counted by (reason, message type), and by (link, reason); the counters
feed /metrics.
"""

from __future__ import annotations

import logging
import re
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink

M = mavlink
log = logging.getLogger("gcs.trust")

VEHICLE_ID_RANGE = range(1, 255)  # 0 is broadcast, 255 the conventional ground station
REBIND_SILENCE_S = 5.0  # five missed heartbeats: the old sender is gone, not just lossy
ALERT_REPEAT_S = 60.0  # one alert per (system, reason) per this long
ALERTS_PER_WINDOW = 20  # and at most this many trust alerts per window: a fuzzer must not flush
                        # the officer's mission alarms out of the service's bounded alert list

# Why a frame was dropped (the `reason` label of uavc_mavlink_dropped_total).
NOT_ALLOWED = "not_allowed"  # system id outside the allow-list
FOREIGN_SENDER = "foreign_sender"  # a bound system id from another link or address, unsigned
UNBOUND = "unbound"  # a system whose autopilot has not sent its first HEARTBEAT yet
GROUND_STATION = "ground_station"  # another GCS's heartbeat: never a vehicle
UNKNOWN_MESSAGE = "unknown_message"  # a message id outside the dialect: its CRC cannot be checked

_RANGE = re.compile(r"^\s*(\d+)\s*(?:-\s*(\d+)\s*)?$")


def parse_vehicle_ids(text: str) -> frozenset[int]:
    """System ids from '1-250', '1,2,5-8' or '3'; ValueError saying what is wrong."""
    ids: set[int] = set()
    for part in text.split(","):
        if not part.strip():
            continue
        m = _RANGE.match(part)
        if m is None:
            raise ValueError(f"vehicle ids: {part.strip()!r} is not an id or a range like 5-8")
        lo = int(m[1])
        hi = int(m[2]) if m[2] is not None else lo
        if lo > hi:
            raise ValueError(f"vehicle ids: range {lo}-{hi} runs backwards")
        if lo not in VEHICLE_ID_RANGE or hi not in VEHICLE_ID_RANGE:
            raise ValueError(f"vehicle ids: {part.strip()} is outside 1-254 (0 is broadcast, 255 a ground station)")
        ids.update(range(lo, hi + 1))
    if not ids:
        raise ValueError(f"vehicle ids: {text!r} names no vehicle")
    return frozenset(ids)


def format_vehicle_ids(ids: Iterable[int]) -> str:
    """The compact form parse_vehicle_ids reads: '1-5,8'."""
    out, run = [], []
    for i in sorted(set(ids)):
        if run and i == run[-1] + 1:
            run.append(i)
            continue
        if run:
            out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
        run = [i]
    if run:
        out.append(f"{run[0]}-{run[-1]}" if len(run) > 1 else str(run[0]))
    return ",".join(out)


@dataclass
class Binding:
    link: str
    addr: tuple
    last_heard_s: float


def message_kind(msg) -> str:
    """A message's type for counting; every id outside the dialect is one 'UNKNOWN' (bounded labels)."""
    kind = msg.get_type()
    return "UNKNOWN" if kind.startswith("UNKNOWN") else kind


class SenderTrust:
    """Admits or drops each parsed frame by its sender, before it reaches the fleet state."""

    def __init__(self, clock: Callable[[], float], allowed: Iterable[int] | None = None,
                 rebind_silence_s: float = REBIND_SILENCE_S):
        self.clock = clock
        self.allowed = frozenset(VEHICLE_ID_RANGE) if allowed is None else frozenset(allowed)
        self.allowed_by_link: dict[str, frozenset[int]] = {}  # a network's own vehicle ids
        self.rebind_silence_s = rebind_silence_s
        self.bindings: dict[int, Binding] = {}  # at most one per allowed id
        self.dropped: Counter[tuple[str, str]] = Counter()  # (reason, message type) -> frames
        self.dropped_by_link: Counter[tuple[str, str]] = Counter()  # (link, reason) -> frames
        self.alert_listeners: list[Callable[[int, str, str], None]] = []  # (sysid, kind, message)
        self._alerted: dict[tuple[int, str], float] = {}
        self._window: tuple[float, int] = (-ALERT_REPEAT_S, 0)  # (start, alerts sent in it)

    def allow_on(self, link: str, vehicle_ids: Iterable[int]) -> None:
        """Frames on `link` are admitted only for these vehicle ids (a network's own allow-list)."""
        self.allowed_by_link[link] = frozenset(vehicle_ids)

    # -- the gate ------------------------------------------------------------------------------
    def admit(self, link: str, addr: tuple, msg) -> str | None:
        """None if the frame may enter the fleet state, else the reason it is dropped (counted)."""
        reason = self._verdict(link, addr, msg)
        if reason is not None:
            self.drop(reason, msg, link)
        return reason

    def _verdict(self, link: str, addr: tuple, msg) -> str | None:
        kind = msg.get_type()
        if kind.startswith("UNKNOWN"):
            return UNKNOWN_MESSAGE
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        if kind == "HEARTBEAT" and msg.type == M.MAV_TYPE_GCS:
            return GROUND_STATION
        allowed = self.allowed_by_link.get(link, self.allowed)
        if sysid not in allowed:
            self._alert(sysid, "mavlink_not_allowed",
                        f"system {sysid} sent {kind} from {_where(link, addr)} but is not an allowed vehicle"
                        f" ({format_vehicle_ids(allowed)}); its frames are dropped")
            return NOT_ALLOWED
        now = self.clock()
        autopilot_heartbeat = kind == "HEARTBEAT" and compid == M.MAV_COMP_ID_AUTOPILOT1
        b = self.bindings.get(sysid)
        if b is None:
            if not autopilot_heartbeat:
                return UNBOUND
            self.bindings[sysid] = Binding(link, addr, now)
            log.info("vehicle %d bound to %s", sysid, _where(link, addr))
            return None
        if b.link == link and b.addr == addr:
            b.last_heard_s = now
            return None
        if msg.get_signed():  # pymavlink checked it with the link's key: the network vouches for it
            self._rebind(sysid, b, link, addr, now, "a signed frame")
            return None
        if autopilot_heartbeat and now - b.last_heard_s > self.rebind_silence_s:
            self._rebind(sysid, b, link, addr, now, f"{now - b.last_heard_s:.1f} s of silence from the old sender")
            return None
        self._alert(sysid, "mavlink_foreign_sender",
                    f"vehicle {sysid}: {kind} from {_where(link, addr)}, but the vehicle is bound to"
                    f" {_where(b.link, b.addr)}; dropped")
        return FOREIGN_SENDER

    def _rebind(self, sysid: int, b: Binding, link: str, addr: tuple, now: float, why: str) -> None:
        old = _where(b.link, b.addr)
        b.link, b.addr, b.last_heard_s = link, addr, now
        self._alert(sysid, "mavlink_rebound", f"vehicle {sysid} moved from {old} to {_where(link, addr)} after {why}")

    def bound_address(self, sysid: int) -> tuple[str, tuple] | None:
        b = self.bindings.get(sysid)
        return None if b is None else (b.link, b.addr)

    # -- counting and alerts -------------------------------------------------------------------
    def drop(self, reason: str, msg, link: str = "") -> None:
        self.dropped[(reason, message_kind(msg))] += 1
        self.dropped_by_link[(link, reason)] += 1

    def dropped_by_reason(self) -> dict[str, int]:
        out: Counter[str] = Counter()
        for (reason, _kind), n in self.dropped.items():
            out[reason] += n
        return dict(out)

    def _alert(self, sysid: int, kind: str, message: str) -> None:
        now = self.clock()
        key = (sysid, kind)
        if now - self._alerted.get(key, -ALERT_REPEAT_S) < ALERT_REPEAT_S:
            return
        start, sent = self._window
        if now - start >= ALERT_REPEAT_S:
            start, sent = now, 0
        if sent >= ALERTS_PER_WINDOW:
            return  # still counted in `dropped`; the log keeps the first ones of the window
        self._window = (start, sent + 1)
        if len(self._alerted) > 4 * len(VEHICLE_ID_RANGE):
            self._alerted.clear()
        self._alerted[key] = now
        log.warning("%s", message)
        for listener in list(self.alert_listeners):
            try:
                listener(sysid, kind, message)
            except Exception:
                log.exception("alert listener failed")


def _where(link: str, addr: tuple) -> str:
    return f"{link} {':'.join(str(x) for x in addr)}"
