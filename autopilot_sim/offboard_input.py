"""Offboard setpoints from MAVLink (SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT, SET_ATTITUDE_TARGET)
into a vehicle's OffboardTarget, as PX4's mavlink_receiver.cpp decodes them; what PX4 would not
fly is refused here (input_checks.setpoint_problem) and said, never flown.

A finite position however far is flown, as PX4 does (PositionControl flies towards it at the
velocity limit); the geofence (GF_MAX_HOR_DIST, an uploaded fence) is what bounds it.
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from . import input_checks as checks
from .physics import yaw_from_quat
from .vehicle import OffboardTarget, Vehicle

M = mavlink
_BODY_FRAMES = (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED, M.MAV_FRAME_BODY_FRD)


def _yaws(msg) -> tuple[float, float]:
    mask = msg.type_mask
    return (math.nan if mask & 1024 else float(msg.yaw)), (math.nan if mask & 2048 else float(msg.yaw_rate))


def local_ned(v: Vehicle, msg) -> None:
    mask = msg.type_mask
    pos = np.array([msg.x, msg.y, msg.z], dtype=float)
    vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
    acc = np.array([msg.afx, msg.afy, msg.afz], dtype=float)
    for bit, arr, axis in ((1, pos, 0), (2, pos, 1), (4, pos, 2), (8, vel, 0), (16, vel, 1), (32, vel, 2),
                           (64, acc, 0), (128, acc, 1), (256, acc, 2)):
        if mask & bit:
            arr[axis] = math.nan
    yaw, yawrate = _yaws(msg)
    problem = checks.setpoint_problem(pos, vel, acc, yaw, yawrate)
    if problem:
        v.refuse_setpoint(*problem)
        return
    frame = msg.coordinate_frame
    if frame in _BODY_FRAMES:
        heading = float(yaw_from_quat(v.fleet.state.quat_wxyz[v.index:v.index + 1])[0])
        c, s = math.cos(heading), math.sin(heading)
        for arr in (pos, vel, acc):
            arr[0], arr[1] = c * arr[0] - s * arr[1], s * arr[0] + c * arr[1]
        pos = pos + v.pos_local
    elif frame == M.MAV_FRAME_LOCAL_OFFSET_NED:
        pos = pos + v.pos_local
    elif frame not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_FRD):
        return
    v.set_offboard_target(OffboardTarget(pos, vel, acc, yaw, yawrate, v.now_s))


def global_int(v: Vehicle, msg) -> None:
    mask = msg.type_mask
    pos = np.full(3, math.nan)
    if not mask & 7:
        lat, lon = msg.lat_int / 1e7, msg.lon_int / 1e7
        problem = checks.position_problem(lat, lon)
        if problem:
            v.refuse_setpoint(checks.SETPOINT_STOP, f"Offboard setpoint refused: {problem}")
            return
        alt = msg.alt + (v.home_alt_amsl_m if msg.coordinate_frame != M.MAV_FRAME_GLOBAL_INT else 0.0)
        pos = np.array(v.to_local(lat, lon, alt if math.isfinite(alt) else v.home_alt_amsl_m))
        if not math.isfinite(alt):
            pos[2] = alt  # not given (NaN), or refused below (inf)
    vel = np.array([msg.vx, msg.vy, msg.vz], dtype=float)
    if mask & 56:
        vel[:] = math.nan
    acc = np.array([msg.afx, msg.afy, msg.afz], dtype=float)
    if mask & 448:
        acc[:] = math.nan
    yaw, yawrate = _yaws(msg)
    problem = checks.setpoint_problem(pos, vel, acc, yaw, yawrate)
    if problem:
        v.refuse_setpoint(*problem)
        return
    v.set_offboard_target(OffboardTarget(pos, vel, acc, yaw, yawrate, v.now_s))


def attitude_target(v: Vehicle, msg) -> None:
    if msg.type_mask & 128:  # attitude ignored: rate-only control is not emulated
        return
    q = np.array(msg.q, dtype=float)
    norm = float(np.linalg.norm(q))
    if not (math.isfinite(norm) and math.isfinite(msg.thrust)):
        v.refuse_setpoint(checks.SETPOINT_IGNORED, "SET_ATTITUDE_TARGET refused: a value is not a number")
        return
    if norm < 1e-6:
        return
    nan3 = np.full(3, math.nan)
    v.set_offboard_target(OffboardTarget(nan3, nan3.copy(), nan3.copy(), math.nan, math.nan, v.now_s,
                                         attitude_quat=q / norm, thrust=float(np.clip(msg.thrust, 0, 1))))
