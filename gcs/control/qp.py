"""A convex QP, its answer, and the solvers that answer it, behind one interface:

    min  1/2 x^T P x + q^T x    s.t.  l <= A x <= u      (l = u: an equality; +-inf: no bound)

Backends (make_solver(name)):
  osqp  ADMM (sparse, first order): cheap iterations, warm starts, eps-accurate answers.
  daqp  dual active set (dense): exact answers of small dense QPs; warm-started from the duals.
  piqp  proximal interior point (sparse): robust and accurate, no warm start.
A solver object is persistent: it sets up on its first problem and, while the problems it gets
keep that sparsity pattern (the caller keeps one solver per pattern), only pushes new values.
Rows with one non-zero are handed to DAQP and PIQP as variable bounds, equality rows (l = u) to
PIQP as its equality block; duals come back per row in OSQP's convention either way.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import scipy.sparse as sp

from .barrier import FloatArray, IntArray
from .errors import ControlError
from .safety import BoolArray


@dataclass(frozen=True)
class QpProblem:
    p: sp.csc_matrix  # (n, n): the upper triangle, or the full symmetric matrix
    q: FloatArray  # (n,)
    a: sp.csc_matrix  # (m, n)
    l: FloatArray  # (m,)
    u: FloatArray  # (m,)

    @property
    def n(self) -> int:
        return int(self.q.shape[0])

    @property
    def m(self) -> int:
        return int(self.l.shape[0])

    def p_upper(self) -> sp.csc_matrix:
        return sp.triu(self.p, format="csc")

    def p_full(self) -> sp.csc_matrix:
        upper = self.p_upper()
        return sp.csc_matrix(upper + sp.triu(upper, k=1).T)

    def objective(self, x: FloatArray) -> float:
        return float(0.5 * x @ (self.p_full() @ x) + self.q @ x)

    def violation(self, x: FloatArray) -> float:
        """Largest amount by which A x leaves [l, u] (0: feasible)."""
        z = self.a @ x
        return float(np.max(np.maximum(self.l - z, 0.0) + np.maximum(z - self.u, 0.0), initial=0.0))


@dataclass(frozen=True)
class QpResult:
    success: bool  # x is the solver's accepted answer
    status: str  # the solver's own word for it
    iterations: int
    solve_time_s: float  # the solver's own clock (setup and factorisation included where it did one)
    x: FloatArray  # (n,) primal, NaN where the solver returned none
    y: FloatArray  # (m,) duals in OSQP's sign convention: < 0 at a lower bound, > 0 at an upper one


class QpSolver(Protocol):
    name: str
    loose_statuses: frozenset[str]  # not converged, yet its iterate may be used once checked feasible

    def solve(self, prob: QpProblem, x0: FloatArray | None = None, y0: FloatArray | None = None) -> QpResult: ...


BACKENDS = ("osqp", "daqp", "piqp")


def make_solver(name: str, settings: Mapping[str, Any] | None = None) -> QpSolver:
    """A persistent solver of backend `name`; settings are the backend's own (OSQP's keywords,
    DAQP's settings dict, PIQP's Settings attributes)."""
    kinds: dict[str, type] = {"osqp": OsqpSolver, "daqp": DaqpSolver, "piqp": PiqpSolver}
    if name not in kinds:
        raise ControlError(f"unknown QP backend {name!r}; one of {', '.join(BACKENDS)}")
    return kinds[name](settings or {})


def _pattern_key(prob: QpProblem) -> tuple[Any, ...]:
    """Identifies a sparsity pattern cheaply: shapes, non-zero counts and the index arrays' ids
    (callers that keep a pattern reuse its index arrays; anything else re-sets up)."""
    return (prob.n, prob.m, prob.p.nnz, prob.a.nnz, id(prob.p.indices), id(prob.a.indices), id(prob.p))


class OsqpSolver:
    name = "osqp"
    loose_statuses = frozenset({"solved inaccurate", "maximum iterations reached"})

    def __init__(self, settings: Mapping[str, Any]) -> None:
        import osqp

        self._osqp = osqp
        self._settings = {"verbose": False, **dict(settings)}
        self._solver: Any = None
        self._key: tuple[Any, ...] | None = None

    def solve(self, prob: QpProblem, x0: FloatArray | None = None, y0: FloatArray | None = None) -> QpResult:
        key = _pattern_key(prob)
        if self._solver is None or key != self._key:
            self._solver = self._osqp.OSQP()
            # Copies: OSQP keeps the arrays it was set up with and writes later update()s into them.
            self._solver.setup(prob.p_upper(), prob.q.copy(), prob.a.copy(), prob.l.copy(), prob.u.copy(),
                               **self._settings)
            self._key = key
        else:
            self._solver.update(q=prob.q, l=prob.l, u=prob.u, Ax=prob.a.data)
        if x0 is not None or y0 is not None:
            self._solver.warm_start(x=x0, y=y0)
        res = self._solver.solve(raise_error=False)
        status = str(res.info.status)
        return QpResult(success=status == "solved", status=status, iterations=int(res.info.iter),
                        solve_time_s=float(res.info.run_time),
                        x=np.full(prob.n, np.nan) if res.x is None else np.array(res.x, dtype=float),
                        y=np.full(prob.m, np.nan) if res.y is None else np.array(res.y, dtype=float))


@dataclass(frozen=True)
class _RowKinds:
    """Rows of A by what they are to DAQP / PIQP (a property of the pattern): bounds on one
    variable, or general rows."""

    bound_rows: IntArray  # rows with one non-zero
    bound_var: IntArray  # its variable
    bound_pos: IntArray  # its index in A's CSC data
    general: IntArray  # the other rows

    @classmethod
    def of(cls, a: sp.csc_matrix) -> _RowKinds:
        cols = np.repeat(np.arange(a.shape[1]), np.diff(a.indptr))
        per_row = np.bincount(a.indices, minlength=a.shape[0])
        single = per_row[a.indices] == 1
        pos = np.flatnonzero(single)
        rows = a.indices[pos]
        order = np.argsort(rows, kind="stable")
        return cls(rows[order].astype(np.int64), cols[pos][order].astype(np.int64), pos[order].astype(np.int64),
                   np.flatnonzero(per_row != 1))

    def var_bounds(self, prob: QpProblem) -> tuple[FloatArray, FloatArray, IntArray, IntArray]:
        """Per-variable (lower, upper) from the bound rows, and which bound row gives each (-1: none)."""
        coef = prob.a.data[self.bound_pos]
        lo_r, hi_r = prob.l[self.bound_rows] / coef, prob.u[self.bound_rows] / coef
        lo_r, hi_r = np.where(coef > 0, lo_r, hi_r), np.where(coef > 0, hi_r, lo_r)
        lower, upper = np.full(prob.n, -np.inf), np.full(prob.n, np.inf)
        lo_row, hi_row = np.full(prob.n, -1, dtype=np.int64), np.full(prob.n, -1, dtype=np.int64)
        # Several rows on one variable: the tightest wins (sorted so it is written last).
        up = np.argsort(lo_r, kind="stable")
        lower[self.bound_var[up]], lo_row[self.bound_var[up]] = lo_r[up], up
        down = np.argsort(-hi_r, kind="stable")
        upper[self.bound_var[down]], hi_row[self.bound_var[down]] = hi_r[down], down
        return lower, upper, lo_row, hi_row

    def row_duals(self, prob: QpProblem, y_general: FloatArray, z_bounds: FloatArray, lo_row: IntArray,
                  hi_row: IntArray) -> FloatArray:
        """Duals per row of A (OSQP's convention) from the general rows' and the variable bounds'
        (z_j < 0: x_j at its lower bound); a bound's dual goes to the row that gives it."""
        y = np.zeros(prob.m)
        y[self.general] = y_general
        coef = prob.a.data[self.bound_pos]
        for z_side, owner in ((np.minimum(z_bounds, 0.0), lo_row), (np.maximum(z_bounds, 0.0), hi_row)):
            has = np.flatnonzero((owner >= 0) & (z_side != 0.0))
            k = owner[has]
            y[self.bound_rows[k]] += z_side[has] / coef[k]
        return y

    def bound_duals(self, prob: QpProblem, y: FloatArray) -> FloatArray:
        """The inverse of row_duals for the bounds: each variable's bound multiplier."""
        z = np.zeros(prob.n)
        np.add.at(z, self.bound_var, y[self.bound_rows] * prob.a.data[self.bound_pos])
        return z


class DaqpSolver:
    """DAQP on the dense problem: P and the general rows of A as dense arrays (filled in place
    from the CSC data while the pattern holds), bound rows as DAQP's simple bounds."""

    name = "daqp"
    loose_statuses = frozenset()  # a dual method's unfinished iterate is not primal feasible
    _FLAGS = {1: "optimal", 2: "soft optimal", -1: "primal infeasible", -2: "cycling", -3: "unbounded",
              -4: "iteration limit", -5: "nonconvex", -6: "initial point infeasible"}

    def __init__(self, settings: Mapping[str, Any]) -> None:
        import daqp

        self._daqp = daqp
        self._settings = dict(settings)
        self._key: tuple[Any, ...] | None = None

    def _setup(self, prob: QpProblem) -> None:
        self._kinds = _RowKinds.of(prob.a)
        self._h = prob.p_full().toarray()
        self._a_dense = np.zeros((self._kinds.general.size, prob.n))
        # CSC position -> (row among the general rows, column), for refilling the dense rows.
        coo = prob.a.tocoo()
        order = np.lexsort((coo.row, coo.col))
        where = np.full(prob.m, -1, dtype=np.int64)
        where[self._kinds.general] = np.arange(self._kinds.general.size)
        rows, cols = where[coo.row[order]], coo.col[order]
        self._fill = np.flatnonzero(rows >= 0), rows[rows >= 0], cols[rows >= 0]
        self._key = _pattern_key(prob)

    def solve(self, prob: QpProblem, x0: FloatArray | None = None, y0: FloatArray | None = None) -> QpResult:
        t0 = time.perf_counter()
        if self._key != _pattern_key(prob):
            self._setup(prob)
        kinds = self._kinds
        pos, rr, cc = self._fill
        self._a_dense[rr, cc] = prob.a.data[pos]
        lower, upper, lo_row, hi_row = kinds.var_bounds(prob)
        gl, gu = prob.l[kinds.general], prob.u[kinds.general]
        sense = np.where(gl == gu, 5, 0).astype(np.int32)
        bl, bu = np.concatenate([lower, gl]), np.concatenate([upper, gu])
        sense = np.concatenate([np.zeros(prob.n, dtype=np.int32), sense])
        extra: dict[str, Any] = {}
        if y0 is not None and np.all(np.isfinite(y0)):
            extra["dual_start"] = np.concatenate([kinds.bound_duals(prob, y0), y0[kinds.general]])
        x, _, flag, info = self._daqp.solve(self._h, prob.q, self._a_dense, bu, bl, sense, **extra, **self._settings)
        lam = np.asarray(info["lam"], dtype=float)
        y = kinds.row_duals(prob, lam[prob.n:], lam[:prob.n], lo_row, hi_row)
        status = self._FLAGS.get(int(flag), f"exitflag {int(flag)}")
        return QpResult(success=int(flag) in (1, 2), status=status, iterations=int(info["iterations"]),
                        solve_time_s=time.perf_counter() - t0, x=np.asarray(x, dtype=float), y=y)


class PiqpSolver:
    """PIQP's sparse interface: equality rows as its A x = b, bound rows as x_l <= x <= x_u, the
    rest as h_l <= G x <= h_u; set up once per pattern (and equality set), then update()d."""

    name = "piqp"
    loose_statuses = frozenset({"max_iter_reached"})

    def __init__(self, settings: Mapping[str, Any]) -> None:
        import piqp

        self._piqp = piqp
        self._settings = dict(settings)
        self._solver: Any = None
        self._key: tuple[Any, ...] | None = None

    def _setup(self, prob: QpProblem, key: tuple[Any, ...], eq: BoolArray) -> None:
        kinds = _RowKinds.of(prob.a)
        # The A and G blocks keep the pattern; where each of their entries sits in A's data.
        where = sp.csc_matrix((np.arange(1.0, prob.a.nnz + 1.0), prob.a.indices, prob.a.indptr), shape=prob.a.shape)
        rows = sp.csr_matrix(where)[kinds.general]
        self._a_eq, self._a_in = sp.csc_matrix(rows[eq]), sp.csc_matrix(rows[~eq])
        self._pos_eq = self._a_eq.data.astype(np.int64) - 1
        self._pos_in = self._a_in.data.astype(np.int64) - 1
        self._solver = self._piqp.SparseSolver()
        for name, value in {"verbose": False, **self._settings}.items():
            setattr(self._solver.settings, name, value)
        self._kinds, self._key, self._eq = kinds, key, eq

    def solve(self, prob: QpProblem, x0: FloatArray | None = None, y0: FloatArray | None = None) -> QpResult:
        t0 = time.perf_counter()
        pattern = _pattern_key(prob)
        kinds = self._kinds if self._key is not None and self._key[0] == pattern else _RowKinds.of(prob.a)
        gen = kinds.general
        eq = prob.l[gen] == prob.u[gen]
        key = (pattern, eq.tobytes())
        fresh = self._solver is None or key != self._key
        if fresh:
            self._setup(prob, key, eq)
        self._a_eq.data[:] = prob.a.data[self._pos_eq]
        self._a_in.data[:] = prob.a.data[self._pos_in]
        lower, upper, lo_row, hi_row = kinds.var_bounds(prob)
        gl, gu = prob.l[gen], prob.u[gen]
        b, hl, hu = gl[eq], gl[~eq], gu[~eq]
        if fresh:
            self._solver.setup(prob.p_upper(), prob.q, self._a_eq, b, self._a_in, hl, hu, lower, upper)
        else:
            self._solver.update(c=prob.q, A=self._a_eq, b=b, G=self._a_in, h_l=hl, h_u=hu, x_l=lower, x_u=upper)
        status = self._solver.solve()
        res = self._solver.result
        y_gen = np.zeros(gen.size)
        y_gen[eq] = res.y
        y_gen[~eq] = np.asarray(res.z_u) - np.asarray(res.z_l)
        z_bounds = np.asarray(res.z_bu) - np.asarray(res.z_bl)
        z_bounds = np.where(np.isfinite(z_bounds), z_bounds, 0.0)
        y = kinds.row_duals(prob, y_gen, z_bounds, lo_row, hi_row)
        word = status.name.removeprefix("PIQP_").lower()
        return QpResult(success=word == "solved", status=word, iterations=int(res.info.iter),
                        solve_time_s=time.perf_counter() - t0, x=np.array(res.x, dtype=float), y=y)
