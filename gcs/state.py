"""What the ground station knows about each vehicle, updated from its telemetry.

Incoming messages are dispatched by a table from message type to an `_on_<TYPE>` method.
Units and frames are in the names; NED positions are the vehicle's own local frame (PX4's
origin is where it booted), global ones WGS84 with altitude AMSL.

Every value is checked before it enters the state: a handler that finds a non-finite number,
a position off the globe or an implausible altitude, or a home that jumps where PX4 would not
move it, changes nothing and returns the reason; `handle` passes it on to be counted. Who may
send at all is decided before, by gcs.trust.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .px4 import mode_name
from .upload_checks import distance_m

M = mavlink
PAYLOAD_KINDS = frozenset({"NAMED_VALUE_FLOAT", "STATUSTEXT"})  # kept from a vehicle's other components too
HEALTH_BITS = {
    "gyro": M.MAV_SYS_STATUS_SENSOR_3D_GYRO,
    "accel": M.MAV_SYS_STATUS_SENSOR_3D_ACCEL,
    "mag": M.MAV_SYS_STATUS_SENSOR_3D_MAG,
    "gps": M.MAV_SYS_STATUS_SENSOR_GPS,
    "prearm": M.MAV_SYS_STATUS_PREARM_CHECK,
}
# Plausible values (the reasons below label uavc_mavlink_dropped_total).
ALT_AMSL_RANGE_M = (-500.0, 10_000.0)  # the Dead Sea shore to well above any multirotor's ceiling
LOCAL_RANGE_M = 1e6  # |x|, |y|, |z| of a local NED position or home
SPEED_MAX_MPS = 200.0
ANGLE_MAX_RAD = 7.0  # PX4 sends -pi..pi; a little slack for other autopilots' 0..2pi
# PX4 moves home by itself only to where the vehicle stands (at arming, or when it was carried
# while disarmed: HomePosition::hasMovedFromCurrentHomeLocation) and corrects its altitude by a
# few metres after takeoff. A new home farther than this from the old one is taken only if the
# vehicle is on the ground within this of it; anything else (a forged or corrupt frame, a
# DO_SET_HOME elsewhere from another ground station) is refused.
HOME_JUMP_MAX_M = 50.0
ADSB_MAX_TRACKS = 256  # the stalest track goes first when a new one arrives
ADSB_EXPIRY_S = 60.0  # GCS seconds; the formation loop stops avoiding a track well before (ADSB_TIMEOUT_S)
NON_FINITE = "non_finite"
OUT_OF_RANGE = "out_of_range"
HOME_JUMP = "home_jump"
_LANDED_STATES = frozenset(e for e in M.enums["MAV_LANDED_STATE"] if e != M.MAV_LANDED_STATE_ENUM_END)
_GENERIC_MODES = ((M.MAV_MODE_FLAG_AUTO_ENABLED, "AUTO"), (M.MAV_MODE_FLAG_GUIDED_ENABLED, "GUIDED"),
                  (M.MAV_MODE_FLAG_STABILIZE_ENABLED, "STABILIZE"), (M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED, "MANUAL"))


def generic_mode_name(base_mode: int) -> str:
    """A mode from the base_mode flags alone, for autopilots whose custom_mode we do not know."""
    for flag, name in _GENERIC_MODES:
        if base_mode & flag:
            return f"GENERIC_{name}"
    return "GENERIC"


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


def _global_problem(lat_deg: float, lon_deg: float, alt_m: float) -> str | None:
    if not _finite(lat_deg, lon_deg, alt_m):
        return NON_FINITE
    if abs(lat_deg) > 90.0 or abs(lon_deg) > 180.0 or not ALT_AMSL_RANGE_M[0] <= alt_m <= ALT_AMSL_RANGE_M[1]:
        return OUT_OF_RANGE
    return None


def _bounded_problem(values, limit: float) -> str | None:
    if not _finite(*values):
        return NON_FINITE
    return OUT_OF_RANGE if any(abs(x) > limit for x in values) else None


@dataclass
class PayloadSample:
    time_s: float  # GCS receive time
    time_boot_ms: int
    name: str
    value: float
    lat_deg: float
    lon_deg: float
    alt_m: float  # AMSL
    pos_ned_m: tuple[float, float, float]


@dataclass
class AdsbTrack:
    icao: int
    callsign: str
    lat_deg: float
    lon_deg: float
    alt_m: float
    heading_deg: float
    speed_mps: float
    climb_mps: float
    time_s: float


@dataclass
class VehicleState:
    sysid: int  # the vehicle id: its network's sysid_offset + network_sysid (gcs.networks)
    link: str = ""  # the network (link) it is heard on
    network_sysid: int = 0  # its own MAVLink system id on that network
    last_heard_s: float = 0.0
    heartbeat_s: float = 0.0
    autopilot: int = 0
    vehicle_type: int = 0
    armed: bool = False
    mode: str = "UNKNOWN"
    system_status: int = 0
    landed_state: int = M.MAV_LANDED_STATE_UNDEFINED
    pos_ned_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    vel_ned_mps: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    local_time_s: float = 0.0  # when LOCAL_POSITION_NED last arrived (GCS clock)
    local_time_boot_ms: int = 0
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    alt_m: float = math.nan
    relative_alt_m: float = math.nan
    attitude_rad: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    battery_v: float = math.nan
    battery_remaining: float = math.nan  # fraction 0..1
    health: dict[str, bool] = field(default_factory=dict)
    home_lat_deg: float = math.nan
    home_lon_deg: float = math.nan
    home_alt_m: float = math.nan
    home_ned_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    mission_seq: int = -1
    mission_total: int = 0
    mission_state: int = 0
    mission_reached: int = -1
    statustext: deque = field(default_factory=lambda: deque(maxlen=100))
    payload: deque = field(default_factory=lambda: deque(maxlen=100_000))
    components: dict[int, float] = field(default_factory=dict)  # other components heard: compid -> last heartbeat

    def has_component(self, compid: int, now_s: float, within_s: float = 5.0) -> bool:
        return now_s - self.components.get(compid, -math.inf) <= within_s

    @property
    def in_air(self) -> bool:
        return self.landed_state in (M.MAV_LANDED_STATE_IN_AIR, M.MAV_LANDED_STATE_TAKEOFF,
                                     M.MAV_LANDED_STATE_LANDING)

    @property
    def healthy(self) -> bool:
        return bool(self.health) and all(self.health.get(k, False) for k in ("gyro", "accel", "mag", "gps"))

    def snapshot(self) -> dict:
        """Plain-data view for the API layer."""
        return {
            "sysid": self.sysid, "link": self.link, "network_sysid": self.network_sysid,
            "armed": self.armed, "mode": self.mode,
            "in_air": self.in_air, "landed_state": int(self.landed_state),
            "position_ned_m": [float(x) for x in self.pos_ned_m],
            "velocity_ned_mps": [float(x) for x in self.vel_ned_mps],
            "lat_deg": self.lat_deg, "lon_deg": self.lon_deg, "alt_m": self.alt_m,
            "relative_alt_m": self.relative_alt_m,
            "attitude_rad": [float(x) for x in self.attitude_rad],
            "battery_v": self.battery_v, "battery_remaining": self.battery_remaining,
            "health": dict(self.health), "healthy": self.healthy,
            "home": {"lat_deg": self.home_lat_deg, "lon_deg": self.home_lon_deg, "alt_m": self.home_alt_m},
            "mission": {"seq": self.mission_seq, "total": self.mission_total, "state": self.mission_state},
            "last_heard_s": self.last_heard_s,
        }


class FleetState:
    """All vehicles heard so far, plus intruder tracks, fed message by message."""

    def __init__(self, clock):
        self.clock = clock
        self.vehicles: dict[int, VehicleState] = {}
        self.adsb: dict[int, AdsbTrack] = {}
        self.listeners: list = []  # callables(sysid, msg): messages of the vehicles' autopilots
        self.component_listeners: list = []  # the same, for messages of every component of a vehicle

    def vehicle(self, sysid: int) -> VehicleState | None:
        return self.vehicles.get(sysid)

    def handle(self, link_name: str, msg: M.MAVLink_message, sysid_offset: int = 0) -> str | None:
        """Take one message in (its source system already the vehicle id; sysid_offset: its network's);
        the reason if its values were implausible (then nothing changed)."""
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.type == M.MAV_TYPE_GCS:
            return None  # another ground station, not a vehicle (gcs.trust counts it)
        if compid != M.MAV_COMP_ID_AUTOPILOT1 and kind != "ADSB_VEHICLE":
            # Payloads, cameras, companions: not tracked as vehicles, but their readings reach the
            # subscribers that asked for them, once their vehicle is known.
            v = self.vehicles.get(sysid)
            if v is not None:
                if kind == "HEARTBEAT":
                    v.components[compid] = self.clock()
                elif kind in PAYLOAD_KINDS:
                    problem = getattr(self, "_on_" + kind)(v, msg, self.clock())
                    if problem is not None:
                        return problem
                for listener in list(self.component_listeners):
                    listener(sysid, msg)
            return None
        v = self.vehicles.get(sysid)
        if v is None:
            if kind != "HEARTBEAT":
                return None  # a vehicle exists once it has sent a heartbeat (a plausible one)
            v = VehicleState(sysid, link=link_name, network_sysid=sysid - sysid_offset)
        now = self.clock()
        if kind == "HEARTBEAT" and self.adsb:
            self.expire_adsb(now)
        handler = getattr(self, "_on_" + kind, None)
        if handler is not None:
            problem = handler(v, msg, now)
            if problem is not None:
                return problem
        self.vehicles.setdefault(sysid, v)
        v.last_heard_s = now
        v.link = link_name
        v.network_sysid = sysid - sysid_offset
        for listener in list(self.listeners):
            listener(sysid, msg)
        for listener in list(self.component_listeners):
            listener(sysid, msg)
        return None

    # -- handlers: each returns None, or the reason it changed nothing ------------------------
    @staticmethod
    def _on_HEARTBEAT(v: VehicleState, m, now: float) -> str | None:
        if m.system_status > M.MAV_STATE_FLIGHT_TERMINATION:
            return OUT_OF_RANGE
        v.heartbeat_s = now
        v.autopilot, v.vehicle_type = m.autopilot, m.type
        v.armed = bool(m.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
        if m.autopilot == M.MAV_AUTOPILOT_PX4:  # custom_mode means something only for a known autopilot
            if m.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                v.mode = mode_name(m.custom_mode)
        else:
            v.mode = generic_mode_name(m.base_mode)
        v.system_status = m.system_status
        return None

    @staticmethod
    def _on_LOCAL_POSITION_NED(v: VehicleState, m, now: float) -> str | None:
        problem = (_bounded_problem((m.x, m.y, m.z), LOCAL_RANGE_M)
                   or _bounded_problem((m.vx, m.vy, m.vz), SPEED_MAX_MPS))
        if problem is not None:
            return problem
        v.pos_ned_m = np.array([m.x, m.y, m.z])
        v.vel_ned_mps = np.array([m.vx, m.vy, m.vz])
        v.local_time_s = now
        v.local_time_boot_ms = m.time_boot_ms
        return None

    @staticmethod
    def _on_GLOBAL_POSITION_INT(v: VehicleState, m, now: float) -> str | None:
        lat, lon, alt, rel = m.lat / 1e7, m.lon / 1e7, m.alt / 1000.0, m.relative_alt / 1000.0
        problem = _global_problem(lat, lon, alt)
        if problem is None and abs(rel) > ALT_AMSL_RANGE_M[1] - ALT_AMSL_RANGE_M[0]:
            problem = OUT_OF_RANGE
        if problem is not None:
            return problem
        v.lat_deg, v.lon_deg, v.alt_m, v.relative_alt_m = lat, lon, alt, rel
        return None

    @staticmethod
    def _on_ATTITUDE(v: VehicleState, m, now: float) -> str | None:
        problem = _bounded_problem((m.roll, m.pitch, m.yaw), ANGLE_MAX_RAD)
        if problem is not None:
            return problem
        v.attitude_rad = np.array([m.roll, m.pitch, m.yaw])
        return None

    @staticmethod
    def _on_SYS_STATUS(v: VehicleState, m, now: float) -> str | None:
        if m.battery_remaining > 100:  # int8: -1 is "unknown", 0..100 percent
            return OUT_OF_RANGE
        for name, bit in HEALTH_BITS.items():
            if m.onboard_control_sensors_present & bit:
                v.health[name] = bool(m.onboard_control_sensors_health & bit)
        if m.voltage_battery != 65535:
            v.battery_v = m.voltage_battery / 1000.0
        if m.battery_remaining >= 0:
            v.battery_remaining = m.battery_remaining / 100.0
        return None

    @staticmethod
    def _on_EXTENDED_SYS_STATE(v: VehicleState, m, now: float) -> str | None:
        if m.landed_state not in _LANDED_STATES:
            return OUT_OF_RANGE
        if m.landed_state != M.MAV_LANDED_STATE_UNDEFINED:
            v.landed_state = m.landed_state
        return None

    @staticmethod
    def _on_HOME_POSITION(v: VehicleState, m, now: float) -> str | None:
        lat, lon, alt = m.latitude / 1e7, m.longitude / 1e7, m.altitude / 1000.0
        problem = _global_problem(lat, lon, alt) or _bounded_problem((m.x, m.y, m.z), LOCAL_RANGE_M)
        if problem is not None:
            return problem
        if not math.isnan(v.home_lat_deg) and _far(v.home_lat_deg, v.home_lon_deg, v.home_alt_m, lat, lon, alt):
            stands_there = (not v.in_air and not math.isnan(v.lat_deg)
                            and not _far(v.lat_deg, v.lon_deg, v.alt_m, lat, lon, alt))
            if not stands_there:
                return HOME_JUMP
        v.home_lat_deg, v.home_lon_deg, v.home_alt_m = lat, lon, alt
        v.home_ned_m = np.array([m.x, m.y, m.z])
        return None

    @staticmethod
    def _on_MISSION_CURRENT(v: VehicleState, m, now: float) -> None:
        v.mission_seq, v.mission_total = m.seq, m.total
        v.mission_state = getattr(m, "mission_state", 0)

    @staticmethod
    def _on_MISSION_ITEM_REACHED(v: VehicleState, m, now: float) -> None:
        v.mission_reached = m.seq

    @staticmethod
    def _on_STATUSTEXT(v: VehicleState, m, now: float) -> None:
        v.statustext.append((now, m.severity, m.text))

    @staticmethod
    def _on_NAMED_VALUE_FLOAT(v: VehicleState, m, now: float) -> str | None:
        if not math.isfinite(m.value):
            return NON_FINITE  # a reading that would poison the mission's map
        v.payload.append(PayloadSample(now, m.time_boot_ms, m.name, float(m.value), v.lat_deg, v.lon_deg, v.alt_m,
                                       tuple(float(x) for x in v.pos_ned_m)))
        return None

    def _on_ADSB_VEHICLE(self, v: VehicleState, m, now: float) -> str | None:
        lat, lon, alt = m.lat / 1e7, m.lon / 1e7, m.altitude / 1000.0
        problem = _global_problem(lat, lon, alt)
        if problem is not None:
            return problem
        if m.ICAO_address not in self.adsb and len(self.adsb) >= ADSB_MAX_TRACKS:
            self.expire_adsb(now)
            if len(self.adsb) >= ADSB_MAX_TRACKS:
                del self.adsb[min(self.adsb, key=lambda icao: self.adsb[icao].time_s)]
        self.adsb[m.ICAO_address] = AdsbTrack(
            m.ICAO_address, m.callsign, lat, lon, alt, m.heading / 100.0,
            m.hor_velocity / 100.0, m.ver_velocity / 100.0, now)
        return None

    def expire_adsb(self, now: float) -> None:
        """Forget tracks not heard from for ADSB_EXPIRY_S."""
        for icao in [k for k, t in self.adsb.items() if now - t.time_s > ADSB_EXPIRY_S]:
            del self.adsb[icao]


def _far(lat_a: float, lon_a: float, alt_a: float, lat_b: float, lon_b: float, alt_b: float) -> bool:
    """More than HOME_JUMP_MAX_M apart, horizontally or vertically."""
    return abs(alt_a - alt_b) > HOME_JUMP_MAX_M or distance_m(lat_a, lon_a, lat_b, lon_b) > HOME_JUMP_MAX_M
