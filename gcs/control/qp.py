"""A convex QP and its answer, independent of the solver:

    min  1/2 x^T P x + q^T x    s.t.  l <= A x <= u      (l = u: an equality; +-inf: no bound)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from .barrier import FloatArray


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
