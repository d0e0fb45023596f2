"""The plant's compiled inner loop (of `Fleet` and `BatchPlant`): the PX4-like cascade, the RK4 step
and ground contact fused per vehicle.

`CascadedController.compute`, `QuadrotorDynamics.rk4_step` and `QuadrotorDynamics.apply_ground`
are written for whole-fleet numpy arrays; for a few hundred vehicles each physics step is then
hundreds of small numpy calls, dominated by call overhead. `advance_plant` does exactly the same
arithmetic (same formulas, same operation order, same branches) for one vehicle at a time in a
numba-compiled loop, for all the physics steps of a frame in one call, updating the caller's arrays
in place. Wind, external acceleration (Fleet's disturbance) and the ground height are inputs;
autopilot_sim.compiled_plant is the Python side that calls it.

The arithmetic is a transcription, not a shared source: tests/test_batch_plant.py compares this
kernel with the numpy code, so any change to controller.py or physics.py that is not mirrored here
fails that test. Every constant the numpy code imports (gravity, settle time, attitude lag, idle
thrust, motor codes, airframe) is passed in through `kernel_constants`, never read as a global:
numba freezes globals into its on-disk cache, which is only invalidated when this file changes.

Known difference: a NaN reaching the state (a diverged simulation) propagates differently through
min/max here than through numpy's NaN-propagating minimum/maximum. Finite inputs agree to round-off.
"""

from __future__ import annotations

import numba
import numpy as np

from .controller import (
    ACC_FF_MAX_MPS2,
    ACC_FF_OVER_BAND_MPS,
    ATTITUDE_LAG_S,
    IDLE_THRUST_FRACTION,
    MIXER_TOL_N,
    MOTORS_FLYING,
    MOTORS_OFF,
    SETTLE_TIME_S,
)
from .physics import GRAVITY_MPS2, LIFTOFF_TOL_MPS, Airframe

# Slots of the constants vector (one small array instead of a dozen scalar arguments).
C_MASS, C_ROTOR_MAX, C_MOTOR_TAU, C_DRAG_LIN, C_DRAG_QUAD, C_GRAVITY = 0, 1, 2, 3, 4, 5
C_SETTLE, C_LAG, C_IDLE, C_MOTORS_FLYING, C_MOTORS_OFF = 6, 7, 8, 9, 10
C_IX, C_IY, C_IZ = 11, 12, 13
C_MIXER_TOL, C_LIFTOFF_TOL, C_ACC_FF_MAX, C_ACC_FF_BAND = 14, 15, 16, 17
N_CONSTANTS = 18
_FLOAT_MAX = np.finfo(np.float64).max  # what np.nan_to_num makes of +inf

# Argument groups in the kernel's order: CompiledPlant gathers them by these attribute names.
STATE_FIELDS = ("pos_ned_m", "vel_ned_mps", "quat_wxyz", "rate_frd_radps", "rotor_thrust_n")
CONTROLLER_FIELDS = ("vel_smooth", "acc_smooth", "vel_integral", "yaw_hold", "needs_reset", "acc_cmd",
                     "_vel_des", "_acc_sp", "_yawrate_sp", "_kp", "_ki")
SETPOINT_FIELDS = ("pos_ned_m", "vel_ned_mps", "acc_ned_mps2", "yaw_rad", "yawrate_radps", "speed_xy_mps",
                   "speed_up_mps", "speed_down_mps", "attitude_mode", "attitude_quat", "attitude_thrust", "motors",
                   "smooth", "acc_xy_mps2", "acc_up_mps2", "jerk_mps3", "climb_limit_mps")
GAIN_FIELDS = ("xy_p", "z_p", "xy_vel_p", "xy_vel_i", "z_vel_p", "z_vel_i", "vel_xy_max_mps", "vel_up_max_mps",
               "vel_down_max_mps", "acc_xy_max_mps2", "acc_up_max_mps2", "acc_down_max_mps2", "jerk_max_mps3",
               "tilt_max_rad", "hover_thrust", "att_p", "rate_max_radps", "rate_bandwidth")


