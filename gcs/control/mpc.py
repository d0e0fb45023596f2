"""Event-triggered DCBF-MPC (paper eq 35-38) with the CLF conflict-resolution factor Theta.

Per UAV: double integrator x = [p, v], u = a, horizon H steps of dt. Cost (eq 35-36)
    sum_{k=1}^{H-1} a_x ||p_k - p_plan,k||^2 + a_T ||p_H - p_plan,H||^2 + a_Tv ||v_H||^2     (p(x_N))
  + sum_k a_u ||u_k||^2 + a_ut ||u_0 - u~||^2 + a_du sum_{k>=1} ||(u_k - u_{k-1})/dt||^2
  + c_Theta sum Theta_k^2 + c_omega sum (omega - 1)^2
subject to the dynamics, |u| <= a_max, |v_k| <= v_max (per axis, k >= 1) and, for k = 0..H-1,
    D-CBF   h(x_{k+1}) >= omega_k (1 - gamma) h_ref,k,   0 <= omega_k <= 1          (eq 33/35)
    CLF     V(x_{k+1}) <= (1 - alpha) V(x_k) + Theta_k,  Theta_k >= 0, V = ||p - p_goal||^2
Both are linearised around the previous SQP iterate ("linearise and iterate", a few OSQP
solves). Obstacles move with constant velocity/growth over the horizon; other UAVs are moving
obstacles that follow their published plans (the paper's non-cooperative scheme).

States stay decision variables (not condensed): every D-CBF/CLF row then touches one or two
states only, the KKT matrix stays banded and sparse, and a cluster is simply the block-diagonal
stack of its UAVs' problems - one OSQP call instead of N.

h_ref,k = max(h(xbar_k), min(0, h(x_0)) (1 - gamma)^k): with a safe current state h_ref >= 0, so
every accepted plan has h >= 0 at every step for the TRUE h (the linearised signed distance is
an inner approximation); from an unsafe state it must recover at least geometrically.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .barrier import FloatArray, IntArray, Obstacles, obstacle_distance
from .errors import ControlError
from .safety import BoolArray, PersistentQP


@dataclass(frozen=True)
class MpcConfig:
    dt_s: float = 0.2
    horizon: int = 12
    a_max_mps2: float | FloatArray = 3.0  # per axis, scalar or (d,)
    v_max_mps: float | FloatArray = 5.0
    gamma: float = 0.3  # D-CBF decay (eq 33), 0 < gamma <= 1
    alpha: float = 0.2  # CLF decay, 0 < alpha <= 1
    a_x: float = 1.0
    a_u: float = 0.05
    a_u_tilde: float = 0.5
    a_du: float = 0.01
    a_terminal: float = 5.0
    a_terminal_vel: float = 1.0
    c_theta: float = 1e-2
    c_omega: float = 10.0
    pair_margin_m: float = 0.2  # UAV-UAV clearance beyond both radii
    backoff_m: float = 5e-3  # D-CBF rows tightened by this so solver tolerance cannot eat the margin
    sqp_iterations: int = 4
    sqp_tol_m: float = 1e-3
    max_traffic: int | None = 8  # nearest other UAVs considered per UAV
    # None: D-CBF rows are hard (an infeasible QP brakes). A weight: one slack s_k >= 0 per UAV and
    # step, shared by its D-CBF rows, costing weight * (s + s^2) (metres of h): a UAV pushed inside
    # its margin (tracking error, a surprise) still gets the least-violating plan instead of braking.
    cbf_slack_weight: float | None = None
    osqp_settings: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not (self.dt_s > 0 and np.isfinite(self.dt_s)) or self.horizon < 1:
            raise ControlError("need dt_s > 0 and horizon >= 1")
        if not 0 < self.gamma <= 1 or not 0 < self.alpha <= 1:
            raise ControlError("need 0 < gamma <= 1 and 0 < alpha <= 1")
        weights = (self.a_x, self.a_u, self.a_u_tilde, self.a_du, self.a_terminal, self.a_terminal_vel,
                   self.c_theta, self.c_omega, self.pair_margin_m, self.backoff_m, self.sqp_tol_m)
        if min(weights) < 0 or self.c_theta <= 0 or self.c_omega <= 0 or self.a_u + self.a_du <= 0:
            raise ControlError("weights and margins must be >= 0; c_theta, c_omega and a_u + a_du > 0")
        if self.sqp_iterations < 1 or (self.max_traffic is not None and self.max_traffic < 0):
            raise ControlError("sqp_iterations >= 1 and max_traffic >= 0 required")

    def limits(self, d: int) -> tuple[FloatArray, FloatArray]:
        try:
            a = np.broadcast_to(np.asarray(self.a_max_mps2, dtype=float), (d,))
            v = np.broadcast_to(np.asarray(self.v_max_mps, dtype=float), (d,))
        except ValueError:
            raise ControlError(f"a_max_mps2 and v_max_mps must be scalars or ({d},)") from None
        if np.any(a <= 0) or np.any(v <= 0) or not (np.all(np.isfinite(a)) and np.all(np.isfinite(v))):
            raise ControlError("a_max_mps2 and v_max_mps must be finite and > 0")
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
    iterations: int  # OSQP iterations, summed over the SQP iterations
    solve_time_s: float  # OSQP run_time, summed
    sqp_iterations: int
    fallback: BoolArray  # (n,) UAVs given a braking plan instead
    pos_m: FloatArray  # (n, H+1, d) planned positions (exact rollout of u)
    vel_mps: FloatArray  # (n, H+1, d)
    u_mps2: FloatArray  # (n, H, d)
    theta: FloatArray  # (n, H) CLF relaxation used
    omega_min: FloatArray  # (n,) smallest D-CBF rounding factor (1 = unrelaxed), 1 without rows
    min_h_m: FloatArray  # (n,) smallest TRUE h along the plan (k = 1..H), inf without rows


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
    """(n, H, d) inputs that bring each UAV to rest as fast as the per-axis limit allows."""
    u = np.empty((vel_mps.shape[0], horizon, vel_mps.shape[1]))
    v = vel_mps.copy()
    for k in range(horizon):
        u[:, k] = np.clip(-v / dt_s, -a_max_mps2, a_max_mps2)
        v = v + dt_s * u[:, k]
    return u


def _ball_pairs(points: FloatArray, radius: FloatArray, targets: FloatArray) -> tuple[IntArray, IntArray]:
    """(i, j) with |points[i] - targets[j]| <= radius[i], i ascending (a k-d tree on the targets)."""
    if points.shape[0] == 0 or targets.shape[0] == 0:
        z = np.zeros(0, dtype=np.int64)
        return z, z
    hits = cKDTree(targets).query_ball_point(points, radius)
    counts = np.fromiter((len(h) for h in hits), dtype=np.int64, count=points.shape[0])
    i = np.repeat(np.arange(points.shape[0], dtype=np.int64), counts)
    j = np.fromiter((x for h in hits for x in h), dtype=np.int64, count=int(counts.sum()))
    return i, j


@dataclass(frozen=True)
class _Pairs:
    owner: IntArray  # UAV of the problem
    local: IntArray  # index among its owner's pairs (row/omega layout)
    obs: IntArray  # obstacle index or -1
    trf: IntArray  # traffic index or -1
    per_uav: IntArray  # (n,) pair count


class DcbfMpc:
    """DCBF-MPC for n UAVs solved as one block-diagonal OSQP problem (n = 1 for a single UAV)."""

    def __init__(self, config: MpcConfig) -> None:
        self.config = config
        settings = dict(config.osqp_settings)
        self._qp = PersistentQP(settings)
        self._scratch = PersistentQP(settings)  # single-UAV retries after a cluster failure
        self.solve_count = 0  # calls of solve()
        self.qp_count = 0  # OSQP solves (SQP iterations)

    @property
    def qp(self) -> PersistentQP:
        """The persistent OSQP wrapper of the cluster problem (problem() is the last SQP QP)."""
        return self._qp

    # -- public ------------------------------------------------------------------------------
    def solve(self, pos_m: FloatArray, vel_mps: FloatArray, goal_m: FloatArray, radius_m: float | FloatArray,
              *, obstacles: Obstacles | None = None, traffic: Traffic | None = None,
              u_prev_mps2: FloatArray | None = None, ref_pos_m: FloatArray | None = None,
              guess_pos_m: FloatArray | None = None) -> MpcResult:
        cfg, hor = self.config, self.config.horizon
        pos = np.atleast_2d(np.asarray(pos_m, dtype=float))
        n, d = pos.shape
        if d not in (2, 3):
            raise ControlError(f"pos_m must be (n, 2) or (n, 3), got {pos.shape}")
        vel = np.asarray(vel_mps, dtype=float).reshape(n, d)
        goal = np.broadcast_to(np.asarray(goal_m, dtype=float), (n, d)).copy()
        rad = np.broadcast_to(np.asarray(radius_m, dtype=float), (n,)).copy()
        u_prev = np.zeros((n, d)) if u_prev_mps2 is None else np.asarray(u_prev_mps2, dtype=float).reshape(n, d)
        ref = (np.repeat(goal[:, None], hor + 1, axis=1) if ref_pos_m is None
               else np.broadcast_to(np.asarray(ref_pos_m, dtype=float), (n, hor + 1, d)).copy())
        for name, arr in (("pos", pos), ("vel", vel), ("goal", goal), ("u_prev", u_prev), ("ref", ref)):
            if not np.all(np.isfinite(arr)):
                raise ControlError(f"{name} must be finite")
        if np.any(rad < 0) or not np.all(np.isfinite(rad)):
            raise ControlError("radius_m must be finite and >= 0")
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
        obs_at = [obs.predicted(k * cfg.dt_s) for k in range(hor + 1)]
        args = (pos, vel, goal, rad, u_prev, ref, obs_at, trf)
        res = self._sqp(*args, guess, self._qp)
        if res.success or n == 1:
            return res
        # One infeasible UAV sinks the whole block: retry the two halves, recursively, so only the
        # infeasible UAVs brake (a few solves when one UAV of a large batch is stuck, n when all are).
        half = n // 2
        parts = [self._retry(np.arange(half), *args, guess), self._retry(np.arange(half, n), *args, guess)]
        fb = np.concatenate([p.fallback for p in parts])
        return MpcResult(
            success=not fb.any(), status=f"split retry after cluster failure ({res.status}); braking: "
            f"{np.flatnonzero(fb).tolist()}", iterations=res.iterations + sum(p.iterations for p in parts),
            solve_time_s=res.solve_time_s + sum(p.solve_time_s for p in parts),
            sqp_iterations=res.sqp_iterations + sum(p.sqp_iterations for p in parts), fallback=fb,
            **{f: np.concatenate([getattr(p, f) for p in parts]) for f in
               ("pos_m", "vel_mps", "u_mps2", "theta", "omega_min", "min_h_m")})

    def _retry(self, idx: IntArray, pos: FloatArray, vel: FloatArray, goal: FloatArray, rad: FloatArray,
               u_prev: FloatArray, ref: FloatArray, obs_at: list[Obstacles], trf: Traffic,
               guess: FloatArray) -> MpcResult:
        where = np.full(pos.shape[0], -1, dtype=np.int64)
        where[idx] = np.arange(idx.size)
        own = np.where(trf.owner >= 0, where[np.maximum(trf.owner, 0)], -1)
        sub = Traffic(trf.pos_m, trf.radius_m, own)
        res = self._sqp(pos[idx], vel[idx], goal[idx], rad[idx], u_prev[idx], ref[idx], obs_at, sub, guess[idx],
                        self._scratch)
        if res.success or idx.size == 1:
            return res
        half = idx.size // 2
        args = (pos, vel, goal, rad, u_prev, ref, obs_at, trf, guess)
        parts = [self._retry(idx[:half], *args), self._retry(idx[half:], *args)]
        return MpcResult(
            success=False, status=res.status, iterations=res.iterations + sum(p.iterations for p in parts),
            solve_time_s=res.solve_time_s + sum(p.solve_time_s for p in parts),
            sqp_iterations=res.sqp_iterations + sum(p.sqp_iterations for p in parts),
            fallback=np.concatenate([p.fallback for p in parts]),
            **{f: np.concatenate([getattr(p, f) for p in parts]) for f in
               ("pos_m", "vel_mps", "u_mps2", "theta", "omega_min", "min_h_m")})

    # -- pair selection (fixed over the SQP iterations) -----------------------------------------
    def _select(self, pos: FloatArray, vel: FloatArray, rad: FloatArray, obs_at: list[Obstacles],
                trf: Traffic) -> _Pairs:
        cfg, hor = self.config, self.config.horizon
        n = pos.shape[0]
        a_max, v_max = cfg.limits(pos.shape[1])
        # Sound reach bound: |p_k - p_0| <= H dt (max(|v_0|, |v_max|) + dt |a_max| / 2).
        vbar = np.maximum(np.linalg.norm(vel, axis=1), np.linalg.norm(v_max))
        reach = hor * cfg.dt_s * (vbar + 0.5 * cfg.dt_s * np.linalg.norm(a_max)) + cfg.backoff_m
        owner, obs_i, trf_i = [], [], []
        o0 = obs_at[0]
        if o0.count:
            # k-d tree candidates (horizontal distance never exceeds the signed distance plus the
            # radius, so the ball is conservative), then the exact test on the candidates only.
            drift_all = hor * cfg.dt_s * (np.linalg.norm(o0.vel_mps, axis=1) + np.maximum(o0.radius_rate_mps, 0))
            ball = reach + rad + float(np.max(o0.radius_m + o0.margin_m + drift_all)) + 1e-9
            ii, oo = _ball_pairs(pos[:, :2], ball, o0.pos_m[:, :2])
            dist, _ = obstacle_distance(pos[ii], o0, oo)
            keep = dist - o0.margin_m[oo] - rad[ii] <= reach[ii] + drift_all[oo]
            owner.append(ii[keep])
            obs_i.append(oo[keep])
            trf_i.append(np.full(int(keep.sum()), -1))
        m = trf.pos_m.shape[0]
        if m and n:
            path = trf.pos_m[:, : hor + 1]
            spread = float(np.max(np.linalg.norm(path - path[:, :1], axis=2)))
            ball = reach + rad + float(np.max(trf.radius_m)) + cfg.pair_margin_m + spread + 1e-9
            ii, jj = _ball_pairs(pos, ball, path[:, 0])
            gap = (np.linalg.norm(pos[ii, None] - path[jj], axis=2).min(axis=1)
                   - rad[ii] - trf.radius_m[jj] - cfg.pair_margin_m) if ii.size else np.zeros(0)
            mine = trf.owner[jj] == ii
            keep = (gap <= reach[ii]) & ~mine
            if cfg.max_traffic is not None and ii.size:
                order = np.lexsort((np.where(mine, np.inf, gap), ii))  # by owner, nearest first
                rank = np.empty_like(order)
                start = np.searchsorted(ii[order], ii[order])
                rank[order] = np.arange(order.shape[0]) - start
                keep &= rank < cfg.max_traffic
            owner.append(ii[keep])
            obs_i.append(np.full(int(keep.sum()), -1))
            trf_i.append(jj[keep])
        if not owner:
            z = np.zeros(0, dtype=np.int64)
            return _Pairs(z, z, z, z, np.zeros(n, dtype=np.int64))
        own = np.concatenate(owner).astype(np.int64)
        order = np.argsort(own, kind="stable")
        own = own[order]
        per = np.bincount(own, minlength=n).astype(np.int64)
        local = np.arange(own.shape[0]) - np.concatenate([[0], np.cumsum(per)[:-1]])[own]
        return _Pairs(own, local, np.concatenate(obs_i)[order].astype(np.int64),
                      np.concatenate(trf_i)[order].astype(np.int64), per)

    def _geometry(self, pbar: FloatArray, rad: FloatArray, pairs: _Pairs, obs_at: list[Obstacles],
                  trf: Traffic) -> tuple[FloatArray, FloatArray]:
        """h and its unit (sub)gradient for every pair at every step of the trajectory pbar."""
        hor, d = self.config.horizon, pbar.shape[2]
        p = pairs.owner.shape[0]
        h, g = np.empty((p, hor + 1)), np.empty((p, hor + 1, d))
        is_obs = pairs.obs >= 0
        io = np.flatnonzero(is_obs)
        for k in range(hor + 1):
            if io.size:
                dist, grad = obstacle_distance(pbar[pairs.owner[io], k], obs_at[k], pairs.obs[io])
                h[io, k] = dist - obs_at[k].margin_m[pairs.obs[io]] - rad[pairs.owner[io]]
                g[io, k] = grad
        it = np.flatnonzero(~is_obs)
        if it.size:
            diff = pbar[pairs.owner[it]] - trf.pos_m[pairs.trf[it], : hor + 1]
            norm = np.linalg.norm(diff, axis=2)
            unit = np.zeros_like(diff)
            ok = norm > 1e-12
            unit[ok] = diff[ok] / norm[ok][:, None]
            unit[~ok, 0] = 1.0  # coincident: any unit vector is a subgradient of the norm
            h[it] = norm - (rad[pairs.owner[it]] + trf.radius_m[pairs.trf[it]] + self.config.pair_margin_m)[:, None]
            g[it] = unit
        return h, g

    # -- the QP ------------------------------------------------------------------------------------
    def _sqp(self, pos: FloatArray, vel: FloatArray, goal: FloatArray, rad: FloatArray, u_prev: FloatArray,
             ref: FloatArray, obs_at: list[Obstacles], trf: Traffic, guess: FloatArray,
             qp: PersistentQP) -> MpcResult:
        cfg, hor = self.config, self.config.horizon
        n, d = pos.shape
        dt, nx = cfg.dt_s, 2 * d
        a_max, v_max = cfg.limits(d)
        pairs = self._select(pos, vel, rad, obs_at, trf)
        per = pairs.per_uav
        n_slack = hor if cfg.cbf_slack_weight is not None else 0
        nvar_u = hor * 3 * d + per * hor + hor + n_slack  # [x_1..x_H, u_0..u_{H-1}, omega, Theta, slack] per UAV
        var0 = np.concatenate([[0], np.cumsum(nvar_u)[:-1]]).astype(np.int64)
        nv = int(nvar_u.sum())
        n_dyn, n_cbf = n * nx * hor, int(per.sum()) * hor
        r_bnd, r_cbf = n_dyn, n_dyn + nv
        r_clf = r_cbf + n_cbf
        key = ("mpc", n, d, hor, per.tobytes())
        ks = np.arange(hor)
        xcol = var0[:, None, None] + ks[None, :, None] * nx + np.arange(nx)  # (n, H, 2d): x_{k+1}
        ucol = var0[:, None, None] + hor * nx + ks[None, :, None] * d + np.arange(d)  # (n, H, d)
        tcol = var0[:, None] + hor * 3 * d + (per * hor)[:, None] + ks  # (n, H)
        scol = tcol + hor  # (n, H), only used with cbf_slack_weight

        # Dynamics (equality rows): x_{k+1} - A x_k - B u_k = 0, the k = 0 row carries x_0.
        rows_d = np.arange(n_dyn).reshape(n, hor, nx)
        dr = [rows_d, rows_d[..., :d], rows_d[..., d:]]
        dc = [xcol, ucol, ucol]
        dv = [np.ones(xcol.shape), np.full(ucol.shape, -0.5 * dt**2), np.full(ucol.shape, -dt)]
        if hor > 1:
            prev = xcol[:, :-1]  # x_k for k >= 1 feeds row k
            rk = rows_d[:, 1:]
            dr += [rk, rk[..., :d]]
            dc += [prev, prev[..., d:]]
            dv += [np.full(prev.shape, -1.0), np.full(prev[..., d:].shape, -dt)]
        dyn_rhs = np.zeros((n, hor, nx))
        # Positions are decision variables relative to each UAV's own start (x - pos): the rows
        # then carry metres of motion, not the absolute coordinates, which keeps OSQP's tolerances
        # meaningful far from the origin (a batch lays rounds out kilometres apart).
        dyn_rhs[:, 0, :d] = dt * vel
        dyn_rhs[:, 0, d:] = vel
        # Variable bounds.
        lo_v, hi_v = np.full(nv, -np.inf), np.full(nv, np.inf)
        vcol = xcol[..., d:]
        lo_v[vcol.ravel()], hi_v[vcol.ravel()] = np.tile(-v_max, n * hor), np.tile(v_max, n * hor)
        lo_v[ucol.ravel()], hi_v[ucol.ravel()] = np.tile(-a_max, n * hor), np.tile(a_max, n * hor)
        wcol = (var0[pairs.owner] + hor * 3 * d + pairs.local * hor)[:, None] + ks  # (P, H)
        lo_v[wcol.ravel()], hi_v[wcol.ravel()] = 0.0, 1.0
        lo_v[tcol.ravel()] = 0.0
        if n_slack:
            lo_v[scol.ravel()] = 0.0
        # Linear cost terms.
        q = np.zeros(nv)
        wpos = np.full(hor, cfg.a_x)
        wpos[-1] = cfg.a_terminal
        q[xcol[..., :d]] = -2.0 * wpos[None, :, None] * (ref[:, 1:] - pos[:, None])
        q[ucol[:, 0]] += -2.0 * cfg.a_u_tilde * u_prev
        q[wcol] = -2.0 * cfg.c_omega
        if n_slack:
            q[scol] = float(cfg.cbf_slack_weight)

        def make_p() -> sp.csc_matrix:
            diag = np.zeros(nv)
            diag[xcol[..., :d]] = 2.0 * wpos[None, :, None]
            diag[xcol[:, -1, d:]] += 2.0 * cfg.a_terminal_vel
            wdu = cfg.a_du / dt**2
            du_count = np.full(hor, 2.0)
            du_count[[0, -1]] = 1.0 if hor > 1 else 0.0
            diag[ucol] = 2.0 * cfg.a_u + 2.0 * wdu * du_count[None, :, None]
            diag[ucol[:, 0]] += 2.0 * cfg.a_u_tilde
            diag[wcol] = 2.0 * cfg.c_omega
            diag[tcol] = 2.0 * cfg.c_theta
            if n_slack:
                diag[scol] = 2.0 * float(cfg.cbf_slack_weight)
            mat = sp.diags(diag, format="coo")
            if hor > 1:  # coupling of u_{k-1} and u_k from the rate term, upper triangle only
                r_, c_ = ucol[:, :-1].ravel(), ucol[:, 1:].ravel()
                mat = mat + sp.coo_matrix((np.full(r_.shape, -2.0 * wdu), (r_, c_)), shape=(nv, nv))
            return sp.csc_matrix(mat)

        pbar = guess
        total_it, total_t, used, status = 0, 0.0, 0, "not solved"
        best: tuple[FloatArray, FloatArray, FloatArray, FloatArray] | None = None
        retried = False
        while used < cfg.sqp_iterations + int(retried):
            h, g = self._geometry(pbar, rad, pairs, obs_at, trf)
            h0 = h[:, :1]
            h_ref = np.maximum(h[:, :hor], np.minimum(0.0, h0) * (1.0 - cfg.gamma) ** ks)
            crow = r_cbf + np.arange(n_cbf).reshape(-1, hor)  # pairs are sorted by owner, as is wcol
            pc = xcol[pairs.owner][..., :d]  # (P, H, d) p_{k+1} columns
            p_loc = pbar - pos[:, None]
            cbf_lo = np.einsum("pkd,pkd->pk", g[:, 1:], p_loc[pairs.owner, 1:]) - h[:, 1:] + cfg.backoff_m
            # CLF rows, V linearised at pbar: V(p) ~ a^T p + C with a = 2 (pbar - goal).
            av = 2.0 * (pbar - goal[:, None])
            cv = np.sum((pbar - goal[:, None]) ** 2, axis=2) - np.sum(av * p_loc, axis=2)
            cv[:, 0] = np.sum((pos - goal) ** 2, axis=1)  # V(x_0) is exact: x_0 is data
            lrow = r_clf + np.arange(n * hor).reshape(n, hor)
            parts_r = dr + [r_bnd + np.arange(nv), np.repeat(crow[..., None], d, 2), crow,
                            np.repeat(lrow[..., None], d, 2), lrow]
            parts_c = dc + [np.arange(nv), pc, wcol, xcol[..., :d], tcol]
            parts_v = dv + [np.ones(nv), g[:, 1:], -(1.0 - cfg.gamma) * h_ref, av[:, 1:], np.full((n, hor), -1.0)]
            if n_slack and n_cbf:
                parts_r.append(crow)
                parts_c.append(scol[pairs.owner])
                parts_v.append(np.ones(crow.shape))
            if hor > 1:
                parts_r.append(np.repeat(lrow[:, 1:, None], d, 2))
                parts_c.append(xcol[:, :-1, :d])
                parts_v.append(-(1.0 - cfg.alpha) * av[:, 1:hor])
            a_rows = np.concatenate([np.ravel(x) for x in parts_r]).astype(np.int64)
            a_cols = np.concatenate([np.ravel(x) for x in parts_c]).astype(np.int64)
            a_vals = np.concatenate([np.ravel(x) for x in parts_v]).astype(float)
            clf_hi = (1.0 - cfg.alpha) * cv[:, :hor] - cv[:, 1:]
            lower = np.concatenate([dyn_rhs.ravel(), lo_v, cbf_lo.ravel(), np.full(n * hor, -np.inf)])
            upper = np.concatenate([dyn_rhs.ravel(), hi_v, np.full(n_cbf, np.inf), clf_hi.ravel()])
            sol = qp.solve(key, make_p, q, a_rows, a_cols, a_vals, lower, upper)
            self.qp_count += 1
            total_it, total_t, used, status = total_it + sol.iterations, total_t + sol.run_time_s, used + 1, sol.status
            if not sol.solved:
                if best is None and not retried:
                    # Re-linearise around the braking rollout: it satisfies its own linearised rows
                    # whenever braking is truly safe, so this QP is feasible in that case.
                    retried = True
                    pbar = rollout(pos, vel, brake_plan(vel, a_max, hor, dt), dt)[0]
                    continue
                break
            u = np.clip(sol.x[ucol], -a_max, a_max)
            p_new, v_new = rollout(pos, vel, u, dt)
            omega = sol.x[wcol] if n_cbf else np.ones((0, hor))
            best = (p_new, v_new, u, np.maximum(sol.x[tcol], 0.0))
            step = float(np.max(np.abs(p_new - pbar)))
            pbar = p_new
            if step < cfg.sqp_tol_m:
                break
        fb = np.zeros(n, dtype=bool)
        if best is None:
            u = brake_plan(vel, a_max, hor, dt)
            p_new, v_new = rollout(pos, vel, u, dt)
            best, fb[:] = (p_new, v_new, u, np.zeros((n, hor))), True
            status, omega = f"brake_fallback (osqp: {status})", np.ones((pairs.owner.shape[0], hor))
        elif status != "solved":
            status = f"solved (sqp stopped early: {status})"
        h_fin, _ = self._geometry(best[0], rad, pairs, obs_at, trf)
        min_h, om_min = np.full(n, np.inf), np.ones(n)
        if pairs.owner.size:
            np.minimum.at(min_h, pairs.owner, h_fin[:, 1:].min(axis=1))
            np.minimum.at(om_min, pairs.owner, omega.min(axis=1))
        return MpcResult(success=not fb.any(), status=status, iterations=total_it, solve_time_s=total_t,
                         sqp_iterations=used, fallback=fb, pos_m=best[0], vel_mps=best[1], u_mps2=best[2],
                         theta=best[3], omega_min=np.clip(om_min, 0.0, 1.0), min_h_m=min_h)


# -- event triggering (eq 37-38) ---------------------------------------------------------------
@dataclass(frozen=True)
class Plan:
    """A cached optimal sequence: states at t_p + k dt (k = 0..H) and the inputs between them."""

    pos_m: FloatArray  # (H+1, d)
    vel_mps: FloatArray  # (H+1, d)
    u_mps2: FloatArray  # (H, d)
    dt_s: float

    @property
    def steps(self) -> int:
        return int(self.u_mps2.shape[0])

    def published(self, offset: int, steps: int) -> FloatArray:
        """Positions from step `offset` on, (steps+1, d), continued at the final velocity past the end."""
        tail = self.pos_m[offset:]
        extra = steps + 1 - tail.shape[0]
        if extra <= 0:
            return tail[: steps + 1].copy()
        ext = self.pos_m[-1] + np.arange(1, extra + 1)[:, None] * self.dt_s * self.vel_mps[-1]
        return np.concatenate([tail, ext])


TRIGGER_REASONS = ("no_plan", "always", "plan_exhausted", "state_deviation", "obstacle", "uav_conflict")


@dataclass(frozen=True)
class EventTrigger:
    """Decides whether a UAV re-solves its MPC or keeps playing its cached plan.

    Paper conditions: 'obstacle' (eq 37: g = d_safe - d_pred >= 0 anywhere on the rest of the
    cached plan, d_pred the distance from the planned position to the obstacle surface as the
    obstacle is predicted now, d_safe = obstacle margin + UAV radius, i.e. h <= 0) and
    'uav_conflict' (eq 38: ||p_i^pred - p_j^plan|| - d_safe^uav_ij <= 0 for another UAV's
    published plan, d_safe^uav_ij = r_i + r_j + pair margin; the paper's "g >= 0 fires" sign
    would fire on every conflict-FREE pair, so the conflict side is taken).
    Additions (not in the paper): 'no_plan', 'plan_exhausted' (fewer than min_remaining_steps
    inputs left, so the plan still looks far enough ahead when it is replaced),
    'state_deviation' (|p - p_plan| > pos_tol_m or |v - v_plan| > vel_tol_mps: the vehicle is
    not where the plan assumed, e.g. wind) and 'always' (a re-solve-every-step baseline).
    """

    dt_s: float
    pair_margin_m: float = 0.2
    min_remaining_steps: int = 1
    pos_tol_m: float = 0.3
    vel_tol_mps: float = 0.5
    always: bool = False

    def __post_init__(self) -> None:
        if not self.dt_s > 0 or self.min_remaining_steps < 1 or self.pos_tol_m < 0 or self.vel_tol_mps < 0:
            raise ControlError("need dt_s > 0, min_remaining_steps >= 1 and non-negative tolerances")

    def check(self, plan: Plan | None, offset: int, pos_m: FloatArray, vel_mps: FloatArray, radius_m: float,
              obstacles: Obstacles | None = None, traffic: Traffic | None = None,
              self_index: int | None = None) -> tuple[str, ...]:
        """Reasons to re-solve now (empty: play plan.u_mps2[offset]). Traffic entries owned by
        self_index (>= 0) are this UAV's own published plan and are skipped."""
        if plan is None:
            return ("no_plan",)
        pos, vel = np.asarray(pos_m, dtype=float), np.asarray(vel_mps, dtype=float)
        reasons: list[str] = ["always"] if self.always else []
        remaining = plan.steps - offset
        if remaining < self.min_remaining_steps:
            reasons.append("plan_exhausted")
        if remaining < 0:
            return tuple(reasons)
        k_now = min(offset, plan.steps)
        if (np.linalg.norm(pos - plan.pos_m[k_now]) > self.pos_tol_m
                or np.linalg.norm(vel - plan.vel_mps[k_now]) > self.vel_tol_mps):
            reasons.append("state_deviation")
        ahead = plan.pos_m[k_now:]  # the rest of the cached plan, ahead[k] at t + k dt
        if obstacles is not None and obstacles.count:
            idx = np.arange(obstacles.count)
            for k in range(ahead.shape[0]):
                o_k = obstacles.predicted(k * self.dt_s)
                d_pred, _ = obstacle_distance(np.repeat(ahead[k][None], obstacles.count, 0), o_k, idx)
                if np.any(o_k.margin_m + radius_m - d_pred >= 0.0):  # eq 37
                    reasons.append("obstacle")
                    break
        if traffic is not None and traffic.pos_m.shape[0]:
            others = np.ones(traffic.pos_m.shape[0], dtype=bool) if self_index is None else traffic.owner != self_index
            steps = min(ahead.shape[0], traffic.pos_m.shape[1])
            gap = (np.linalg.norm(ahead[None, :steps] - traffic.pos_m[others, :steps], axis=2)
                   - (radius_m + traffic.radius_m[others] + self.pair_margin_m)[:, None])
            if gap.size and gap.min() <= 0.0:  # eq 38
                reasons.append("uav_conflict")
        return tuple(reasons)


