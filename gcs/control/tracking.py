"""Closing the loop on the real vehicle: a tracking integrator per UAV.

The consensus chains are the reference each UAV should fly. A PX4-style vehicle following
position + velocity setpoints lags at speed (drag against a slow velocity integrator), so
the streamed setpoint is the chain plus an integral of the vehicle's tracking error; the lag
goes to zero without touching the vehicle's own gains. If a vehicle falls too far behind its
chain (a gust, a failsafe, a late start) the chain is re-seeded from the measurement instead
of asking for an impossible catch-up.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ControlError


@dataclass
class TrackingIntegrator:
    n: int
    gain_per_s: float = 1.0
    limit_m: float = 5.0
    reseed_m: float = 4.0
    active_m: float = 2.0

    def __post_init__(self) -> None:
        if self.gain_per_s < 0 or self.limit_m <= 0 or self.reseed_m <= 0:
            raise ControlError("gain must be >= 0 and limits > 0")
        self.offset_m = np.zeros((self.n, 3))

    def update(self, ref_pos_m: np.ndarray, measured_pos_m: np.ndarray, dt_s: float) -> np.ndarray:
        """Integrate the error between the reference and the vehicle at the same instant.

        Only errors under `active_m` are integrated: during a long chase the vehicle lags for
        good reasons (it is at its limits), and winding up then would overshoot the slot.
        Returns the offset (n, 3) to add to the next position setpoints.
        """
        err = np.asarray(ref_pos_m) - np.asarray(measured_pos_m)
        small = np.linalg.norm(err, axis=1, keepdims=True) < self.active_m
        self.offset_m = np.clip(self.offset_m + np.where(small, self.gain_per_s * err * dt_s, 0.0),
                                -self.limit_m, self.limit_m)
        return self.offset_m

    def needs_reseed(self, ref_pos_m: np.ndarray, measured_pos_m: np.ndarray) -> np.ndarray:
        """(n,) bool: vehicles too far from their reference to keep chasing it."""
        far = np.linalg.norm(np.asarray(ref_pos_m) - np.asarray(measured_pos_m), axis=1) > self.reseed_m
        self.offset_m[far] = 0.0
        return far


@dataclass
class TrackingPid:
    """PID on each vehicle's tracking error, sent as an acceleration correction.

    The onboard cascade (position P -> velocity PI -> acceleration) is too soft for a
    disturbance such as F sin(t) (0.6 m/s^2 leaves ~0.6 m of error at 1 rad/s) and lags at
    speed (drag against a slow velocity integrator). This adds, in the acceleration
    setpoint the autopilot adds to its own command,

      a_corr = kp e + kd e' + ki int(e) + c v_ref,   e = chain position - measured position,

    which stiffens the loop at the disturbance's frequencies without touching the vehicle's
    gains. Drag grows with speed, so the integral's component along the reference velocity is
    kept as a drag coefficient c (1/s) times the reference velocity: when the join ends and the
    vehicle slows from 10 to 7.5 m/s the compensation falls with it instead of overshooting
    until a plain integral unwinds. The integrals only run on errors under `active_m` (a long
    chase at the limits is not a disturbance and would wind them up); the PID part is capped
    at `max_mps2`.
    """

    n: int
    kp_per_s2: float = 2.0
    kd_per_s: float = 1.0
    ki_per_s3: float = 1.0
    max_mps2: float = 1.5
    integral_limit_m_s: float = 3.0
    drag_limit_per_s: float = 1.0
    active_m: float = 2.0
    steady_acc_mps2: float = 0.5
    reseed_m: float = 4.0
    speed_max_mps: float | None = None  # horizontal speed limit the correction must not push past
    speed_margin_mps: float = 0.3

    def __post_init__(self) -> None:
        if min(self.kp_per_s2, self.kd_per_s, self.ki_per_s3) < 0:
            raise ControlError("tracking gains must be >= 0")
        if min(self.max_mps2, self.integral_limit_m_s, self.drag_limit_per_s, self.active_m, self.reseed_m) <= 0:
            raise ControlError("tracking limits must be > 0")
        self.integral_m_s = np.zeros((self.n, 3))
        self.drag_per_s = np.zeros(self.n)

    def update(self, ref_pos_m: np.ndarray, ref_vel_mps: np.ndarray, measured_pos_m: np.ndarray,
               measured_vel_mps: np.ndarray, dt_s: float, ref_acc_mps2: np.ndarray | None = None) -> np.ndarray:
        """Acceleration correction (n, 3) from reference and measurement at the same instant.

        ref_acc: the reference's acceleration; while it exceeds `steady_acc_mps2` the error is
        the vehicle's transient lag, not a disturbance, and the integrals hold.
        """
        if dt_s <= 0:
            raise ControlError(f"dt_s must be > 0, got {dt_s}")
        ref_vel = np.asarray(ref_vel_mps, dtype=float)
        err = np.asarray(ref_pos_m, dtype=float) - np.asarray(measured_pos_m, dtype=float)
        err_rate = ref_vel - np.asarray(measured_vel_mps, dtype=float)
        small = np.linalg.norm(err, axis=1) < self.active_m
        if ref_acc_mps2 is not None:
            small &= np.linalg.norm(np.asarray(ref_acc_mps2, dtype=float), axis=1) <= self.steady_acc_mps2
        # Split the error: along the horizontal reference velocity -> drag coefficient, the rest -> integral.
        v_h = ref_vel.copy()
        v_h[:, 2] = 0.0
        speed = np.linalg.norm(v_h, axis=1)
        unit = v_h / np.maximum(speed, 1e-9)[:, None]
        along = np.where(speed > 1.0, np.sum(err * unit, axis=1), 0.0)
        rest = err - along[:, None] * unit
        drag_step = np.where(small, self.ki_per_s3 * along / np.maximum(speed, 1.0) * dt_s, 0.0)
        self.drag_per_s = np.clip(self.drag_per_s + drag_step, -self.drag_limit_per_s, self.drag_limit_per_s)
        self.integral_m_s = np.clip(self.integral_m_s + np.where(small[:, None], rest * dt_s, 0.0),
                                    -self.integral_limit_m_s, self.integral_limit_m_s)
        pid = self.kp_per_s2 * err + self.kd_per_s * err_rate + self.ki_per_s3 * self.integral_m_s
        if self.speed_max_mps is not None:
            # A catch-up must not take the vehicle past the speed limit: at the limit, drop the
            # part of the correction that would speed it up (braking and turning stay).
            vel = np.asarray(measured_vel_mps, dtype=float)[:, :2]
            meas_speed = np.linalg.norm(vel, axis=1)
            at_limit = meas_speed >= self.speed_max_mps - self.speed_margin_mps
            if at_limit.any():
                unit_v = vel[at_limit] / meas_speed[at_limit, None]
                push = np.maximum(np.sum(pid[at_limit, :2] * unit_v, axis=1), 0.0)
                pid[at_limit, :2] -= push[:, None] * unit_v
        norm = np.linalg.norm(pid, axis=1, keepdims=True)
        # The cap keeps a catch-up after a big transient gentle (the acceleration stays near the
        # chain's); the drag feed-forward is outside it, as it only replaces what drag takes.
        return pid * np.minimum(1.0, self.max_mps2 / np.maximum(norm, 1e-12)) + self.drag_per_s[:, None] * v_h

    def needs_reseed(self, ref_pos_m: np.ndarray, measured_pos_m: np.ndarray) -> np.ndarray:
        """(n,) bool: vehicles too far from their reference to keep chasing it (their integral is cleared)."""
        far = np.linalg.norm(np.asarray(ref_pos_m) - np.asarray(measured_pos_m), axis=1) > self.reseed_m
        self.integral_m_s[far] = 0.0
        return far

