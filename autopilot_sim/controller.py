"""Onboard cascaded flight controller, PX4 style, vectorised over the fleet.

position -> velocity (with speed limits and a braking profile) -> smoothed velocity setpoint
(acceleration limit) -> acceleration -> thrust vector with tilt limit (hover thrust as in the
paper's eq 4, U1 = m g / (cos(theta) cos(phi)), falls out of |f| at zero vertical acceleration)
-> attitude (geometric error on SO(3)) -> body rates -> torques -> rotor thrusts (mixer with
desaturation). All gains and limits are per-vehicle arrays so every vehicle has its own
parameters.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .physics import GRAVITY_MPS2, Airframe, FleetState, quat_to_rotmat, yaw_from_quat


@dataclass
class Gains:
    """Per-vehicle gains and limits, in SI units, built from the PX4-named parameters."""

    xy_p: np.ndarray
    z_p: np.ndarray
    xy_vel_p: np.ndarray
    xy_vel_i: np.ndarray
    z_vel_p: np.ndarray
    z_vel_i: np.ndarray
    vel_xy_max_mps: np.ndarray
    vel_up_max_mps: np.ndarray
    vel_down_max_mps: np.ndarray
    acc_xy_max_mps2: np.ndarray
    acc_up_max_mps2: np.ndarray
    acc_down_max_mps2: np.ndarray
    jerk_max_mps3: np.ndarray
    tilt_max_rad: np.ndarray
    hover_thrust: np.ndarray  # fraction of full collective thrust needed to hover
    att_p: np.ndarray  # (N,3) roll, pitch, yaw: rad/s per rad
    rate_max_radps: np.ndarray  # (N,3)
    rate_bandwidth: np.ndarray = field(default_factory=lambda: np.array([20.0, 20.0, 10.0]))


@dataclass
class Setpoints:
    """What the flight modes ask of the controller, per vehicle. NaN means 'not commanded'."""

    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    acc_ned_mps2: np.ndarray
    yaw_rad: np.ndarray
    yawrate_radps: np.ndarray
    # Per-mode speed caps (mission cruise speed, takeoff/land speed), never above the gains' limits.
    speed_xy_mps: np.ndarray
    speed_up_mps: np.ndarray
    speed_down_mps: np.ndarray
    attitude_mode: np.ndarray  # bool: SET_ATTITUDE_TARGET control
    attitude_quat: np.ndarray  # (N,4)
    attitude_thrust: np.ndarray  # (N,) 0..1
    motors: np.ndarray  # int: 0 off, 1 idle (armed on ground), 2 flying
    # PX4's flight-task layer (fleet.py sets these per mode; inf/True: the gains' limits).
    # smooth False is OFFBOARD: PX4 feeds trajectory_setpoint from MAVLink straight into
    # PositionControl (MulticopterPositionControl.cpp:441), no trajectory generator, no
    # braking profile: a position step is a P-loop step limited only by speed and tilt.
    smooth: np.ndarray  # bool
    acc_xy_mps2: np.ndarray  # trajectory's horizontal acceleration cap (auto modes: MPC_ACC_HOR)
    acc_up_mps2: np.ndarray  # trajectory's upward acceleration cap (takeoff: MPC_TKO_SPEED/MPC_TKO_RAMP_T)
    jerk_mps3: np.ndarray  # trajectory's jerk cap (auto modes: MPC_JERK_AUTO)
    # Upward velocity limit of the velocity loop itself, under the trajectory: PX4's takeoff ramp
    # (Takeoff.cpp updateRamp) starts it at -g/MPC_Z_VEL_P_ACC (negative: pressed down) and
    # raises it over MPC_TKO_RAMP_T; inf outside that ramp.
    climb_limit_mps: np.ndarray

    @classmethod
    def idle(cls, n: int) -> Setpoints:
        nan3 = np.full((n, 3), np.nan)
        quat = np.zeros((n, 4))
        quat[:, 0] = 1.0
        return cls(
            pos_ned_m=nan3.copy(),
            vel_ned_mps=nan3.copy(),
            acc_ned_mps2=nan3.copy(),
            yaw_rad=np.full(n, np.nan),
            yawrate_radps=np.full(n, np.nan),
            speed_xy_mps=np.full(n, np.inf),
            speed_up_mps=np.full(n, np.inf),
            speed_down_mps=np.full(n, np.inf),
            attitude_mode=np.zeros(n, dtype=bool),
            attitude_quat=quat,
            attitude_thrust=np.zeros(n),
            motors=np.zeros(n, dtype=np.int8),
            smooth=np.ones(n, dtype=bool),
            acc_xy_mps2=np.full(n, np.inf),
            acc_up_mps2=np.full(n, np.inf),
            jerk_mps3=np.full(n, np.inf),
            climb_limit_mps=np.full(n, np.inf),
        )


MOTORS_OFF, MOTORS_IDLE, MOTORS_FLYING = 0, 1, 2
IDLE_THRUST_FRACTION = 0.05
SETTLE_TIME_S = 0.15  # time constant of the smoothed setpoint's final approach
ATTITUDE_LAG_S = 0.12  # how long the tilt takes to follow a thrust-vector change
MIXER_TOL_N = 1e-9  # see the mixer's yaw-room test
# An acceleration setpoint is scaled down to this largest component (2 g: more than the tilt limit
# lets a multicopter fly horizontally, so what is flown saturates the same), so the velocity-limit
# fade below works on numbers of a flight's size, not on 1e30s whose rounding would steer.
ACC_FF_MAX_MPS2 = 20.0
# Speed band, centred on a velocity limit, over which the part of an acceleration setpoint that pushes
# further out is faded to nothing (see _limit_acc_feedforward). Its gain, ACC_FF_MAX_MPS2 / band
# (40 1/s), stays well inside what the outer loop's step takes: 100 m/s^2 over 0.25 m/s chattered
# and the numpy and compiled plants flew 0.18 m apart.
ACC_FF_OVER_BAND_MPS = 0.5


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (N,3) arrays (np.cross costs ~5x more at fleet sizes)."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _braking_speed(dist: np.ndarray, acc: np.ndarray, jerk: np.ndarray) -> np.ndarray:
    """Largest speed from which a jerk-limited stop still fits in `dist`.

    Stopping from v with deceleration a reached at jerk j takes v^2/(2a) + v a/(2j); solved for v.
    """
    lag = acc * acc / (2.0 * jerk)
    return -lag + np.sqrt(lag * lag + 2.0 * acc * dist)


def _speed_limits(sp: Setpoints, g: Gains) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Horizontal, upward and downward speed limits: the mode's caps under the gains' limits."""
    return (np.minimum(sp.speed_xy_mps, g.vel_xy_max_mps), np.minimum(sp.speed_up_mps, g.vel_up_max_mps),
            np.minimum(sp.speed_down_mps, g.vel_down_max_mps))