def _reach_m(config: MpcConfig, vel: FloatArray, d: int) -> FloatArray:
    """Bound on how far a UAV can get from where it is within one horizon."""
    a_max, v_max = config.limits(d)
    vbar = np.maximum(np.linalg.norm(vel, axis=1), np.linalg.norm(v_max))
    return config.horizon * config.dt_s * (vbar + 0.5 * config.dt_s * np.linalg.norm(a_max))


def trigger_batch(trigger: EventTrigger, config: MpcConfig, has_plan: BoolArray, offset: IntArray,
                  plan_pos: FloatArray, plan_vel: FloatArray, pos: FloatArray, vel: FloatArray, rad: FloatArray,
                  obstacles: Obstacles | None, published: FloatArray, candidates: tuple[IntArray, IntArray],
                  check: BoolArray) -> dict[str, BoolArray]:
    """EventTrigger.check for many UAVs at once: reason -> (n,) mask (only where `check`).

    plan_* are (n, H+1, d) cached plans (rows without a plan are ignored), offset the step each
    plan is at, published (n, H+1, d) every UAV's published plan, candidates the UAV pairs (i, j)
    that can come within reach of each other this horizon (both orders)."""
    n, hor = pos.shape[0], config.horizon
    none = np.zeros(n, dtype=bool)
    out = {r: none.copy() for r in TRIGGER_REASONS}
    out["no_plan"] = check & ~has_plan
    live = check & has_plan
    if trigger.always:
        out["always"] = live.copy()
    remaining = hor - offset
    out["plan_exhausted"] = live & (remaining < trigger.min_remaining_steps)
    live &= remaining >= 0
    k_now = np.clip(offset, 0, hor)
    rows = np.arange(n)
    out["state_deviation"] = live & ((np.linalg.norm(pos - plan_pos[rows, k_now], axis=1) > trigger.pos_tol_m)
                                     | (np.linalg.norm(vel - plan_vel[rows, k_now], axis=1) > trigger.vel_tol_mps))
    # ahead[i, k] = plan position k steps from now; valid while k_now + k <= H.
    ks = np.arange(hor + 1)
    idx = k_now[:, None] + ks[None, :]
    valid = idx <= hor
    ahead = plan_pos[rows[:, None], np.minimum(idx, hor)]
    if obstacles is not None and obstacles.count and live.any():
        reach = _reach_m(config, vel, pos.shape[1])
        drift = hor * trigger.dt_s * (np.linalg.norm(obstacles.vel_mps, axis=1)
                                      + np.maximum(obstacles.radius_rate_mps, 0.0))
        ball = reach + rad + float(np.max(obstacles.radius_m + obstacles.margin_m + drift)) + 1e-9
        live_idx = np.flatnonzero(live)
        ii, oo = _ball_pairs(pos[live_idx, :2], ball[live_idx], obstacles.pos_m[:, :2])
        ii = live_idx[ii]
        hit = np.zeros(ii.shape[0], dtype=bool)
        for k in range(hor + 1):
            sel = np.flatnonzero(valid[ii, k] & ~hit)
            if sel.size == 0:
                continue
            o_k = obstacles.predicted(k * trigger.dt_s)
            d_pred, _ = obstacle_distance(ahead[ii[sel], k], o_k, oo[sel])
            hit[sel] |= o_k.margin_m[oo[sel]] + rad[ii[sel]] - d_pred >= 0.0  # eq 37
        out["obstacle"][ii[hit]] = True
    ci, cj = candidates
    sel = live[ci] & (ci != cj)
    ci, cj = ci[sel], cj[sel]
    if ci.size:
        steps = np.minimum(hor + 1 - k_now[ci], published.shape[1])
        gap = (np.linalg.norm(ahead[ci] - published[cj], axis=2)
               - (rad[ci] + rad[cj] + trigger.pair_margin_m)[:, None])
        gap[ks[None, :] >= steps[:, None]] = np.inf
        conflict = gap.min(axis=1) <= 0.0  # eq 38
        out["uav_conflict"][ci[conflict]] = True
    return out


