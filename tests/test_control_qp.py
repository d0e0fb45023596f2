"""The QP layer (gcs.control.qp) and the MPC's own interior-point backend (gcs.control.mpc_ipm):
they agree on QPs the campaign's MPC recorded, and `bench qp` replays a slice of that corpus
into one JSON object."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import scipy.sparse as sp

from bench import bench_qp
from gcs.control.errors import ControlError
from gcs.control.mpc_ipm import LayoutQpSolver
from gcs.control.mpc_layout import QpLayout
from gcs.control.mpc_model import MPC_BACKENDS
from gcs.control.qp import BACKENDS, QpProblem, make_solver

SLICE = 12  # recorded QPs the agreement test solves (the corpus holds ~250)


@pytest.fixture(scope="module")
def recorded() -> list:
    return bench_qp.Corpus.load(bench_qp.CORPUS).problems(SLICE)


@pytest.fixture(scope="module")
def reference(recorded: list) -> list:
    ref = make_solver(*bench_qp.REFERENCE)
    out = [ref.solve(prob) for prob, _ in recorded]
    assert all(r.success for r in out)
    return out


@pytest.mark.parametrize("backend", MPC_BACKENDS)
def test_backends_agree_on_the_recorded_mpc_qps(backend: str, recorded: list, reference: list) -> None:
    # Tight settings: each backend is asked for the optimum, and must deliver it from the MPC's
    # warm start and on one persistent solver (values updated, pattern kept), as the MPC uses it.
    tight = {"osqp": {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": True, "max_iter": 100000},
             "daqp": {}, "piqp": {"eps_abs": 1e-9, "eps_rel": 1e-9},
             "ipm": {"eps_primal": 1e-9, "eps_dual": 1e-10, "eps_gap": 1e-10}}[backend]
    if backend == "ipm":  # written for the MPC's layout: the campaign's (horizon 15, 2-D, 8 slots, octagons)
        solver = LayoutQpSolver(QpLayout(15, 2, 8, 8), tight)
    else:
        solver = make_solver(backend, tight)
    for (prob, (x0, y0)), ref in zip(recorded, reference, strict=True):
        res = solver.solve(prob, x0, y0)
        assert res.success, (backend, res.status)
        f, f_ref = prob.objective(res.x), prob.objective(ref.x)
        assert abs(f - f_ref) <= 1e-6 * max(1.0, abs(f_ref)), (backend, f, f_ref)
        assert prob.violation(res.x) < 1e-6
        # The plan itself (inputs of the first steps), not only its cost.
        assert np.allclose(res.x, ref.x, atol=1e-3), backend
        # Duals in OSQP's convention: stationarity P x + q + A^T y = 0.
        stat = prob.p_full() @ res.x + prob.q + prob.a.T @ res.y
        assert np.abs(stat).max() < 1e-3 * max(1.0, np.abs(prob.q).max()), backend


def test_bound_rows_and_equalities_map_back_to_rows() -> None:
    # x0 + x1 = 1 (equality), 0 <= x0 <= 0.7 and x1 <= 0.7 (bounds, one written as -x1 >= -0.7).
    p = sp.csc_matrix(np.array([[4.0, 1.0], [0.0, 2.0]]))
    a = sp.csc_matrix(np.array([[1.0, 1.0], [1.0, 0.0], [0.0, -1.0]]))
    prob = QpProblem(p, np.array([1.0, 1.0]), a, np.array([1.0, 0.0, -0.7]), np.array([1.0, 0.7, np.inf]))
    for backend in BACKENDS:
        res = make_solver(backend, {"eps_abs": 1e-9, "eps_rel": 1e-9} if backend != "daqp" else {}).solve(prob)
        assert res.success and np.allclose(res.x, [0.3, 0.7], atol=1e-6), backend
        # x1 = 0.7 binds through row 2 (-x1 >= -0.7: a lower bound, so y < 0); row 1 is slack.
        assert np.allclose(res.y, [-2.9, 0.0, -0.2], atol=1e-5), (backend, res.y)
    with pytest.raises(ControlError):
        make_solver("quadprog")


def test_bench_qp_replays_a_slice_into_one_json_object(capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    bench_qp.add_arguments(parser)
    assert bench_qp.run(parser.parse_args(["--limit", "6", "--json"])) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["qps"] == 6 and set(report["backends"]) == set(MPC_BACKENDS)
    assert report["reference_disagreement_max"] < 1e-6
    for name, r in report["backends"].items():
        for key in ("time_us_p50", "time_us_p99", "iterations_p50", "max_violation", "objective_gap_max",
                    "success_rate"):
            assert key in r, (name, key)
        assert 0 < r["time_us_p50"] <= r["time_us_p99"] and 0.0 <= r["success_rate"] <= 1.0
    assert report["backends"]["piqp"]["objective_gap_max"] < 1e-6  # the exact methods hit the optimum
    assert report["backends"]["daqp"]["objective_gap_max"] < 1e-6
    assert report["backends"]["ipm"]["objective_gap_max"] < 1e-6
    assert report["backends"]["ipm"]["max_violation"] < 1e-6


def test_the_condensed_qps_have_the_recorded_qps_optimum(recorded: list, reference: list) -> None:
    # bench qp --condensed eliminates the states; the full optimum's inputs, slacks, Theta and omega
    # must be feasible there and optimal (the objectives differ by a constant only).
    condensed = bench_qp.condense(recorded[:4])
    solver = make_solver(*bench_qp.REFERENCE)
    for (prob, _), (full, _), ref in zip(condensed, recorded[:4], reference[:4], strict=True):
        assert prob.n < full.n and prob.m < full.m
        res = solver.solve(prob)
        assert res.success
        keep = bench_qp.condensed_variables()
        z_full = ref.x[keep]
        assert prob.violation(z_full) < 1e-6
        assert abs(prob.objective(z_full) - prob.objective(res.x)) <= 1e-6 * max(1.0, abs(prob.objective(res.x)))
