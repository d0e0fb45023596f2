"""Telemetry messages built from the fleet's state: pure functions, no sockets.

`FrameSnapshot` computes the fleet-wide arrays once per frame (Euler angles, geodetic
positions, battery), so building a message is a few attribute reads and one pymavlink
constructor. Field semantics follow PX4's streams (units: mm, cm/s, cdeg, degE7).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from .fleet import Fleet
from .modes import FlightMode, custom_mode
from .physics import quat_to_euler
from .streams import HotPayloads
from .vehicle import Vehicle

M = mavlink
UINT16_MAX = 65535
INT16_MAX = 32767

SENSORS = (
    M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
    | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
    | M.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL | M.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | M.MAV_SYS_STATUS_SENSOR_YAW_POSITION | M.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | M.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | M.MAV_SYS_STATUS_SENSOR_BATTERY | M.MAV_SYS_STATUS_AHRS | M.MAV_SYS_STATUS_PREARM_CHECK
)

CAPABILITIES = (
    M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | M.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT | M.MAV_PROTOCOL_CAPABILITY_FLIGHT_TERMINATION
    | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)
# PX4 version encoding: major << 24 | minor << 16 | patch << 8 | type (0xFF = release).
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 0xFF

AUTO_MODES = frozenset({FlightMode.TAKEOFF, FlightMode.LOITER, FlightMode.MISSION, FlightMode.RTL, FlightMode.LAND})


@dataclass
class FrameSnapshot:
    """Fleet-wide telemetry arrays for one frame."""

    time_boot_ms: int
    time_usec: int
    euler: np.ndarray
    rates: np.ndarray
    pos_local: np.ndarray
    vel: np.ndarray
    lat_e7: np.ndarray
    lon_e7: np.ndarray
    alt_amsl_mm: np.ndarray
    home_lat_e7: np.ndarray
    home_lon_e7: np.ndarray
    home_alt_mm: np.ndarray
    voltage_v: np.ndarray
    hot: HotPayloads = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.hot = HotPayloads(self)

    @classmethod
    def take(cls, fleet: Fleet) -> FrameSnapshot:
        s = fleet.state
        # Position and velocity as the estimator reports them (noisy with SIM_EST_NOISE), so
        # every message that carries them agrees; attitude and rates stay the true ones.
        pos, vel = fleet.estimated_state()
        lat, lon, alt = fleet.frame.to_geodetic(pos)
        homes = fleet.origins_ned + np.array([v.home_local for v in fleet.vehicles])
        hlat, hlon, halt = fleet.frame.to_geodetic(homes)
        return cls(
            time_boot_ms=int(fleet.time_s * 1000) & 0xFFFFFFFF,
            time_usec=int(fleet.time_s * 1e6),
            euler=quat_to_euler(s.quat_wxyz),
            rates=s.rate_frd_radps.copy(),
            pos_local=pos - fleet.origins_ned,
            vel=vel.copy(),
            lat_e7=np.round(lat * 1e7).astype(np.int64),
            lon_e7=np.round(lon * 1e7).astype(np.int64),
            alt_amsl_mm=np.round(alt * 1000).astype(np.int64),
            home_lat_e7=np.round(hlat * 1e7).astype(np.int64),
            home_lon_e7=np.round(hlon * 1e7).astype(np.int64),
            home_alt_mm=np.round(halt * 1000).astype(np.int64),
            voltage_v=fleet.battery_voltage_v(),
        )


def heartbeat(v: Vehicle) -> M.MAVLink_message:
    base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
    if v.mode in AUTO_MODES or v.mode == FlightMode.OFFBOARD:
        base |= M.MAV_MODE_FLAG_AUTO_ENABLED | M.MAV_MODE_FLAG_GUIDED_ENABLED
    if v.armed:
        base |= M.MAV_MODE_FLAG_SAFETY_ARMED
    if v.crashed:
        status = M.MAV_STATE_EMERGENCY
    else:
        status = M.MAV_STATE_ACTIVE if v.armed else M.MAV_STATE_STANDBY
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_PX4, base, custom_mode(v.mode), status, 3)


def sys_status(v: Vehicle, snap: FrameSnapshot) -> M.MAVLink_message:
    i = v.index
    health = SENSORS
    if v.preflight_failure() is not None and not v.armed:
        health &= ~M.MAV_SYS_STATUS_PREARM_CHECK
    if v.crashed:
        health &= ~(M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_PREARM_CHECK)
    fleet = v.fleet
    return M.MAVLink_sys_status_message(
        SENSORS, SENSORS, health, 250,
        int(snap.voltage_v[i] * 1000), int(fleet.battery_current_a[i] * 100),
        int(round(fleet.battery_remaining[i] * 100)), 0, 0, 0, 0, 0, 0, 0, 0, 0,
    )


def extended_sys_state(v: Vehicle) -> M.MAVLink_message:
    return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, v.landed_state())


def attitude(v: Vehicle, snap: FrameSnapshot) -> M.MAVLink_message:
    e, r = snap.euler[v.index], snap.rates[v.index]
    return M.MAVLink_attitude_message(snap.time_boot_ms, e[0], e[1], e[2], r[0], r[1], r[2])


def local_position_ned(v: Vehicle, snap: FrameSnapshot) -> M.MAVLink_message:
    p, u = snap.pos_local[v.index], snap.vel[v.index]
    return M.MAVLink_local_position_ned_message(snap.time_boot_ms, p[0], p[1], p[2], u[0], u[1], u[2])


def _heading_cdeg(yaw_rad: float) -> int:
    return int(round(math.degrees(yaw_rad) % 360.0 * 100)) % 36000


def global_position_int(v: Vehicle, snap: FrameSnapshot) -> M.MAVLink_message:
    i = v.index
    u = snap.vel[i]
    rel_mm = int(snap.alt_amsl_mm[i] - snap.home_alt_mm[i])
    return M.MAVLink_global_position_int_message(
        snap.time_boot_ms, int(snap.lat_e7[i]), int(snap.lon_e7[i]), int(snap.alt_amsl_mm[i]), rel_mm,
        int(u[0] * 100), int(u[1] * 100), int(u[2] * 100), _heading_cdeg(snap.euler[i, 2]),
    )


def gps_raw_int(v: Vehicle, snap: FrameSnapshot) -> M.MAVLink_message:
    i = v.index
    u = snap.vel[i]
    ground_speed = math.hypot(u[0], u[1])
    cog = _heading_cdeg(math.atan2(u[1], u[0])) if ground_speed > 0.2 else UINT16_MAX
    return M.MAVLink_gps_raw_int_message(
        snap.time_usec, M.GPS_FIX_TYPE_3D_FIX, int(snap.lat_e7[i]), int(snap.lon_e7[i]), int(snap.alt_amsl_mm[i]),
        80, 120, int(ground_speed * 100), cog, 12, int(snap.alt_amsl_mm[i]), 500, 800, 200, 0, 0,
    )


def vfr_hud(v: Vehicle, snap: FrameSnapshot) -> M.MAVLink_message:
    i = v.index
    u = snap.vel[i]
    fleet = v.fleet
    throttle = int(round(100 * fleet.controller.collective_n[i] / fleet.airframe.thrust_max_n))
    speed = math.hypot(u[0], u[1])
    heading = int(math.degrees(snap.euler[i, 2]) % 360)
    return M.MAVLink_vfr_hud_message(speed, speed, heading, throttle, snap.alt_amsl_mm[i] / 1000.0, -u[2])


def battery_status(v: Vehicle, snap: FrameSnapshot) -> M.MAVLink_message:
    i = v.index
    fleet = v.fleet
    cells = int(v.params["BAT1_N_CELLS"])
    cell_mv = int(snap.voltage_v[i] / cells * 1000)
    voltages = [cell_mv] * min(cells, 10) + [UINT16_MAX] * (10 - min(cells, 10))
    charge = (M.MAV_BATTERY_CHARGE_STATE_OK, M.MAV_BATTERY_CHARGE_STATE_LOW, M.MAV_BATTERY_CHARGE_STATE_CRITICAL,
              M.MAV_BATTERY_CHARGE_STATE_EMERGENCY)[v.battery_warning]
    return M.MAVLink_battery_status_message(
        0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, INT16_MAX, voltages,
        int(fleet.battery_current_a[i] * 100), int(fleet.battery_consumed_mah[i]), -1,
        int(round(fleet.battery_remaining[i] * 100)), 0, charge, [0, 0, 0, 0], 0, 0,
    )


def home_position(v: Vehicle, snap: FrameSnapshot) -> M.MAVLink_message:
    i = v.index
    h = v.home_local
    return M.MAVLink_home_position_message(
        int(snap.home_lat_e7[i]), int(snap.home_lon_e7[i]), int(snap.home_alt_mm[i]), h[0], h[1], h[2],
        [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, snap.time_usec,
    )


def autopilot_version(v: Vehicle) -> M.MAVLink_message:
    return M.MAVLink_autopilot_version_message(
        CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, v.sysid, [0] * 18,
    )


def mission_current(v: Vehicle) -> M.MAVLink_message:
    n = len(v.mission_items)
    if n == 0 or not v.mission.valid:  # PX4: a mission its feasibility check refused is no mission
        state = M.MISSION_STATE_NO_MISSION
    elif v.mission_finished:
        state = M.MISSION_STATE_COMPLETE
    elif v.mode == FlightMode.MISSION:
        state = M.MISSION_STATE_ACTIVE
    elif v.mission_current > 0:
        state = M.MISSION_STATE_PAUSED
    else:
        state = M.MISSION_STATE_NOT_STARTED
    return M.MAVLink_mission_current_message(
        v.mission_current, n if n else UINT16_MAX, state, 1 if v.mode == FlightMode.MISSION else 0,
    )


def adsb_vehicles(fleet: Fleet) -> list[M.MAVLink_message]:
    """ADSB_VEHICLE for every intruder, as a receiver on board would report them."""
    out = []
    for intruder, pos, vel in fleet.world.intruder_states(fleet.time_s):
        lat, lon, alt = fleet.frame.to_geodetic(pos[None, :])
        heading = _heading_cdeg(math.atan2(vel[1], vel[0]))
        flags = (M.ADSB_FLAGS_VALID_COORDS | M.ADSB_FLAGS_VALID_ALTITUDE | M.ADSB_FLAGS_VALID_HEADING
                 | M.ADSB_FLAGS_VALID_VELOCITY | M.ADSB_FLAGS_VALID_CALLSIGN)
        out.append(M.MAVLink_adsb_vehicle_message(
            0xA00000 + intruder.id, int(round(lat[0] * 1e7)), int(round(lon[0] * 1e7)),
            M.ADSB_ALTITUDE_TYPE_GEOMETRIC, int(round(alt[0] * 1000)), heading,
            int(math.hypot(vel[0], vel[1]) * 100), int(-vel[2] * 100), intruder.callsign.encode()[:9],
            M.ADSB_EMITTER_TYPE_UAV, 0, flags, 0,
        ))
    return out


def system_time(v: Vehicle, snap: FrameSnapshot) -> M.MAVLink_message:
    """PX4's SYSTEM_TIME stream (streams/SYSTEM_TIME.hpp): the host's real-time clock in µs and
    the time since boot; PX4 skips a send while the clock is before 2001 (not set yet)."""
    return M.MAVLink_system_time_message(int(time.time() * 1e6), snap.time_boot_ms)


def timesync_request(v: Vehicle, snap: FrameSnapshot) -> M.MAVLink_message:
    """PX4's TIMESYNC stream on an onboard link: a request (tc1 = 0) stamped with boot time in ns."""
    return M.MAVLink_timesync_message(0, snap.time_usec * 1000)


def statustext(severity: int, text: str) -> M.MAVLink_message:
    return M.MAVLink_statustext_message(severity, text.encode()[:50], 0, 0)


def named_value_float(snap_ms: int, name: str, value: float) -> M.MAVLink_message:
    return M.MAVLink_named_value_float_message(snap_ms, name.encode()[:10], value)
