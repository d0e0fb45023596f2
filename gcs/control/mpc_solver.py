"""The DCBF-MPC's QP solves: OSQP solvers kept per (dimension, batch bucket), set up once and
afterwards only updated and warm-started (every UAV's pattern is the same, see mpc_layout)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import osqp
import scipy.sparse as sp

from .barrier import FloatArray
from .mpc_layout import QpLayout, bucket
from .qp import QpProblem, QpResult
from .safety import BoolArray

MPC_OSQP: dict[str, Any] = {
    "verbose": False,
    "eps_abs": 1e-3,
    "eps_rel": 1e-3,
    "polishing": False,
    "max_iter": 1000,
    "warm_starting": True,
    "adaptive_rho": True,
    "check_termination": 5,
}
# An unconverged iterate is still used when its own rows hold to this (m, m/s; per UAV block).
_LOOSE_VIOLATION = 0.05

# Called with every QP solved and its answer, and how many UAVs it plans (a block holds padding).
QpObserver = Callable[[QpProblem, QpResult, int], None]


@dataclass(frozen=True)
class BatchAnswer:
    usable: BoolArray  # (n,) UAVs whose part of the answer to use (the rest brake)
    x: FloatArray  # (n, nv)
    y: FloatArray  # (n, m)
    iterations: int
    solve_time_s: float
    status: str


class MpcQpSolver:
    """Solves the (n, .) QP values of n UAVs on one layout: as one block padded to its bucket, or
    (per_uav) one small QP after another on ONE persistent solver, so an easy UAV stops after its
    own few iterations instead of running as long as the hardest one of a block."""

    def __init__(self, cost: Callable[[QpLayout], sp.csc_matrix], settings: Mapping[str, Any],
                 per_uav: bool, observer: QpObserver | None = None) -> None:
        self._cost = cost
        self._settings = {**MPC_OSQP, **dict(settings)}
        self._per_uav = per_uav
        self.observer = observer
        self._solvers: dict[tuple[int, int], osqp.OSQP] = {}
        self._p_cache: dict[tuple[int, int], sp.csc_matrix] = {}
        self._a_blocks: dict[tuple[int, int], sp.csc_matrix] = {}
        self.qp_count = 0  # OSQP solves
        self.setup_count = 0  # OSQP setups (one per batch bucket and dimension)

    def solve(self, lay: QpLayout, q: FloatArray, lo: FloatArray, hi: FloatArray, a_vals: FloatArray,
              x0: FloatArray, y0: FloatArray) -> BatchAnswer:
        if self._per_uav:
            return self._solve_each(lay, q, lo, hi, a_vals, x0, y0)
        n = q.shape[0]
        # Pad to the bucket with inert copies of the first UAV's data (solved, ignored).
        nb = bucket(n)
        pad = nb - n
        if pad:
            q, lo, hi, a_vals, x0, y0 = (np.concatenate([v, np.repeat(v[:1], pad, 0)])
                                         for v in (q, lo, hi, a_vals, x0, y0))
        res, a_now = self._run(lay, nb, q, lo, hi, a_vals, x0, y0, n)
        x = np.asarray(res.x, dtype=float).reshape(nb, lay.nv) if res.x is not None else np.full((nb, lay.nv), np.nan)
        y = np.asarray(res.y, dtype=float).reshape(nb, lay.m) if res.y is not None else np.zeros((nb, lay.m))
        status = str(res.info.status)
        ok = _usable(np.full(n, status), x[:n], a_now, nb, lay, lo[:n], hi[:n])
        return BatchAnswer(ok, x[:n], y[:n], int(res.info.iter), float(res.info.run_time), status)

    def _solve_each(self, lay: QpLayout, q: FloatArray, lo: FloatArray, hi: FloatArray, a_vals: FloatArray,
                    x0: FloatArray, y0: FloatArray) -> BatchAnswer:
        n = q.shape[0]
        x, y = np.full((n, lay.nv), np.nan), np.zeros((n, lay.m))
        status = np.empty(n, dtype=object)
        total_it, total_t = 0, 0.0
        ok = np.zeros(n, dtype=bool)
        for i in range(n):
            res, a_now = self._run(lay, 1, q[i], lo[i], hi[i], a_vals[i], x0[i], y0[i], 1)
            status[i] = str(res.info.status)
            total_it += int(res.info.iter)
            total_t += float(res.info.run_time)
            if res.x is not None:
                x[i], y[i] = res.x, res.y
            ok[i] = _usable(status[i:i + 1], x[i:i + 1], a_now, 1, lay, lo[i:i + 1], hi[i:i + 1])[0]
        summary = "solved" if np.all(status == "solved") else ", ".join(sorted(set(status.tolist())))
        return BatchAnswer(ok, x, y, total_it, total_t, summary)

    def _run(self, lay: QpLayout, nb: int, q: FloatArray, lo: FloatArray, hi: FloatArray, a_vals: FloatArray,
             x0: FloatArray, y0: FloatArray, uavs: int) -> tuple[Any, sp.csc_matrix]:
        """One warm-started OSQP solve of an nb-UAV block (its solver set up on first use only)."""
        key = (lay.d, nb)
        solver = self._solvers.get(key)
        a_now = self._a_blocks.get(key)
        if a_now is None:
            a_now = self._a_blocks[key] = lay.block_a(nb)
        a_now.data = a_vals.ravel().copy()
        if solver is None:
            p_mat = sp.triu(sp.block_diag([self._cost(lay)] * nb, format="csc"), format="csc")
            solver = osqp.OSQP()
            solver.setup(p_mat, q.ravel(), a_now, lo.ravel(), hi.ravel(), **self._settings)
            self._solvers[key] = solver
            self._p_cache[key] = p_mat
            self.setup_count += 1
        else:
            solver.update(q=q.ravel(), l=lo.ravel(), u=hi.ravel(), Ax=a_vals.ravel())
        solver.warm_start(x=x0.ravel(), y=y0.ravel())
        res = solver.solve(raise_error=False)
        self.qp_count += 1
        if self.observer is not None:
            prob = QpProblem(self._p_cache[key], q.ravel().copy(), a_now.copy(), lo.ravel().copy(), hi.ravel().copy())
            n_x, n_y = lay.nv * nb, lay.m * nb
            self.observer(prob, QpResult(
                success=str(res.info.status) == "solved", status=str(res.info.status), iterations=int(res.info.iter),
                solve_time_s=float(res.info.run_time),
                x=np.full(n_x, np.nan) if res.x is None else np.array(res.x, dtype=float),
                y=np.full(n_y, np.nan) if res.y is None else np.array(res.y, dtype=float)), uavs)
        return res, a_now


def _usable(status: Any, x: FloatArray, a_now: sp.csc_matrix, nb: int, lay: QpLayout, lo: FloatArray,
            hi: FloatArray) -> BoolArray:
    """Which UAVs' parts of a solution to use: solved, or an unconverged iterate whose own
    rows nearly hold (checked per UAV block); the rest brake."""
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
        ok &= ~loose | (viol.max(axis=1) < _LOOSE_VIOLATION)
    return ok
