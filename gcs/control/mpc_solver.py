"""The DCBF-MPC's QP solves through gcs.control.qp: one persistent solver per (dimension, batch
bucket), set up once and afterwards only given new values and warm starts (every UAV's pattern
is the same, see mpc_layout)."""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import scipy.sparse as sp

from .barrier import FloatArray
from .mpc_ipm import CondensedIpm, row_values
from .mpc_layout import QpLayout, bucket
from .qp import QpProblem, QpResult, QpSolver, make_solver
from .safety import BoolArray

# Each backend's settings for the MPC (MpcConfig.qp_settings / osqp_settings go on top).
MPC_QP_SETTINGS: dict[str, dict[str, Any]] = {
    "osqp": {
        "verbose": False,
        "eps_abs": 1e-3,
        "eps_rel": 1e-3,
        "polishing": False,
        "max_iter": 1000,
        "warm_starting": True,
        "adaptive_rho": True,
        "check_termination": 5,
    },
    "daqp": {},
    "piqp": {"eps_abs": 1e-5, "eps_rel": 1e-6},
    "ipm": {},
}
# An unconverged iterate is still used when its own rows hold to this (m, m/s; per UAV block).
_LOOSE_VIOLATION = 0.05

# Called with every QP solved, the warm start it was given (x0, y0), its answer, and how many
# UAVs it plans (a block holds padding).
QpObserver = Callable[[QpProblem, tuple[FloatArray, FloatArray], QpResult, int], None]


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

    def __init__(self, cost: Callable[[QpLayout], sp.csc_matrix], backend: str, settings: Mapping[str, Any],
                 per_uav: bool, observer: QpObserver | None = None, rescue: str | None = None) -> None:
        self._cost = cost
        self._backend = backend
        self._settings = {**MPC_QP_SETTINGS.get(backend, {}), **dict(settings)}
        self._per_uav = per_uav
        self.observer = observer
        # A QP the backend does not converge on is solved again by `rescue` (its MPC settings), from
        # the same warm start; its answer replaces the first where it converges.
        self._rescue = rescue
        self._rescuers: dict[tuple[int, int], QpSolver] = {}
        self.rescue_count = 0
        self._solvers: dict[tuple[int, int], QpSolver] = {}
        self._p_cache: dict[tuple[int, int], sp.csc_matrix] = {}
        self._ipms: dict[int, CondensedIpm] = {}
        self._a_blocks: dict[tuple[int, int], sp.csc_matrix] = {}
        self.qp_count = 0  # QP solves
        self.setup_count = 0  # solvers made (one per batch bucket and dimension)

    def solve(self, lay: QpLayout, q: FloatArray, lo: FloatArray, hi: FloatArray, a_vals: FloatArray,
              x0: FloatArray, y0: FloatArray) -> BatchAnswer:
        if self._backend == "ipm":
            return self._solve_ipm(lay, q, lo, hi, a_vals, x0)
        if self._per_uav:
            return self._solve_each(lay, q, lo, hi, a_vals, x0, y0)
        n = q.shape[0]
        # Pad to the bucket with inert copies of the first UAV's data (solved, ignored).
        nb = bucket(n)
        pad = nb - n
        if pad:
            q, lo, hi, a_vals, x0, y0 = (np.concatenate([v, np.repeat(v[:1], pad, 0)])
                                         for v in (q, lo, hi, a_vals, x0, y0))
        res, prob, solver = self._run(lay, nb, q, lo, hi, a_vals, x0, y0, n)
        x, y = res.x.reshape(nb, lay.nv), res.y.reshape(nb, lay.m)
        ok = _usable(solver, np.full(n, res.status), np.full(n, res.success), x[:n], prob.a, nb, lay, lo[:n], hi[:n])
        return BatchAnswer(ok, x[:n], np.nan_to_num(y[:n]), res.iterations, res.solve_time_s, res.status)

    def _solve_ipm(self, lay: QpLayout, q: FloatArray, lo: FloatArray, hi: FloatArray, a_vals: FloatArray,
                   x0: FloatArray) -> BatchAnswer:
        """The whole batch in one compiled call; an answer at the iteration cap is used where its
        rows nearly hold, as OSQP's are (a batch holds no padding, so no bucket)."""
        ipm = self._ipms.get(id(lay))
        if ipm is None:
            ipm = self._ipms[id(lay)] = CondensedIpm(lay, self._cost(lay), self._settings)
            self.setup_count += 1
        ans = ipm.solve(q, lo, hi, a_vals, x0)
        status = np.array(ans.status)
        ok = np.all(np.isfinite(ans.x), axis=1) & np.isin(status, ("solved", "maximum iterations reached"))
        late = ok & (status != "solved")
        if late.any():
            z = row_values(lay, a_vals[late], ans.x[late])
            viol = np.maximum(lo[late] - z, 0.0) + np.maximum(z - hi[late], 0.0)
            ok[np.flatnonzero(late)[viol.max(axis=1) >= _LOOSE_VIOLATION]] = False
        self.qp_count += q.shape[0]
        if self.observer is not None:
            self._observe_each(lay, q, lo, hi, a_vals, x0, ans)
        words = set(ans.status)
        summary = "solved" if words == {"solved"} else ", ".join(sorted(words))
        return BatchAnswer(ok, ans.x, ans.y, int(ans.iterations.sum()), ans.solve_time_s, summary)

    def _observe_each(self, lay: QpLayout, q: FloatArray, lo: FloatArray, hi: FloatArray, a_vals: FloatArray,
                      x0: FloatArray, ans: Any) -> None:
        """The observer sees each UAV's QP of an ipm batch as its own (the batch's time shared out)."""
        key = (lay.d, 1)
        if key not in self._p_cache:
            self._p_cache[key] = sp.triu(self._cost(lay), format="csc")
        share = ans.solve_time_s / max(q.shape[0], 1)
        for i in range(q.shape[0]):
            a = lay.block_a(1)
            a.data = a_vals[i].copy()
            prob = QpProblem(self._p_cache[key], q[i].copy(), a, lo[i].copy(), hi[i].copy())
            res = QpResult(success=ans.status[i] == "solved", status=ans.status[i],
                           iterations=int(ans.iterations[i]), solve_time_s=share, x=ans.x[i], y=ans.y[i])
            self.observer(prob, (x0[i].copy(), np.zeros(lay.m)), res, 1)

    def _solve_each(self, lay: QpLayout, q: FloatArray, lo: FloatArray, hi: FloatArray, a_vals: FloatArray,
                    x0: FloatArray, y0: FloatArray) -> BatchAnswer:
        n = q.shape[0]
        x, y = np.full((n, lay.nv), np.nan), np.zeros((n, lay.m))
        status = np.empty(n, dtype=object)
        total_it, total_t = 0, 0.0
        ok = np.zeros(n, dtype=bool)
        for i in range(n):
            res, prob, solver = self._run(lay, 1, q[i], lo[i], hi[i], a_vals[i], x0[i], y0[i], 1)
            status[i] = res.status
            total_it += res.iterations
            total_t += res.solve_time_s
            x[i], y[i] = res.x, np.nan_to_num(res.y)
            ok[i] = _usable(solver, status[i:i + 1], np.array([res.success]), x[i:i + 1], prob.a, 1, lay, lo[i:i + 1],
                            hi[i:i + 1])[0]
        words = set(status.tolist())
        summary = "solved" if words == {"solved"} else ", ".join(sorted(words))
        return BatchAnswer(ok, x, y, total_it, total_t, summary)

    def _run(self, lay: QpLayout, nb: int, q: FloatArray, lo: FloatArray, hi: FloatArray, a_vals: FloatArray,
             x0: FloatArray, y0: FloatArray, uavs: int) -> tuple[QpResult, QpProblem, QpSolver]:
        """One warm-started solve of an nb-UAV block (its solver made on first use only)."""
        key = (lay.d, nb)
        solver = self._solvers.get(key)
        a_now = self._a_blocks.get(key)
        if a_now is None:
            a_now = self._a_blocks[key] = lay.block_a(nb)
        a_now.data = a_vals.ravel().copy()
        if solver is None:
            self._p_cache[key] = sp.triu(sp.block_diag([self._cost(lay)] * nb, format="csc"), format="csc")
            solver = self._solvers[key] = make_solver(self._backend, self._settings)
            self.setup_count += 1
        prob = QpProblem(self._p_cache[key], q.ravel(), a_now, lo.ravel(), hi.ravel())
        warm = (x0.ravel(), y0.ravel())
        res = solver.solve(prob, *warm)
        if not res.success and self._rescue is not None:
            rescuer = self._rescuers.get(key)
            if rescuer is None:
                rescuer = self._rescuers[key] = make_solver(self._rescue, MPC_QP_SETTINGS.get(self._rescue, {}))
            again = rescuer.solve(prob, *warm)
            self.rescue_count += 1
            if again.success:
                res, solver = replace(again, iterations=res.iterations + again.iterations,
                                      solve_time_s=res.solve_time_s + again.solve_time_s), rescuer
        self.qp_count += 1
        if self.observer is not None:
            self.observer(QpProblem(prob.p, prob.q.copy(), prob.a.copy(), prob.l.copy(), prob.u.copy()),
                          (warm[0].copy(), warm[1].copy()), res, uavs)
        return res, prob, solver


def _usable(solver: QpSolver, status: Any, success: BoolArray, x: FloatArray, a_now: sp.csc_matrix, nb: int,
            lay: QpLayout, lo: FloatArray, hi: FloatArray) -> BoolArray:
    """Which UAVs' parts of a solution to use: solved, or an unconverged iterate (of a status the
    backend allows) whose own rows nearly hold (checked per UAV block); the rest brake."""
    status = np.asarray(status)
    n = x.shape[0]
    loose = ~success & np.isin(status, list(solver.loose_statuses))
    ok = (success | loose) & np.all(np.isfinite(x), axis=1)
    loose &= ok
    if loose.any():
        xx = np.zeros((nb, lay.nv))
        xx[:n] = np.nan_to_num(x)
        z = (a_now @ xx.ravel()).reshape(nb, lay.m)[:n]
        viol = np.maximum(lo - z, 0.0) + np.maximum(z - hi, 0.0)
        ok &= ~loose | (viol.max(axis=1) < _LOOSE_VIOLATION)
    return ok