def kernel_constants(airframe: Airframe) -> np.ndarray:
    """The airframe and controller constants the kernel needs, in its slot order."""
    c = np.empty(N_CONSTANTS)
    c[C_MASS] = airframe.mass_kg
    c[C_ROTOR_MAX] = airframe.rotor_thrust_max_n
    c[C_MOTOR_TAU] = airframe.motor_time_constant_s
    c[C_DRAG_LIN] = airframe.drag_linear_nspm
    c[C_DRAG_QUAD] = airframe.drag_quadratic_ns2pm2
    c[C_GRAVITY] = GRAVITY_MPS2
    c[C_SETTLE] = SETTLE_TIME_S
    c[C_LAG] = ATTITUDE_LAG_S
    c[C_IDLE] = IDLE_THRUST_FRACTION
    c[C_MOTORS_FLYING] = MOTORS_FLYING
    c[C_MOTORS_OFF] = MOTORS_OFF
    c[C_IX], c[C_IY], c[C_IZ] = airframe.inertia_kgm2
    c[C_MIXER_TOL] = MIXER_TOL_N
    c[C_LIFTOFF_TOL] = LIFTOFF_TOL_MPS
    c[C_ACC_FF_MAX] = ACC_FF_MAX_MPS2
    c[C_ACC_FF_BAND] = ACC_FF_OVER_BAND_MPS
    return c


@numba.njit(cache=True, error_model="numpy")
def _derivatives(x: np.ndarray, thrust_cmd: np.ndarray, wind0: float, wind1: float, wind2: float, ext0: float,
                 ext1: float, ext2: float, mixer: np.ndarray, c: np.ndarray, out: np.ndarray) -> None:
    """QuadrotorDynamics.derivatives for one vehicle, wind and external acceleration in NED.

    x = [vel(3), quat(4), rate(3), rotor thrust(4)]; out gets their time derivatives.
    """
    w, qx, qy, qz = x[3], x[4], x[5], x[6]
    p, q, r = x[7], x[8], x[9]
    wrench0 = x[10] * mixer[0, 0] + x[11] * mixer[0, 1] + x[12] * mixer[0, 2] + x[13] * mixer[0, 3]
    wrench1 = x[10] * mixer[1, 0] + x[11] * mixer[1, 1] + x[12] * mixer[1, 2] + x[13] * mixer[1, 3]
    wrench2 = x[10] * mixer[2, 0] + x[11] * mixer[2, 1] + x[12] * mixer[2, 2] + x[13] * mixer[2, 3]
    wrench3 = x[10] * mixer[3, 0] + x[11] * mixer[3, 1] + x[12] * mixer[3, 2] + x[13] * mixer[3, 3]
    mass = c[C_MASS]
    u1_m = wrench0 / mass
    air0, air1, air2 = x[0] - wind0, x[1] - wind1, x[2] - wind2
    speed = np.sqrt(air0 * air0 + air1 * air1 + air2 * air2)
    drag_per_mass = (c[C_DRAG_LIN] + c[C_DRAG_QUAD] * speed) / mass
    out[0] = -2.0 * (qx * qz + w * qy) * u1_m - drag_per_mass * air0 + ext0
    out[1] = -2.0 * (qy * qz - w * qx) * u1_m - drag_per_mass * air1 + ext1
    out[2] = -(1.0 - 2.0 * (qx * qx + qy * qy)) * u1_m + c[C_GRAVITY] - drag_per_mass * air2 + ext2
    out[3] = -0.5 * (qx * p + qy * q + qz * r)
    out[4] = 0.5 * (w * p + qy * r - qz * q)
    out[5] = 0.5 * (w * q - qx * r + qz * p)
    out[6] = 0.5 * (w * r + qx * q - qy * p)
    ix, iy, iz = c[C_IX], c[C_IY], c[C_IZ]
    out[7] = (wrench1 - (iz - iy) * q * r) / ix
    out[8] = (wrench2 - (ix - iz) * r * p) / iy
    out[9] = (wrench3 - (iy - ix) * p * q) / iz
    inv_tau = 1.0 / c[C_MOTOR_TAU]
    for m in range(4):
        out[10 + m] = (thrust_cmd[m] - x[10 + m]) * inv_tau


