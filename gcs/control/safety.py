"""Cluster-wide D-CBF safety filter (eq 31-34): one sparse OSQP problem per control tick.

    min  sum_i ||u_i - u_nom_i||^2 + sum_r (rho_1 s_r + rho_2 s_r^2)
    s.t. n_r^T (u_i - u_j) + s_r >= b_r        linearised D-CBF rows (barrier.py), s_r >= 0
         lo <= u <= hi                          |u| <= a_max and |v + u dt| <= v_max per axis

UAV-UAV rows couple u_i and u_j: the GCS is central, so both UAVs share an avoidance manoeuvre.
Slack keeps the QP feasible whatever the scene; the linear penalty is exact (s = 0 whenever the
rows can be met and their multipliers stay below rho_1). If OSQP still fails, every UAV brakes.
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
import osqp
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .barrier import CbfRows, FloatArray, IntArray, Obstacles, next_h, obstacle_h, obstacle_rows, uav_pair_rows
from .errors import ControlError
from .geometry import ball_pairs, clip_norm, close_pairs, inscribed_polygon

BoolArray = npt.NDArray[np.bool_]

# Polishing is off in the settings and done by PersistentQP only when a constraint is active:
# OSQP 1.1 prints "Polishing not needed" to stdout (even with verbose off) whenever it polishes a
# solution without an active set, i.e. on most calm ticks, and the control core must not do I/O.
_DEFAULT_OSQP: dict[str, Any] = {
    "verbose": False,
    "eps_abs": 1e-5,
    "eps_rel": 1e-5,
    "polishing": False,
    "max_iter": 20000,
    "warm_starting": True,
}
_ACTIVE_DUAL = 1e-4  # |y| above this: some constraint is active, polishing has something to do


@dataclass(frozen=True)
class QpSolution:
    x: FloatArray
    y: FloatArray
    solved: bool
    status: str
    iterations: int
    run_time_s: float  # OSQP's own run_time (setup included on a re-setup)
    resetup: bool
    setup_time_s: float = 0.0  # OSQP's setup_time (factorisation), 0 when only updated


class PersistentQP:
    """One OSQP solver kept across calls. Same key => same sparsity pattern, so only the values
    are pushed (update(q, l, u, Ax)) and OSQP warm-starts from its last iterate; a new key
    costs a fresh setup (factorisation), which is what the pattern cache exists to avoid.

    ADMM answers are only eps-accurate, and the slack penalty inflates OSQP's relative tolerance;
    when some dual is clearly non-zero the solve is repeated from its own warm start with
    polishing on (about 25 iterations and one reduced KKT solve), which returns the exact optimum
    of the active set. Pass polishing=True in the settings to polish always instead."""

    def __init__(self, settings: Mapping[str, Any] | None = None) -> None:
        self._settings = {**_DEFAULT_OSQP, **dict(settings or {})}
        self._solver: osqp.OSQP | None = None
        self._key: Hashable | None = None
        self._perm: IntArray | None = None
        self._pattern: tuple[sp.csc_matrix, sp.csc_matrix] | None = None  # (P, A) as set up
        self._data: tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None = None  # q, Ax (CSC order), l, u
        self.setup_count = 0
        self.last: QpSolution | None = None

    @property
    def key(self) -> Hashable | None:
        return self._key

    def problem(self) -> tuple[sp.csc_matrix, FloatArray, sp.csc_matrix, FloatArray, FloatArray]:
        """(P upper triangle, q, A, l, u) of the last solve, for independent checks."""
        if self._pattern is None or self._data is None:
            raise ControlError("no problem has been solved yet")
        p_mat, a_mat = self._pattern
        q, ax, lower, upper = self._data
        a_now = sp.csc_matrix((ax, a_mat.indices, a_mat.indptr), shape=a_mat.shape)
        return p_mat, q, a_now, lower, upper

    def solve(self, key: Hashable, make_p: Callable[[], sp.csc_matrix], q: FloatArray, a_rows: IntArray,
              a_cols: IntArray, a_vals: FloatArray, lower: FloatArray, upper: FloatArray,
              x0: FloatArray | None = None) -> QpSolution:
        """make_p builds the upper-triangular P; it is only called on a (re-)setup."""
        n, m = q.shape[0], lower.shape[0]
        resetup = self._solver is None or key != self._key
        if resetup:
            # Order the triplets column-major once; later calls reuse the permutation so Ax lines
            # up with OSQP's CSC data without building a scipy matrix per tick.
            order = np.lexsort((a_rows, a_cols))
            indptr = np.zeros(n + 1, dtype=np.int64)
            np.cumsum(np.bincount(a_cols, minlength=n), out=indptr[1:])
            a_mat = sp.csc_matrix((a_vals[order], a_rows[order], indptr), shape=(m, n))
            p_mat = make_p()
            solver = osqp.OSQP()
            solver.setup(p_mat, q, a_mat, lower, upper, **self._settings)
            if x0 is not None:
                solver.warm_start(x=x0)
            self._solver, self._key, self._perm = solver, key, order
            self._pattern = (p_mat, a_mat)
            self._data = (q, a_mat.data, lower, upper)
            self.setup_count += 1
        else:
            assert self._solver is not None and self._perm is not None
            ax = a_vals[self._perm]
            self._solver.update(q=q, l=lower, u=upper, Ax=ax)
            self._data = (q, ax, lower, upper)
        res = self._solver.solve(raise_error=False)
        iters, run_time = int(res.info.iter), float(res.info.run_time)
        if (str(res.info.status) == "solved" and not self._settings.get("polishing", False)
                and res.y is not None and np.max(np.abs(res.y), initial=0.0) > _ACTIVE_DUAL):
            self._solver.update_settings(polishing=True)
            polished = self._solver.solve(raise_error=False)
            self._solver.update_settings(polishing=False)
            if str(polished.info.status) == "solved":
                res = polished
                iters, run_time = iters + int(res.info.iter), run_time + float(res.info.run_time)
        status = str(res.info.status)
        ok = status == "solved" and res.x is not None and bool(np.all(np.isfinite(res.x)))
        x = np.asarray(res.x, dtype=float) if res.x is not None else np.full(n, np.nan)
        y = np.asarray(res.y, dtype=float) if res.y is not None else np.full(m, np.nan)
        if not ok:
            # A failed iterate is a poor warm start; force a clean setup next time.
            self._key = None
        self.last = QpSolution(x, y, ok, status, iters, run_time, resetup,
                               float(res.info.setup_time) if resetup else 0.0)
        return self.last


def _axis_limits(value: float | FloatArray, n: int, d: int, name: str) -> FloatArray:
    try:
        arr = np.broadcast_to(np.asarray(value, dtype=float), (n, d))
    except ValueError:
        raise ControlError(f"{name} must broadcast to ({n}, {d})") from None
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ControlError(f"{name} must be finite and > 0")
    return arr


@dataclass(frozen=True)
class SafetyConfig:
    dt_s: float
    a_max_mps2: float | FloatArray  # per axis; scalar, (d,) or (N, d)
    v_max_mps: float | FloatArray
    gamma: float | None = None  # eq 33, 0 < gamma <= 1; None: braking-consistent, see braking_gamma
    w_h: float = 1.0  # eq 33 rounding factor, 0 <= w_h <= 1
    pair_margin_m: float = 0.2  # extra UAV-UAV clearance beyond the two radii
    max_neighbours: int | None = 8  # cap of K nearest per UAV (None: radius only)
    prune: bool = True  # False: every pair gets a row (reference / tests)
    backoff_m: float = 1e-4  # rows are tightened by this so solver tolerance cannot eat the margin
    hysteresis_m: float = 0.2  # pairs get a row this much (in h) before they may bind, see _sticky
    slack_weight_linear: float = 1e3
    slack_weight_quadratic: float = 10.0
    # 0: per-axis boxes (|a_x|, |a_y| <= a_max: up to sqrt(2) a_max diagonally). k >= 4: the
    # horizontal |u| <= a_max and |v + u dt| <= v_max as NORMS, by an inscribed k-gon each (its
    # vertices on the circle, one pointing along the nominal velocity), so no direction exceeds
    # the limit; the vertical axis (3-D) keeps its box.
    norm_polygon_sides: int = 0
    osqp_settings: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.norm_polygon_sides != 0 and self.norm_polygon_sides < 4:
            raise ControlError("norm_polygon_sides must be 0 (boxes) or >= 4")
        if not (self.dt_s > 0 and np.isfinite(self.dt_s)):
            raise ControlError(f"dt_s must be > 0, got {self.dt_s}")
        if (self.gamma is not None and not 0.0 < self.gamma <= 1.0) or not 0.0 <= self.w_h <= 1.0:
            raise ControlError("need 0 < gamma <= 1 and 0 <= w_h <= 1")
        if self.pair_margin_m < 0 or self.backoff_m < 0 or self.hysteresis_m < 0:
            raise ControlError("pair_margin_m, backoff_m and hysteresis_m must be >= 0")
        if self.max_neighbours is not None and self.max_neighbours < 1:
            raise ControlError("max_neighbours must be >= 1 or None")
        if self.slack_weight_linear <= 0 or self.slack_weight_quadratic <= 0:
            raise ControlError("slack weights must be > 0")



def braking_gamma(dt_s: float, a_max_mps2: FloatArray, v_max_mps: FloatArray, obstacle_speed_mps: float = 0.0) -> float:
    """The largest gamma whose D-CBF the UAVs can actually follow when braking.

    Eq 34's h is a position: for a double integrator it has relative degree two, and the one-step
    condition h_{k+1} >= (1 - gamma) h_k lets h shrink at a rate of about lambda h with
    lambda = gamma / dt. Tracking that decay needs a deceleration lambda * (closing speed); with
    at most a_max along any direction (the smallest axis limit) and closing speeds up to |v_max|
    per UAV (pairs brake together: 2 a against 2 v) plus the obstacle's speed/growth, that stays
    feasible for lambda <= a_min / (|v_max| + v_obs). A larger gamma lets fast UAVs reach a point
    where no admissible input keeps h >= 0 (seen in a head-on test at gamma/dt = 4/s).
    """
    a_min = float(np.min(a_max_mps2))
    v_norm = float(np.max(np.linalg.norm(np.atleast_2d(v_max_mps), axis=1)))
    return float(min(1.0, dt_s * a_min / (v_norm + max(obstacle_speed_mps, 0.0))))


@dataclass(frozen=True)
class SafetyResult:
    u_mps2: FloatArray  # (N, d) command to send
    success: bool  # OSQP solved (False => brake fallback)
    status: str
    iterations: int
    solve_time_s: float
    fallback: bool
    resetup: bool  # the sparsity pattern changed, OSQP was set up afresh
    pairs: IntArray  # (P, 2) UAV pairs with a row
    obstacle_pairs: IntArray  # (Q, 2) (UAV, obstacle) with a row; rows are pairs first, then these
    row_satisfied: BoolArray  # linear row holds at u without slack => true D-CBF holds
    slack_used: BoolArray
    slack_m: FloatArray  # slack of each row in metres of h
    h_now_m: FloatArray
    h_next_m: FloatArray  # TRUE h(x_{k+1}) at the returned command
    min_h_now_m: float  # inf without rows
    min_h_next_m: float
    gamma: float  # the decay used this tick (config value or braking_gamma)

    @property
    def all_satisfied(self) -> bool:
        return bool(np.all(self.row_satisfied))


class SafetyFilter:
    """Minimal change to the nominal accelerations of a whole cluster that keeps eq 33.

    Neighbours: a cKDTree gives the pairs within a radius that bounds how far h can fall in one
    step (speeds, dt, a_max, radii, margins, 1/kappa), capped at the K nearest per UAV; a pair
    outside it provably cannot bind (its linear row holds for every admissible command), so
    without the cap the pruned QP equals the all-pairs QP. Rows therefore grow ~linearly in N.
    The pair list is kept between ticks while it covers every pair that may bind now, so OSQP
    is only updated and warm-started; it is set up afresh when the list has to change.
    """

    def __init__(self, config: SafetyConfig, dim: int) -> None:
        if dim not in (2, 3):
            raise ControlError(f"dim must be 2 or 3, got {dim}")
        self.config, self.dim = config, dim
        self._qp = PersistentQP(config.osqp_settings)
        self._pairs = np.zeros((0, 2), dtype=np.int64)
        self._obs_pairs = np.zeros((0, 2), dtype=np.int64)
        self._n_agents = -1
        self._n_obstacles = -1
        self._last_u: FloatArray | None = None
        self._kappa = 1.0

    @property
    def setup_count(self) -> int:
        return self._qp.setup_count

    @property
    def qp(self) -> PersistentQP:
        """The persistent OSQP wrapper (its problem() is the last cluster QP)."""
        return self._qp

    # -- neighbour selection ---------------------------------------------------------------
    def _inflate(self, bound: FloatArray) -> FloatArray:
        # In kappa*h units, like the strict test kappa h < bound + backoff.
        return bound + self.config.backoff_m + self._kappa * self.config.hysteresis_m

    def _candidate_pairs(self, pos: FloatArray, vel: FloatArray, rad: FloatArray,
                         a_norm: FloatArray) -> tuple[IntArray, BoolArray]:
        """(pairs worth a row, mask of those that may bind now)."""
        n, cfg = pos.shape[0], self.config
        if n < 2:
            return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=bool)
        if not cfg.prune:
            i, j = np.triu_indices(n, 1)
            return np.column_stack([i, j]).astype(np.int64), np.ones(i.shape[0], dtype=bool)
        speed = np.linalg.norm(vel, axis=1)
        # A row can bind only if kappa h_k < closing + backoff, with the most the gap can shrink
        # in one step: |dv| dt + dt^2/2 (|a_i| + |a_j|) (the linear row obeys the same bound, so
        # dropping such a pair changes nothing). This radius covers that for every pair.
        closing = self._inflate(np.asarray(2 * speed.max() * cfg.dt_s + cfg.dt_s**2 * a_norm.max()))
        radius = 2 * rad.max() + cfg.pair_margin_m + float(closing) / self._kappa
        if cfg.max_neighbours is None:
            pairs = close_pairs(pos, radius)
        else:
            k = min(cfg.max_neighbours + 1, n)
            dist, idx = cKDTree(pos).query(pos, k=k, distance_upper_bound=radius)
            ii = np.repeat(np.arange(n), k)
            jj = idx.ravel()
            keep = (jj < n) & (jj != ii)
            a, b = ii[keep], jj[keep]
            pairs = np.unique(np.column_stack([np.minimum(a, b), np.maximum(a, b)]), axis=0).astype(np.int64)
        if pairs.shape[0] == 0:
            return pairs.reshape(0, 2), np.zeros(0, dtype=bool)
        i, j = pairs[:, 0], pairs[:, 1]
        kh = self._kappa * (np.linalg.norm(pos[i] - pos[j], axis=1) - rad[i] - rad[j] - cfg.pair_margin_m)
        bound = np.linalg.norm(vel[i] - vel[j], axis=1) * cfg.dt_s + 0.5 * cfg.dt_s**2 * (a_norm[i] + a_norm[j])
        keep = kh < self._inflate(bound)
        return pairs[keep], (kh < bound + cfg.backoff_m)[keep]

    def _candidate_obstacles(self, pos: FloatArray, vel: FloatArray, rad: FloatArray, a_norm: FloatArray,
                             obs: Obstacles) -> tuple[IntArray, BoolArray]:
        cfg = self.config
        if obs.count == 0:
            return np.zeros((0, 2), dtype=np.int64), np.zeros(0, dtype=bool)
        n = pos.shape[0]
        if cfg.prune:
            speed = np.linalg.norm(vel, axis=1)
            growth = np.maximum(obs.radius_rate_mps, 0.0) * cfg.dt_s
            obs_step = np.linalg.norm(obs.vel_mps, axis=1) * cfg.dt_s + growth
            closing = self._inflate(np.asarray(speed.max() * cfg.dt_s + 0.5 * cfg.dt_s**2 * a_norm.max()
                                               + obs_step.max()))
            size = (obs.radius_m + obs.margin_m).max() + rad.max()
            # Horizontal distance never exceeds the 3-D distance to a cylinder: the tree stays conservative.
            a, o = ball_pairs(pos[:, :2], size + float(closing) / self._kappa, obs.pos_m[:, :2])
        else:
            a, o = np.repeat(np.arange(n), obs.count), np.tile(np.arange(obs.count), n)
        if a.shape[0] == 0 or not cfg.prune:
            return np.column_stack([a, o]).astype(np.int64).reshape(-1, 2), np.ones(a.shape[0], dtype=bool)
        h = obstacle_h(pos, rad, obs, a, o)
        bound = (np.linalg.norm(vel[a], axis=1) * cfg.dt_s + 0.5 * cfg.dt_s**2 * a_norm[a]
                 + np.linalg.norm(obs.vel_mps[o], axis=1) * cfg.dt_s + np.maximum(obs.radius_rate_mps[o], 0) * cfg.dt_s)
        keep = self._kappa * h < self._inflate(bound)
        return np.column_stack([a[keep], o[keep]]).astype(np.int64), (self._kappa * h < bound + cfg.backoff_m)[keep]

    @staticmethod
    def _sticky(prev: IntArray, cand: IntArray, need: BoolArray, n: int) -> IntArray:
        """Keep last tick's pair list while it still covers every pair that may bind now (and is
        not bloated): extra rows are valid D-CBF rows that cannot bind, and an unchanged pattern
        means update + warm start instead of a new factorisation. On a change, take the inflated
        candidate set so the next ticks' needed pairs are likely covered by it."""
        if prev.shape[0] > 2 * cand.shape[0] + 16:
            return cand
        needed = cand[need]
        if np.all(np.isin(needed[:, 0] * n + needed[:, 1], prev[:, 0] * n + prev[:, 1])):
            return prev
        return cand

    # -- the tick ---------------------------------------------------------------------------
    def solve(self, pos_m: FloatArray, vel_mps: FloatArray, u_nom_mps2: FloatArray, radius_m: float | FloatArray,
              obstacles: Obstacles | None = None) -> SafetyResult:
        cfg, d = self.config, self.dim
        pos = np.asarray(pos_m, dtype=float)
        if pos.ndim != 2 or pos.shape[1] != d or pos.shape[0] < 1:
            raise ControlError(f"pos_m must be (N, {d}), got {pos.shape}")
        n = pos.shape[0]
        vel, u_nom = np.asarray(vel_mps, dtype=float), np.asarray(u_nom_mps2, dtype=float)
        rad = np.broadcast_to(np.asarray(radius_m, dtype=float), (n,)).copy()
        if vel.shape != pos.shape or u_nom.shape != pos.shape:
            raise ControlError("vel_mps and u_nom_mps2 must have the shape of pos_m")
        if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)) and np.all(np.isfinite(u_nom))):
            raise ControlError("positions, velocities and nominal commands must be finite")
        if not np.all(np.isfinite(rad)) or np.any(rad < 0):
            raise ControlError("radius_m must be finite and >= 0")
        obs = Obstacles.empty(d) if obstacles is None else obstacles
        if obs.dim != d:
            raise ControlError(f"obstacles are {obs.dim}-D, the filter is {d}-D")
        a_max = _axis_limits(cfg.a_max_mps2, n, d, "a_max_mps2")
        v_max = _axis_limits(cfg.v_max_mps, n, d, "v_max_mps")
        dt = cfg.dt_s
        # Velocity limits as input bounds, clipped into the acceleration box so the box is never
        # empty: a UAV already over v_max simply gets the strongest braking allowed.
        lo = np.clip((-v_max - vel) / dt, -a_max, a_max)
        hi = np.clip((v_max - vel) / dt, -a_max, a_max)
        a_norm = np.linalg.norm(a_max, axis=1)
        obs_speed = float(np.max(np.linalg.norm(obs.vel_mps, axis=1) + np.maximum(obs.radius_rate_mps, 0.0),
                                 initial=0.0))
        gamma = cfg.gamma if cfg.gamma is not None else braking_gamma(dt, a_max, v_max, obs_speed)
        # kappa = 1 - w_h (1 - gamma): the fraction of h a row may lose in one step (pruning bounds).
        self._kappa = 1.0 - cfg.w_h * (1.0 - gamma)

        pairs, need = self._candidate_pairs(pos, vel, rad, a_norm)
        obs_pairs, obs_need = self._candidate_obstacles(pos, vel, rad, a_norm, obs)
        if cfg.prune and n == self._n_agents and obs.count == self._n_obstacles:
            pairs = self._sticky(self._pairs, pairs, need, n)
            obs_pairs = self._sticky(self._obs_pairs, obs_pairs, obs_need, max(obs.count, 1))
        self._pairs, self._obs_pairs, self._n_agents, self._n_obstacles = pairs, obs_pairs, n, obs.count

        rows = CbfRows.concat(
            uav_pair_rows(pos, vel, rad, pairs[:, 0], pairs[:, 1], dt, gamma, cfg.w_h, cfg.pair_margin_m,
                          cfg.backoff_m),
            obstacle_rows(pos, vel, rad, obs, obs_pairs[:, 0], obs_pairs[:, 1], dt, gamma, cfg.w_h,
                          cfg.backoff_m),
        )
        poly = self._polygon_rows(vel, u_nom, a_max, v_max) if cfg.norm_polygon_sides else None
        if poly is not None:
            # The horizontal box is replaced by the polygons (kept as a loose outer bound).
            lo[:, :2], hi[:, :2] = -a_max[:, :2], a_max[:, :2]
        sol = self._solve_qp(rows, u_nom, lo, hi, n, poly)
        if sol is not None and sol.solved:
            u = np.clip(sol.x[: n * d].reshape(n, d), lo, hi)
            if poly is not None:
                u[:, :2] = clip_norm(u[:, :2], a_max[:, 0])  # a solver-tolerance clean-up
            slack = np.maximum(sol.x[n * d:], 0.0) * 0.5 * dt**2
            status, fallback = "solved", False
        else:
            # Brake: head for zero velocity as hard as a_max allows.
            u = np.clip(-vel / dt, -a_max, a_max)
            if poly is not None:
                u[:, :2] = clip_norm(-vel[:, :2] / dt, a_max[:, 0])
            slack = np.full(rows.count, np.nan)
            status = f"brake_fallback (osqp: {sol.status if sol is not None else 'not run'})"
            fallback = True
        backoff_a = cfg.backoff_m / (0.5 * dt**2)
        satisfied = rows.residual_mps2(u) + backoff_a >= 0.0
        h_next = next_h(pos, vel, u, rad, rows, dt, obs, cfg.pair_margin_m)
        self._last_u = u
        return SafetyResult(
            u_mps2=u,
            success=not fallback,
            status=status,
            iterations=sol.iterations if sol is not None else 0,
            solve_time_s=sol.run_time_s if sol is not None else 0.0,
            fallback=fallback,
            resetup=bool(sol.resetup) if sol is not None else False,
            pairs=pairs,
            obstacle_pairs=obs_pairs,
            row_satisfied=satisfied,
            slack_used=~satisfied | (np.nan_to_num(slack, nan=0.0) > 1e-6),
            slack_m=slack,
            h_now_m=rows.h_now_m,
            h_next_m=h_next,
            min_h_now_m=float(rows.h_now_m.min()) if rows.count else float("inf"),
            min_h_next_m=float(h_next.min()) if rows.count else float("inf"),
            gamma=gamma,
        )

    def _polygon_rows(self, vel: FloatArray, u_nom: FloatArray, a_max: FloatArray,
                      v_max: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(N, k, 2) outward face normals and (N, k) upper bounds on n^T u of both polygons,
        stacked: first the acceleration k-gon, then the velocity one (n^T (v + u dt) <= face)."""
        cfg, dt = self.config, self.config.dt_s
        k = cfg.norm_polygon_sides
        normals, face = inscribed_polygon(vel[:, :2] + dt * u_nom[:, :2], k)  # (N, k, 2)
        a_face = (a_max[:, 0] * face)[:, None]
        v_along = np.einsum("nkd,nd->nk", normals, vel[:, :2])
        # A UAV beyond the speed polygon may brake back at the rate the acceleration polygon allows.
        v_bound = np.maximum((v_max[:, 0:1] * face - v_along) / dt, -0.98 * a_face)
        return np.concatenate([normals, normals], axis=1), np.concatenate(
            [np.broadcast_to(a_face, v_bound.shape), v_bound], axis=1)

    def _solve_qp(self, rows: CbfRows, u_nom: FloatArray, lo: FloatArray, hi: FloatArray, n: int,
                  poly: tuple[FloatArray, FloatArray] | None = None) -> QpSolution | None:
        cfg, d = self.config, self.dim
        nu, r = n * d, rows.count
        # Variables [u (N*d, agent-major), s (R)]; constraints [box on u; CBF rows; s >= 0].
        q = np.concatenate([-2.0 * u_nom.ravel(), np.full(r, cfg.slack_weight_linear)])
        pair = rows.agent_j >= 0
        row_of = np.arange(r) + nu
        comp = np.arange(d)
        ci = (rows.agent_i[:, None] * d + comp).ravel()
        cj = (rows.agent_j[pair][:, None] * d + comp).ravel()
        a_rows = np.concatenate([np.arange(nu), np.repeat(row_of, d), np.repeat(row_of[pair], d), row_of,
                                 nu + r + np.arange(r)])
        a_cols = np.concatenate([np.arange(nu), ci, cj, nu + np.arange(r), nu + np.arange(r)])
        a_vals = np.concatenate([np.ones(nu), rows.normal.ravel(), -rows.normal[pair].ravel(), np.ones(r),
                                 np.ones(r)])
        inf = np.inf
        lower = np.concatenate([lo.ravel(), rows.bound_mps2, np.zeros(r)])
        upper = np.concatenate([hi.ravel(), np.full(r, inf), np.full(r, inf)])
        if poly is not None:
            normals, bound = poly
            k2 = normals.shape[1]
            prow = nu + 2 * r + np.arange(n * k2).reshape(n, k2)
            a_rows = np.concatenate([a_rows, np.repeat(prow[..., None], 2, 2).ravel()])
            a_cols = np.concatenate([a_cols, np.broadcast_to((np.arange(n) * d)[:, None, None] + np.arange(2),
                                                             (n, k2, 2)).ravel()])
            a_vals = np.concatenate([a_vals, normals.ravel()])
            lower = np.concatenate([lower, np.full(n * k2, -inf)])
            upper = np.concatenate([upper, bound.ravel()])
        # The sparsity depends only on which UAVs each row touches (not on which obstacle it is).
        key = ("cbf", n, d, rows.agent_i.tobytes(), rows.agent_j.tobytes(), poly is not None)

        def make_p() -> sp.csc_matrix:
            diag = np.concatenate([np.full(nu, 2.0), np.full(r, 2.0 * cfg.slack_weight_quadratic)])
            return sp.diags(diag, format="csc")

        x0 = None
        if self._last_u is not None and self._last_u.shape == (n, d):
            x0 = np.concatenate([self._last_u.ravel(), np.zeros(r)])
        return self._qp.solve(key, make_p, q, a_rows, a_cols, a_vals, lower, upper, x0=x0)
