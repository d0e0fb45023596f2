"""The environmental payload as its own MAVLink component (MAV_COMP_ID_ONBOARD_COMPUTER, 191).

DESIGN: readings travel as NAMED_VALUE_FLOAT from a component of the vehicle's system, and a
water sample is triggered by a mission item stock PX4 flies (the GCS plans a NAV_LOITER_TIME
at each site), never by a custom MAV_CMD. So the same component runs inside the emulator and,
through `payload_cli`, beside a real PX4 SITL: all it needs is the vehicle's position, whether
it is in the air, and the autopilot's MISSION_ITEM_REACHED.

  - HEARTBEAT at 1 Hz (MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID);
  - "PM25" at PLD_PM25_RATE Hz while in the air, from the world's field for PLD_PM25_PHASE;
  - on an item reached within PLD_SITE_RAD metres (horizontally) of a water site and no higher
    than PLD_REACH_M above it (the hose's reach): "SITE",
    then "pH", "COD", "TP", "NH3N", "DO" for PLD_WATER_PERIOD, and a STATUSTEXT;
  - the parameter protocol for its own component id only (target_component 191), with PX4's
    bytewise INT32 encoding;
  - every reading (PM2.5, and each water sample's SITE and indicators) also in an onboard log
    per flight, fetched with MAVLink's log protocol (payload_log), so readings lost on the link
    are not lost.

`PayloadComponent` is pure: callers feed it time, state and decoded messages and send what it
returns, so the emulator and the standalone process share every decision.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .payload_log import ReadingLog
from .protocols import decode_param_value, encode_param_value
from .world import PM25_PHASES, WATER_PERIODS, World

M = mavlink
COMPID = M.MAV_COMP_ID_ONBOARD_COMPUTER
INT32, FLOAT = "INT32", "FLOAT"


@dataclass(frozen=True)
class Spec:
    name: str
    default: float
    kind: str
    minimum: float
    maximum: float


SPECS = {s.name: s for s in (
    Spec("PLD_PM25_PHASE", 0, INT32, 0, 1),       # PM2.5 field: 0 before sprinkling, 1 after
    Spec("PLD_WATER_PERIOD", 1, INT32, 0, 2),     # water period: 0 flood, 1 normal, 2 dry
    Spec("PLD_PM25_RATE", 2.0, FLOAT, 0.0, 50.0),  # PM2.5 readings per second in the air [Hz]
    Spec("PLD_SITE_RAD", 3.0, FLOAT, 0.0, 100.0),  # horizontal distance to a site for a sample [m]
    Spec("PLD_REACH_M", 8.0, FLOAT, 0.5, 100.0),  # the sampler's hose reaches the water from this high [m]
)}
_PARAM_TYPE = {INT32: M.MAV_PARAM_TYPE_INT32, FLOAT: M.MAV_PARAM_TYPE_REAL32}


class PayloadParams:
    """The payload's own parameters: clamped to range, NaN refused (the old value stays)."""

    def __init__(self, overrides: dict[str, float] | None = None):
        self.values = {name: float(s.default) for name, s in SPECS.items()}
        for name, value in (overrides or {}).items():
            self.set(name, value)

    def __getitem__(self, name: str) -> float:
        return self.values[name]

    def names(self) -> list[str]:
        return list(self.values)

    def set(self, name: str, value: float) -> float:
        spec = SPECS[name]
        value = float(value)
        if not math.isfinite(value):
            raise ValueError(f"{name}: {value} is not a value")
        value = min(max(value, spec.minimum), spec.maximum)
        if spec.kind == INT32:
            value = float(int(round(value)))
        self.values[name] = value
        return value

    def value_message(self, name: str) -> M.MAVLink_message:
        spec = SPECS[name]
        return M.MAVLink_param_value_message(name.encode(), encode_param_value(spec.kind, self.values[name]),
                                             _PARAM_TYPE[spec.kind], len(self.values), self.names().index(name))