@numba.njit(cache=True, error_model="numpy")
def advance_plant(outer_at, dt_s,
                  pos, vel, quat, rate, rotor, accel_out,
                  wind, external_accel, ground_down, on_ground, collective_at,
                  vel_smooth, acc_smooth, vel_integral, yaw_hold, needs_reset, acc_cmd,
                  vel_des, acc_sp, yawrate_sp, kp, ki,
                  sp_pos, sp_vel, sp_acc, sp_yaw, sp_yawrate, sp_speed_xy, sp_speed_up, sp_speed_dn,
                  sp_attitude_mode, sp_attitude_quat, sp_attitude_thrust, sp_motors,
                  sp_smooth, sp_acc_xy, sp_acc_up, sp_jerk, sp_climb_limit,
                  g_xy_p, g_z_p, g_xy_vel_p, g_xy_vel_i, g_z_vel_p, g_z_vel_i, g_vel_xy_max, g_vel_up_max,
                  g_vel_down_max, g_acc_xy_max, g_acc_up_max, g_acc_down_max, g_jerk_max, g_tilt_max,
                  g_hover_thrust, g_att_p, g_rate_max, g_rate_bandwidth,
                  mixer, mixer_inv, c):  # pragma: no cover - compiled; tests compare it with the numpy path
    """len(outer_at) physics steps for every vehicle: CascadedController.compute (with the position
    loop where outer_at is True), QuadrotorDynamics.rk4_step and .apply_ground, state and
    controller arrays updated in place.

    wind (N,3) holds for every step; external_accel (steps,N,3) acts on a vehicle only while it is
    off the ground (on_ground (N,) is read and written, as Fleet.resting). accel_out gets the last
    step's mean RK4 acceleration, collective_at (steps,N) every step's rotor thrust sum."""
    n = pos.shape[0]
    rotor_max = c[C_ROTOR_MAX]
    mixer_tol = c[C_MIXER_TOL]
    liftoff_tol = c[C_LIFTOFF_TOL]
    acc_ff_max = c[C_ACC_FF_MAX]
    acc_ff_band = c[C_ACC_FF_BAND]
    thrust_max = 4.0 * rotor_max
    gravity = c[C_GRAVITY]
    settle = c[C_SETTLE]
    lag_over_dt = c[C_LAG] / dt_s
    motors_flying, motors_off = c[C_MOTORS_FLYING], c[C_MOTORS_OFF]
    ix, iy, iz = c[C_IX], c[C_IY], c[C_IZ]
    two_pi = 2 * np.pi
    h = dt_s / 2
    k6 = dt_s / 6
    # Per-vehicle scratch, allocated once per call.
    rot = np.empty((3, 3))
    rot_des = np.empty((3, 3))
    rp = np.empty(4)
    yaw_mix = np.empty(4)
    thrust = np.empty(4)
    x0 = np.empty(14)
    xs = np.empty(14)
    x2 = np.empty(14)
    x3 = np.empty(14)
    x4 = np.empty(14)
    d1 = np.empty(14)
    d2 = np.empty(14)
    d3 = np.empty(14)
    d4 = np.empty(14)
    for i in range(n):
        wind0, wind1, wind2 = wind[i, 0], wind[i, 1], wind[i, 2]
        ground = ground_down[i]
        flying = sp_motors[i] == motors_flying
        smooth = sp_smooth[i]
        # CascadedController._traj_limits
        acc_xy_max = min(g_acc_xy_max[i], sp_acc_xy[i])
        jerk_max = min(g_jerk_max[i], sp_jerk[i])
        acc_up_max = min(g_acc_up_max[i], sp_acc_up[i])
        for step in range(outer_at.shape[0]):
            # -- CascadedController._apply_resets
            if needs_reset[i]:
                for j in range(3):
                    vel_smooth[i, j] = vel[i, j]
                    acc_smooth[i, j] = 0.0
                    vel_integral[i, j] = 0.0
                w, qx, qy, qz = quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3]
                yaw_hold[i] = np.arctan2(2 * (w * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
                needs_reset[i] = False

            # -- velocity_demand (position loop) and the per-frame feed-forwards
            if outer_at[step]:
                ex = sp_pos[i, 0] - pos[i, 0]
                ey = sp_pos[i, 1] - pos[i, 1]
                ez_raw = sp_pos[i, 2] - pos[i, 2]
                ff0, ff1, ff2 = _nan_to_num(sp_vel[i, 0]), _nan_to_num(sp_vel[i, 1]), _nan_to_num(sp_vel[i, 2])
                speed_xy = min(sp_speed_xy[i], g_vel_xy_max[i])
                speed_up = min(sp_speed_up[i], g_vel_up_max[i])
                speed_dn = min(sp_speed_dn[i], g_vel_down_max[i])
                exy0, exy1 = _nan_to_num(ex), _nan_to_num(ey)
                dxy = np.sqrt(exy0 * exy0 + exy1 * exy1)
                brake = _braking_speed(dxy, 0.5 * acc_xy_max, jerk_max) if smooth else np.inf
                cmd_xy = min(min(g_xy_p[i] * dxy, brake), speed_xy)
                if not np.isnan(ex):  # the numpy code tests the x component only
                    d = max(dxy, 1e-9)
                    vx = ff0 + exy0 / d * cmd_xy
                    vy = ff1 + exy1 / d * cmd_xy
                else:
                    vx, vy = ff0, ff1
                norm = np.sqrt(vx * vx + vy * vy)
                if norm > speed_xy:
                    scale = speed_xy / max(norm, 1e-12)
                    vx, vy = vx * scale, vy * scale
                ez = _nan_to_num(ez_raw)
                dz = abs(ez)
                acc_z = acc_up_max if ez < 0 else g_acc_down_max[i]
                brake_z = _braking_speed(dz, 0.8 * acc_z, jerk_max) if smooth else np.inf
                cmd_z = min(g_z_p[i] * dz, brake_z) * _sign(ez)
                vz = ff2 if np.isnan(ez_raw) else ff2 + cmd_z
                vel_des[i, 0], vel_des[i, 1] = vx, vy
                vel_des[i, 2] = max(min(vz, speed_dn), -speed_up)
                # CascadedController._limit_acc_feedforward: not past the velocity limits
                a0, a1, a2 = _nan_to_zero(sp_acc[i, 0]), _nan_to_zero(sp_acc[i, 1]), _nan_to_zero(sp_acc[i, 2])
                peak = max(max(abs(a0), abs(a1)), abs(a2))
                if peak > acc_ff_max:
                    scale = acc_ff_max / max(peak, 1e-12)
                    a0, a1, a2 = a0 * scale, a1 * scale, a2 * scale
                v0, v1, v2 = vel[i, 0], vel[i, 1], vel[i, 2]
                speed = np.sqrt(v0 * v0 + v1 * v1)
                half = 0.5 * acc_ff_band
                over = min(max((speed - speed_xy + half) / acc_ff_band, 0.0), 1.0)
                ux, uy = v0 / max(speed, 1e-12), v1 / max(speed, 1e-12)
                push = max(a0 * ux + a1 * uy, 0.0) * over
                acc_sp[i, 0], acc_sp[i, 1] = a0 - push * ux, a1 - push * uy
                over_up = min(max((-v2 - speed_up + half) / acc_ff_band, 0.0), 1.0)
                over_dn = min(max((v2 - speed_dn + half) / acc_ff_band, 0.0), 1.0)
                acc_sp[i, 2] = a2 - over_up * min(a2, 0.0) - over_dn * max(a2, 0.0)
                yawrate_sp[i] = 0.0 if np.isnan(sp_yawrate[i]) else sp_yawrate[i]
                kp[i, 0], kp[i, 1], kp[i, 2] = g_xy_vel_p[i], g_xy_vel_p[i], g_z_vel_p[i]
                ki[i, 0], ki[i, 1], ki[i, 2] = g_xy_vel_i[i], g_xy_vel_i[i], g_z_vel_i[i]

            # -- jerk- and acceleration-limited smoothing of the velocity setpoint
            dv0 = vel_des[i, 0] - vel_smooth[i, 0]
            dv1 = vel_des[i, 1] - vel_smooth[i, 1]
            dv2 = vel_des[i, 2] - vel_smooth[i, 2]
            jerk_step = jerk_max * dt_s
            e_xy = np.sqrt(dv0 * dv0 + dv1 * dv1)
            a_xy = min(min(acc_xy_max, np.sqrt(2.0 * jerk_max * e_xy)), e_xy / settle)
            ratio = a_xy / max(e_xy, 1e-9)
            acc_des0, acc_des1 = dv0 * ratio, dv1 * ratio
            a_z = min(np.sqrt(2.0 * jerk_max * abs(dv2)), abs(dv2) / settle)
            acc_des2 = _sign(dv2) * min(a_z, acc_up_max if dv2 < 0 else g_acc_down_max[i])
            da0 = acc_des0 - acc_smooth[i, 0]
            da1 = acc_des1 - acc_smooth[i, 1]
            da2 = acc_des2 - acc_smooth[i, 2]
            norm = np.sqrt(da0 * da0 + da1 * da1)
            if norm > jerk_step:
                scale = jerk_step / max(norm, 1e-12)
                da0, da1 = da0 * scale, da1 * scale
            da2 = min(max(da2, -jerk_step), jerk_step)
            if smooth:
                acc_smooth[i, 0] += da0
                acc_smooth[i, 1] += da1
                acc_smooth[i, 2] += da2
                for j in range(3):
                    vel_smooth[i, j] += acc_smooth[i, j] * dt_s
            else:  # OFFBOARD: the position loop's output as it is
                da0 = da1 = da2 = 0.0
                for j in range(3):
                    acc_smooth[i, j] = 0.0
                    vel_smooth[i, j] = vel_des[i, j]
            acc_ff0 = acc_smooth[i, 0] + lag_over_dt * da0 + acc_sp[i, 0]
            acc_ff1 = acc_smooth[i, 1] + lag_over_dt * da1 + acc_sp[i, 1]
            acc_ff2 = acc_smooth[i, 2] + lag_over_dt * da2 + acc_sp[i, 2]
            if sp_climb_limit[i] < np.inf:  # the takeoff ramp, as controller.py
                acc_ff2 = 0.0

            # -- velocity PI (the climb limit of the takeoff ramp on the setpoint)
            ve0 = vel_smooth[i, 0] - vel[i, 0]
            ve1 = vel_smooth[i, 1] - vel[i, 1]
            ve2 = max(vel_smooth[i, 2], -sp_climb_limit[i]) - vel[i, 2]
            ac0 = acc_ff0 + kp[i, 0] * ve0 + ki[i, 0] * vel_integral[i, 0]
            ac1 = acc_ff1 + kp[i, 1] * ve1 + ki[i, 1] * vel_integral[i, 1]
            ac2 = acc_ff2 + kp[i, 2] * ve2 + ki[i, 2] * vel_integral[i, 2]
            acc_cmd[i, 0], acc_cmd[i, 1], acc_cmd[i, 2] = ac0, ac1, ac2

            # -- thrust vector with tilt and thrust limits
            mass_est = g_hover_thrust[i] * thrust_max / gravity
            f0 = mass_est * (ac0 - 0.0)
            f1 = mass_est * (ac1 - 0.0)
            fz_min = -0.1 * mass_est * gravity
            fz = min(mass_est * (ac2 - gravity), fz_min)
            fxy_max = -fz * np.tan(g_tilt_max[i])
            norm = np.sqrt(f0 * f0 + f1 * f1)
            if norm > fxy_max:
                scale = fxy_max / max(norm, 1e-12)
                f0, f1 = f0 * scale, f1 * scale
            f_cap = 0.95 * thrust_max
            fz = max(fz, -f_cap)
            room = np.sqrt(max(f_cap * f_cap - fz * fz, 0.0))
            norm = np.sqrt(f0 * f0 + f1 * f1)
            if norm > room:
                scale = room / max(norm, 1e-12)
                f0, f1 = f0 * scale, f1 * scale

            # -- CascadedController._integrate: PX4's integrator with its anti-windup
            e2 = ve2
            if (fz >= fz_min and e2 >= 0.0) or (fz <= -f_cap and e2 <= 0.0):
                e2 = 0.0
            made0, made1 = f0 / mass_est, f1 / mass_est
            arw = 2.0 / kp[i, 0] if ac0 * ac0 + ac1 * ac1 > made0 * made0 + made1 * made1 else 0.0
            e0 = ve0 - arw * (ac0 - made0)
            e1 = ve1 - arw * (ac1 - made1)
            if flying and not sp_attitude_mode[i]:
                vel_integral[i, 0] = vel_integral[i, 0] + e0 * dt_s
                vel_integral[i, 1] = vel_integral[i, 1] + e1 * dt_s
                vel_integral[i, 2] = vel_integral[i, 2] + e2 * dt_s
            elif not flying:
                for j in range(3):
                    vel_integral[i, j] = 0.0
            vz_int = ki[i, 2] * vel_integral[i, 2]
            if abs(vz_int) > gravity:
                vel_integral[i, 2] = _sign(vz_int) * gravity / max(ki[i, 2], 1e-12)

            collective = np.sqrt(f0 * f0 + f1 * f1 + fz * fz)
            zb0, zb1, zb2 = -f0 / collective, -f1 / collective, -fz / collective

            # -- yaw: hold, track a setpoint, or integrate a rate; desired rotation [x_b y_b z_b]
            yawrate = yawrate_sp[i]
            y_hold = sp_yaw[i] if not np.isnan(sp_yaw[i]) else yaw_hold[i] + yawrate * dt_s
            y_hold = (y_hold + np.pi) % two_pi - np.pi
            yaw_hold[i] = y_hold
            xc0, xc1, xc2 = np.cos(y_hold), np.sin(y_hold), 0.0
            yb0 = zb1 * xc2 - zb2 * xc1
            yb1 = zb2 * xc0 - zb0 * xc2
            yb2 = zb0 * xc1 - zb1 * xc0
            yn = np.sqrt(yb0 * yb0 + yb1 * yb1 + yb2 * yb2)
            yb0, yb1, yb2 = yb0 / yn, yb1 / yn, yb2 / yn
            rot_des[0, 0] = yb1 * zb2 - yb2 * zb1
            rot_des[1, 0] = yb2 * zb0 - yb0 * zb2
            rot_des[2, 0] = yb0 * zb1 - yb1 * zb0
            rot_des[0, 1], rot_des[1, 1], rot_des[2, 1] = yb0, yb1, yb2
            rot_des[0, 2], rot_des[1, 2], rot_des[2, 2] = zb0, zb1, zb2
            if sp_attitude_mode[i]:
                _quat_to_rotmat(sp_attitude_quat[i, 0], sp_attitude_quat[i, 1], sp_attitude_quat[i, 2],
                                sp_attitude_quat[i, 3], rot_des)
                collective = min(max(sp_attitude_thrust[i], 0.0), 1.0) * thrust_max

            # -- attitude: e_R = 1/2 vee(Rd^T R - R^T Rd), rate setpoint, torques
            _quat_to_rotmat(quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3], rot)
            m21 = rot_des[0, 2] * rot[0, 1] + rot_des[1, 2] * rot[1, 1] + rot_des[2, 2] * rot[2, 1]
            m12 = rot_des[0, 1] * rot[0, 2] + rot_des[1, 1] * rot[1, 2] + rot_des[2, 1] * rot[2, 2]
            m02 = rot_des[0, 0] * rot[0, 2] + rot_des[1, 0] * rot[1, 2] + rot_des[2, 0] * rot[2, 2]
            m20 = rot_des[0, 2] * rot[0, 0] + rot_des[1, 2] * rot[1, 0] + rot_des[2, 2] * rot[2, 0]
            m10 = rot_des[0, 1] * rot[0, 0] + rot_des[1, 1] * rot[1, 0] + rot_des[2, 1] * rot[2, 0]
            m01 = rot_des[0, 0] * rot[0, 1] + rot_des[1, 0] * rot[1, 1] + rot_des[2, 0] * rot[2, 1]
            e0 = 0.5 * (m21 - m12)
            e1 = 0.5 * (m02 - m20)
            e2 = 0.5 * (m10 - m01)
            rs0 = min(max(-g_att_p[i, 0] * e0, -g_rate_max[i, 0]), g_rate_max[i, 0])
            rs1 = min(max(-g_att_p[i, 1] * e1, -g_rate_max[i, 1]), g_rate_max[i, 1])
            rs2 = min(max(-g_att_p[i, 2] * e2, -g_rate_max[i, 2]), g_rate_max[i, 2])
            rs2 += yawrate * rot[2, 2]
            p, q, r = rate[i, 0], rate[i, 1], rate[i, 2]
            pi_, qi_, ri_ = p * ix, q * iy, r * iz
            tq0 = g_rate_bandwidth[0] * (rs0 - p) * ix + (q * ri_ - r * qi_)
            tq1 = g_rate_bandwidth[1] * (rs1 - q) * iy + (r * pi_ - p * ri_)
            tq2 = g_rate_bandwidth[2] * (rs2 - r) * iz + (p * qi_ - q * pi_)

            # -- mixer with desaturation (roll/pitch first, then yaw, then collective)
            for m in range(4):
                rp[m] = tq0 * mixer_inv[m, 1] + tq1 * mixer_inv[m, 2]
                yaw_mix[m] = tq2 * mixer_inv[m, 3]
            # Spreads by scalar max/min: array.max() would pull numpy's reduction machinery into
            # the compile (~1 s) for four values.
            spread_rp = _spread(rp[0], rp[1], rp[2], rp[3])
            rp_scale = min(1.0, rotor_max / max(spread_rp, 1e-9))
            for m in range(4):
                rp[m] *= rp_scale
            spread_rp = _spread(rp[0], rp[1], rp[2], rp[3])
            spread_yaw = _spread(rp[0] + yaw_mix[0], rp[1] + yaw_mix[1], rp[2] + yaw_mix[2], rp[3] + yaw_mix[3])
            if spread_yaw > rotor_max + mixer_tol:  # as controller.py, see there
                yaw_room = min(max((rotor_max - spread_rp) / max(spread_yaw - spread_rp, 1e-9), 0.0), 1.0)
                for m in range(4):
                    yaw_mix[m] *= yaw_room
            base = collective / 4.0
            for m in range(4):
                thrust[m] = base + rp[m] + yaw_mix[m]
            t_hi = max(max(thrust[0], thrust[1]), max(thrust[2], thrust[3]))
            t_lo = min(min(thrust[0], thrust[1]), min(thrust[2], thrust[3]))
            shift = max(t_hi - rotor_max, 0.0) - max(-t_lo, 0.0)
            for m in range(4):
                thrust[m] = min(max(thrust[m] - shift, 0.0), rotor_max)
            if not flying:
                idle = 0.0 if sp_motors[i] == motors_off else c[C_IDLE] * rotor_max
                for m in range(4):
                    thrust[m] = idle
            collective_at[step, i] = thrust[0] + thrust[1] + thrust[2] + thrust[3]

            # -- QuadrotorDynamics.rk4_step with the command held; the ground holds what rests on it
            if on_ground[i]:
                ext0 = ext1 = ext2 = 0.0
            else:
                ext0, ext1, ext2 = external_accel[step, i, 0], external_accel[step, i, 1], external_accel[step, i, 2]
            for j in range(3):
                x0[j] = vel[i, j]
                x0[7 + j] = rate[i, j]
            for j in range(4):
                x0[3 + j] = quat[i, j]
                x0[10 + j] = rotor[i, j]
            _derivatives(x0, thrust, wind0, wind1, wind2, ext0, ext1, ext2, mixer, c, d1)
            for j in range(14):
                x2[j] = x0[j] + h * d1[j]
            _derivatives(x2, thrust, wind0, wind1, wind2, ext0, ext1, ext2, mixer, c, d2)
            for j in range(14):
                x3[j] = x0[j] + h * d2[j]
            _derivatives(x3, thrust, wind0, wind1, wind2, ext0, ext1, ext2, mixer, c, d3)
            for j in range(14):
                x4[j] = x0[j] + dt_s * d3[j]
            _derivatives(x4, thrust, wind0, wind1, wind2, ext0, ext1, ext2, mixer, c, d4)
            for j in range(14):
                xs[j] = d1[j] + 2 * d2[j] + 2 * d3[j] + d4[j]
            for j in range(3):
                pos[i, j] = pos[i, j] + k6 * (x0[j] + 2 * x2[j] + 2 * x3[j] + x4[j])
                acc_mean = xs[j] / 6
                accel_out[i, j] = acc_mean
                vel[i, j] = x0[j] + dt_s * acc_mean
                rate[i, j] = x0[7 + j] + k6 * xs[7 + j]
            qw = x0[3] + k6 * xs[3]
            qa = x0[4] + k6 * xs[4]
            qb = x0[5] + k6 * xs[5]
            qc = x0[6] + k6 * xs[6]
            qn = np.sqrt(qw * qw + qa * qa + qb * qb + qc * qc)
            quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3] = qw / qn, qa / qn, qb / qn, qc / qn
            for j in range(4):
                rotor[i, j] = min(max(x0[10 + j] + k6 * xs[10 + j], 0.0), rotor_max)

            # -- QuadrotorDynamics.apply_ground: stopped and levelled (yaw kept) unless lifting off
            on_ground[i] = pos[i, 2] >= ground
            if on_ground[i]:
                pos[i, 2] = ground
                if vel[i, 2] >= -liftoff_tol:
                    for j in range(3):
                        vel[i, j] = 0.0
                        rate[i, j] = 0.0
                    w, qx, qy, qz = quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3]
                    yaw = np.arctan2(2 * (w * qz + qx * qy), 1 - 2 * (qy * qy + qz * qz))
                    quat[i, 0], quat[i, 1], quat[i, 2], quat[i, 3] = np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)


