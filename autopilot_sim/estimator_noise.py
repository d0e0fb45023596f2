"""Estimator noise on the position and velocity the vehicles report (off unless SIM_EST_NOISE > 0).

PX4 SITL never reports the true state: EKF2 fuses SIH's noisy GPS (0.2 m horizontal, 0.5 m
vertical, 8 Hz), baro (~0.08 m, 20 Hz) and IMU, and LOCAL_POSITION_NED / GLOBAL_POSITION_INT carry
its estimate. What EKF2 makes of that noise is not documented, so the levels here are measured:
LOCAL_POSITION_NED of PX4 SIH hovering (default parameters, three flights of
`uavcluster bench fidelity --px4-runs 3`, std over the last 5 s of a 10 s hover and std of the
30 Hz sample-to-sample change), N / E / D:

    position std 0.063 / 0.122 / 0.043 m,    change 0.0024 / 0.0047 / 0.0031 m
    velocity std 0.049 / 0.098 / 0.047 m/s,  change 0.0060 / 0.0197 / 0.0159 m/s

The position is smooth (its change is what its velocity error explains), so the model is a
velocity error u, first-order Gauss-Markov (std VEL_SIGMA, correlation time VEL_TAU), and a
position error that integrates u and decays with POS_TAU (EKF2 pulling it back to GPS):
dp/dt = u - p/POS_TAU. The constants are the best fit of those eight figures (windowed the
same way); east is twice as noisy as north in PX4 too (SIH's GPS velocity noise is larger east).
Wander over longer than 5 s was not measured. Deterministic: the fleet gives it its own
generator seeded from FleetConfig.seed.

Only the reports are noisy: the onboard controller and the vehicle logic use the true state
(PX4's controller uses the estimate, so a real hover also wanders a little; here the truth holds
still and the report wanders by the same amount).
"""

from __future__ import annotations

import numpy as np

VEL_SIGMA_MPS = np.array([0.08, 0.15, 0.08])  # N, E, D
VEL_TAU_S = np.array([4.0, 4.0, 1.0])
POS_TAU_S = np.array([4.0, 4.0, 2.0])
# Stationary std of the position error: var = sigma_u^2 tau_u tau_p^2 / (tau_u + tau_p).
POS_SIGMA_M = VEL_SIGMA_MPS * np.sqrt(VEL_TAU_S * POS_TAU_S**2 / (VEL_TAU_S + POS_TAU_S))


class EstimatorNoise:
    """Per-vehicle noise states, advanced once per frame."""

    def __init__(self, n: int, rng: np.random.Generator):
        self.rng = rng
        self.pos = np.zeros((n, 3))
        self.vel = np.zeros((n, 3))
        self.scale = np.zeros(n)
        self._started = False

    def advance(self, dt_s: float, scale: np.ndarray) -> None:
        """One frame of dt_s; scale (N,) is each vehicle's SIM_EST_NOISE (0: report the truth)."""
        self.scale = scale
        if not np.any(scale):
            return  # no draws: a fleet without noise uses no random numbers here
        n = self.pos.shape[0]
        if not self._started:  # start in the stationary distribution, not at zero
            self.vel = VEL_SIGMA_MPS * self.rng.standard_normal((n, 3))
            self.pos = POS_SIGMA_M * self.rng.standard_normal((n, 3))
            self._started = True
            return
        a = np.exp(-dt_s / VEL_TAU_S)
        self.vel = a * self.vel + np.sqrt(1.0 - a * a) * VEL_SIGMA_MPS * self.rng.standard_normal((n, 3))
        self.pos = np.exp(-dt_s / POS_TAU_S) * self.pos + self.vel * dt_s

    def apply(self, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not np.any(self.scale):
            return pos_ned_m, vel_ned_mps
        k = self.scale[:, None]
        return pos_ned_m + k * self.pos, vel_ned_mps + k * self.vel