def _limit_acc_feedforward(acc: np.ndarray, vel: np.ndarray, speed_xy: np.ndarray, speed_up: np.ndarray,
                           speed_dn: np.ndarray) -> np.ndarray:
    """The acceleration setpoint cannot push a vehicle (much) past its velocity limits.

    Up to a quarter of a metre per second below a limit it is PX4's, untouched: PositionControl::
    _velocityControl adds it with only the tilt limiting it, and a feed-forward that carries drag at
    cruise, close to MPC_XY_VEL_MAX, must keep working. Nearer and beyond, the part that pushes further
    out (horizontally: along the velocity; vertically: up past MPC_Z_VEL_MAX_UP, down past
    MPC_Z_VEL_MAX_DN) fades to nothing over ACC_FF_OVER_BAND_MPS centred on the limit, and the velocity
    loop brings the speed back: a 1e30 m/s^2 setpoint flies about 0.35 m/s past the limit
    (tests/test_emulator_bad_input.py), where PX4 flew it at the tilt limit's terminal speed. So much
    is stricter than PX4 on purpose. First the setpoint is scaled down to ACC_FF_MAX_MPS2, so what
    follows works on numbers of a flight's size."""
    peak = np.abs(acc).max(axis=1)
    acc = acc * np.where(peak > ACC_FF_MAX_MPS2, ACC_FF_MAX_MPS2 / np.maximum(peak, 1e-12), 1.0)[:, None]
    speed = np.sqrt((vel[:, :2] ** 2).sum(axis=1))
    half = 0.5 * ACC_FF_OVER_BAND_MPS
    over = np.clip((speed - speed_xy + half) / ACC_FF_OVER_BAND_MPS, 0.0, 1.0)
    ux = vel[:, 0] / np.maximum(speed, 1e-12)
    uy = vel[:, 1] / np.maximum(speed, 1e-12)
    push = np.maximum(acc[:, 0] * ux + acc[:, 1] * uy, 0.0) * over
    out = np.empty_like(acc)
    out[:, 0] = acc[:, 0] - push * ux
    out[:, 1] = acc[:, 1] - push * uy
    over_up = np.clip((-vel[:, 2] - speed_up + half) / ACC_FF_OVER_BAND_MPS, 0.0, 1.0)  # NED: climbing is < 0
    over_dn = np.clip((vel[:, 2] - speed_dn + half) / ACC_FF_OVER_BAND_MPS, 0.0, 1.0)
    az = acc[:, 2]
    out[:, 2] = az - over_up * np.minimum(az, 0.0) - over_dn * np.maximum(az, 0.0)
    return out