@numba.njit(cache=True, error_model="numpy")
def _nan_to_num(v: float) -> float:
    if np.isnan(v):
        return 0.0
    if np.isinf(v):
        return _FLOAT_MAX if v > 0 else -_FLOAT_MAX
    return v


@numba.njit(cache=True, error_model="numpy")
def _nan_to_zero(v: float) -> float:
    return 0.0 if np.isnan(v) else v


@numba.njit(cache=True, error_model="numpy")
def _spread(a: float, b: float, c: float, d: float) -> float:
    """max - min of four values."""
    return max(max(a, b), max(c, d)) - min(min(a, b), min(c, d))


@numba.njit(cache=True, error_model="numpy")
def _sign(v: float) -> float:
    return 1.0 if v > 0 else (-1.0 if v < 0 else 0.0)


@numba.njit(cache=True, error_model="numpy")
def _braking_speed(dist: float, acc: float, jerk: float) -> float:
    lag = acc * acc / (2.0 * jerk)
    return -lag + np.sqrt(lag * lag + 2.0 * acc * dist)


@numba.njit(cache=True, error_model="numpy")
def _quat_to_rotmat(w: float, x: float, y: float, z: float, r: np.ndarray) -> None:
    r[0, 0] = 1 - 2 * (y * y + z * z)
    r[0, 1] = 2 * (x * y - w * z)
    r[0, 2] = 2 * (x * z + w * y)
    r[1, 0] = 2 * (x * y + w * z)
    r[1, 1] = 1 - 2 * (x * x + z * z)
    r[1, 2] = 2 * (y * z - w * x)
    r[2, 0] = 2 * (x * z - w * y)
    r[2, 1] = 2 * (y * z + w * x)
    r[2, 2] = 1 - 2 * (x * x + y * y)
