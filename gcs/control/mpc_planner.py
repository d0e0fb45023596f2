"""DcbfMpc: the DCBF-MPC plans of n UAVs in one call (see gcs.control.mpc for the problem): the
reference, slot selection, an SQP over the linearised QPs, re-tries from other guesses, and the
braking fallback."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .barrier import FloatArray, IntArray, Obstacles, PredictedObstacles
from .errors import ControlError
from .geometry import clip_norm
from .mpc_layout import QpLayout, cost_matrix, primal_guess, qp_values
from .mpc_model import MpcConfig, MpcResult, PlanProblem, Traffic, brake_plan, rollout
from .mpc_slots import select_slots, slot_barriers
from .mpc_solver import MpcQpSolver, QpObserver
from .safety import BoolArray


@dataclass
class _SqpOutcome:
    """What the SQP gives each UAV row (arrays) and what it cost (the QP solves it ran)."""

    u: FloatArray  # (n, H, d) inputs
    theta: FloatArray  # (n, H)
    omega_min: FloatArray  # (n,)
    slack: FloatArray  # (n,)
    fallback: BoolArray  # (n,) no usable first QP: brake
    dual: FloatArray  # (n, m)
    iterations: int = 0
    solve_time_s: float = 0.0
    qp_solves: int = 0
    statuses: set[str] = field(default_factory=set)

    def absorb_cost(self, other: _SqpOutcome) -> None:
        self.iterations += other.iterations
        self.solve_time_s += other.solve_time_s
        self.qp_solves += other.qp_solves
        self.statuses |= other.statuses


class DcbfMpc:
    """DCBF-MPC for n UAVs solved as one block-diagonal QP (n = 1 for a single UAV), or one QP
    per UAV (config.per_uav_solves). Solvers are kept per batch-size bucket; the pattern of a
    bucket never changes, so after its first setup every solve is update() + warm start + solve().
    `observer` (optional) sees every QP solved, e.g. to record a corpus of them."""

    def __init__(self, config: MpcConfig, observer: QpObserver | None = None) -> None:
        self.config = config
        self._layouts: dict[int, QpLayout] = {}
        self._qp = MpcQpSolver(lambda lay: cost_matrix(config, lay), config.qp_backend, config.backend_settings,
                               config.per_uav_solves, observer, config.qp_rescue_backend)
        self.solve_count = 0  # calls of solve()
        self._obs_cache: tuple[Obstacles, tuple[float, float, float], PredictedObstacles] | None = None
        self.retries = 0  # UAV plans re-tried from other guesses because they needed slack
        self.retries_improved = 0

    @property
    def qp_count(self) -> int:
        """QP solves."""
        return self._qp.qp_count

    @property
    def setup_count(self) -> int:
        """Solver setups (one per batch bucket and dimension)."""
        return self._qp.setup_count

    def _layout(self, d: int) -> QpLayout:
        if d not in self._layouts:
            cfg = self.config
            self._layouts[d] = QpLayout(cfg.horizon, d, cfg.slots, cfg.polygon_sides)
        return self._layouts[d]

    def predicted_obstacles(self, obs: Obstacles) -> PredictedObstacles:
        """The obstacles at t + k dt, k = 0..H; reused while the same obstacles come back (the
        trigger and the waves of one control step)."""
        stamp = (float(obs.pos_m.sum()), float(obs.vel_mps.sum()), float(obs.radius_m.sum()))
        if self._obs_cache is not None and self._obs_cache[0] is obs and self._obs_cache[1] == stamp:
            return self._obs_cache[2]
        obs_at = PredictedObstacles.of(obs, self.config.dt_s, self.config.horizon + 1)
        self._obs_cache = (obs, stamp, obs_at)
        return obs_at

    def solve(self, pos_m: FloatArray, vel_mps: FloatArray, goal_m: FloatArray, radius_m: float | FloatArray,
              *, obstacles: Obstacles | None = None, traffic: Traffic | None = None,
              u_prev_mps2: FloatArray | None = None, ref_pos_m: FloatArray | None = None,
              guess_pos_m: FloatArray | None = None, guess_u_mps2: FloatArray | None = None,
              warm_dual: FloatArray | None = None) -> MpcResult:
        """Plans for n UAVs. guess_pos_m (n, H+1, d): where to linearise (default: constant
        velocity); guess_u_mps2 (n, H, d) and warm_dual (n, m): QP warm start (a previous plan
        and its duals), optional. ref_pos_m (n, H+1, d): the reference (default: the carrot)."""
        cfg, hor = self.config, self.config.horizon
        pos = np.atleast_2d(np.asarray(pos_m, dtype=float))
        n, d = pos.shape
        if d not in (2, 3):
            raise ControlError(f"pos_m must be (n, 2) or (n, 3), got {pos.shape}")
        vel = np.asarray(vel_mps, dtype=float).reshape(n, d)
        goal = np.broadcast_to(np.asarray(goal_m, dtype=float), (n, d)).copy()
        rad = np.broadcast_to(np.asarray(radius_m, dtype=float), (n,)).copy()
        u_prev = np.zeros((n, d)) if u_prev_mps2 is None else np.asarray(u_prev_mps2, dtype=float).reshape(n, d)
        for name, arr in (("pos", pos), ("vel", vel), ("goal", goal), ("u_prev", u_prev)):
            if not np.all(np.isfinite(arr)):
                raise ControlError(f"{name} must be finite")
        if np.any(rad < 0) or not np.all(np.isfinite(rad)):
            raise ControlError("radius_m must be finite and >= 0")
        a_max, v_max = cfg.limits(d)
        ref, ref_vel = self._reference(pos, vel, goal, a_max, v_max, ref_pos_m)
        obs = Obstacles.empty(d) if obstacles is None else obstacles
        trf = Traffic.empty(hor, d) if traffic is None else traffic
        if obs.dim != d or trf.pos_m.shape[2] != d or trf.pos_m.shape[1] < hor + 1:
            raise ControlError("obstacles/traffic dimension or traffic plan length does not match")
        if guess_pos_m is None:
            guess = pos[:, None] + np.arange(hor + 1)[None, :, None] * cfg.dt_s * vel[:, None]
        else:
            guess = np.array(np.broadcast_to(guess_pos_m, (n, hor + 1, d)), dtype=float)
            guess[:, 0] = pos
        self.solve_count += 1
        obs_at = self.predicted_obstacles(obs)
        slot_obs, slot_trf, active = select_slots(cfg, pos, vel, rad, guess, obs_at, trf)
        prob = PlanProblem(pos, vel, goal, rad, u_prev, ref, ref_vel, slot_obs, slot_trf, active, a_max, v_max,
                           obs_at, trf)
        lay = self._layout(d)
        # Warm start: the guess plan (inputs, their rollout), omega 1, no slack; duals if given.
        u0 = np.zeros((n, hor, d)) if guess_u_mps2 is None else np.asarray(guess_u_mps2, dtype=float).reshape(
            n, hor, d)
        x0 = primal_guess(lay, cfg.dt_s, vel, u0)
        y0 = np.zeros((n, lay.m)) if warm_dual is None or warm_dual.shape != (n, lay.m) else warm_dual
        out = self._sqp(lay, prob, guess, x0, y0)
        retry = np.flatnonzero((out.slack > cfg.retry_slack_m) & ~out.fallback) if cfg.retry_slack_m is not None else []
        if len(retry):
            self._retry(lay, prob, out, retry)
        if out.fallback.any():
            out.u[out.fallback] = brake_plan(vel[out.fallback], a_max, hor, cfg.dt_s)
        p_fin, v_fin = rollout(pos, vel, out.u, cfg.dt_s)
        h_fin, _ = slot_barriers(cfg, prob, p_fin)
        min_h = np.where(active[:, :, None], h_fin[:, :, 1:], np.inf).min(axis=(1, 2))
        statuses = out.statuses
        status = "solved" if statuses <= {"solved"} else "solved (" + ", ".join(sorted(statuses)) + ")"
        if out.fallback.any():
            status = (f"brake_fallback for {np.flatnonzero(out.fallback).tolist()} "
                      f"({cfg.qp_backend}: {', '.join(sorted(statuses))})")
        return MpcResult(success=not out.fallback.any(), status=status, iterations=out.iterations,
                         solve_time_s=out.solve_time_s, sqp_iterations=out.qp_solves, fallback=out.fallback,
                         pos_m=p_fin, vel_mps=v_fin, u_mps2=out.u, theta=out.theta, omega_min=out.omega_min,
                         min_h_m=min_h, slack_max_m=out.slack, dual=out.dual)

    # -- pieces ----------------------------------------------------------------------------------
    def _retry(self, lay: QpLayout, prob: PlanProblem, out: _SqpOutcome, retry: IntArray) -> None:
        """A plan that needs slack may only reflect where it was linearised: re-plan those UAVs
        from other guesses (brake; swerve left; swerve right) side by side in one QP and keep
        whichever needs the least slack (out is updated in place)."""
        cfg, hor, d = self.config, self.config.horizon, lay.d
        pos, vel = prob.pos, prob.vel
        alts = self._alternative_inputs(vel[retry], prob.goal[retry] - pos[retry], prob.a_max)
        g_n = len(alts)
        rep = np.repeat(retry, g_n)
        u_alt = np.concatenate([a[:, None] for a in alts], axis=1).reshape(-1, hor, d)
        p_alt, _ = rollout(pos[rep], vel[rep], u_alt, cfg.dt_s)
        x_alt = primal_guess(lay, cfg.dt_s, vel[rep], u_alt)
        alt = self._sqp(lay, prob.take(rep), p_alt, x_alt, np.zeros((rep.size, lay.m)))
        out.absorb_cost(alt)
        alt_slack = np.where(alt.fallback, np.inf, alt.slack).reshape(retry.size, g_n)
        best = np.argmin(alt_slack, axis=1)
        pick = alt_slack[np.arange(retry.size), best] < out.slack[retry] - 1e-3
        src = (np.arange(retry.size) * g_n + best)[pick]
        alt.slack = alt_slack.reshape(-1)
        for name in ("u", "theta", "omega_min", "slack", "dual"):
            getattr(out, name)[retry[pick]] = getattr(alt, name)[src]
        self.retries += int(retry.size)
        self.retries_improved += int(pick.sum())

    def _sqp(self, lay: QpLayout, prob: PlanProblem, guess: FloatArray, x0: FloatArray,
             y0: FloatArray) -> _SqpOutcome:
        """Linearise along the guess, solve, and re-linearise at the new plan those UAVs whose
        plan moved far or needed slack (x0, y0: the warm start, updated in place)."""
        cfg, hor = self.config, self.config.horizon
        n, d = prob.pos.shape
        a_max = prob.a_max
        out = _SqpOutcome(u=np.zeros((n, hor, d)), theta=np.zeros((n, hor)), omega_min=np.ones(n),
                          slack=np.zeros(n), fallback=np.zeros(n, dtype=bool), dual=np.zeros((n, lay.m)))
        todo = np.arange(n)
        pbar = guess
        for it in range(cfg.sqp_iterations):
            if todo.size == 0:
                break
            part = prob.take(todo)
            h, g = slot_barriers(cfg, part, pbar[todo], linearise=True)
            q, lo, hi, a_vals = qp_values(cfg, lay, part, pbar[todo], h, g)
            ans = self._qp.solve(lay, q, lo, hi, a_vals, x0[todo], y0[todo])
            out.iterations += ans.iterations
            out.solve_time_s += ans.solve_time_s
            out.qp_solves += 1
            out.statuses.add(ans.status)
            x, y, good = ans.x, ans.y, ans.usable
            u = x[:, lay.ucol]
            u[:, :, :2] = clip_norm(u[:, :, :2], float(a_max[0]))
            if d == 3:
                u[:, :, 2] = np.clip(u[:, :, 2], -a_max[2], a_max[2])
            p_new, _ = rollout(part.pos, part.vel, u, cfg.dt_s)
            out.u[todo[good]] = u[good]
            out.theta[todo[good]] = np.maximum(x[good][:, lay.tcol], 0.0)
            w = x[:, lay.wcol]
            out.omega_min[todo[good]] = np.clip(np.where(part.active[:, None, :], w, 1.0).min(axis=(1, 2)),
                                                0.0, 1.0)[good]
            s_now = np.maximum(x[:, lay.scol], 0.0).max(axis=1)
            out.slack[todo[good]] = s_now[good]
            out.dual[todo[good]] = y[good]
            if it == 0:  # a failed re-linearised QP keeps the first plan
                out.fallback[todo] = ~good
            moved = np.abs(p_new - pbar[todo]).max(axis=(1, 2))
            again = good & ((moved > cfg.sqp_tol_m) | (s_now > 0.01))
            pbar = pbar.copy()
            pbar[todo[good]] = p_new[good]
            x0[todo[good]] = x[good]
            y0[todo[good]] = y[good]
            todo = todo[again]
        return out

    def _alternative_inputs(self, vel: FloatArray, to_goal: FloatArray, a_max: FloatArray) -> list[FloatArray]:
        """(n, H, d) input guesses for a re-plan: brake, swerve left, swerve right (full lateral
        acceleration across the direction of motion, or of the goal when hovering)."""
        hor, d = self.config.horizon, vel.shape[1]
        brake = brake_plan(vel, a_max, hor, self.config.dt_s)
        way = np.where(np.linalg.norm(vel[:, :2], axis=1, keepdims=True) > 0.5, vel[:, :2], to_goal[:, :2])
        way = way / np.maximum(np.linalg.norm(way, axis=1, keepdims=True), 1e-9)
        left = np.zeros((vel.shape[0], hor, d))
        left[:, :, 0], left[:, :, 1] = -way[:, None, 1], way[:, None, 0]
        left *= 0.9 * float(a_max[0])
        return [brake, left, -left]

    def _reference(self, pos: FloatArray, vel: FloatArray, goal: FloatArray, a_max: FloatArray, v_max: FloatArray,
                   ref_pos_m: FloatArray | None) -> tuple[FloatArray, FloatArray]:
        """(n, H+1, d) reference positions and velocities. The carrot: from the UAV's position
        straight towards its goal, its speed ramping up from the UAV's speed along that line at
        70 % of a_max to the cruise speed, and braking so it stops on the goal."""
        cfg, hor = self.config, self.config.horizon
        n, d = pos.shape
        ts = np.arange(hor + 1) * cfg.dt_s
        if ref_pos_m is not None:
            ref = np.broadcast_to(np.asarray(ref_pos_m, dtype=float), (n, hor + 1, d)).copy()
            if not np.all(np.isfinite(ref)):
                raise ControlError("ref_pos_m must be finite")
            rv = np.gradient(ref, cfg.dt_s, axis=1) if hor >= 1 else np.zeros_like(ref)
            return ref, rv
        to_goal = goal - pos
        dist = np.linalg.norm(to_goal, axis=1)
        unit = to_goal / np.maximum(dist, 1e-9)[:, None]
        cruise = float(v_max[0]) if cfg.cruise_speed_mps is None else min(cfg.cruise_speed_mps, float(v_max[0]))
        acc = 0.7 * float(a_max[0])
        v_along = np.maximum(np.einsum("nd,nd->n", vel, unit), 0.0)
        speed = np.minimum(cruise, v_along[:, None] + acc * ts[None, :])
        travelled = _distance_along(speed, cfg.dt_s)
        # Brake to stop at the goal: never faster than sqrt(2 a (dist - s)).
        s = np.minimum(travelled, dist[:, None])
        stop = np.sqrt(2.0 * acc * np.maximum(dist[:, None] - s, 0.0))
        speed = np.minimum(speed, stop)
        s = np.minimum(_distance_along(speed, cfg.dt_s), dist[:, None])
        return pos[:, None] + s[..., None] * unit[:, None], speed[..., None] * unit[:, None]


def _distance_along(speed: FloatArray, dt_s: float) -> FloatArray:
    """(n, H+1) distance travelled by t + k dt at these (n, H+1) speeds (trapezoids)."""
    steps = np.cumsum(0.5 * (speed[:, 1:] + speed[:, :-1]) * dt_s, axis=1)
    return np.concatenate([np.zeros((speed.shape[0], 1)), steps], axis=1)