@dataclass(frozen=True)
class ControlStep:
    u_mps2: FloatArray  # (n, d) inputs to apply now
    fired: BoolArray  # (n,) which UAVs' triggers fired
    reasons: tuple[tuple[str, ...], ...]
    results: tuple[MpcResult, ...]  # MPC solves of this step (priority rounds after the first)
    ref_pos_m: FloatArray | None = None  # (n, d) plan state the input starts from (a setpoint to track)
    ref_vel_mps: FloatArray | None = None


class EventTriggeredMpc:
    """Cluster controller: checks every UAV's trigger, re-solves the fired ones together as one
    block-diagonal problem (each avoiding the others' published plans, non-cooperatively), plays
    cached plans otherwise.

    Solving simultaneously against each other's OLD plans can yield new plans that conflict, and
    the next tick would flip-flop. The GCS is central, so it breaks the tie by priority: a fired
    UAV whose new plan conflicts with a lower-index UAV's plan re-solves against the fresh plans
    (at most max_rounds solves per tick; what is left is caught by the trigger next tick).
    solve_count counts MPC solves; uav_solve_count the UAV plans they produced.

    Everything per UAV is an array (plans (n, H+1, d)), triggers are evaluated for all UAVs at
    once with k-d tree candidate pairs, so one controller can carry many independent clusters
    (e.g. benchmark rounds laid out far apart) at the cost of one OSQP call per tick. `active`
    leaves UAVs out (landed, retired): they are neither checked, solved nor published."""

    def __init__(self, config: MpcConfig, n_uav: int, trigger: EventTrigger | None = None,
                 max_rounds: int = 3) -> None:
        if n_uav < 1 or max_rounds < 1:
            raise ControlError("n_uav and max_rounds must be >= 1")
        self.config, self.n_uav, self.max_rounds = config, n_uav, max_rounds
        self.trigger = trigger or EventTrigger(dt_s=config.dt_s, pair_margin_m=config.pair_margin_m,
                                               min_remaining_steps=max(1, config.horizon // 2))
        if abs(self.trigger.dt_s - config.dt_s) > 1e-12:
            raise ControlError("trigger and MPC must use the same dt_s")
        self.mpc = DcbfMpc(config)
        self._has_plan = np.zeros(n_uav, dtype=bool)
        self._plan_pos: FloatArray | None = None
        self._plan_vel: FloatArray | None = None
        self._plan_u: FloatArray | None = None
        self._offset = np.zeros(n_uav, dtype=np.int64)
        self._u_last: FloatArray | None = None
        self.trigger_counts: Counter[str] = Counter()
        self.uav_solve_count = 0
        self.steps = 0

    @property
    def solve_count(self) -> int:
        return self.mpc.solve_count

    def _published(self, pos: FloatArray, vel: FloatArray) -> FloatArray:
        """(n, H+1, d): the rest of each plan from its current step, continued at the plan's final
        velocity past its end; constant velocity for a UAV without a plan."""
        hor, dt = self.config.horizon, self.config.dt_s
        ks = np.arange(hor + 1)
        out = pos[:, None] + ks[None, :, None] * dt * vel[:, None]
        has = np.flatnonzero(self._has_plan)
        if has.size:
            assert self._plan_pos is not None and self._plan_vel is not None
            idx = np.clip(self._offset[has], 0, hor)[:, None] + ks[None, :]
            inside = np.minimum(idx, hor)
            rows = has[:, None]
            tail = self._plan_pos[rows, inside]
            extra = np.maximum(idx - hor, 0)[..., None] * dt * self._plan_vel[has, hor][:, None]
            out[has] = tail + extra
        return out

    def _candidates(self, pos: FloatArray, vel: FloatArray, rad: FloatArray,
                    act: IntArray) -> tuple[IntArray, IntArray]:
        """UAV pairs (both orders, among `act`) that could meet within a horizon."""
        if act.size < 2:
            z = np.zeros(0, dtype=np.int64)
            return z, z
        reach = _reach_m(self.config, vel[act], pos.shape[1])
        radius = 2.0 * float(reach.max()) + 2.0 * float(rad[act].max()) + self.config.pair_margin_m + 1e-9
        pairs = cKDTree(pos[act]).query_pairs(radius, output_type="ndarray").astype(np.int64)
        i, j = act[pairs[:, 0]], act[pairs[:, 1]]
        return np.concatenate([i, j]), np.concatenate([j, i])

    def _solve(self, idx: IntArray, act: IntArray, pos: FloatArray, vel: FloatArray, goal: FloatArray,
               rad: FloatArray, obstacles: Obstacles | None, ref_pos_m: FloatArray | None) -> MpcResult:
        assert self._u_last is not None
        hor, n, d = self.config.horizon, pos.shape[0], pos.shape[1]
        pub = self._published(pos, vel)
        where = np.full(n, -1, dtype=np.int64)
        where[idx] = np.arange(idx.size)
        ref = None if ref_pos_m is None else np.asarray(ref_pos_m, dtype=float)[idx]
        res = self.mpc.solve(pos[idx], vel[idx], goal[idx], rad[idx], obstacles=obstacles,
                             traffic=Traffic(pub[act], rad[act], where[act]), u_prev_mps2=self._u_last[idx],
                             ref_pos_m=ref, guess_pos_m=pub[idx])
        self.uav_solve_count += idx.size
        if self._plan_pos is None:
            self._plan_pos, self._plan_vel = np.zeros((n, hor + 1, d)), np.zeros((n, hor + 1, d))
            self._plan_u = np.zeros((n, hor, d))
        assert self._plan_vel is not None and self._plan_u is not None
        self._plan_pos[idx], self._plan_vel[idx], self._plan_u[idx] = res.pos_m, res.vel_mps, res.u_mps2
        self._has_plan[idx] = True
        # A braking plan is played for this step but not cached: the UAV re-solves next tick.
        self._offset[idx] = np.where(res.fallback, -1, 0)
        return res

    def step(self, pos_m: FloatArray, vel_mps: FloatArray, goal_m: FloatArray, radius_m: float | FloatArray,
             obstacles: Obstacles | None = None, ref_pos_m: FloatArray | None = None,
             active: BoolArray | None = None) -> ControlStep:
        pos = np.asarray(pos_m, dtype=float)
        if pos.ndim != 2 or pos.shape[0] != self.n_uav:
            raise ControlError(f"pos_m must be ({self.n_uav}, d), got {pos.shape}")
        n, d = pos.shape
        hor = self.config.horizon
        vel = np.asarray(vel_mps, dtype=float).reshape(n, d)
        goal = np.broadcast_to(np.asarray(goal_m, dtype=float), (n, d))
        rad = np.broadcast_to(np.asarray(radius_m, dtype=float), (n,))
        on = np.ones(n, dtype=bool) if active is None else np.asarray(active, dtype=bool).reshape(n)
        if self._u_last is None or self._u_last.shape != (n, d):
            self._u_last = np.zeros((n, d))
        if self._plan_pos is not None and self._plan_pos.shape[2] != d:
            raise ControlError(f"the controller's plans are {self._plan_pos.shape[2]}-D, got {d}-D states")
        braked = self._offset < 0
        self._has_plan[braked | ~on] = False  # last step braked (or retired): no plan to keep
        self._offset[braked] = 0
        act = np.flatnonzero(on)
        cand = self._candidates(pos, vel, rad, act)
        if self._plan_pos is None:
            plan_pos = plan_vel = np.zeros((n, hor + 1, d))
        else:
            plan_pos, plan_vel = self._plan_pos, self._plan_vel
        assert plan_vel is not None
        masks = trigger_batch(self.trigger, self.config, self._has_plan, self._offset, plan_pos, plan_vel, pos,
                              vel, rad, obstacles, self._published(pos, vel), cand, on)
        names = [r for r in TRIGGER_REASONS if masks[r].any()]
        for r in names:
            self.trigger_counts[r] += int(masks[r].sum())
        fired = np.zeros(n, dtype=bool)
        for r in names:
            fired |= masks[r]
        reasons = tuple(tuple(r for r in names if masks[r][i]) for i in range(n))
        results: list[MpcResult] = []
        todo = np.flatnonzero(fired)
        ci, cj = cand
        lower = cj < ci  # j < i: j has priority over i
        ci, cj = ci[lower], cj[lower]
        while todo.size and len(results) < self.max_rounds:
            results.append(self._solve(todo, act, pos, vel, goal, rad, obstacles, ref_pos_m))
            if ci.size == 0:
                break
            pub = self._published(pos, vel)
            gap = (np.linalg.norm(pub[ci] - pub[cj], axis=2).min(axis=1)
                   - (rad[ci] + rad[cj] + self.config.pair_margin_m))
            bad = np.zeros(n, dtype=bool)
            bad[ci[gap <= 0]] = True
            todo = np.flatnonzero(bad & fired)
        u = np.zeros((n, d))
        ref_p, ref_v = pos.copy(), vel.copy()
        has = np.flatnonzero(self._has_plan & on)
        if has.size:
            assert self._plan_u is not None and self._plan_pos is not None and self._plan_vel is not None
            k = np.maximum(self._offset[has], 0)
            u[has] = self._plan_u[has, np.minimum(k, hor - 1)]
            ref_p[has] = self._plan_pos[has, np.minimum(k, hor)]
            ref_v[has] = self._plan_vel[has, np.minimum(k, hor)]
            self._offset[has] = np.where(self._offset[has] >= 0, self._offset[has] + 1, self._offset[has])
        self._u_last = u
        self.steps += 1
        return ControlStep(u, fired, reasons, tuple(results), ref_p, ref_v)
