"""`qp_backend="ipm"`: the DCBF-MPC's QPs solved by an interior-point method written for their
structure (gcs.control.mpc_ipm_kernel), instead of a general sparse solver.

The per-UAV QP (gcs.control.mpc_layout) is a double integrator's trajectory (positions and
velocities fixed by the inputs through equality rows), rows that each touch one or two steps of
it, and auxiliary variables (the slack s_k shared by a step's D-CBF rows, Theta_k and omega_kj
each in one row) with box bounds and diagonal costs. `CondensedIpm` reads that structure off the
layout's sparsity pattern once: the equality rows become the affine map X(u) = T u + x_off
(condensing), the cost becomes Qc = T^T P T, and every other row becomes its blocks of X plus
its auxiliaries. A batch's QP values (the same arrays OSQP is given) are then scattered into
that form and solved in one compiled call. Answers come back in the layout's variables and in
OSQP's dual convention, so the MPC uses them like any backend's.

Pure numerics: no I/O. Numba compiles the kernel on first use and caches it on disk.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from .barrier import FloatArray, IntArray
from .errors import ControlError
from .mpc_layout import QpLayout

DEFAULT_SETTINGS: dict[str, Any] = {"max_iter": 60, "eps_primal": 1e-6, "eps_dual": 1e-6, "eps_gap": 1e-7}
STATUS_WORDS = ("solved", "maximum iterations reached", "failed")
_INF = 1e20


@functools.cache
def _kernel() -> Any:
    from . import mpc_ipm_kernel

    return mpc_ipm_kernel


@dataclass(frozen=True)
class IpmAnswer:
    x: FloatArray  # (n, nv) in the layout's variables
    y: FloatArray  # (n, m) duals, OSQP's convention (< 0 at a lower bound, > 0 at an upper one)
    status: list[str]  # per QP, one of STATUS_WORDS
    iterations: IntArray  # (n,)
    solve_time_s: float  # the batch's compiled call


class CondensedIpm:
    """Solves batches of one layout's QPs; P (upper triangle or full) is the layout's cost."""

    def __init__(self, lay: QpLayout, p: sp.spmatrix, settings: Mapping[str, Any] | None = None) -> None:
        unknown = set(settings or {}) - set(DEFAULT_SETTINGS)
        if unknown:
            raise ControlError(f"unknown ipm settings {sorted(unknown)}; known: {sorted(DEFAULT_SETTINGS)}")
        self.settings = {**DEFAULT_SETTINGS, **dict(settings or {})}
        self.lay = lay
        d, hor = lay.d, lay.hor
        self.nu = nu = hor * d
        self.nx = nx = 3 * nu  # X = (p_1..p_H, v_1..v_H, u_0..u_{H-1}), the layout's first columns
        starts = (lay.pcol.ravel(), lay.vcol.ravel(), lay.ucol.ravel())
        if any(not np.array_equal(c, k * nu + np.arange(nu)) for k, c in enumerate(starts)):
            raise ControlError("ipm: the layout must start with positions, velocities and inputs")
        self.na = na = lay.nv - nx
        a = lay.a_one.tocsc()
        a.sort_indices()
        self._indptr = a.indptr
        cols = np.repeat(np.arange(lay.nv), np.diff(a.indptr))
        rows = a.indices
        self._nz_rows = rows
        dyn = np.zeros(lay.m, dtype=bool)
        dyn[lay.r_dp.ravel()] = dyn[lay.r_dv.ravel()] = True
        row_nnz = np.bincount(rows, minlength=lay.m)
        single_aux = np.zeros(lay.m, dtype=bool)
        single_aux[rows[cols >= nx]] = True
        single_aux &= (row_nnz == 1) & ~dyn
        general = ~dyn & ~single_aux
        self.dyn_rows = np.flatnonzero(dyn)
        self.bound_rows = np.flatnonzero(single_aux)
        self.gen_rows = np.flatnonzero(general)
        self._dyn_nz = np.flatnonzero(dyn[rows])
        # The dynamics: E_x X_pv + E_u u = rhs, with E_x square (positions and velocities).
        self._dyn_shape = (self.dyn_rows.size, lay.nv)
        if self.dyn_rows.size != 2 * nu:
            raise ControlError("ipm: the equality rows must fix every position and velocity")
        # General rows: their blocks of X (d columns starting at a multiple of d) and auxiliaries.
        gen_index = np.full(lay.m, -1)
        gen_index[self.gen_rows] = np.arange(self.gen_rows.size)
        nr = self.gen_rows.size
        blk = np.full((nr, 2), -1, dtype=np.int64)
        aux_rows: dict[int, list[int]] = {}
        by_row = np.argsort(rows, kind="stable")
        bounds = np.searchsorted(rows[by_row], np.arange(lay.m + 1))
        for ri, r in enumerate(self.gen_rows):
            rc = cols[by_row[bounds[r]:bounds[r + 1]]]
            starts = sorted({int(c) // d * d for c in rc if c < nx})
            if len(starts) > 2:
                raise ControlError(f"ipm: row {r} touches more than two steps")
            blk[ri, :len(starts)] = starts
            for c in rc[rc >= nx]:
                aux_rows.setdefault(int(c) - nx, []).append(ri)
        # Shared: in several rows, or beside another auxiliary that has its row to itself (with one
        # D-CBF slot per step, s_k and omega_k are both in one row alone; s_k is taken as shared).
        shared = {a_ for a_, rs in aux_rows.items() if len(rs) > 1}
        for ri in range(nr):
            alone = sorted(a_ for a_, rs in aux_rows.items() if ri in rs and a_ not in shared)
            shared.update(alone[:-1])
        s_idx, z_idx = np.full(nr, -1, dtype=np.int64), np.full(nr, -1, dtype=np.int64)
        s_blk = np.full(na, -1, dtype=np.int64)
        for a_, rs in aux_rows.items():
            target = s_idx if a_ in shared else z_idx
            for ri in rs:
                if target[ri] >= 0:
                    raise ControlError("ipm: a row may hold one shared and one private auxiliary")
                target[ri] = a_
            if a_ in shared:
                starts = {int(blk[ri, 0]) for ri in rs}
                if len(starts) != 1 or np.any(blk[rs, 1] >= 0):
                    raise ControlError("ipm: a shared auxiliary's rows must touch one and the same step")
                s_blk[a_] = starts.pop()
        self.blk, self.s_idx, self.z_idx, self.s_blk = blk, s_idx, z_idx, s_blk
        # Where each non-zero of A goes: coef (nr, 2, d) flat, s_coef / z_coef (nr,), or aux bounds.
        gen_nz = np.flatnonzero(general[rows])
        g_r, g_c = gen_index[rows[gen_nz]], cols[gen_nz]
        is_x = g_c < nx
        bslot = np.where(blk[g_r, 0] == g_c // d * d, 0, 1)
        self._coef_nz = gen_nz[is_x]
        self._coef_dest = (g_r[is_x] * 2 + bslot[is_x]) * d + g_c[is_x] % d
        aux_c = g_c[~is_x] - nx
        shared_mask = s_idx[g_r[~is_x]] == aux_c
        self._s_nz, self._s_dest = gen_nz[~is_x][shared_mask], g_r[~is_x][shared_mask]
        self._z_nz, self._z_dest = gen_nz[~is_x][~shared_mask], g_r[~is_x][~shared_mask]
        bnd_nz = np.flatnonzero(single_aux[rows])
        self._bnd_nz, self._bnd_aux, self._bnd_row = bnd_nz, cols[bnd_nz] - nx, rows[bnd_nz]
        if np.unique(self._bnd_aux).size != self._bnd_aux.size:
            raise ControlError("ipm: one bound row per auxiliary")
        # Which X type blocks (positions, velocities, inputs) the rows couple.
        kinds = {(int(b1) // nu, int(b2) // nu) for row in blk for b1 in row if b1 >= 0 for b2 in row if b2 >= 0}
        kinds |= {(int(s) // nu, int(s) // nu) for s in s_blk if s >= 0}
        # (start, stop of the first, start, stop of the second, both the inputs (T = I there)).
        self.pairs = np.array([[i * nu, (i + 1) * nu, j * nu, (j + 1) * nu, int(i == j == 2)]
                               for i, j in sorted(kinds)], dtype=np.int64)
        # The cost: X and the auxiliaries apart, the auxiliaries' part diagonal.
        full = sp.csc_matrix(p)
        if (sp.triu(full, 1) != sp.tril(full, -1).T).nnz != 0:
            upper = sp.triu(full, format="csc")
            full = sp.csc_matrix(upper + sp.triu(upper, 1).T)
        dense = full.toarray()
        aux_block = dense[nx:, nx:]
        if np.any(dense[:nx, nx:] != 0) or np.any(aux_block != np.diag(np.diag(aux_block))):
            raise ControlError("ipm: the auxiliaries' cost must be diagonal and apart from the trajectory's")
        self.p_x = dense[:nx, :nx]
        self.p_full = full
        self.pa = np.ascontiguousarray(np.diag(aux_block))
        self._dyn_cache: tuple[bytes, FloatArray, FloatArray, FloatArray, FloatArray] | None = None

    # -- the dynamics, condensed ----------------------------------------------------------------
    def _condensed(self, a_dyn: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """(T (nx, nu), E_x^-1 (2nu, 2nu), Qc, E_x^-T) for the dynamics' values (same every QP)."""
        key = a_dyn.tobytes()
        if self._dyn_cache is not None and self._dyn_cache[0] == key:
            return self._dyn_cache[1:]
        nu, nx = self.nu, self.nx
        vals = np.zeros(self.lay.a_one.nnz)
        vals[self._dyn_nz] = a_dyn
        e = sp.csc_matrix((vals, self.lay.a_one.indices, self.lay.a_one.indptr), shape=self.lay.a_one.shape)
        e = e[self.dyn_rows].toarray()
        e_x, e_u = e[:, :2 * nu], e[:, 2 * nu:nx]
        try:
            e_inv = np.linalg.inv(e_x)
        except np.linalg.LinAlgError:
            raise ControlError("ipm: the dynamics rows are singular") from None
        t_mat = np.vstack([-e_inv @ e_u, np.eye(nu)])
        qc = t_mat.T @ self.p_x @ t_mat
        qc = 0.5 * (qc + qc.T)
        out = (np.ascontiguousarray(t_mat), e_inv, np.ascontiguousarray(qc), np.ascontiguousarray(e_inv.T))
        self._dyn_cache = (key, *out)
        return out

    def solve(self, q: FloatArray, lo: FloatArray, hi: FloatArray, a_vals: FloatArray,
              x0: FloatArray | None = None) -> IpmAnswer:
        """Every QP of the batch: q (n, nv), lo / hi (n, m), a_vals (n, nnz) in the layout's CSC
        order; x0 (n, nv) the start (its inputs and auxiliaries), optional."""
        lay, nu, nx, na = self.lay, self.nu, self.nx, self.na
        n, d = q.shape[0], lay.d
        a_dyn = a_vals[:, self._dyn_nz]
        if n > 1 and np.any(a_dyn != a_dyn[:1]):
            raise ControlError("ipm: every QP of a batch must share its dynamics")
        t_mat, e_inv, qc, e_inv_t = self._condensed(a_dyn[0])
        rhs = lo[:, self.dyn_rows]
        x_off = np.zeros((n, nx))
        x_off[:, :2 * nu] = rhs @ e_inv.T
        c_u = (x_off @ self.p_x + q[:, :nx]) @ t_mat
        nr = self.gen_rows.size
        coef = np.zeros((n, nr * 2 * d))
        coef[:, self._coef_dest] = a_vals[:, self._coef_nz]
        s_coef, z_coef = np.zeros((n, nr)), np.zeros((n, nr))
        s_coef[:, self._s_dest] = a_vals[:, self._s_nz]
        z_coef[:, self._z_dest] = a_vals[:, self._z_nz]
        # C order throughout: numba compiles (and caches) one version per array layout.
        rlo = np.ascontiguousarray(np.maximum(lo[:, self.gen_rows], -_INF))
        rhi = np.ascontiguousarray(np.minimum(hi[:, self.gen_rows], _INF))
        # Auxiliary bounds: a row c z in [l, u] is z in [l / c, u / c] (swapped for c < 0).
        alo, ahi = np.full((n, na), -_INF), np.full((n, na), _INF)
        c = np.ascontiguousarray(a_vals[:, self._bnd_nz])
        blo, bhi = lo[:, self._bnd_row] / c, hi[:, self._bnd_row] / c
        alo[:, self._bnd_aux] = np.maximum(np.where(c > 0, blo, bhi), -_INF)
        ahi[:, self._bnd_aux] = np.minimum(np.where(c > 0, bhi, blo), _INF)
        if x0 is None:
            u = np.zeros((n, nu))
            z = np.clip(np.zeros((n, na)), alo, ahi)
        else:
            u = np.array(x0[:, 2 * nu:nx], dtype=float, order="C")
            z = np.array(x0[:, nx:], dtype=float, order="C")
        u, z = np.nan_to_num(u, copy=False), np.nan_to_num(z, copy=False)
        lam_row, lam_aux = np.zeros((n, nr)), np.zeros((n, na))
        status, iterations = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
        st = self.settings
        started = time.perf_counter()
        _kernel().ipm_batch(t_mat, qc, np.ascontiguousarray(c_u), x_off, self.blk, coef.reshape(n, nr, 2, d),
                            self.s_idx, s_coef, self.z_idx, z_coef, rlo, rhi, self.s_blk, self.pa,
                            np.ascontiguousarray(q[:, nx:]), alo, ahi, u, z, self.pairs, d, int(st["max_iter"]),
                            float(st["eps_primal"]), float(st["eps_dual"]), float(st["eps_gap"]), lam_row, lam_aux,
                            status, iterations)
        elapsed = time.perf_counter() - started
        x = np.concatenate([u @ t_mat.T + x_off, z], axis=1)
        y = np.zeros((n, lay.m))
        y[:, self.gen_rows] = lam_row
        y[:, self._bnd_row] = lam_aux[:, self._bnd_aux] / c
        # Duals of the dynamics from stationarity in positions and velocities:
        # P x + q + A^T y = 0 there, where only E_x^T y_dyn is still missing.
        grad = x[:, :nx] @ self.p_x + q[:, :nx]
        contrib = a_vals * y[:, self._nz_rows]
        at_y = np.add.reduceat(contrib, self._indptr[:-1], axis=1)[:, :nx]
        y[:, self.dyn_rows] = -(grad + at_y)[:, :2 * nu] @ e_inv_t.T
        return IpmAnswer(x, y, [STATUS_WORDS[s] for s in status], iterations, elapsed)


