"""Estimator noise on the position and velocity the vehicles report (off unless SIM_EST_NOISE > 0).

PX4 SITL never reports the true state: EKF2 fuses SIH's noisy GPS (0.2 m horizontal, 0.5 m
vertical, 8 Hz), baro (~0.08 m, 20 Hz) and IMU, and LOCAL_POSITION_NED / GLOBAL_POSITION_INT carry
its estimate. What EKF2 makes of that noise is not documented, so the levels here were measured:
the jitter of PX4 SIH's LOCAL_POSITION_NED while it hovers (`uavcluster bench fidelity` prints it
on stderr), matched by a first-order Gauss-Markov process per axis, whose standard deviation is
the hover jitter's and whose correlation time reproduces its sample-to-sample change.
Deterministic: the fleet gives it its own generator seeded from FleetConfig.seed.

Only the reports are noisy: the onboard controller and the vehicle logic use the true state
(PX4's controller uses the estimate, so a real hover also wanders a little; here the truth holds
still and the report wanders by the same amount).
"""

from __future__ import annotations

import numpy as np

# Hover jitter of PX4 SIH LOCAL_POSITION_NED (std of 4 s at 30 Hz, default parameters), N, E, D.
POS_SIGMA_M = np.array([0.02, 0.02, 0.04])
VEL_SIGMA_MPS = np.array([0.03, 0.03, 0.04])
POS_TAU_S = 1.0
VEL_TAU_S = 0.3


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
            self.pos = POS_SIGMA_M * self.rng.standard_normal((n, 3))
            self.vel = VEL_SIGMA_MPS * self.rng.standard_normal((n, 3))
            self._started = True
            return
        for state, sigma, tau in ((self.pos, POS_SIGMA_M, POS_TAU_S), (self.vel, VEL_SIGMA_MPS, VEL_TAU_S)):
            a = np.exp(-dt_s / tau)
            state *= a
            state += np.sqrt(1.0 - a * a) * sigma * self.rng.standard_normal((n, 3))

    def apply(self, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not np.any(self.scale):
            return pos_ned_m, vel_ned_mps
        k = self.scale[:, None]
        return pos_ned_m + k * self.pos, vel_ned_mps + k * self.vel