def _clip_norm(v: np.ndarray, limit: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=1)
    scale = np.where(norm > limit, limit / np.maximum(norm, 1e-12), 1.0)
    return v * scale[:, None]


class CascadedController:
    """Computes rotor thrust commands for all vehicles from their setpoints and state."""

    def __init__(self, airframe: Airframe, n: int):
        self.airframe = airframe
        self.mixer_inv = np.linalg.inv(airframe.mixer())
        self.inertia = np.array(airframe.inertia_kgm2)
        self.vel_smooth = np.zeros((n, 3))
        self.acc_smooth = np.zeros((n, 3))
        self.vel_integral = np.zeros((n, 3))
        self.yaw_hold = np.zeros(n)
        self.needs_reset = np.ones(n, dtype=bool)
        self._vel_des: np.ndarray | None = None
        # Diagnostics the tests and telemetry read.
        self.acc_cmd = np.zeros((n, 3))
        self.collective_n = np.zeros(n)

    def reset(self, index: int) -> None:
        """Re-initialise the smoothed setpoint from the current state (on a mode change)."""
        self.needs_reset[index] = True

    def _apply_resets(self, s: FleetState) -> None:
        r = self.needs_reset
        if not r.any():
            return
        self.vel_smooth[r] = s.vel_ned_mps[r]
        self.acc_smooth[r] = 0.0
        self.vel_integral[r] = 0.0
        self.yaw_hold[r] = yaw_from_quat(s.quat_wxyz[r])
        r[:] = False

    def velocity_demand(self, s: FleetState, sp: Setpoints, g: Gains) -> np.ndarray:
        """Position loop: velocity each vehicle should fly now, within its speed limits."""
        pos_err = sp.pos_ned_m - s.pos_ned_m
        ff = np.nan_to_num(sp.vel_ned_mps)
        speed_xy, speed_up, speed_dn = _speed_limits(sp, g)
        acc_xy, jerk = self._traj_limits(sp, g)

        # Horizontal: P near the target, a braking profile sqrt(2 a d) far away (auto modes' smooth
        # trajectory; none in OFFBOARD), capped speed.
        exy = np.nan_to_num(pos_err[:, :2])
        dxy = np.linalg.norm(exy, axis=1)
        brake = np.where(sp.smooth, _braking_speed(dxy, 0.5 * acc_xy, jerk), np.inf)
        cmd_xy = np.minimum(np.minimum(g.xy_p * dxy, brake), speed_xy)
        dir_xy = exy / np.maximum(dxy, 1e-9)[:, None]
        vel_xy = ff[:, :2] + dir_xy * cmd_xy[:, None]
        has_pos_xy = ~np.isnan(pos_err[:, 0])
        vel_xy = np.where(has_pos_xy[:, None], vel_xy, ff[:, :2])
        vel_xy = _clip_norm(vel_xy, speed_xy)

        ez = np.nan_to_num(pos_err[:, 2])
        dz = np.abs(ez)
        acc_z = np.where(ez < 0, np.minimum(g.acc_up_max_mps2, sp.acc_up_mps2), g.acc_down_max_mps2)
        brake_z = np.where(sp.smooth, _braking_speed(dz, 0.8 * acc_z, jerk), np.inf)
        cmd_z = np.minimum(g.z_p * dz, brake_z) * np.sign(ez)
        vel_z = np.where(np.isnan(pos_err[:, 2]), ff[:, 2], ff[:, 2] + cmd_z)
        # PX4's constrain(v, -up, down) order: a negative upward limit (the takeoff ramp) wins.
        vel_z = np.maximum(np.minimum(vel_z, speed_dn), -speed_up)
        return np.column_stack([vel_xy, vel_z])

    @staticmethod
    def _traj_limits(sp: Setpoints, g: Gains) -> tuple[np.ndarray, np.ndarray]:
        """Horizontal acceleration and jerk of the smoothed setpoint: the gains' (MPC_ACC_HOR_MAX,
        MPC_JERK_MAX) unless the mode asks for less."""
        return np.minimum(g.acc_xy_max_mps2, sp.acc_xy_mps2), np.minimum(g.jerk_max_mps3, sp.jerk_mps3)

    def _integrate(self, vel_err: np.ndarray, acc_cmd: np.ndarray, acc_xy_made: np.ndarray, z_at_max: np.ndarray,
                   z_at_min: np.ndarray, kp: np.ndarray, ki: np.ndarray, integrate: np.ndarray, flying: np.ndarray,
                   dt_s: float) -> None:
        """PX4's velocity integrator (PositionControl.cpp _velocityControl): the whole error, with
        anti-windup. Vertically it stops while the thrust is saturated in the error's direction and
        is bounded to +-g; horizontally, while the tilt or thrust limit cuts the command, the error
        is reduced by 2/P times the acceleration that was asked for but not produced (tracking
        anti-windup), so a saturated step unwinds the integrator instead of winding it up.
        Frozen under attitude setpoints, zero on the ground."""
        e = vel_err.copy()
        e[:, 2] = np.where((z_at_min & (e[:, 2] >= 0.0)) | (z_at_max & (e[:, 2] <= 0.0)), 0.0, e[:, 2])
        asked2 = (acc_cmd[:, :2] ** 2).sum(axis=1)
        made2 = (acc_xy_made**2).sum(axis=1)
        arw = np.where(asked2 > made2, 2.0 / kp[:, 0], 0.0)[:, None]
        e[:, :2] = e[:, :2] - arw * (acc_cmd[:, :2] - acc_xy_made)
        self.vel_integral = np.where(integrate[:, None], self.vel_integral + e * dt_s,
                                     np.where(flying[:, None], self.vel_integral, 0.0))
        vz_int = ki[:, 2] * self.vel_integral[:, 2]
        self.vel_integral[:, 2] = np.where(np.abs(vz_int) > GRAVITY_MPS2,
                                           np.sign(vz_int) * GRAVITY_MPS2 / np.maximum(ki[:, 2], 1e-12),
                                           self.vel_integral[:, 2])

    def compute(self, s: FleetState, sp: Setpoints, g: Gains, dt_s: float, outer: bool = True) -> np.ndarray:
        """Rotor thrust commands (N,4) in newtons.

        `outer`: also run the position loop. Like PX4, whose position controller runs slower
        than its attitude and rate loops, the fleet runs it once per frame.
        """
        af = self.airframe
        n = s.count
        self._apply_resets(s)
        flying = sp.motors == MOTORS_FLYING
        if outer or self._vel_des is None:
            self._vel_des = self.velocity_demand(s, sp, g)
            self._acc_sp = _limit_acc_feedforward(np.where(np.isnan(sp.acc_ned_mps2), 0.0, sp.acc_ned_mps2),
                                                  s.vel_ned_mps, *_speed_limits(sp, g))
            self._yawrate_sp = np.where(np.isnan(sp.yawrate_radps), 0.0, sp.yawrate_radps)
            self._kp = np.column_stack([g.xy_vel_p, g.xy_vel_p, g.z_vel_p])
            self._ki = np.column_stack([g.xy_vel_i, g.xy_vel_i, g.z_vel_i])

        # Smoothed velocity setpoint, jerk- and acceleration-limited like PX4's trajectory
        # generator: the acceleration ramps at most at MPC_JERK_MAX and is already easing off
        # when the velocity error reaches zero (a = sqrt(2 j e)), so the setpoint never overshoots.
        dv = self._vel_des - self.vel_smooth
        acc_xy_max, jerk_max = self._traj_limits(sp, g)
        jerk_step = jerk_max * dt_s
        e_xy = np.sqrt((dv[:, :2] ** 2).sum(axis=1))
        # sqrt(2 j e) is infinitely steep at e = 0 and would chatter; a linear zone settles it.
        a_xy = np.minimum(np.minimum(acc_xy_max, np.sqrt(2.0 * jerk_max * e_xy)), e_xy / SETTLE_TIME_S)
        acc_des = np.empty_like(dv)
        acc_des[:, :2] = dv[:, :2] * (a_xy / np.maximum(e_xy, 1e-9))[:, None]
        a_z = np.minimum(np.sqrt(2.0 * jerk_max * np.abs(dv[:, 2])), np.abs(dv[:, 2]) / SETTLE_TIME_S)
        acc_up = np.minimum(g.acc_up_max_mps2, sp.acc_up_mps2)
        acc_des[:, 2] = np.sign(dv[:, 2]) * np.minimum(a_z, np.where(dv[:, 2] < 0, acc_up, g.acc_down_max_mps2))
        d_acc = acc_des - self.acc_smooth
        jerk = np.empty_like(d_acc)
        jerk[:, :2] = _clip_norm(d_acc[:, :2], jerk_step)
        jerk[:, 2] = np.clip(d_acc[:, 2], -jerk_step, jerk_step)
        # OFFBOARD (smooth False): the setpoint is the position loop's output as it is.
        raw = ~sp.smooth[:, None]
        jerk = np.where(raw, 0.0, jerk)
        self.acc_smooth = np.where(raw, 0.0, self.acc_smooth + jerk)
        self.vel_smooth = np.where(raw, self._vel_des, self.vel_smooth + self.acc_smooth * dt_s)
        # Lead the feed-forward by the tilt response time, so the airframe's acceleration
        # (which lags the command while it tilts) arrives when the setpoint wants it.
        acc_ff = self.acc_smooth + (ATTITUDE_LAG_S / dt_s) * jerk + self._acc_sp
        # No vertical feed-forward while the takeoff ramp runs: PX4 drops it so the ramp alone
        # lifts the vehicle (MulticopterPositionControl.cpp:510-513).
        acc_ff[:, 2] = np.where(sp.climb_limit_mps < np.inf, 0.0, acc_ff[:, 2])

        vel_sp = self.vel_smooth.copy()
        vel_sp[:, 2] = np.maximum(vel_sp[:, 2], -sp.climb_limit_mps)  # the takeoff ramp, see Setpoints
        vel_err = vel_sp - s.vel_ned_mps
        kp, ki = self._kp, self._ki
        acc_cmd = acc_ff + kp * vel_err + ki * self.vel_integral
        self.acc_cmd = acc_cmd

        # Thrust vector: the controller's mass estimate comes from the hover-thrust parameter.
        mass_est = g.hover_thrust * af.thrust_max_n / GRAVITY_MPS2
        f = mass_est[:, None] * (acc_cmd - np.array([0.0, 0.0, GRAVITY_MPS2]))
        fz_min = -0.1 * mass_est * GRAVITY_MPS2
        fz = np.minimum(f[:, 2], fz_min)  # always some upward thrust
        fxy_max = -fz * np.tan(g.tilt_max_rad)
        fxy = _clip_norm(f[:, :2], fxy_max)
        f_cap = 0.95 * af.thrust_max_n
        fz = np.maximum(fz, -f_cap)  # vertical first, horizontal gets what is left
        fxy = _clip_norm(fxy, np.sqrt(np.maximum(f_cap**2 - fz**2, 0.0)))
        self._integrate(vel_err, acc_cmd, fxy / mass_est[:, None], fz <= -f_cap, fz >= fz_min, kp, ki,
                        flying & ~sp.attitude_mode, flying, dt_s)
        f = np.empty((n, 3))
        f[:, :2] = fxy
        f[:, 2] = fz
        collective = np.linalg.norm(f, axis=1)
        z_body_des = -f / collective[:, None]

        # Yaw: hold, track a setpoint, or integrate a rate.
        yawrate = self._yawrate_sp
        has_yaw = ~np.isnan(sp.yaw_rad)
        self.yaw_hold = np.where(has_yaw, sp.yaw_rad, self.yaw_hold + yawrate * dt_s)
        self.yaw_hold = (self.yaw_hold + np.pi) % (2 * np.pi) - np.pi
        x_course = np.zeros((n, 3))
        x_course[:, 0] = np.cos(self.yaw_hold)
        x_course[:, 1] = np.sin(self.yaw_hold)
        y_body = _cross(z_body_des, x_course)
        y_body /= np.sqrt((y_body * y_body).sum(axis=1))[:, None]
        x_body = _cross(y_body, z_body_des)
        rot_des = np.stack([x_body, y_body, z_body_des], axis=2)

        if sp.attitude_mode.any():
            am = sp.attitude_mode
            rot_des[am] = quat_to_rotmat(sp.attitude_quat[am])
            collective[am] = np.clip(sp.attitude_thrust[am], 0.0, 1.0) * af.thrust_max_n

        # Attitude: geometric error e_R = 1/2 vee(Rd^T R - R^T Rd), rates proportional to it.
        rot = quat_to_rotmat(s.quat_wxyz)
        m = np.einsum("nji,njk->nik", rot_des, rot)
        skew = m - np.transpose(m, (0, 2, 1))
        e_rot = np.empty((n, 3))
        e_rot[:, 0] = 0.5 * skew[:, 2, 1]
        e_rot[:, 1] = 0.5 * skew[:, 0, 2]
        e_rot[:, 2] = 0.5 * skew[:, 1, 0]
        rate_sp = np.clip(-g.att_p * e_rot, -g.rate_max_radps, g.rate_max_radps)
        rate_sp[:, 2] += yawrate * rot[:, 2, 2]

        # Rates -> torques, with gyroscopic feed-forward.
        ang_acc = g.rate_bandwidth * (rate_sp - s.rate_frd_radps)
        torque = ang_acc * self.inertia + _cross(s.rate_frd_radps, s.rate_frd_radps * self.inertia)

        # Mixer with desaturation: keep roll/pitch authority, give up collective and then yaw.
        t_max = af.rotor_thrust_max_n
        base = (collective / 4.0)[:, None]
        rp = torque[:, :2] @ self.mixer_inv[:, 1:3].T
        yaw = torque[:, 2:3] * self.mixer_inv[:, 3]
        spread_rp = rp.max(axis=1) - rp.min(axis=1)
        rp *= np.minimum(1.0, t_max / np.maximum(spread_rp, 1e-9))[:, None]
        spread_rp = rp.max(axis=1) - rp.min(axis=1)
        spread_yaw = (rp + yaw).max(axis=1) - (rp + yaw).min(axis=1)
        yaw_room = np.clip((t_max - spread_rp) / np.maximum(spread_yaw - spread_rp, 1e-9), 0.0, 1.0)
        # 1 nN of tolerance: with roll/pitch saturated along a diagonal the yaw-free spread equals
        # t_max to the last bit, and a round-off difference must not switch yaw authority off.
        yaw *= np.where(spread_yaw > t_max + MIXER_TOL_N, yaw_room, 1.0)[:, None]
        thrust = base + rp + yaw
        over = np.maximum(thrust.max(axis=1) - t_max, 0.0)
        under = np.maximum(-thrust.min(axis=1), 0.0)
        thrust -= (over - under)[:, None]
        thrust = np.clip(thrust, 0.0, t_max)

        not_flying = ~flying
        if not_flying.any():
            thrust[not_flying] = IDLE_THRUST_FRACTION * t_max
            thrust[sp.motors == MOTORS_OFF] = 0.0
        self.collective_n = thrust.sum(axis=1)
        return thrust
