"""The MPC's own interior-point backend (gcs.control.mpc_ipm): plans as an exact general solver
does on MPCs of every shape, solves a batch as it solves each QP alone, and says so when a QP
has no answer (the MPC then brakes that UAV)."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from bench import bench_qp
from gcs.control.barrier import Obstacles
from gcs.control.errors import ControlError
from gcs.control.mpc import DcbfMpc
from gcs.control.mpc_ipm import CondensedIpm
from gcs.control.mpc_layout import QpLayout, cost_matrix
from gcs.control.mpc_model import MpcConfig

CAMPAIGN_LAYOUT = (15, 2, 8, 8)  # the corpus's: horizon, dimension, slots, polygon sides


@pytest.fixture(scope="module")
def corpus() -> bench_qp.Corpus:
    return bench_qp.Corpus.load(bench_qp.CORPUS)


@settings(max_examples=12, deadline=None)
@given(horizon=st.integers(2, 8), dim=st.sampled_from([2, 3]), slots=st.integers(1, 4),
       sides=st.sampled_from([4, 6, 8]), seed=st.integers(0, 10_000))
def test_ipm_plans_as_tight_piqp_on_mpcs_of_any_shape(horizon: int, dim: int, slots: int, sides: int,
                                                      seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 3
    pos = rng.uniform(-3.0, 3.0, (n, dim))
    vel = rng.uniform(-2.0, 2.0, (n, dim))
    goal = pos + rng.uniform(5.0, 15.0, (n, dim)) * np.r_[1.0, 1.0, 0.1][:dim]
    obs = Obstacles(pos_m=pos[:1] + np.r_[4.0, 0.5, 0.0][:dim], radius_m=np.array([1.5]), margin_m=0.2,
                    vel_mps=rng.uniform(-1.0, 1.0, (1, dim)))
    a_max = 3.0 if dim == 2 else np.array([3.0, 3.0, 2.0])
    v_max = 4.0 if dim == 2 else np.array([4.0, 4.0, 1.5])
    plans = {}
    for backend, extra in (("piqp", {"eps_abs": 1e-9, "eps_rel": 1e-9}),
                           ("ipm", {"eps_primal": 1e-9, "eps_dual": 1e-10, "eps_gap": 1e-10})):
        cfg = MpcConfig(dt_s=0.2, horizon=horizon, slots=slots, polygon_sides=sides, a_max_mps2=a_max,
                        v_max_mps=v_max, qp_backend=backend, qp_settings=extra)
        res = DcbfMpc(cfg).solve(pos, vel, goal, 0.4, obstacles=obs)
        assert res.success, (backend, res.status)
        plans[backend] = res.u_mps2
    assert np.allclose(plans["ipm"], plans["piqp"], atol=1e-4)


def test_a_batch_is_solved_as_each_qp_alone(corpus: bench_qp.Corpus) -> None:
    ipm = CondensedIpm(QpLayout(*CAMPAIGN_LAYOUT), corpus.p)
    k = slice(0, 6)
    batch = ipm.solve(corpus.q[k], corpus.l[k], corpus.u[k], corpus.a_data[k], corpus.x0[k])
    assert batch.status == ["solved"] * 6
    for i in range(6):
        one = ipm.solve(corpus.q[i:i + 1], corpus.l[i:i + 1], corpus.u[i:i + 1], corpus.a_data[i:i + 1],
                        corpus.x0[i:i + 1])
        # The same QP (up to the rounding of numpy's batched products in the set-up): the same answer.
        assert np.allclose(one.x[0], batch.x[i], rtol=0, atol=1e-9)
        assert np.allclose(one.y[0], batch.y[i], rtol=1e-9, atol=1e-6)
        assert abs(int(one.iterations[0]) - int(batch.iterations[i])) <= 1


def test_an_infeasible_qp_is_reported_not_solved_and_its_neighbours_still_are(corpus: bench_qp.Corpus) -> None:
    lay = QpLayout(*CAMPAIGN_LAYOUT)
    ipm = CondensedIpm(lay, corpus.p)
    lo, hi = corpus.l[:3].copy(), corpus.u[:3].copy()
    # QP 1: the first input must point along an octagon normal at 10 m/s^2 and also keep within 3:
    # along -normal it is bounded by 3 while the opposite face demands 10.
    face = lay.r_au[0, 0]
    opposite = lay.r_au[0, lay.sides // 2]
    hi[1, face] = -10.0
    hi[1, opposite] = -10.0
    ans = ipm.solve(corpus.q[:3], lo, hi, corpus.a_data[:3], corpus.x0[:3])
    assert ans.status[0] == "solved" and ans.status[2] == "solved"
    assert ans.status[1] != "solved"


def test_a_cost_that_couples_an_auxiliary_to_the_trajectory_is_refused(corpus: bench_qp.Corpus) -> None:
    lay = QpLayout(*CAMPAIGN_LAYOUT)
    p = sp.lil_matrix(corpus.p)
    p[0, lay.scol[0]] = 0.5  # a position priced together with a slack: not this solver's structure
    with pytest.raises(ControlError, match="auxiliaries"):
        CondensedIpm(lay, sp.csc_matrix(p))
    with pytest.raises(ControlError, match="unknown ipm settings"):
        CondensedIpm(lay, corpus.p, {"eps": 1e-3})


def test_the_mpc_brakes_a_uav_whose_ipm_qp_has_no_answer() -> None:
    # An iteration cap of 1 leaves every QP unconverged with rows far from holding: each UAV brakes.
    cfg = MpcConfig(dt_s=0.2, horizon=8, a_max_mps2=3.0, v_max_mps=4.0, qp_backend="ipm",
                    qp_settings={"max_iter": 1})
    pos, vel = np.array([[0.0, 0.0], [0.0, 4.0]]), np.array([[2.0, 0.0], [0.0, -1.0]])
    res = DcbfMpc(cfg).solve(pos, vel, np.array([[20.0, 0.0], [20.0, 4.0]]), 0.4,
                             obstacles=Obstacles(pos_m=np.array([[6.0, 0.0]]), radius_m=np.array([1.5])))
    assert not res.success and res.fallback.all()
    assert "brake_fallback" in res.status
    # Braking: the first input opposes the velocity.
    assert np.all(np.einsum("nd,nd->n", res.u_mps2[:, 0], vel) < 0)


def test_the_cost_matrix_it_is_given_may_be_the_upper_triangle_or_the_full_matrix(corpus: bench_qp.Corpus) -> None:
    cfg = MpcConfig(horizon=15)
    lay = QpLayout(*CAMPAIGN_LAYOUT)
    upper = cost_matrix(cfg, lay)
    full = sp.csc_matrix(upper + sp.triu(upper, 1).T)
    a, b = CondensedIpm(lay, upper), CondensedIpm(lay, full)
    assert np.array_equal(a.p_x, b.p_x) and np.array_equal(a.pa, b.pa)


def test_the_observer_sees_each_uavs_qp_with_its_answer() -> None:
    # bench qp --record and the QP tests observe the MPC's QPs; ipm batches them, the observer
    # still gets one per UAV, each a QP of its own whose answer is that QP's optimum.
    from gcs.control.qp import make_solver

    seen = []
    cfg = MpcConfig(dt_s=0.2, horizon=6, slots=3, a_max_mps2=3.0, v_max_mps=4.0, qp_backend="ipm", sqp_iterations=1)
    mpc = DcbfMpc(cfg, observer=lambda prob, warm, ans, uavs: seen.append((prob, ans, uavs)))
    pos = np.array([[0.0, 0.0], [0.0, 3.0], [2.0, -3.0]])
    mpc.solve(pos, np.zeros((3, 2)), pos + [15.0, 0.0], 0.4,
              obstacles=Obstacles(pos_m=np.array([[5.0, 0.0]]), radius_m=np.array([1.0])))
    assert len(seen) >= 3 and all(uavs == 1 for _, _, uavs in seen)
    ref = make_solver("piqp", {"eps_abs": 1e-10, "eps_rel": 1e-10})
    for prob, ans, _ in seen:
        assert ans.success and prob.violation(ans.x) < 1e-6
        best = prob.objective(ref.solve(prob).x)
        assert abs(prob.objective(ans.x) - best) <= 1e-5 * max(1.0, abs(best))
