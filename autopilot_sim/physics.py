"""Nonlinear quadrotor rigid-body model (paper eq 3), vectorised over a whole fleet.

Frames: world is local NED (x north, y east, z down, metres) with its origin at the world
origin; body is FRD (x forward, y right, z down). Attitude is a unit quaternion
[w, x, y, z] rotating body vectors into NED. Everything here is pure numpy: no clocks,
no sockets, so benchmarks can fly thousands of vehicles in-process.

Eq 3 of the paper writes the translational dynamics with the collective thrust U1 and the
Euler angles; we integrate the same physics in quaternion form (no gimbal lock), with the
rotor thrust and torque limits, first-order motor lag and drag the paper leaves out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

GRAVITY_MPS2 = 9.80665
# A vehicle at the ground climbing slower than this is held at rest by it; a faster climb lifts off.
LIFTOFF_TOL_MPS = 1e-6


@dataclass(frozen=True)
class Airframe:
    """Physical constants of one quadrotor: PX4 SITL SIH's quadx by default, the airframe the
    emulator is measured against (`uavcluster bench fidelity`).

    simulator_sih/sih_params.c: SIH_MASS 1 kg, SIH_IXX/IYY/IZZ 0.025/0.025/0.030 kg m^2,
    SIH_T_MAX 5 N per rotor (thrust-to-weight 2.04, hover at 49 %), SIH_Q_MAX 0.1 N m (yaw
    torque 0.02 m per newton), SIH_L_ROLL = SIH_L_PITCH 0.2 m (rotors at +-0.2, +-0.2 m, an
    arm of 0.2 sqrt 2), SIH_T_TAU 0.05 s rotor lag and SIH_KDV 1 N/(m/s) of purely linear drag
    (sih.cpp:329 `_Fa_E = -_KDV * _v_E`). The drag matters most: at 45 deg of tilt it caps
    level flight at g tan(45 deg) / (KDV/m) = 9.8 m/s, which is why PX4 SIH peaks near 8 m/s
    on a 20 m step and never reaches MPC_XY_VEL_MAX.
    """

    mass_kg: float = 1.0
    inertia_kgm2: tuple[float, float, float] = (0.025, 0.025, 0.030)
    arm_length_m: float = 0.2 * 2**0.5
    rotor_thrust_max_n: float = 5.0
    rotor_torque_coeff_m: float = 0.02  # yaw reaction torque per newton of thrust
    motor_time_constant_s: float = 0.05
    drag_linear_nspm: float = 1.0  # N per (m/s) of airspeed
    drag_quadratic_ns2pm2: float = 0.0  # N per (m/s)^2

    @property
    def thrust_max_n(self) -> float:
        return 4.0 * self.rotor_thrust_max_n

    @property
    def hover_thrust_fraction(self) -> float:
        return self.mass_kg * GRAVITY_MPS2 / self.thrust_max_n

    def mixer(self) -> np.ndarray:
        """Matrix M with [U1, tau_x, tau_y, tau_z] = M @ [T1..T4], PX4 quad-X motor order.

        Motor 1 front-right (CCW), 2 rear-left (CCW), 3 front-left (CW), 4 rear-right (CW).
        A rotor at body (rx, ry) pushing -T along body z gives torque (-ry*T, rx*T, 0); a CCW
        rotor's reaction torque on the frame is clockwise seen from above, i.e. +z in FRD.
        """
        a = self.arm_length_m / np.sqrt(2.0)
        rx = np.array([a, -a, a, -a])
        ry = np.array([a, -a, -a, a])
        spin = np.array([1.0, 1.0, -1.0, -1.0])  # +1 CCW
        km = self.rotor_torque_coeff_m
        return np.vstack([np.ones(4), -ry, rx, km * spin])


@dataclass
class FleetState:
    """State of N vehicles as arrays (the integrator's state vector, split by meaning)."""

    pos_ned_m: np.ndarray  # (N, 3)
    vel_ned_mps: np.ndarray  # (N, 3)
    quat_wxyz: np.ndarray  # (N, 4)
    rate_frd_radps: np.ndarray  # (N, 3)
    rotor_thrust_n: np.ndarray  # (N, 4)

    @classmethod
    def at_rest(cls, pos_ned_m: np.ndarray, yaw_rad: np.ndarray | None = None) -> FleetState:
        n = pos_ned_m.shape[0]
        yaw = np.zeros(n) if yaw_rad is None else np.asarray(yaw_rad, dtype=float)
        quat = np.zeros((n, 4))
        quat[:, 0] = np.cos(yaw / 2)
        quat[:, 3] = np.sin(yaw / 2)
        return cls(
            pos_ned_m=np.array(pos_ned_m, dtype=float),
            vel_ned_mps=np.zeros((n, 3)),
            quat_wxyz=quat,
            rate_frd_radps=np.zeros((n, 3)),
            rotor_thrust_n=np.zeros((n, 4)),
        )

    @property
    def count(self) -> int:
        return self.pos_ned_m.shape[0]


def quat_to_rotmat(q: np.ndarray) -> np.ndarray:
    """(N,4) quaternions [w,x,y,z] -> (N,3,3) rotation matrices body->NED."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    r = np.empty((q.shape[0], 3, 3))
    r[:, 0, 0] = 1 - 2 * (y * y + z * z)
    r[:, 0, 1] = 2 * (x * y - w * z)
    r[:, 0, 2] = 2 * (x * z + w * y)
    r[:, 1, 0] = 2 * (x * y + w * z)
    r[:, 1, 1] = 1 - 2 * (x * x + z * z)
    r[:, 1, 2] = 2 * (y * z - w * x)
    r[:, 2, 0] = 2 * (x * z - w * y)
    r[:, 2, 1] = 2 * (y * z + w * x)
    r[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return r


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """(N,4) -> (N,3) roll, pitch, yaw in radians (ZYX convention, as MAVLink ATTITUDE)."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.column_stack([roll, pitch, yaw])


def yaw_from_quat(q: np.ndarray) -> np.ndarray:
    """(N,4) -> (N,) yaw in radians."""
    return np.arctan2(2 * (q[:, 0] * q[:, 3] + q[:, 1] * q[:, 2]), 1 - 2 * (q[:, 2] ** 2 + q[:, 3] ** 2))


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    aw, ax, ay, az = a[:, 0], a[:, 1], a[:, 2], a[:, 3]
    bw, bx, by, bz = b[:, 0], b[:, 1], b[:, 2], b[:, 3]
    return np.column_stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


class QuadrotorDynamics:
    """Eq 3 with rotor limits, motor lag and drag, integrated with RK4 for N vehicles at once."""

    def __init__(self, airframe: Airframe):
        self.airframe = airframe
        self.mixer = airframe.mixer()
        self.inertia = np.array(airframe.inertia_kgm2)

    def derivatives(
        self,
        vel: np.ndarray,
        quat: np.ndarray,
        rate: np.ndarray,
        thrust: np.ndarray,
        thrust_cmd: np.ndarray,
        external_accel: np.ndarray | float,
        wind_ned_mps: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        # Written out component by component: this runs 4x per physics step for the whole
        # fleet, and numpy's generic cross/stack helpers cost more than the arithmetic.
        af = self.airframe
        wrench = thrust @ self.mixer.T  # (N,4): U1, tau_x, tau_y, tau_z
        w, x, y, z = quat[:, 0], quat[:, 1], quat[:, 2], quat[:, 3]
        u1_m = wrench[:, 0] / af.mass_kg
        air = vel - wind_ned_mps
        speed = np.sqrt((air * air).sum(axis=1))
        drag_per_mass = ((af.drag_linear_nspm + af.drag_quadratic_ns2pm2 * speed) / af.mass_kg)[:, None]
        acc = np.empty_like(vel)
        # Thrust acts along -z_body; z_body in NED is the third column of R(q).
        acc[:, 0] = -2.0 * (x * z + w * y) * u1_m
        acc[:, 1] = -2.0 * (y * z - w * x) * u1_m
        acc[:, 2] = -(1.0 - 2.0 * (x * x + y * y)) * u1_m + GRAVITY_MPS2
        acc -= drag_per_mass * air
        acc += external_accel
        p, q, r = rate[:, 0], rate[:, 1], rate[:, 2]
        dquat = np.empty_like(quat)
        dquat[:, 0] = -0.5 * (x * p + y * q + z * r)
        dquat[:, 1] = 0.5 * (w * p + y * r - z * q)
        dquat[:, 2] = 0.5 * (w * q - x * r + z * p)
        dquat[:, 3] = 0.5 * (w * r + x * q - y * p)
        ix, iy, iz = self.inertia
        drate = np.empty_like(rate)
        drate[:, 0] = (wrench[:, 1] - (iz - iy) * q * r) / ix
        drate[:, 1] = (wrench[:, 2] - (ix - iz) * r * p) / iy
        drate[:, 2] = (wrench[:, 3] - (iy - ix) * p * q) / iz
        dthrust = (thrust_cmd - thrust) * (1.0 / af.motor_time_constant_s)
        return acc, dquat, drate, dthrust

    def rk4_step(
        self,
        s: FleetState,
        thrust_cmd: np.ndarray,
        dt_s: float,
        external_accel: np.ndarray,
        wind_ned_mps: np.ndarray,
    ) -> np.ndarray:
        """Advance the state in place by dt_s with the command held. Returns the mean acceleration."""
        p0, v0, q0, w0, t0 = s.pos_ned_m, s.vel_ned_mps, s.quat_wxyz, s.rate_frd_radps, s.rotor_thrust_n
        args = (thrust_cmd, external_accel, wind_ned_mps)
        a1, dq1, dw1, dt1 = self.derivatives(v0, q0, w0, t0, *args)
        h = dt_s / 2
        v2, q2, w2, t2 = v0 + h * a1, q0 + h * dq1, w0 + h * dw1, t0 + h * dt1
        a2, dq2, dw2, dt2 = self.derivatives(v2, q2, w2, t2, *args)
        v3, q3, w3, t3 = v0 + h * a2, q0 + h * dq2, w0 + h * dw2, t0 + h * dt2
        a3, dq3, dw3, dt3 = self.derivatives(v3, q3, w3, t3, *args)
        v4, q4, w4, t4 = v0 + dt_s * a3, q0 + dt_s * dq3, w0 + dt_s * dw3, t0 + dt_s * dt3
        a4, dq4, dw4, dt4 = self.derivatives(v4, q4, w4, t4, *args)
        k = dt_s / 6
        s.pos_ned_m = p0 + k * (v0 + 2 * v2 + 2 * v3 + v4)
        acc_mean = (a1 + 2 * a2 + 2 * a3 + a4) / 6
        s.vel_ned_mps = v0 + dt_s * acc_mean
        q = q0 + k * (dq1 + 2 * dq2 + 2 * dq3 + dq4)
        s.quat_wxyz = q / np.linalg.norm(q, axis=1, keepdims=True)
        s.rate_frd_radps = w0 + k * (dw1 + 2 * dw2 + 2 * dw3 + dw4)
        s.rotor_thrust_n = np.clip(t0 + k * (dt1 + 2 * dt2 + 2 * dt3 + dt4), 0.0, self.airframe.rotor_thrust_max_n)
        return acc_mean

    def apply_ground(self, s: FleetState, ground_down_m: np.ndarray) -> np.ndarray:
        """Keep vehicles on or above the ground plane. Returns (N,) bool: resting on the ground.

        A vehicle that reaches the ground is stopped and levelled (yaw kept): the landing gear
        takes the load, as a real frame sitting on a pad.
        """
        below = s.pos_ned_m[:, 2] >= ground_down_m
        if not below.any():
            return below
        s.pos_ned_m[below, 2] = ground_down_m[below]
        resting = below & (s.vel_ned_mps[:, 2] >= -LIFTOFF_TOL_MPS)
        # Upward acceleration (thrust exceeding weight) lifts off; otherwise the ground holds it.
        if resting.any():
            s.vel_ned_mps[resting] = 0.0
            s.rate_frd_radps[resting] = 0.0
            yaw = yaw_from_quat(s.quat_wxyz[resting])
            s.quat_wxyz[resting] = np.column_stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw),
                                                    np.sin(yaw / 2)])
        return below
