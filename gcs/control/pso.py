"""Particle-swarm choice of each UAV's velocity (paper eq 1-2 and 14), vectorised.

At every control step each UAV gets the velocity v* that minimises its predicted formation
error, within the eq 18 limits. A particle is a candidate v*; the cost of a candidate is

  J = sum_k h ||p_k - slot_k||^2  (k = 1..H, the paper's 7 steps of 0.2 s)  +  tail

in m^2 s: the formation error integrated over the horizon, then over the rest of the join.

- p_k is predicted with the chain's own response to v* (the velocity-tracking part of the
  consensus law, jerk and acceleration limited and projected like the chain itself), from the
  chain's current velocity, acceleration and jerk. A point-mass model that reaches v* at the
  acceleration limit at once brakes too late for a jerk-limited chain and overshoots.
- The tail is the error still to come after the horizon along the fastest straight-line
  continuation: accelerate to the largest relative speed the velocity set allows in that
  direction, cruise, brake (jerk-aware braking distance). A 1.4 s horizon alone cannot see
  that a slot 80 m away takes 14 s, nor weigh an along-track error it leaves for later
  (relative speed along the track is only 2.5 m/s either way). Velocity across the line to
  the slot costs the time to brake it, spent at the current error.

Particles of all UAVs move together as one (n, P, 2) array, with eq 14's update:
a <- w a + c1 r1 (pbest - v) + c2 r2 (gbest - v); v <- v + a.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .consensus import Limits, project_velocity
from .errors import ControlError
from .geometry import clip_norm


@dataclass(frozen=True)
class PsoSettings:
    particles: int = 24
    iterations: int = 15
    inertia: float = 0.6  # w_a
    c_personal: float = 1.5  # c1
    c_global: float = 1.5  # c2
    horizon_steps: int = 7
    step_s: float = 0.2
    substeps: int = 4  # prediction substeps per step (the chain is stiff in jerk)
    # The chain's response to v*: u = -kv (v - v*) - ka a - kj j (the velocity-tracking terms of
    # the consensus law; ConsensusFormation.velocity_response() gives them for its gains).
    response_gains: tuple[float, float, float] = (32.0, 24.0, 8.0)
    neighbour_weight: float = 0.0  # weight of the relative-position (consensus) error
    tail_weight: float = 1.0


@dataclass(frozen=True)
class PsoResult:
    velocity_mps: np.ndarray  # (n, 2) chosen horizontal velocities
    cost: np.ndarray  # (n,) best cost per UAV
    iterations: int
    evaluations: int


def _project(v: np.ndarray, limits: Limits, heading_rad: float) -> np.ndarray:
    return project_velocity(v, limits, heading_rad)


def _drop_outward(x: np.ndarray, unit: np.ndarray, mask: np.ndarray) -> np.ndarray:
    outward = np.maximum(np.sum(x * unit, axis=-1, keepdims=True), 0.0)
    return np.where(mask[..., None], x - outward * unit, x)


def max_relative_speed(direction: np.ndarray, leader_vel: np.ndarray, limits: Limits, heading_rad: float
                       ) -> np.ndarray:
    """Largest r with leader_vel + r * direction in the eq 18 velocity set; direction (..., 2) unit vectors."""
    lv = np.asarray(leader_vel, dtype=float)[:2]
    b = direction @ lv
    disc = b * b - lv @ lv + limits.speed_max_mps ** 2
    r = -b + np.sqrt(np.maximum(disc, 0.0))
    if limits.along_track_min_mps is not None:
        e = np.array([math.cos(heading_rad), math.sin(heading_rad)])
        ue = direction @ e
        room = lv @ e - limits.along_track_min_mps
        r = np.where(ue < -1e-9, np.minimum(r, room / np.maximum(-ue, 1e-9)), r)
    return np.maximum(r, 0.0)


def braking_distance_m(speed: np.ndarray, acc: float, jerk: float) -> np.ndarray:
    """Distance to stop from `speed` at deceleration `acc`, reached at `jerk`: v^2/(2a) + v a/(2j)."""
    return speed * speed / (2 * acc) + speed * acc / (2 * jerk)


def tail_cost(to_go: np.ndarray, rel_vel: np.ndarray, leader_vel: np.ndarray, limits: Limits, heading_rad: float
              ) -> np.ndarray:
    """Integrated squared error (m^2 s) of the fastest straight-line join from a state.

    to_go (..., 2): slot minus position; rel_vel (..., 2): velocity minus the leader's.
    Phases: reach the peak speed, cruise at the largest relative speed in the direction of the
    slot, brake; each phase integrates D^2 at its average speed. Across-line velocity costs
    the time to brake it, spent at the current distance.
    """
    a, j = limits.horizontal_acc_max_mps2, limits.jerk_max_mps3
    dist = np.linalg.norm(to_go, axis=-1)
    u = to_go / np.maximum(dist, 1e-9)[..., None]
    r = np.maximum(max_relative_speed(u, leader_vel, limits, heading_rad), 0.1)
    s0 = np.sum(rel_vel * u, axis=-1)
    perp = np.linalg.norm(rel_vel - s0[..., None] * u, axis=-1)
    # Peak speed of a speed change then a brake within dist: (v^2 - s0^2)/(2a) + v^2/(2a) + v a/(2j) = dist.
    lag = a / (2 * j)
    v_peak = (-lag + np.sqrt(lag * lag + 4 / a * (dist + s0 * s0 / (2 * a)))) * a / 2
    overshoot = braking_distance_m(np.maximum(s0, 0.0), a, j) > dist
    v_p = np.clip(v_peak, 0.05, r)
    d1 = dist - (v_p * v_p - s0 * s0) / (2 * a)  # where the speed change ends (signed)
    d2 = np.clip(braking_distance_m(v_p, a, j), 0.0, np.maximum(d1, 0.0))  # where braking starts
    t1 = np.abs(v_p - s0) / a
    join = t1 * 0.5 * (dist * dist + d1 * d1) + np.maximum(d1 ** 3 - d2 ** 3, 0.0) / (3 * v_p) + d2 ** 3 / (2.5 * v_p)
    # Overshoot: brake through the slot, then come back from the rest point.
    s_pos = np.maximum(s0, 1e-3)
    over = np.maximum(braking_distance_m(s_pos, a, j) - dist, 0.0)
    t_back = 2 * np.sqrt(over / a)
    overshoot_cost = (s_pos / a) * 0.5 * (dist * dist + over * over) + 0.4 * over * over * t_back
    return np.where(overshoot, overshoot_cost, join) + (perp / a) * dist * dist


class VelocityPso:
    def __init__(self, limits: Limits | None = None, settings: PsoSettings | None = None):
        self.limits = limits or Limits()
        self.settings = settings or PsoSettings()
        st = self.settings
        if st.particles < 4 or st.iterations < 1 or st.horizon_steps < 1 or st.substeps < 1:
            raise ControlError("PSO needs >= 4 particles, >= 1 iteration, a horizon of >= 1 step and >= 1 substep")
        if st.step_s <= 0 or min(st.response_gains) <= 0:
            raise ControlError("PSO step and response gains must be positive")

    def predict(self, cand: np.ndarray, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, jerk: np.ndarray,
                heading_rad: float) -> tuple[np.ndarray, np.ndarray]:
        """Chain positions at each step (n, P, H, 2) and the final velocity (n, P, 2) for candidates (n, P, 2)."""
        st, lim = self.settings, self.limits
        kv, ka, kj = st.response_gains
        h = st.step_s / st.substeps
        a_max, j_max = lim.horizontal_acc_max_mps2, lim.jerk_max_mps3
        shape = cand.shape
        p = np.broadcast_to(pos[:, None, :], shape).copy()
        v = np.broadcast_to(vel[:, None, :], shape).copy()
        a = np.broadcast_to(acc[:, None, :], shape).copy()
        jk = np.broadcast_to(jerk[:, None, :], shape).copy()
        out = np.empty(shape[:2] + (st.horizon_steps, 2))
        for k in range(st.horizon_steps * st.substeps):
            jk = clip_norm(jk + h * (-kv * (v - cand) - ka * a - kj * jk), j_max)
            a = a + h * jk
            a_norm = np.linalg.norm(a, axis=-1, keepdims=True)
            at_limit = a_norm[..., 0] >= a_max
            jk = _drop_outward(jk, a / np.maximum(a_norm, 1e-12), at_limit)
            a = clip_norm(a, a_max)
            v_new = v + h * a
            v_proj = _project(v_new, lim, heading_rad)
            push = v_new - v_proj
            push_norm = np.linalg.norm(push, axis=-1, keepdims=True)
            moved = push_norm[..., 0] > 1e-12
            unit = push / np.maximum(push_norm, 1e-12)
            a = _drop_outward(a, unit, moved)
            jk = _drop_outward(jk, unit, moved)
            p = p + h * v_proj
            v = v_proj
            if (k + 1) % st.substeps == 0:
                out[:, :, (k + 1) // st.substeps - 1] = p
        return out, v

    def cost(self, cand: np.ndarray, pos: np.ndarray, vel: np.ndarray, slot_traj: np.ndarray, leader_vel: np.ndarray,
             neighbour_traj: np.ndarray | None, adjacency: np.ndarray | None, rel: np.ndarray | None,
             acc: np.ndarray | None = None, jerk: np.ndarray | None = None, heading_rad: float | None = None
             ) -> np.ndarray:
        """Cost of candidates cand (n, P, 2) -> (n, P)."""
        st = self.settings
        zeros = np.zeros_like(vel)
        heading = math.atan2(leader_vel[1], leader_vel[0]) if heading_rad is None else heading_rad
        traj, v_end = self.predict(cand, pos, vel, zeros if acc is None else acc, zeros if jerk is None else jerk,
                                   heading)
        err = traj - slot_traj[:, None, 1:, :]
        total = st.step_s * np.sum(err * err, axis=(-1, -2))
        if neighbour_traj is not None and adjacency is not None and rel is not None and st.neighbour_weight > 0:
            # sum_j a_ij || (p_i - p_j) - R_ij ||^2 against the neighbours' nominal paths
            d = traj[:, None] - neighbour_traj[None, :, None, 1:, :] - rel[:, :, None, None, :]
            total += st.step_s * st.neighbour_weight * np.einsum("ij,ijp->ip", adjacency, np.sum(d * d, axis=(-1, -2)))
        if st.tail_weight > 0:
            to_go = slot_traj[:, None, -1, :] - traj[:, :, -1, :]
            total += st.tail_weight * tail_cost(to_go, v_end - leader_vel[None, None, :], leader_vel, self.limits,
                                                heading)
        return total

    def solve(self, pos_m: np.ndarray, vel_mps: np.ndarray, slot_traj_m: np.ndarray, leader_vel_mps: np.ndarray,
              heading_rad: float, rng: np.random.Generator, adjacency: np.ndarray | None = None,
              rel_m: np.ndarray | None = None, warm_start_mps: np.ndarray | None = None,
              acc_mps2: np.ndarray | None = None, jerk_mps3: np.ndarray | None = None) -> PsoResult:
        """pos, vel (n, 2 or 3); slot_traj (n, H+1, 2): each slot now and at every horizon step.

        acc, jerk: the chain's current acceleration and jerk (zero if not given).
        """
        st = self.settings
        pos = np.asarray(pos_m, dtype=float)[:, :2]
        vel = np.asarray(vel_mps, dtype=float)[:, :2]
        slot_traj = np.asarray(slot_traj_m, dtype=float)[..., :2]
        n = pos.shape[0]
        if vel.shape != (n, 2):
            raise ControlError(f"vel_mps must match pos_m: {n} rows, got {vel.shape}")
        if slot_traj.shape != (n, st.horizon_steps + 1, 2):
            raise ControlError(f"slot_traj must be (n, {st.horizon_steps + 1}, 2), got {slot_traj.shape}")
        acc = np.zeros((n, 2)) if acc_mps2 is None else np.asarray(acc_mps2, dtype=float)[:, :2]
        jerk = np.zeros((n, 2)) if jerk_mps3 is None else np.asarray(jerk_mps3, dtype=float)[:, :2]
        lv = np.asarray(leader_vel_mps, dtype=float)[:2]
        neighbour_traj = None
        if adjacency is not None and rel_m is not None:
            # Neighbours' nominal paths: constant velocity from where they are.
            steps = np.arange(st.horizon_steps + 1) * st.step_s
            neighbour_traj = pos[:, None, :] + vel[:, None, :] * steps[None, :, None]
            rel_m = np.asarray(rel_m, dtype=float)[..., :2]
        vmax = self.limits.speed_max_mps
        # Seeds: hold, the formation velocity, the fastest straight line to the slot; the rest random.
        to_slot = slot_traj[:, -1] - pos
        unit = to_slot / np.maximum(np.linalg.norm(to_slot, axis=1, keepdims=True), 1e-9)
        dash = lv + unit * max_relative_speed(unit, lv, self.limits, heading_rad)[:, None]
        x = rng.uniform(-vmax, vmax, size=(n, st.particles, 2))
        x[:, 0] = vel
        x[:, 1] = lv
        x[:, 2] = dash
        if warm_start_mps is not None:
            # Last step's optimum: keeps the choice consistent from one step to the next.
            x[:, 3] = np.asarray(warm_start_mps, dtype=float)[:, :2]
        x = _project(x, self.limits, heading_rad)
        a = np.zeros_like(x)
        args = (pos, vel, slot_traj, lv, neighbour_traj, adjacency, rel_m, acc, jerk, heading_rad)
        f = self.cost(x, *args)
        pbest, pbest_f = x.copy(), f.copy()
        g_idx = np.argmin(f, axis=1)
        gbest = x[np.arange(n), g_idx]
        gbest_f = f[np.arange(n), g_idx]
        for _ in range(st.iterations):
            r1 = rng.random(x.shape[:2] + (1,))
            r2 = rng.random(x.shape[:2] + (1,))
            a = st.inertia * a + st.c_personal * r1 * (pbest - x) + st.c_global * r2 * (gbest[:, None] - x)
            x = _project(x + a, self.limits, heading_rad)
            f = self.cost(x, *args)
            better = f < pbest_f
            pbest[better] = x[better]
            pbest_f[better] = f[better]
            g_idx = np.argmin(pbest_f, axis=1)
            gbest = pbest[np.arange(n), g_idx]
            gbest_f = pbest_f[np.arange(n), g_idx]
        return PsoResult(gbest, gbest_f, st.iterations, st.particles * (st.iterations + 1))