def _name(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return str(raw).split("\x00", 1)[0].strip()


class PayloadComponent:
    """What the payload sends, when. Returned messages are to be sent with component id 191.

    `handle` returns (to_sender, message) pairs: to_sender False means every link, as PX4
    broadcasts a PARAM_VALUE after a PARAM_SET.
    """

    PER_POLL = 20  # PARAM_VALUEs of a list request per poll, so a list never floods the link

    def __init__(self, sysid: int, world: World, rng: np.random.Generator | None = None,
                 params: dict[str, float] | None = None):
        self.sysid = sysid
        self.world = world
        self.rng = rng if rng is not None else np.random.default_rng()
        self.params = PayloadParams(params)
        self._next_heartbeat_s = 0.0
        self._next_pm25_s = 0.0
        self._pending: list[tuple[object, str]] = []
        self.samples_taken = 0
        self.log = ReadingLog()  # every reading, one log per flight (payload_log)
        self._was_in_air = False

    # -- periodic ----------------------------------------------------------------------------
    def poll(self, now_s: float, boot_ms: int, in_air: bool, pos_ned: np.ndarray | None,
             heartbeat_s: float | None = None) -> list:
        """Heartbeat and PM2.5 readings due at `now_s` (the vehicle's clock; the heartbeat may
        run on its own clock, `heartbeat_s`, when the vehicle's is not known yet)."""
        out = []
        hb_s = now_s if heartbeat_s is None else heartbeat_s
        if hb_s >= self._next_heartbeat_s or hb_s < self._next_heartbeat_s - 2.0:
            self._next_heartbeat_s = hb_s + 1.0
            out.append(M.MAVLink_heartbeat_message(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                                   M.MAV_STATE_ACTIVE, 3))
        if in_air and not self._was_in_air:
            self.log.start_flight()
        self._was_in_air = in_air
        rate = self.params["PLD_PM25_RATE"]
        if now_s < self._next_pm25_s - 1.0 / max(rate, 1e-3) - 1.0:
            self._next_pm25_s = now_s  # the vehicle's clock went back (a reboot): start again
        if rate > 0 and in_air and pos_ned is not None and now_s >= self._next_pm25_s and self.world.pm25:
            self._next_pm25_s = now_s + 1.0 / rate
            phase = PM25_PHASES[int(self.params["PLD_PM25_PHASE"])]
            value = float(self.world.pm25_at(np.asarray(pos_ned, dtype=float).reshape(1, 3), phase)[0])
            if math.isfinite(value):
                value = max(value + self.world.pm25_noise_ugm3 * self.rng.standard_normal(), 0.0)
                self.log.record(boot_ms, "PM25", value, pos_ned)
                out.append(_named(boot_ms, "PM25", value))
        return out

    def poll_params(self) -> list[tuple[object, M.MAVLink_message]]:
        """Queued replies due now: parameter list entries, then log data being downloaded."""
        due, self._pending = self._pending[: self.PER_POLL], self._pending[self.PER_POLL:]
        return [(peer, self.params.value_message(name)) for peer, name in due] + self.log.poll()

    # -- the water sampler -------------------------------------------------------------------
    def on_item_reached(self, seq: int, boot_ms: int, in_air: bool, pos_ned: np.ndarray | None) -> list:
        """The autopilot reached mission item `seq`: sample if a water site is close enough."""
        if pos_ned is None:
            return []
        site = self.world.water_site_within(float(pos_ned[0]), float(pos_ned[1]), self.params["PLD_SITE_RAD"])
        if site is None:
            return []  # a transit waypoint, not a sampling site
        if -float(pos_ned[2]) > self.params["PLD_REACH_M"]:
            return []  # passing over the site on a transit layer: the hose does not reach the water
        if not in_air:
            return [_text(M.MAV_SEVERITY_WARNING, f"Sampling failed at site {site.id}: not flying")]
        period = WATER_PERIODS[int(self.params["PLD_WATER_PERIOD"])]
        truth = site.periods.get(period)
        if truth is None:
            return [_text(M.MAV_SEVERITY_WARNING, f"Sampling failed: site {site.id} has no {period} data")]
        noise = self.world.water_noise_fraction
        readings = [("SITE", float(site.id))]
        readings += [(name, float(value * (1.0 + noise * self.rng.standard_normal()))) for name, value in truth.items()]
        out = []
        for name, value in readings:
            self.log.record(boot_ms, name, value, pos_ned)
            out.append(_named(boot_ms, name, value))
        out.append(_text(M.MAV_SEVERITY_INFO, f"Water sample taken at site {site.id}"))
        self.samples_taken += 1
        return out

    # -- parameter protocol ------------------------------------------------------------------
    def addressed(self, msg) -> bool:
        """Only messages for this component: the autopilot answers component 1 (and broadcasts)."""
        return (getattr(msg, "target_component", None) == COMPID
                and getattr(msg, "target_system", -1) in (0, self.sysid))

    def handle(self, msg, peer: object) -> list[tuple[object, M.MAVLink_message]]:
        """(peer or None for every link, reply) for a decoded message addressed to us."""
        kind = msg.get_type()
        if kind.startswith("LOG_"):
            return self.log.handle(msg, peer)
        if kind == "PARAM_REQUEST_LIST":
            self._pending = [(p, n) for p, n in self._pending if p is not peer]
            self._pending.extend((peer, name) for name in self.params.names())
            return []
        if kind == "PARAM_REQUEST_READ":
            names = self.params.names()
            if msg.param_index >= 0:
                if msg.param_index >= len(names):
                    return []
                name = names[msg.param_index]
            else:
                name = _name(msg.param_id)
            return [(peer, self.params.value_message(name))] if name in SPECS else []
        if kind == "PARAM_SET":
            name = _name(msg.param_id)
            spec = SPECS.get(name)
            if spec is None:
                return [(peer, _text(M.MAV_SEVERITY_WARNING, f"Unknown parameter {name}"))]
            try:
                self.params.set(name, decode_param_value(msg.param_type, msg.param_value, spec.kind))
            except (ValueError, OverflowError) as exc:
                return [(peer, _text(M.MAV_SEVERITY_WARNING, str(exc)[:50])), (None, self.params.value_message(name))]
            return [(None, self.params.value_message(name))]
        return []


def _named(boot_ms: int, name: str, value: float) -> M.MAVLink_message:
    return M.MAVLink_named_value_float_message(int(boot_ms) & 0xFFFFFFFF, name.encode()[:10], value)


def _text(severity: int, text: str) -> M.MAVLink_message:
    return M.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0)
