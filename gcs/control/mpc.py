"""Event-triggered DCBF-MPC (paper eq 35-38) with the CLF conflict-resolution factor Theta.

Per UAV: double integrator x = [p, v], u = a, horizon H steps of dt, positions relative to the
UAV's own start (metres of motion, so OSQP's tolerances mean the same far from the origin).

    min  sum_k w_p ||p_k - r_k||^2 (w_T at k = H) + w_v ||v_k - r'_k||^2 + w_u ||u_k||^2
         + w_du ||u_k - u_{k-1}||^2 + w_ut ||u_0 - u~||^2 + c_Theta Theta_k^2
         + c_omega sum (omega_kj - 1)^2 + rho_1 s_k + rho_2 s_k^2
    s.t. dynamics; |u_k| <= a_max and |v_k| <= v_max as norms (inscribed polygons, see below);
         D-CBF  h_j(x_{k+1}) + s_k >= omega_kj (1 - gamma) h_ref,kj,  0 <= omega_kj <= 1   (eq 33/35)
         CLF    V(x_{k+1}) <= (1 - alpha) V(x_k) + Theta_k,  Theta_k >= 0,  s_k >= 0

Why this shape (measured, see bench/bench_avoidance.py):
  * The drive to the goal is a tracking cost to a reference r_k in metres: a carrot that leaves
    the UAV's position towards the goal at cruise speed (or a caller-given path). The paper's CLF
    V = ||p - p_goal||^2 is kept as the relaxed constraint with its Theta, but normalised by its
    value at the start, V0: in m^2 it reached ~2,500 far from the goal and dominated the cost
    (OSQP needed thousands of iterations and traded slack against it).
  * FIXED sparsity: every UAV has exactly K D-CBF slots per step (the K objects - obstacles or
    other UAVs' published plans - with the smallest h along the initial guess); unused slots keep
    their entries with value 0 and lower bound -inf. Every UAV's problem then has the same
    pattern, so one OSQP solver per batch size is set up once and afterwards only update()d and
    warm-started; a batch is padded to a size bucket (1, 2, 3, 4, 6, 8, 12, ...).
  * Norm limits: |u| <= a_max and |v| <= v_max are inscribed regular polygons (8 sides by default,
    its vertices on the circle), rotated so a vertex points along the UAV's way to the goal: the
    plan never exceeds the norm limit (the same limit every benchmark method gets) and still
    reaches full speed on its way. In 3-D the vertical axis keeps a box.
  * One shared slack s_k per UAV and step keeps every QP feasible; its weights make it an exact
    penalty (s = 0 whenever the rows can be met), so plans only enter the margin when nothing
    else is possible, and the result reports how far (min_h_m).
  * per_uav_solves: the same QPs solved one UAV at a time on ONE persistent solver (update + warm
    start + solve; every UAV's pattern is identical): each stops after its own iterations instead of
    running as long as the hardest UAV of a block (benchmark: 1.3 vs 2.4 ms of OSQP per UAV plan).
The signed distance to a disc / capped cylinder / other UAV is convex, so the linearised rows are
inner approximations: the TRUE h of the returned plan is at least the linear one. Where the guess
runs INTO an object, the row is the half-plane facing the UAV instead (_face_the_uav). A second
SQP iteration (re-linearised at the first plan) runs only for UAVs whose plan moved more than
sqp_tol_m from the guess or needed slack; a plan still needing slack is re-tried from three other
guesses (brake, swerve left, swerve right) and the least-slack plan is kept.

h_ref,kj = max(h_j(xbar_k), min(0, h_j(x_0)) (1 - gamma)^k): with a safe current state h_ref >= 0,
so an accepted plan without slack has h >= 0 at every step; from an unsafe state it must recover
at least geometrically.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp
from scipy.spatial import cKDTree

from .barrier import FloatArray, IntArray, Obstacles, obstacle_distance
from .errors import ControlError
from .safety import BoolArray

_MPC_OSQP: dict[str, Any] = {
    "verbose": False,
    "eps_abs": 1e-3,
    "eps_rel": 1e-3,
    "polishing": False,
    "max_iter": 1000,
    "warm_starting": True,
    "adaptive_rho": True,
    "check_termination": 5,
}
_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512)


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
    per_uav_solves: bool = False  # one small QP per UAV (on one persistent solver) instead of one block
    osqp_settings: Mapping[str, Any] = field(default_factory=dict)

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
        u[:, k, :2] = _clip_norm(want[:, :2], float(a_max[0]))
        v = v + dt_s * u[:, k]
    return u


def _clip_norm(vec: FloatArray, limit: float) -> FloatArray:
    norm = np.linalg.norm(vec, axis=-1, keepdims=True)
    return vec * np.minimum(1.0, limit / np.maximum(norm, 1e-12))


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


def _bucket(n: int) -> int:
    for b in _BUCKETS:
        if b >= n:
            return b
    return int(-(-n // _BUCKETS[-1]) * _BUCKETS[-1])


class _Layout:
    """Index bookkeeping of ONE UAV's QP (every UAV's is identical) and its sparsity pattern."""

    def __init__(self, hor: int, d: int, slots: int, sides: int) -> None:
        self.hor, self.d, self.slots, self.sides = hor, d, slots, sides
        ks = np.arange(hor)
        self.pcol = ks[:, None] * d + np.arange(d)  # (H, d): p_{k+1}
        self.vcol = hor * d + self.pcol  # v_{k+1}
        self.ucol = 2 * hor * d + self.pcol  # u_k
        self.scol = 3 * hor * d + ks  # s_k
        self.tcol = self.scol + hor  # Theta_k
        self.wcol = 3 * hor * d + 2 * hor + ks[:, None] * slots + np.arange(slots)  # (H, K) omega
        self.nv = 3 * hor * d + 2 * hor + hor * slots
        n_box = d - 2  # vertical axis (3-D) keeps box rows
        r = 0
        self.r_dp = r + self.pcol.copy()
        r += hor * d
        self.r_dv = r + self.pcol.copy()
        r += hor * d
        self.r_au = r + ks[:, None] * (sides + n_box) + np.arange(sides + n_box)  # (H, sides + box)
        r += hor * (sides + n_box)
        self.r_av = r + ks[:, None] * (sides + n_box) + np.arange(sides + n_box)
        r += hor * (sides + n_box)
        self.r_cbf = r + ks[:, None] * slots + np.arange(slots)  # (H, K)
        r += hor * slots
        self.r_clf = r + ks
        r += hor
        self.r_bs, self.r_bt = r + ks, r + hor + ks
        r += 2 * hor
        self.r_bw = r + ks[:, None] * slots + np.arange(slots)
        r += hor * slots
        self.m = r
        # The triplets in a fixed order; values() below fills them in the same order.
        rows, cols = [], []

        def add(rr: Any, cc: Any) -> None:
            rr, cc = np.broadcast_arrays(np.asarray(rr), np.asarray(cc))
            rows.append(rr.ravel())
            cols.append(cc.ravel())

        add(self.r_dp, self.pcol)  # p_{k+1}
        add(self.r_dp[1:], self.pcol[:-1])  # -p_k
        add(self.r_dp[1:], self.vcol[:-1])  # -dt v_k
        add(self.r_dp, self.ucol)  # -dt^2/2 u_k
        add(self.r_dv, self.vcol)
        add(self.r_dv[1:], self.vcol[:-1])
        add(self.r_dv, self.ucol)
        for r_poly, col in ((self.r_au, self.ucol), (self.r_av, self.vcol)):
            for ax in range(2):
                add(r_poly[:, :sides], col[:, ax:ax + 1])
            if n_box:
                add(r_poly[:, sides], col[:, 2])
        add(self.r_cbf[:, :, None], self.pcol[:, None, :])  # g^T p_{k+1}
        add(self.r_cbf, self.scol[:, None])  # + s_k
        add(self.r_cbf, self.wcol)  # - omega (1 - gamma) h_ref
        add(self.r_clf[:, None], self.pcol)  # a_{k+1}^T p_{k+1}
        add(self.r_clf[1:, None], self.pcol[:-1])  # -(1 - alpha) a_k^T p_k
        add(self.r_clf, self.tcol)  # - Theta_k
        add(self.r_bs, self.scol)
        add(self.r_bt, self.tcol)
        add(self.r_bw, self.wcol)
        self.rows = np.concatenate(rows).astype(np.int64)
        self.cols = np.concatenate(cols).astype(np.int64)
        self.order = np.lexsort((self.rows, self.cols))  # triplet order -> CSC data order
        if np.unique(self.rows * self.nv + self.cols).size != self.rows.size:
            raise AssertionError("duplicate entries in the MPC pattern")
        self.a_one = sp.csc_matrix((np.ones(self.rows.size), (self.rows, self.cols)), shape=(self.m, self.nv))
        self.a_one.sort_indices()

    def block_a(self, count: int) -> sp.csc_matrix:
        """Block-diagonal pattern of `count` UAVs (values 1), CSC data in block-major order."""
        return sp.block_diag([self.a_one] * count, format="csc")


class DcbfMpc:
    """DCBF-MPC for n UAVs solved as one block-diagonal OSQP problem (n = 1 for a single UAV).

    Solvers are kept per batch-size bucket; the pattern of a bucket never changes, so after its
    first setup every solve is update() + warm start + solve()."""

    def __init__(self, config: MpcConfig) -> None:
        self.config = config
        self._settings = {**_MPC_OSQP, **dict(config.osqp_settings)}
        self._layouts: dict[int, _Layout] = {}
        self._solvers: dict[tuple[int, int], osqp.OSQP] = {}
        self._p_cache: dict[tuple[int, int], sp.csc_matrix] = {}
        self._a_blocks: dict[tuple[int, int], sp.csc_matrix] = {}
        self._last: tuple[sp.csc_matrix, sp.csc_matrix, FloatArray, FloatArray, FloatArray, FloatArray,
                          FloatArray] | None = None
        self.solve_count = 0  # calls of solve()
        self.qp_count = 0  # OSQP solves
        self.setup_count = 0  # OSQP setups (one per batch bucket and dimension)
        self.iterations: list[int] = []  # OSQP iterations of every QP (a diagnostic)
        self._obs_cache: tuple[Obstacles, tuple[float, float, float], list[Obstacles]] | None = None
        self.retries = 0  # UAV plans re-tried from other guesses because they needed slack
        self.retries_improved = 0
        self.qp_times_s: list[tuple[int, float]] = []  # (UAVs in the QP, OSQP run time)

    @property
    def qp(self) -> DcbfMpc:
        """Duck-types PersistentQP for tests: problem() and last of the most recent QP."""
        return self

    @property
    def last(self) -> Any:
        if self._last is None:
            raise ControlError("no problem has been solved yet")
        _, _, _, _, _, x, y = self._last

        class _Sol:
            pass

        sol = _Sol()
        sol.x, sol.y = x, y  # type: ignore[attr-defined]
        return sol

    def problem(self) -> tuple[sp.csc_matrix, FloatArray, sp.csc_matrix, FloatArray, FloatArray]:
        """(P upper triangle, q, A, l, u) of the last QP."""
        if self._last is None:
            raise ControlError("no problem has been solved yet")
        p_mat, a_mat, q, lower, upper, _, _ = self._last
        return p_mat, q, a_mat, lower, upper

    def _layout(self, d: int) -> _Layout:
        if d not in self._layouts:
            cfg = self.config
            self._layouts[d] = _Layout(cfg.horizon, d, cfg.slots, cfg.polygon_sides)
        return self._layouts[d]

    def _p_one(self, lay: _Layout) -> sp.csc_matrix:
        cfg, hor = self.config, self.config.horizon
        diag = np.zeros(lay.nv)
        wpos = np.full(hor, cfg.w_track)
        wpos[-1] = cfg.w_terminal
        diag[lay.pcol] = 2.0 * wpos[:, None]
        diag[lay.vcol] = 2.0 * cfg.w_vel
        du_count = np.full(hor, 2.0)
        du_count[-1] = 1.0
        du_count[0] = 1.0 if hor > 1 else 0.0
        diag[lay.ucol] = 2.0 * cfg.w_u + 2.0 * cfg.w_du * du_count[:, None]
        diag[lay.ucol[0]] += 2.0 * cfg.w_u_tilde
        diag[lay.scol] = 2.0 * cfg.slack_quadratic
        diag[lay.tcol] = 2.0 * cfg.c_theta
        diag[lay.wcol] = 2.0 * cfg.c_omega
        mat = sp.diags(diag, format="coo")
        if hor > 1:  # u_{k-1} u_k coupling of the rate term, upper triangle
            r_, c_ = lay.ucol[:-1].ravel(), lay.ucol[1:].ravel()
            mat = mat + sp.coo_matrix((np.full(r_.shape, -2.0 * cfg.w_du), (r_, c_)), shape=(lay.nv, lay.nv))
        return sp.csc_matrix(mat)

    # -- public ------------------------------------------------------------------------------
    def solve(self, pos_m: FloatArray, vel_mps: FloatArray, goal_m: FloatArray, radius_m: float | FloatArray,
              *, obstacles: Obstacles | None = None, traffic: Traffic | None = None,
              u_prev_mps2: FloatArray | None = None, ref_pos_m: FloatArray | None = None,
              guess_pos_m: FloatArray | None = None, guess_u_mps2: FloatArray | None = None,
              warm_dual: FloatArray | None = None) -> MpcResult:
        """Plans for n UAVs. guess_pos_m (n, H+1, d): where to linearise (default: constant
        velocity); guess_u_mps2 (n, H, d) and warm_dual (n, m): OSQP warm start (a previous plan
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
        stamp = (float(obs.pos_m.sum()), float(obs.vel_mps.sum()), float(obs.radius_m.sum()))
        if self._obs_cache is not None and self._obs_cache[0] is obs and self._obs_cache[1] == stamp:
            obs_at = self._obs_cache[2]  # the same obstacles as the last solve (another wave)
        else:
            obs_at = [obs.predicted(k * cfg.dt_s) for k in range(hor + 1)]
            self._obs_cache = (obs, stamp, obs_at)
        slot_obs, slot_trf, active = self._select(pos, vel, rad, guess, obs_at, trf)
        lay = self._layout(d)
        # Warm start: the guess plan (inputs, their rollout), omega 1, no slack; duals if given.
        u0 = np.zeros((n, hor, d)) if guess_u_mps2 is None else np.asarray(guess_u_mps2, dtype=float).reshape(
            n, hor, d)
        x0 = self._primal_guess(lay, pos, vel, u0)
        y0 = np.zeros((n, lay.m)) if warm_dual is None or warm_dual.shape != (n, lay.m) else warm_dual
        out_u, theta, om_min, slack, fallback, dual, stats = self._sqp(
            lay, pos, vel, goal, rad, u_prev, ref, ref_vel, a_max, v_max, guess, x0, y0, slot_obs, slot_trf, active,
            obs_at, trf)
        total_it, total_t, used, statuses = stats
        retry = np.flatnonzero((slack > cfg.retry_slack_m) & ~fallback) if cfg.retry_slack_m is not None else []
        if len(retry):
            # A plan that needs slack may only reflect where it was linearised: re-plan those UAVs
            # from other guesses (brake; swerve left; swerve right) side by side in one QP and
            # keep whichever needs the least slack.
            alts = self._alternative_inputs(vel[retry], goal[retry] - pos[retry], a_max)
            g_n = len(alts)
            rep = np.repeat(retry, g_n)
            u_alt = np.concatenate([a[:, None] for a in alts], axis=1).reshape(-1, hor, d)
            p_alt, _ = rollout(pos[rep], vel[rep], u_alt, cfg.dt_s)
            x_alt = self._primal_guess(lay, pos[rep], vel[rep], u_alt)
            r_u, r_th, r_om, r_sl, r_fb, r_du, r_stats = self._sqp(
                lay, pos[rep], vel[rep], goal[rep], rad[rep], u_prev[rep], ref[rep], ref_vel[rep], a_max, v_max,
                p_alt, x_alt, np.zeros((rep.size, lay.m)), slot_obs[rep], slot_trf[rep], active[rep], obs_at, trf)
            total_it, total_t, used = total_it + r_stats[0], total_t + r_stats[1], used + r_stats[2]
            statuses |= r_stats[3]
            r_sl = np.where(r_fb, np.inf, r_sl).reshape(retry.size, g_n)
            best = np.argmin(r_sl, axis=1)
            pick = r_sl[np.arange(retry.size), best] < slack[retry] - 1e-3
            src = np.arange(retry.size) * g_n + best
            for arr, alt in ((out_u, r_u), (theta, r_th), (om_min, r_om), (slack, r_sl.reshape(-1)), (dual, r_du)):
                arr[retry[pick]] = alt[src[pick]]
            self.retries += int(retry.size)
            self.retries_improved += int(pick.sum())
        if fallback.any():
            out_u[fallback] = brake_plan(vel[fallback], a_max, hor, cfg.dt_s)
        p_fin, v_fin = rollout(pos, vel, out_u, cfg.dt_s)
        h_fin, _ = self._geometry(p_fin, rad, slot_obs, slot_trf, obs_at, trf)
        min_h = np.where(active[:, :, None], h_fin[:, :, 1:], np.inf).min(axis=(1, 2))
        status = "solved" if statuses <= {"solved"} else "solved (" + ", ".join(sorted(statuses)) + ")"
        if fallback.any():
            status = f"brake_fallback for {np.flatnonzero(fallback).tolist()} (osqp: {', '.join(sorted(statuses))})"
        return MpcResult(success=not fallback.any(), status=status, iterations=total_it, solve_time_s=total_t,
                         sqp_iterations=used, fallback=fallback, pos_m=p_fin, vel_mps=v_fin, u_mps2=out_u,
                         theta=theta, omega_min=om_min, min_h_m=min_h, slack_max_m=slack, dual=dual)

    # -- pieces ----------------------------------------------------------------------------------
    def _sqp(self, lay: _Layout, pos: FloatArray, vel: FloatArray, goal: FloatArray, rad: FloatArray,
             u_prev: FloatArray, ref: FloatArray, ref_vel: FloatArray, a_max: FloatArray, v_max: FloatArray,
             guess: FloatArray, x0: FloatArray, y0: FloatArray, slot_obs: IntArray, slot_trf: IntArray,
             active: BoolArray, obs_at: list[Obstacles], trf: Traffic) -> tuple[Any, ...]:
        """Linearise and iterate for every row: inputs, Theta, omega_min, slack, fallback, duals, stats."""
        cfg, hor = self.config, self.config.horizon
        n, d = pos.shape
        out_u = np.zeros((n, hor, d))
        theta, om_min, slack = np.zeros((n, hor)), np.ones(n), np.zeros(n)
        fallback = np.zeros(n, dtype=bool)
        dual = np.zeros((n, lay.m))
        todo = np.arange(n)
        pbar = guess
        total_it, total_t, used, statuses = 0, 0.0, 0, set()
        for it in range(cfg.sqp_iterations):
            if todo.size == 0:
                break
            h, g = self._geometry(pbar[todo], rad[todo], slot_obs[todo], slot_trf[todo], obs_at, trf, linearise=True)
            ok, x, y, n_it, run_t, status = self._qp(lay, todo, pos, vel, goal, u_prev, ref, ref_vel, a_max,
                                                    v_max, pbar, h, g, active[todo], x0[todo], y0[todo])
            total_it, total_t, used = total_it + n_it, total_t + run_t, used + 1
            statuses.add(status)
            u = x[:, lay.ucol]
            u[:, :, :2] = _clip_norm(u[:, :, :2], float(a_max[0]))
            if d == 3:
                u[:, :, 2] = np.clip(u[:, :, 2], -a_max[2], a_max[2])
            p_new, _ = rollout(pos[todo], vel[todo], u, cfg.dt_s)
            good = ok
            out_u[todo[good]] = u[good]
            theta[todo[good]] = np.maximum(x[good][:, lay.tcol], 0.0)
            w = x[:, lay.wcol]
            om_min[todo[good]] = np.clip(np.where(active[todo][:, None, :], w, 1.0).min(axis=(1, 2)), 0.0, 1.0)[good]
            s_now = np.maximum(x[:, lay.scol], 0.0).max(axis=1)
            slack[todo[good]] = s_now[good]
            dual[todo[good]] = y[good]
            if it == 0:  # a failed re-linearised QP keeps the first plan
                fallback[todo] = ~good
            moved = np.abs(p_new - pbar[todo]).max(axis=(1, 2))
            again = good & ((moved > cfg.sqp_tol_m) | (s_now > 0.01))
            pbar = pbar.copy()
            pbar[todo[good]] = p_new[good]
            x0[todo[good]] = x[good]
            y0[todo[good]] = y[good]
            todo = todo[again]
        return out_u, theta, om_min, slack, fallback, dual, (total_it, total_t, used, statuses)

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
        travelled = np.concatenate([np.zeros((n, 1)), np.cumsum(0.5 * (speed[:, 1:] + speed[:, :-1]) * cfg.dt_s,
                                                                axis=1)], axis=1)
        # Brake to stop at the goal: never faster than sqrt(2 a (dist - s)).
        s = np.minimum(travelled, dist[:, None])
        stop = np.sqrt(2.0 * acc * np.maximum(dist[:, None] - s, 0.0))
        speed = np.minimum(speed, stop)
        s = np.minimum(np.concatenate([np.zeros((n, 1)), np.cumsum(0.5 * (speed[:, 1:] + speed[:, :-1]) * cfg.dt_s,
                                                                   axis=1)], axis=1), dist[:, None])
        return pos[:, None] + s[..., None] * unit[:, None], speed[..., None] * unit[:, None]

    def _select(self, pos: FloatArray, vel: FloatArray, rad: FloatArray, guess: FloatArray, obs_at: list[Obstacles],
                trf: Traffic) -> tuple[IntArray, IntArray, BoolArray]:
        """The K objects each UAV gets rows for: (n, K) obstacle index or -1, traffic index or -1,
        and the active mask. Candidates within reach (k-d tree), ranked by their smallest h along
        the guess."""
        cfg, hor, k_slots = self.config, self.config.horizon, self.config.slots
        n, d = pos.shape
        a_max, v_max = cfg.limits(d)
        vbar = np.maximum(np.linalg.norm(vel, axis=1), np.linalg.norm(v_max))
        reach = hor * cfg.dt_s * (vbar + 0.5 * cfg.dt_s * np.linalg.norm(a_max)) + cfg.backoff_m
        cand_i, cand_o, cand_t, cand_h = [], [], [], []
        o0 = obs_at[0]
        if o0.count:
            drift = hor * cfg.dt_s * (np.linalg.norm(o0.vel_mps, axis=1) + np.maximum(o0.radius_rate_mps, 0))
            ball = reach + rad + float(np.max(o0.radius_m + o0.margin_m + drift)) + 1e-9
            ii, oo = _ball_pairs(pos[:, :2], ball, o0.pos_m[:, :2])
            if ii.size:
                hmin = np.full(ii.size, np.inf)
                for k in range(hor + 1):
                    dist, _ = obstacle_distance(guess[ii, k], obs_at[k], oo)
                    hmin = np.minimum(hmin, dist - obs_at[k].margin_m[oo] - rad[ii])
                dist0, _ = obstacle_distance(pos[ii], o0, oo)
                keep = dist0 - o0.margin_m[oo] - rad[ii] <= reach[ii] + drift[oo]
                cand_i.append(ii[keep])
                cand_o.append(oo[keep])
                cand_t.append(np.full(int(keep.sum()), -1))
                cand_h.append(hmin[keep])
        m = trf.pos_m.shape[0]
        if m and n:
            path = trf.pos_m[:, : hor + 1]
            spread = float(np.max(np.linalg.norm(path - path[:, :1], axis=2)))
            ball = reach + rad + float(np.max(trf.radius_m)) + cfg.pair_margin_m + spread + 1e-9
            ii, jj = _ball_pairs(pos, ball, path[:, 0])
            keep = trf.owner[jj] != ii
            ii, jj = ii[keep], jj[keep]
            if ii.size:
                sep = np.linalg.norm(guess[ii] - path[jj], axis=2) - (rad[ii] + trf.radius_m[jj]
                                                                      + cfg.pair_margin_m)[:, None]
                gap0 = (np.linalg.norm(pos[ii, None] - path[jj], axis=2).min(axis=1) - rad[ii] - trf.radius_m[jj]
                        - cfg.pair_margin_m)
                keep = gap0 <= reach[ii]
                cand_i.append(ii[keep])
                cand_o.append(np.full(int(keep.sum()), -1))
                cand_t.append(jj[keep])
                cand_h.append(sep.min(axis=1)[keep])
        slot_obs = np.full((n, k_slots), -1, dtype=np.int64)
        slot_trf = np.full((n, k_slots), -1, dtype=np.int64)
        if not cand_i:
            return slot_obs, slot_trf, np.zeros((n, k_slots), dtype=bool)
        ci, co, ct, ch = (np.concatenate(x) for x in (cand_i, cand_o, cand_t, cand_h))
        order = np.lexsort((ch, ci))  # by UAV, most threatening first
        ci, co, ct = ci[order], co[order], ct[order]
        first = np.searchsorted(ci, ci)
        rank = np.arange(ci.size) - first
        sel = rank < k_slots
        slot_obs[ci[sel], rank[sel]] = co[sel]
        slot_trf[ci[sel], rank[sel]] = ct[sel]
        return slot_obs, slot_trf, (slot_obs >= 0) | (slot_trf >= 0)

    def _geometry(self, pbar: FloatArray, rad: FloatArray, slot_obs: IntArray, slot_trf: IntArray,
                  obs_at: list[Obstacles], trf: Traffic, linearise: bool = False) -> tuple[FloatArray, FloatArray]:
        """h (n, K, H+1) and unit gradients (n, K, H+1, d) of every slot along pbar (0 where unused);
        `linearise`: the (h, g) to build rows from (see _face_the_uav), not the true h."""
        hor = self.config.horizon
        n, k_slots = slot_obs.shape
        d = pbar.shape[2]
        h = np.zeros((n, k_slots, hor + 1))
        g = np.zeros((n, k_slots, hor + 1, d))
        ui, si = np.nonzero(slot_obs >= 0)
        if ui.size:
            oo = slot_obs[ui, si]
            for k in range(hor + 1):
                dist, grad = obstacle_distance(pbar[ui, k], obs_at[k], oo)
                h[ui, si, k] = dist - obs_at[k].margin_m[oo] - rad[ui]
                g[ui, si, k] = grad
        ui, si = np.nonzero(slot_trf >= 0)
        if ui.size:
            jj = slot_trf[ui, si]
            diff = pbar[ui] - trf.pos_m[jj, : hor + 1]
            norm = np.linalg.norm(diff, axis=2)
            unit = np.zeros_like(diff)
            ok = norm > 1e-12
            unit[ok] = diff[ok] / norm[ok][:, None]
            unit[~ok, 0] = 1.0  # coincident: any unit vector is a subgradient of the norm
            h[ui, si] = norm - (rad[ui] + trf.radius_m[jj] + self.config.pair_margin_m)[:, None]
            g[ui, si] = unit
        if linearise:
            self._face_the_uav(pbar, rad, slot_obs, slot_trf, obs_at, trf, h, g)
        return h, g

    def _face_the_uav(self, pbar: FloatArray, rad: FloatArray, slot_obs: IntArray, slot_trf: IntArray,
                      obs_at: list[Obstacles], trf: Traffic, h: FloatArray, g: FloatArray) -> None:
        """Where the guess runs INTO an object (h < 0 at k >= 1), its gradient there can point the
        wrong way (past the centre it points on through). Use instead the supporting half-plane
        that faces the UAV's current position: g = unit(p_0 - c_k) horizontally and the row
        g^T (p - c_k) >= R, which still lies outside the disc / cylinder / other UAV (any unit g
        gives an inner approximation). Measured: a normal perpendicular to the relative motion
        ("pass beside", one side per object) crashed 7 of 100 benchmark rounds where this did 4."""
        hor = self.config.horizon
        bad = h[:, :, 1:] < 0.0
        if not bad.any():
            return
        ui, si, kk = np.nonzero(bad)
        kk = kk + 1
        centre = np.zeros((ui.size, pbar.shape[2]))
        size = np.zeros(ui.size)
        is_obs = slot_obs[ui, si] >= 0
        for k in np.unique(kk[is_obs]):
            sel = np.flatnonzero(is_obs & (kk == k))
            oo = slot_obs[ui[sel], si[sel]]
            centre[sel] = obs_at[k].pos_m[oo]
            size[sel] = obs_at[k].radius_m[oo] + obs_at[k].margin_m[oo] + rad[ui[sel]]
        sel = np.flatnonzero(~is_obs)
        if sel.size:
            jj = slot_trf[ui[sel], si[sel]]
            centre[sel] = trf.pos_m[jj, np.minimum(kk[sel], hor)]
            size[sel] = trf.radius_m[jj] + rad[ui[sel]] + self.config.pair_margin_m
        face = pbar[ui, 0] - centre
        face[:, 2:] = 0.0  # horizontal: a vertical half-space also bounds a capped cylinder
        norm = np.linalg.norm(face, axis=1)
        ok = norm > 1e-9
        unit = np.zeros_like(face)
        unit[ok] = face[ok] / norm[ok, None]
        unit[~ok, 0] = 1.0
        g[ui, si, kk] = unit
        h[ui, si, kk] = np.einsum("nd,nd->n", unit, pbar[ui, kk] - centre) - size

    def _primal_guess(self, lay: _Layout, pos: FloatArray, vel: FloatArray, u: FloatArray) -> FloatArray:
        n = pos.shape[0]
        p, v = rollout(np.zeros_like(pos), vel, u, self.config.dt_s)
        x = np.zeros((n, lay.nv))
        x[:, lay.pcol], x[:, lay.vcol], x[:, lay.ucol] = p[:, 1:], v[:, 1:], u
        x[:, lay.wcol] = 1.0
        return x

    def _qp(self, lay: _Layout, idx: IntArray, pos: FloatArray, vel: FloatArray, goal: FloatArray,
            u_prev: FloatArray, ref: FloatArray, ref_vel: FloatArray, a_max: FloatArray, v_max: FloatArray,
            pbar: FloatArray, h: FloatArray, g: FloatArray, active: BoolArray, x0: FloatArray,
            y0: FloatArray) -> tuple[BoolArray, FloatArray, FloatArray, int, float, str]:
        """Values of the fixed pattern for UAVs idx, one padded block-diagonal OSQP solve."""
        cfg, hor, d, dt = self.config, self.config.horizon, lay.d, self.config.dt_s
        n = idx.size
        p0, v0, gl = pos[idx], vel[idx], goal[idx]
        pb = pbar[idx]
        pb_loc = pb - p0[:, None]
        sides, k_slots = lay.sides, lay.slots
        # Polygon normals, rotated so a vertex points along the way to the goal.
        way = ref[idx, -1, :2] - p0[:, :2]  # the reference's direction (the goal's if it stands still)
        way = np.where(np.linalg.norm(way, axis=1, keepdims=True) > 0.1, way, gl[:, :2] - p0[:, :2])
        heading = np.arctan2(way[:, 1], way[:, 0])
        ang = heading[:, None] + (np.arange(sides) + 0.5) * (2 * np.pi / sides)
        nx, ny = np.cos(ang), np.sin(ang)  # (n, sides)
        face = np.cos(np.pi / sides)
        vals: list[FloatArray] = []

        def put(v: Any, shape: tuple[int, ...]) -> None:
            vals.append(np.broadcast_to(np.asarray(v, dtype=float), (n, *shape)).reshape(n, -1))

        put(1.0, (hor, d))
        put(-1.0, (hor - 1, d))
        put(-dt, (hor - 1, d))
        put(-0.5 * dt**2, (hor, d))
        put(1.0, (hor, d))
        put(-1.0, (hor - 1, d))
        put(-dt, (hor, d))
        for _ in range(2):  # acceleration then velocity polygon
            put(nx[:, None, :], (hor, sides))
            put(ny[:, None, :], (hor, sides))
            if d == 3:
                put(1.0, (hor,))
        gk = np.where(active[:, :, None, None], g[:, :, 1:], 0.0)  # (n, K, H, d)
        put(np.transpose(gk, (0, 2, 1, 3)), (hor, k_slots, d))
        put(np.where(active, 1.0, 0.0)[:, None, :], (hor, k_slots))
        h0 = h[:, :, :1]
        h_ref = np.maximum(h[:, :, :hor], np.minimum(0.0, h0) * (1.0 - cfg.gamma) ** np.arange(hor))
        put(np.transpose(np.where(active[:, :, None], -(1.0 - cfg.gamma) * h_ref, 0.0), (0, 2, 1)), (hor, k_slots))
        # CLF rows in V / V0 (normalised), V linearised at pbar: V(p) ~ a^T p_loc + c.
        v0n = np.maximum(np.sum((p0 - gl) ** 2, axis=1), 1.0)[:, None]
        av = 2.0 * (pb - gl[:, None]) / v0n[:, :, None]
        cv = (np.sum((pb - gl[:, None]) ** 2, axis=2) / v0n - np.sum(av * pb_loc, axis=2))
        cv[:, 0] = np.sum((p0 - gl) ** 2, axis=1) / v0n[:, 0]
        put(av[:, 1:], (hor, d))
        put(-(1.0 - cfg.alpha) * av[:, 1:hor], (hor - 1, d))
        put(-1.0, (hor,))
        put(1.0, (hor,))
        put(1.0, (hor,))
        put(1.0, (hor, k_slots))
        a_vals = np.concatenate(vals, axis=1)[:, lay.order]  # (n, nnz) in CSC order
        # Bounds.
        lo, hi = np.full((n, lay.m), -np.inf), np.full((n, lay.m), np.inf)
        rhs_p = np.zeros((n, hor, d))
        rhs_v = np.zeros((n, hor, d))
        rhs_p[:, 0], rhs_v[:, 0] = dt * v0, v0
        lo[:, lay.r_dp], hi[:, lay.r_dp] = rhs_p, rhs_p
        lo[:, lay.r_dv], hi[:, lay.r_dv] = rhs_v, rhs_v
        a_face, v_face = float(a_max[0]) * face, float(v_max[0]) * face
        hi[:, lay.r_au[:, :sides]] = a_face
        # A UAV already beyond the speed polygon may take the braking it can to get back in.
        v_along = (nx * v0[:, :1] + ny * v0[:, 1:2])[:, None, :]  # (n, 1, sides)
        steps = (np.arange(hor) + 1)[None, :, None]
        hi[:, lay.r_av[:, :sides]] = np.maximum(v_face, v_along - steps * dt * a_face * 0.98)
        if d == 3:
            lo[:, lay.r_au[:, sides]], hi[:, lay.r_au[:, sides]] = -a_max[2], a_max[2]
            vz = np.abs(v0[:, 2:3]) - np.arange(1, hor + 1)[None] * dt * a_max[2] * 0.98
            lim = np.maximum(v_max[2], vz)
            lo[:, lay.r_av[:, sides]], hi[:, lay.r_av[:, sides]] = -lim, lim
        cbf_lo = np.einsum("nkhd,nhd->nhk", gk, pb_loc[:, 1:]) - np.transpose(h[:, :, 1:], (0, 2, 1)) + cfg.backoff_m
        lo[:, lay.r_cbf] = np.where(active[:, None, :], cbf_lo, -np.inf)
        hi[:, lay.r_clf] = (1.0 - cfg.alpha) * cv[:, :hor] - cv[:, 1:]
        lo[:, lay.r_bs], lo[:, lay.r_bt] = 0.0, 0.0
        lo[:, lay.r_bw], hi[:, lay.r_bw] = 0.0, 1.0
        # Linear cost.
        q = np.zeros((n, lay.nv))
        wpos = np.full(hor, cfg.w_track)
        wpos[-1] = cfg.w_terminal
        q[:, lay.pcol] = -2.0 * wpos[None, :, None] * (ref[idx, 1:] - p0[:, None])
        q[:, lay.vcol] = -2.0 * cfg.w_vel * ref_vel[idx, 1:]
        q[:, lay.ucol[0]] += -2.0 * cfg.w_u_tilde * u_prev[idx]
        q[:, lay.scol] = cfg.slack_linear
        q[:, lay.wcol] = -2.0 * cfg.c_omega
        if cfg.per_uav_solves:
            return self._solve_each(lay, q, lo, hi, a_vals, x0, y0)
        # Pad to the bucket with inert copies of the first UAV's data (solved, ignored).
        nb = _bucket(n)
        pad = nb - n
        if pad:
            q = np.concatenate([q, np.repeat(q[:1], pad, 0)])
            lo = np.concatenate([lo, np.repeat(lo[:1], pad, 0)])
            hi = np.concatenate([hi, np.repeat(hi[:1], pad, 0)])
            a_vals = np.concatenate([a_vals, np.repeat(a_vals[:1], pad, 0)])
            x0 = np.concatenate([x0, np.repeat(x0[:1], pad, 0)])
            y0 = np.concatenate([y0, np.repeat(y0[:1], pad, 0)])
        solver, a_now = self._solver(lay, nb, q, lo, hi, a_vals)
        solver.warm_start(x=x0.ravel(), y=y0.ravel())
        res = solver.solve(raise_error=False)
        self.qp_count += 1
        status = str(res.info.status)
        iters, run_t = int(res.info.iter), float(res.info.run_time)
        self.iterations.append(iters)
        self.qp_times_s.append((n, run_t))
        x = np.asarray(res.x, dtype=float).reshape(nb, lay.nv) if res.x is not None else np.full((nb, lay.nv), np.nan)
        y = np.asarray(res.y, dtype=float).reshape(nb, lay.m) if res.y is not None else np.zeros((nb, lay.m))
        if self._keep_problem:
            self._last = (self._p_cache[(lay.d, nb)], a_now.copy(), q.ravel(), lo.ravel(), hi.ravel(), x.ravel(),
                          y.ravel())
        ok = self._usable(np.full(n, status), x[:n], a_now, nb, lay, lo[:n], hi[:n])
        return ok, x[:n], y[:n], iters, run_t, status

    def _solver(self, lay: _Layout, nb: int, q: FloatArray, lo: FloatArray, hi: FloatArray,
                a_vals: FloatArray) -> tuple[osqp.OSQP, sp.csc_matrix]:
        """The persistent solver of an nb-UAV block with these values (set up on first use only)."""
        key = (lay.d, nb)
        solver = self._solvers.get(key)
        a_now = self._a_blocks.get(key)
        if a_now is None:
            a_now = self._a_blocks[key] = lay.block_a(nb)
        a_now.data = a_vals.ravel().copy()
        if solver is None:
            p_mat = sp.triu(sp.block_diag([self._p_one(lay)] * nb, format="csc"), format="csc")
            solver = osqp.OSQP()
            solver.setup(p_mat, q.ravel(), a_now, lo.ravel(), hi.ravel(), **self._settings)
            self._solvers[key] = solver
            self._p_cache[key] = p_mat
            self.setup_count += 1
        else:
            solver.update(q=q.ravel(), l=lo.ravel(), u=hi.ravel(), Ax=a_vals.ravel())
        return solver, a_now

    @staticmethod
    def _usable(status: Any, x: FloatArray, a_now: sp.csc_matrix, nb: int, lay: _Layout, lo: FloatArray,
                hi: FloatArray) -> BoolArray:
        """Which UAVs' parts of a solution to use: solved, or an unconverged iterate whose own
        rows nearly hold (5 cm / 5 cm/s; checked per UAV block); the rest brake."""
        status = np.asarray(status)
        n = x.shape[0]
        ok = np.isin(status, ("solved", "solved inaccurate", "maximum iterations reached"))
        ok &= np.all(np.isfinite(x), axis=1)
        loose = ok & (status != "solved")
        if loose.any():
            xx = np.zeros((nb, lay.nv))
            xx[:n] = np.nan_to_num(x)
            z = (a_now @ xx.ravel()).reshape(nb, lay.m)[:n]
            viol = np.maximum(lo - z, 0.0) + np.maximum(z - hi, 0.0)
            ok &= ~loose | (viol.max(axis=1) < 0.05)
        return ok

    def _solve_each(self, lay: _Layout, q: FloatArray, lo: FloatArray, hi: FloatArray, a_vals: FloatArray,
                    x0: FloatArray, y0: FloatArray) -> tuple[BoolArray, FloatArray, FloatArray, int, float, str]:
        """One small QP per UAV on ONE persistent solver (every UAV's pattern is the same):
        update + warm start + solve each, so an easy UAV stops after its own few iterations
        instead of running as long as the hardest one of a block."""
        n = q.shape[0]
        x, y = np.full((n, lay.nv), np.nan), np.zeros((n, lay.m))
        status = np.empty(n, dtype=object)
        total_it, total_t = 0, 0.0
        ok = np.zeros(n, dtype=bool)
        for i in range(n):
            solver, a_now = self._solver(lay, 1, q[i], lo[i], hi[i], a_vals[i])
            solver.warm_start(x=x0[i], y=y0[i])
            res = solver.solve(raise_error=False)
            self.qp_count += 1
            status[i] = str(res.info.status)
            total_it += int(res.info.iter)
            total_t += float(res.info.run_time)
            self.iterations.append(int(res.info.iter))
            self.qp_times_s.append((1, float(res.info.run_time)))
            if res.x is not None:
                x[i], y[i] = res.x, res.y
            ok[i] = self._usable(status[i:i + 1], x[i:i + 1], a_now, 1, lay, lo[i:i + 1], hi[i:i + 1])[0]
            if self._keep_problem:
                self._last = (self._p_cache[(lay.d, 1)], a_now.copy(), q[i], lo[i], hi[i], x[i], y[i])
        summary = "solved" if np.all(status == "solved") else ", ".join(sorted(set(status.tolist())))
        return ok, x, y, total_it, total_t, summary

    _keep_problem = False  # tests set True to inspect problem()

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
    results: tuple[MpcResult, ...]  # MPC solves of this step (one per priority wave)
    ref_pos_m: FloatArray | None = None  # (n, d) plan state the input starts from (a setpoint to track)
    ref_vel_mps: FloatArray | None = None


class EventTriggeredMpc:
    """Cluster controller: checks every UAV's trigger, re-solves the fired ones, plays cached
    plans otherwise.

    Cooperative priority (the GCS is central): fired UAVs are solved in waves by index. A fired
    UAV waits for every fired lower-index UAV that could meet it within a horizon, and then plans
    against their FRESH plans (and everybody else's published plans); so of any two UAVs the
    higher-index one always sees the other's current plan and no two fresh plans are made
    against each other's stale ones. Fired UAVs without such a conflict share a wave, so all
    rounds of a benchmark (laid out far apart) and non-interacting UAVs are solved in one
    block-diagonal OSQP call per wave. A UAV whose plan still conflicts with a lower-index
    UAV's after the waves re-solves once more in the same step (max_waves bounds the calls).

    Re-plans start from the measured state. With continuous_replan a UAV that still tracks its
    cached plan (no 'state_deviation') re-plans from the plan's state at this step instead, so
    the setpoint stream stays continuous and the vehicle's position loop keeps correcting its
    tracking lag. Measured on 240 tuning rounds of bench avoidance (seed 2): re-solving every step
    from the measured state hands the lag to each new plan (CSR 0.8875, CCR 0.1125), from the
    plan's state it does far better (0.9792 / 0.0208); the event-triggered controller, which
    re-plans rarely and mostly when something changed, did better from the measured state
    (1.0 / 0 against 0.9833 / 0.0042, with 22 % more solves), hence the default.

    solve_count counts MPC solves (QP batches); uav_solve_count the UAV plans they produced.
    Everything per UAV is an array; `active` leaves UAVs out (landed, retired): they are neither
    checked, solved nor published."""

    def __init__(self, config: MpcConfig, n_uav: int, trigger: EventTrigger | None = None,
                 max_waves: int = 8, continuous_replan: bool = False) -> None:
        if n_uav < 1 or max_waves < 1:
            raise ControlError("n_uav and max_waves must be >= 1")
        self.config, self.n_uav, self.max_waves = config, n_uav, max_waves
        self.continuous_replan = continuous_replan
        self.trigger = trigger or EventTrigger(dt_s=config.dt_s, pair_margin_m=config.pair_margin_m,
                                               min_remaining_steps=max(1, config.horizon // 2))
        if abs(self.trigger.dt_s - config.dt_s) > 1e-12:
            raise ControlError("trigger and MPC must use the same dt_s")
        self.mpc = DcbfMpc(config)
        self._has_plan = np.zeros(n_uav, dtype=bool)
        self._plan_pos: FloatArray | None = None
        self._plan_vel: FloatArray | None = None
        self._plan_u: FloatArray | None = None
        self._dual: FloatArray | None = None
        self._offset = np.zeros(n_uav, dtype=np.int64)
        self._u_last: FloatArray | None = None
        self.trigger_counts: Counter[str] = Counter()
        self.uav_solve_count = 0
        self.steps = 0
        self.fallback_count = 0
        self.slack_plans = 0  # plans that had to relax a D-CBF row (s > 1 cm)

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
            tail = self._plan_pos[has[:, None], inside]
            extra = np.maximum(idx - hor, 0)[..., None] * dt * self._plan_vel[has, hor][:, None]
            out[has] = tail + extra
        return out

    def _shifted_u(self, idx: IntArray, d: int) -> FloatArray:
        """(len(idx), H, d) the cached inputs from each plan's current step on, zero past its end."""
        hor = self.config.horizon
        out = np.zeros((idx.size, hor, d))
        if self._plan_u is None:
            return out
        has = self._has_plan[idx]
        k = np.clip(self._offset[idx], 0, hor)[:, None] + np.arange(hor)[None]
        tail = self._plan_u[idx[:, None], np.minimum(k, hor - 1)]
        out[has] = np.where((k < hor)[..., None], tail, 0.0)[has]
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
               rad: FloatArray, obstacles: Obstacles | None, ref_pos_m: FloatArray | None,
               start: tuple[FloatArray, FloatArray]) -> MpcResult:
        assert self._u_last is not None
        hor, n, d = self.config.horizon, pos.shape[0], pos.shape[1]
        pub = self._published(pos, vel)
        where = np.full(n, -1, dtype=np.int64)
        where[idx] = np.arange(idx.size)
        ref = None if ref_pos_m is None else np.asarray(ref_pos_m, dtype=float)[idx]
        warm = None if self._dual is None else self._dual[idx]
        start_pos, start_vel = start
        res = self.mpc.solve(start_pos[idx], start_vel[idx], goal[idx], rad[idx], obstacles=obstacles,
                             traffic=Traffic(pub[act], rad[act], where[act]), u_prev_mps2=self._u_last[idx],
                             ref_pos_m=ref, guess_pos_m=pub[idx], guess_u_mps2=self._shifted_u(idx, d),
                             warm_dual=warm)
        self.uav_solve_count += idx.size
        self.fallback_count += int(res.fallback.sum())
        self.slack_plans += int((res.slack_max_m > 0.01).sum())
        if self._plan_pos is None:
            self._plan_pos, self._plan_vel = np.zeros((n, hor + 1, d)), np.zeros((n, hor + 1, d))
            self._plan_u = np.zeros((n, hor, d))
        if res.dual is not None:
            if self._dual is None or self._dual.shape[1] != res.dual.shape[1]:
                self._dual = np.zeros((n, res.dual.shape[1]))
            self._dual[idx] = res.dual
        assert self._plan_vel is not None and self._plan_u is not None
        self._plan_pos[idx], self._plan_vel[idx], self._plan_u[idx] = res.pos_m, res.vel_mps, res.u_mps2
        self._has_plan[idx] = True
        # A braking plan is played for this step but not cached: the UAV re-solves next tick.
        self._offset[idx] = np.where(res.fallback, -1, 0)
        return res

    def _start_states(self, pos: FloatArray, vel: FloatArray, deviated: BoolArray) -> tuple[FloatArray, FloatArray]:
        """Initial states of this step's re-plans: the cached plan's state now for UAVs that
        track it (see continuous_replan), the measured state for the others."""
        start_pos, start_vel = pos.copy(), vel.copy()
        if not self.continuous_replan or self._plan_pos is None or self._plan_vel is None:
            return start_pos, start_vel
        hor = self.config.horizon
        keep = np.flatnonzero(self._has_plan & ~deviated & (self._offset >= 0) & (self._offset <= hor))
        start_pos[keep] = self._plan_pos[keep, self._offset[keep]]
        start_vel[keep] = self._plan_vel[keep, self._offset[keep]]
        return start_pos, start_vel

    def _conflicted(self, pos: FloatArray, vel: FloatArray, rad: FloatArray, ci: IntArray, cj: IntArray) -> BoolArray:
        """(n,) UAVs i whose published plan comes within the pair distance of a plan of j < i."""
        bad = np.zeros(pos.shape[0], dtype=bool)
        if ci.size:
            pub = self._published(pos, vel)
            gap = (np.linalg.norm(pub[ci] - pub[cj], axis=2).min(axis=1)
                   - (rad[ci] + rad[cj] + self.config.pair_margin_m))
            bad[ci[gap <= 0]] = True
        return bad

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
        start = self._start_states(pos, vel, masks["state_deviation"])
        results: list[MpcResult] = []
        ci, cj = cand
        lower = cj < ci  # j < i: j has priority over i
        ci, cj = ci[lower], cj[lower]
        todo = fired.copy()
        times = np.zeros(n, dtype=np.int64)  # solves of each UAV in this step
        while len(results) < self.max_waves:
            if not todo.any():
                # Fresh plans can still conflict (a slack, a lower-index UAV that changed plan
                # after a higher one was planned against it): re-solve those once more.
                todo = self._conflicted(pos, vel, rad, ci, cj) & on & (times < 2)
                if not todo.any():
                    break
            waiting = np.zeros(n, dtype=bool)
            waiting[ci[todo[ci] & todo[cj]]] = True
            wave = np.flatnonzero(todo & ~waiting)
            results.append(self._solve(wave, act, pos, vel, goal, rad, obstacles, ref_pos_m, start))
            times[wave] += 1
            todo[wave] = False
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
