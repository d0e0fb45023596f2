"""The DCBF-MPC's configuration, its inputs and outputs, and the double integrator it plans with
(x = [p, v], u = a; see gcs.control.mpc for the problem)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from .barrier import FloatArray, IntArray, PredictedObstacles
from .errors import ControlError
from .geometry import clip_norm
from .qp import BACKENDS
from .safety import BoolArray

# The MPC's QP backends: gcs.control.qp's general solvers, and "ipm", written for this QP's
# structure (gcs.control.mpc_ipm; it solves a whole batch in one compiled call).
MPC_BACKENDS = (*BACKENDS, "ipm")


@dataclass(frozen=True)
class MpcConfig:
    dt_s: float = 0.2
    horizon: int = 10
    a_max_mps2: float | FloatArray = 3.0  # horizontal norm limit; (d,) in 3-D: [.., .., vertical]
    v_max_mps: float | FloatArray = 5.0
    cruise_speed_mps: float | None = None  # carrot speed; None: the horizontal v_max
    gamma: float = 0.3  # D-CBF decay (eq 33), 0 < gamma <= 1
    alpha: float = 0.05  # CLF decay per step, 0 < alpha <= 1
    w_track: float = 1.0  # per m^2 of distance to the reference
    w_terminal: float = 4.0
    w_vel: float = 0.1  # per (m/s)^2 of difference to the reference velocity
    w_u: float = 0.02
    w_du: float = 0.05  # per (m/s^2)^2 of input change between steps
    w_u_tilde: float = 0.2  # first input against the one being applied (eq 35's u~)
    c_theta: float = 1.0
    c_omega: float = 10.0
    slack_linear: float = 1e3  # per metre of h
    slack_quadratic: float = 1e2
    pair_margin_m: float = 0.2  # UAV-UAV clearance beyond both radii
    backoff_m: float = 0.02  # D-CBF rows tightened by this so solver tolerance cannot eat the margin
    slots: int = 8  # K: D-CBF rows per UAV per step
    polygon_sides: int = 8
    sqp_iterations: int = 2
    sqp_tol_m: float = 0.3
    retry_slack_m: float | None = 0.01  # plans needing more slack are re-tried from other guesses
    per_uav_solves: bool = False  # one small QP per UAV (on one persistent solver) instead of one block;
    # ipm always solves each UAV's QP on its own (a batch in one compiled call)
    qp_backend: str = "osqp"  # one of MPC_BACKENDS: osqp, daqp, piqp or ipm (see bench qp)
    qp_rescue_backend: str | None = None  # re-solves a QP qp_backend did not converge on (its own settings)
    osqp_settings: Mapping[str, Any] = field(default_factory=dict)  # on top of mpc_solver's, for osqp
    qp_settings: Mapping[str, Any] = field(default_factory=dict)  # likewise, for the other backends

    def __post_init__(self) -> None:
        if not (self.dt_s > 0 and np.isfinite(self.dt_s)) or self.horizon < 1:
            raise ControlError("need dt_s > 0 and horizon >= 1")
        if not 0 < self.gamma <= 1 or not 0 < self.alpha <= 1:
            raise ControlError("need 0 < gamma <= 1 and 0 < alpha <= 1")
        weights = (self.w_track, self.w_terminal, self.w_vel, self.w_u, self.w_du, self.w_u_tilde,
                   self.pair_margin_m, self.backoff_m, self.sqp_tol_m)
        if min(weights) < 0 or self.c_theta <= 0 or self.c_omega <= 0 or self.w_u + self.w_du <= 0:
            raise ControlError("weights and margins must be >= 0; c_theta, c_omega and w_u + w_du > 0")
        if self.slack_linear <= 0 or self.slack_quadratic <= 0:
            raise ControlError("slack weights must be > 0")
        if self.sqp_iterations < 1 or self.slots < 1 or self.polygon_sides < 4:
            raise ControlError("need sqp_iterations >= 1, slots >= 1 and polygon_sides >= 4")
        if self.cruise_speed_mps is not None and not self.cruise_speed_mps > 0:
            raise ControlError("cruise_speed_mps must be > 0")
        if self.qp_backend not in MPC_BACKENDS:
            raise ControlError(f"qp_backend must be one of {', '.join(MPC_BACKENDS)}, got {self.qp_backend!r}")
        if self.qp_rescue_backend is not None and self.qp_rescue_backend not in BACKENDS:
            raise ControlError(f"qp_rescue_backend must be None or one of {', '.join(BACKENDS)}")

    @property
    def backend_settings(self) -> Mapping[str, Any]:
        return self.osqp_settings if self.qp_backend == "osqp" else self.qp_settings

    def limits(self, d: int) -> tuple[FloatArray, FloatArray]:
        """(d,) acceleration and speed limits: entries 0-1 are the horizontal norm limit (their
        minimum), entry 2 the vertical box."""
        try:
            a = np.broadcast_to(np.asarray(self.a_max_mps2, dtype=float), (d,)).copy()
            v = np.broadcast_to(np.asarray(self.v_max_mps, dtype=float), (d,)).copy()
        except ValueError:
            raise ControlError(f"a_max_mps2 and v_max_mps must be scalars or ({d},)") from None
        if np.any(a <= 0) or np.any(v <= 0) or not (np.all(np.isfinite(a)) and np.all(np.isfinite(v))):
            raise ControlError("a_max_mps2 and v_max_mps must be finite and > 0")
        a[:2], v[:2] = a[:2].min(), v[:2].min()
        return a, v


@dataclass(frozen=True)
class Traffic:
    """Other UAVs' published plans: positions at t + k dt, k = 0..K (K >= horizon)."""

    pos_m: FloatArray  # (M, K+1, d)
    radius_m: FloatArray  # (M,)
    owner: IntArray  # (M,) which UAV of the problem published it (it ignores itself), -1 external

    def __post_init__(self) -> None:
        pos = np.asarray(self.pos_m, dtype=float)
        if pos.ndim != 3 or not np.all(np.isfinite(pos)):
            raise ControlError(f"traffic pos_m must be finite (M, K+1, d), got {pos.shape}")
        rad = np.broadcast_to(np.asarray(self.radius_m, dtype=float), pos.shape[:1]).copy()
        own = np.broadcast_to(np.asarray(self.owner, dtype=np.int64), pos.shape[:1]).copy()
        if np.any(rad < 0):
            raise ControlError("traffic radius_m must be >= 0")
        object.__setattr__(self, "pos_m", pos)
        object.__setattr__(self, "radius_m", rad)
        object.__setattr__(self, "owner", own)

    @classmethod
    def empty(cls, steps: int, dim: int) -> Traffic:
        return cls(np.zeros((0, steps + 1, dim)), np.zeros(0), np.zeros(0, dtype=np.int64))


