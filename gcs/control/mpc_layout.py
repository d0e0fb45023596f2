"""The DCBF-MPC's QP layout: where each variable and row of ONE UAV's QP sits, its fixed sparsity
pattern, and the values a solve fills into it.

Variables per UAV: p_{k+1}, v_{k+1}, u_k (positions relative to the UAV's start), slack s_k,
CLF relaxation Theta_k and the D-CBF rounding factors omega_kj (K slots per step). Every UAV's
pattern is identical (unused slots keep their entries with value 0 and lower bound -inf), so a
batch is the block diagonal of one pattern and a solver set up once per batch size is only
updated afterwards.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp

from .barrier import FloatArray
from .geometry import inscribed_polygon
from .mpc_model import MpcConfig, PlanProblem, rollout

# Batch sizes a block is padded to: few patterns (setups), little padding.
BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 96, 128, 192, 256, 384, 512)


def bucket(n: int) -> int:
    for b in BUCKETS:
        if b >= n:
            return b
    return int(-(-n // BUCKETS[-1]) * BUCKETS[-1])


class QpLayout:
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


def _position_weights(config: MpcConfig) -> FloatArray:
    """(H,) weight of each planned position's distance to the reference (the last is terminal)."""
    wpos = np.full(config.horizon, config.w_track)
    wpos[-1] = config.w_terminal
    return wpos


def cost_matrix(config: MpcConfig, lay: QpLayout) -> sp.csc_matrix:
    """P of one UAV's QP (the cost is 1/2 x^T P x + q^T x), upper triangle."""
    cfg, hor = config, config.horizon
    diag = np.zeros(lay.nv)
    wpos = _position_weights(cfg)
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


def primal_guess(lay: QpLayout, dt_s: float, vel: FloatArray, u: FloatArray) -> FloatArray:
    """(n, nv) the variables of the plan that plays inputs u: its rollout, omega 1, no slack."""
    p, v = rollout(np.zeros_like(vel), vel, u, dt_s)
    x = np.zeros((vel.shape[0], lay.nv))
    x[:, lay.pcol], x[:, lay.vcol], x[:, lay.ucol] = p[:, 1:], v[:, 1:], u
    x[:, lay.wcol] = 1.0
    return x


def qp_values(config: MpcConfig, lay: QpLayout, prob: PlanProblem, pbar: FloatArray, h: FloatArray,
              g: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """(q, l, u, A values in CSC order), each (n, .), of every UAV's QP linearised along pbar
    (n, H+1, d) with the slots' h (n, K, H+1) and gradients g (n, K, H+1, d)."""
    cfg, hor, d, dt = config, config.horizon, lay.d, config.dt_s
    n = prob.count
    p0, v0, gl, active = prob.pos, prob.vel, prob.goal, prob.active
    a_max, v_max = prob.a_max, prob.v_max
    pb_loc = pbar - p0[:, None]
    sides, k_slots = lay.sides, lay.slots
    # Polygon normals, rotated so a vertex points along the way to the goal.
    way = prob.ref[:, -1, :2] - p0[:, :2]  # the reference's direction (the goal's if it stands still)
    way = np.where(np.linalg.norm(way, axis=1, keepdims=True) > 0.1, way, gl[:, :2] - p0[:, :2])
    normals, face = inscribed_polygon(way, sides)
    nx, ny = normals[..., 0], normals[..., 1]  # (n, sides)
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
    av = 2.0 * (pbar - gl[:, None]) / v0n[:, :, None]
    cv = (np.sum((pbar - gl[:, None]) ** 2, axis=2) / v0n - np.sum(av * pb_loc, axis=2))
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
    wpos = _position_weights(cfg)
    q[:, lay.pcol] = -2.0 * wpos[None, :, None] * (prob.ref[:, 1:] - p0[:, None])
    q[:, lay.vcol] = -2.0 * cfg.w_vel * prob.ref_vel[:, 1:]
    q[:, lay.ucol[0]] += -2.0 * cfg.w_u_tilde * prob.u_prev
    q[:, lay.scol] = cfg.slack_linear
    q[:, lay.wcol] = -2.0 * cfg.c_omega
    return q, lo, hi, a_vals