def row_values(lay: QpLayout, a_vals: FloatArray, x: FloatArray) -> FloatArray:
    """(n, m) A x of every UAV's QP (a_vals (n, nnz) in the layout's CSC order, x (n, nv))."""
    a = lay.a_one
    cols = np.repeat(np.arange(lay.nv), np.diff(a.indptr))
    n = x.shape[0]
    flat = (a.indices[None, :] + lay.m * np.arange(n)[:, None]).ravel()
    return np.bincount(flat, weights=(a_vals * x[:, cols]).ravel(), minlength=n * lay.m).reshape(n, lay.m)


class LayoutQpSolver:
    """The QpSolver interface (gcs.control.qp) over CondensedIpm, for single-UAV QPs of one
    layout (A's values in its CSC order): what `bench qp` replays its corpus through."""

    name = "ipm"
    loose_statuses = frozenset({STATUS_WORDS[1]})

    def __init__(self, lay: QpLayout, settings: Mapping[str, Any] | None = None) -> None:
        self._lay = lay
        self._settings = dict(settings or {})
        self._ipm: CondensedIpm | None = None
        self._p_id: int | None = None

    def solve(self, prob: Any, x0: FloatArray | None = None, y0: FloatArray | None = None) -> Any:
        from .qp import QpResult

        lay = self._lay
        if (prob.n, prob.m, prob.a.nnz) != (lay.nv, lay.m, lay.a_one.nnz) or not (
                np.array_equal(prob.a.indices, lay.a_one.indices) and np.array_equal(prob.a.indptr, lay.a_one.indptr)):
            raise ControlError("ipm: the problem does not have this layout's sparsity pattern")
        if self._ipm is None or self._p_id != id(prob.p):
            self._ipm, self._p_id = CondensedIpm(lay, prob.p, self._settings), id(prob.p)
        ans = self._ipm.solve(prob.q[None], prob.l[None], prob.u[None], prob.a.data[None],
                              None if x0 is None else np.asarray(x0)[None])
        return QpResult(success=ans.status[0] == STATUS_WORDS[0], status=ans.status[0],
                        iterations=int(ans.iterations[0]), solve_time_s=ans.solve_time_s, x=ans.x[0], y=ans.y[0])


def warm_up() -> float:
    """Load (or compile and cache) the compiled solver by planning one UAV once; returns the
    seconds that took. `make` calls it after installing, so no test or planner process compiles."""
    from .mpc import DcbfMpc
    from .mpc_model import MpcConfig

    started = time.perf_counter()
    cfg = MpcConfig(horizon=3, slots=2, polygon_sides=4, qp_backend="ipm")
    DcbfMpc(cfg).solve(np.zeros((1, 2)), np.ones((1, 2)), np.array([[10.0, 0.0]]), 0.4)
    return time.perf_counter() - started