@dataclass(frozen=True)
class MpcResult:
    success: bool  # every UAV got an optimised plan
    status: str
    iterations: int  # OSQP iterations, summed over the QPs solved
    solve_time_s: float  # OSQP run_time, summed
    sqp_iterations: int  # QP solves (a second one only for UAVs whose plan moved far)
    fallback: BoolArray  # (n,) UAVs given a braking plan instead
    pos_m: FloatArray  # (n, H+1, d) planned positions (exact rollout of u)
    vel_mps: FloatArray  # (n, H+1, d)
    u_mps2: FloatArray  # (n, H, d)
    theta: FloatArray  # (n, H) CLF relaxation used (normalised V)
    omega_min: FloatArray  # (n,) smallest D-CBF rounding factor (1 = unrelaxed), 1 without rows
    min_h_m: FloatArray  # (n,) smallest TRUE h along the plan (k = 1..H) over its slots, inf without
    slack_max_m: FloatArray  # (n,) largest D-CBF slack used (0: no row relaxed)
    dual: FloatArray | None = None  # (n, m) OSQP duals of each UAV's block (a warm start for later)


def rollout(pos_m: FloatArray, vel_mps: FloatArray, u_mps2: FloatArray, dt_s: float) -> tuple[FloatArray, FloatArray]:
    """Exact double-integrator rollout of (n, H, d) inputs: (n, H+1, d) positions and velocities."""
    n, h, d = u_mps2.shape
    pos, vel = np.empty((n, h + 1, d)), np.empty((n, h + 1, d))
    pos[:, 0], vel[:, 0] = pos_m, vel_mps
    for k in range(h):
        pos[:, k + 1] = pos[:, k] + vel[:, k] * dt_s + 0.5 * dt_s**2 * u_mps2[:, k]
        vel[:, k + 1] = vel[:, k] + dt_s * u_mps2[:, k]
    return pos, vel


def brake_plan(vel_mps: FloatArray, a_max_mps2: FloatArray, horizon: int, dt_s: float) -> FloatArray:
    """(n, H, d) inputs that bring each UAV to rest as fast as the limits allow (horizontal norm)."""
    u = np.empty((vel_mps.shape[0], horizon, vel_mps.shape[1]))
    v = vel_mps.copy()
    a_max = np.asarray(a_max_mps2, dtype=float)
    for k in range(horizon):
        want = -v / dt_s
        u[:, k] = np.clip(want, -a_max, a_max)
        u[:, k, :2] = clip_norm(want[:, :2], float(a_max[0]))
        v = v + dt_s * u[:, k]
    return u


def reach_m(config: MpcConfig, vel: FloatArray, d: int) -> FloatArray:
    """Bound on how far a UAV can get from where it is within one horizon."""
    a_max, v_max = config.limits(d)
    vbar = np.maximum(np.linalg.norm(vel, axis=1), np.linalg.norm(v_max))
    return config.horizon * config.dt_s * (vbar + 0.5 * config.dt_s * np.linalg.norm(a_max))


@dataclass(frozen=True)
class PlanProblem:
    """One solve's data: per-UAV rows (the first axis of every array but the shared limits,
    obstacles and traffic), as the SQP linearises and the QP layout fills them in."""

    pos: FloatArray  # (n, d) start state
    vel: FloatArray  # (n, d)
    goal: FloatArray  # (n, d)
    rad: FloatArray  # (n,)
    u_prev: FloatArray  # (n, d) input being applied (eq 35's u~)
    ref: FloatArray  # (n, H+1, d) reference positions
    ref_vel: FloatArray  # (n, H+1, d)
    slot_obs: IntArray  # (n, K) obstacle of each D-CBF slot, -1: none
    slot_trf: IntArray  # (n, K) traffic entry of each slot, -1: none
    active: BoolArray  # (n, K) slots in use
    a_max: FloatArray  # (d,) shared limits, see MpcConfig.limits
    v_max: FloatArray
    obs_at: PredictedObstacles  # the obstacles predicted at t + k dt, k = 0..H
    traffic: Traffic

    @property
    def count(self) -> int:
        return int(self.pos.shape[0])

    def take(self, idx: IntArray) -> PlanProblem:
        """The problem of UAVs idx (repeats allowed: several guesses of one UAV side by side)."""
        rows = {name: getattr(self, name)[idx] for name in _PER_UAV}
        return replace(self, **rows)


_PER_UAV = ("pos", "vel", "goal", "rad", "u_prev", "ref", "ref_vel", "slot_obs", "slot_trf", "active")
