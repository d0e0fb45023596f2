"""D-CBF barrier geometry and the cluster safety filter (gcs.control.barrier / safety)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.optimize import LinearConstraint, minimize

from gcs.control.barrier import (
    Obstacles,
    PredictedObstacles,
    next_h,
    obstacle_distance,
    obstacle_h,
    pair_h,
    uav_pair_rows,
)
from gcs.control.errors import ControlError
from gcs.control.safety import SafetyConfig, SafetyFilter, braking_gamma


def _scene(rng: np.random.Generator, n: int, d: int, n_obs: int, spread_m: float = 6.0):
    pos = rng.uniform(-spread_m, spread_m, (n, d))
    vel = rng.normal(0.0, 2.0, (n, d))
    u_nom = rng.normal(0.0, 3.0, (n, d))
    obs = None
    if n_obs:
        z = {}
        if d == 3:
            z = {"z_min_m": rng.uniform(-8, -2, n_obs), "z_max_m": rng.uniform(0, 6, n_obs)}
        obs = Obstacles(pos_m=rng.uniform(-spread_m, spread_m, (n_obs, d)), radius_m=rng.uniform(0.3, 1.5, n_obs),
                        vel_mps=rng.normal(0, 1.0, (n_obs, d)), radius_rate_mps=rng.uniform(-0.2, 0.5, n_obs),
                        margin_m=rng.uniform(0, 0.3, n_obs), **z)
    return pos, vel, u_nom, obs


# -- geometry ----------------------------------------------------------------------------------
def test_signed_distance_is_convex_so_linear_rows_are_conservative() -> None:
    rng = np.random.default_rng(1)
    obs = Obstacles(pos_m=np.array([[0.0, 0.0, 0.0]]), radius_m=np.array([1.0]), z_min_m=np.array([-2.0]),
                    z_max_m=np.array([1.0]))
    p0 = rng.uniform(-4, 4, (500, 3))
    p1 = rng.uniform(-4, 4, (500, 3))
    idx = np.zeros(500, dtype=np.int64)
    d0, g0 = obstacle_distance(p0, obs, idx)
    d1, _ = obstacle_distance(p1, obs, idx)
    assert np.allclose(np.linalg.norm(g0, axis=1), 1.0)
    # Subgradient inequality: sd(p1) >= sd(p0) + g0^T (p1 - p0) everywhere (inside and outside).
    assert np.all(d1 >= d0 + np.einsum("rd,rd->r", g0, p1 - p0) - 1e-12)


def test_capped_cylinder_distances() -> None:
    obs = Obstacles(pos_m=np.array([[0.0, 0.0, 0.0]]), radius_m=np.array([1.0]), z_min_m=np.array([-3.0]),
                    z_max_m=np.array([0.0]))
    pts = np.array([[3.0, 0.0, -1.0], [0.0, 0.0, 2.0], [4.0, 0.0, 4.0], [0.0, 0.0, -1.5], [0.0, 0.0, -2.9]])
    dist, grad = obstacle_distance(pts, obs, np.zeros(5, dtype=np.int64))
    assert dist == pytest.approx([2.0, 2.0, 5.0, -1.0, -0.1])
    assert grad[1] == pytest.approx([0.0, 0.0, 1.0])
    assert grad[4] == pytest.approx([0.0, 0.0, -1.0])
    # eq 34 adds the margins: h = sd - d_safe_obs - r_uav
    obs_m = Obstacles(pos_m=obs.pos_m, radius_m=obs.radius_m, margin_m=0.5, z_min_m=obs.z_min_m, z_max_m=obs.z_max_m)
    h = obstacle_h(pts[:1], np.array([0.3]), obs_m, np.array([0]), np.array([0]))
    assert h == pytest.approx([2.0 - 0.5 - 0.3])


def test_coincident_points_get_a_deterministic_normal_and_stay_conservative() -> None:
    pos = np.zeros((2, 2))
    rows = uav_pair_rows(pos, np.zeros((2, 2)), np.full(2, 0.5), np.array([0]), np.array([1]), 0.1, 0.5, 1.0)
    assert rows.normal[0] == pytest.approx([1.0, 0.0])
    assert np.all(np.isfinite(rows.bound_mps2))
    rows2 = uav_pair_rows(pos, np.zeros((2, 2)), np.full(2, 0.5), np.array([0]), np.array([1]), 0.1, 0.5, 1.0)
    assert np.array_equal(rows.normal, rows2.normal)


def test_bad_inputs_raise_control_error() -> None:
    with pytest.raises(ControlError):
        Obstacles(pos_m=np.zeros((2, 2)), radius_m=np.array([1.0, -1.0]))
    with pytest.raises(ControlError):
        Obstacles(pos_m=np.zeros((1, 2)), radius_m=np.ones(1), z_min_m=np.zeros(1))
    with pytest.raises(ValueError):  # ControlError is a ValueError
        SafetyConfig(dt_s=0.0, a_max_mps2=1.0, v_max_mps=1.0)
    with pytest.raises(ControlError):
        SafetyConfig(dt_s=0.1, a_max_mps2=1.0, v_max_mps=1.0, gamma=1.5)
    f = SafetyFilter(SafetyConfig(dt_s=0.1, a_max_mps2=1.0, v_max_mps=1.0), 2)
    with pytest.raises(ControlError):
        f.solve(np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3)), 0.3)
    with pytest.raises(ControlError):
        f.solve(np.zeros((3, 2)), np.zeros((2, 2)), np.zeros((3, 2)), 0.3)
    with pytest.raises(ControlError):
        f.solve(np.full((1, 2), np.nan), np.zeros((1, 2)), np.zeros((1, 2)), 0.3)


# -- OSQP against scipy ------------------------------------------------------------------------
def _dense_qp(qp):
    p_up, q, a, lower, upper = qp.problem()
    p_dense = p_up.toarray()
    return p_dense + p_dense.T - np.diag(np.diag(p_dense)), q, a.toarray(), lower, upper


def check_against_scipy(qp, atol: float, rtol: float = 0.0) -> None:
    """The OSQP answer against scipy's trust-constr on the same QP, and the KKT conditions on
    OSQP's active set solved independently with numpy (stationarity, feasibility, dual signs)."""
    p, q, a, lower, upper = _dense_qp(qp)
    x = qp.last.x

    def obj(z: np.ndarray) -> float:
        return float(0.5 * z @ p @ z + q @ z)

    ref = minimize(obj, np.zeros(q.shape[0]), jac=lambda z: p @ z + q, hess=lambda z: p,
                   constraints=[LinearConstraint(a, lower, upper)], method="trust-constr",
                   options={"gtol": 1e-10, "xtol": 1e-12, "maxiter": 5000})
    assert ref.status in (1, 2) and ref.constr_violation < 1e-7
    # OSQP's polished optimum is the exact one; trust-constr stops a little short of it.
    assert obj(x) == pytest.approx(ref.fun, rel=1e-5, abs=1e-6)
    assert np.allclose(x, ref.x, atol=atol, rtol=rtol)
    y = qp.last.y
    act = np.abs(y) > 1e-7
    b = np.where(y[act] < 0, lower[act], upper[act])  # OSQP: y < 0 at a lower bound, > 0 at an upper one
    kkt = np.block([[p, a[act].T], [a[act], np.zeros((act.sum(), act.sum()))]])
    sol = np.linalg.lstsq(kkt, np.concatenate([-q, b]), rcond=None)[0]
    x_kkt, lam = sol[: q.shape[0]], sol[q.shape[0]:]
    assert np.allclose(x_kkt, x, atol=1e-6)
    z = a @ x_kkt
    assert np.all(z >= lower - 1e-7) and np.all(z <= upper + 1e-7)
    assert np.all(np.sign(lam[np.abs(lam) > 1e-6]) == np.sign(y[act][np.abs(lam) > 1e-6]))


@pytest.mark.parametrize("seed", range(4))
def test_osqp_matches_scipy_on_the_filter_qp(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    pos, vel, u_nom, obs = _scene(rng, 3, 2, 2, spread_m=4.0)
    f = SafetyFilter(SafetyConfig(dt_s=0.1, a_max_mps2=4.0, v_max_mps=5.0, prune=False), 2)
    res = f.solve(pos, vel, u_nom, 0.3, obs)
    assert res.success and res.pairs.shape[0] == 3
    check_against_scipy(f.qp, atol=1e-4)
    # After a warm-started update on the same pattern the answer must still be the optimum.
    res2 = f.solve(pos + 0.01, vel, u_nom * 0.9, 0.3, obs)
    assert not res2.resetup
    check_against_scipy(f.qp, atol=1e-4)


# -- the property: reported-feasible rows really hold -------------------------------------------
@settings(max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 6), d=st.sampled_from([2, 3]), n_obs=st.integers(0, 3),
       gamma=st.floats(0.05, 1.0), w_h=st.floats(0.0, 1.0), dt_s=st.sampled_from([0.05, 0.1, 0.2]))
def test_reported_feasible_rows_hold_for_the_true_nonlinear_h(seed: int, n: int, d: int, n_obs: int, gamma: float,
                                                              w_h: float, dt_s: float) -> None:
    rng = np.random.default_rng(seed)
    pos, vel, u_nom, obs = _scene(rng, n, d, n_obs, spread_m=3.0)
    cfg = SafetyConfig(dt_s=dt_s, a_max_mps2=rng.uniform(0.5, 6.0, d), v_max_mps=6.0, gamma=gamma, w_h=w_h)
    rad = rng.uniform(0.1, 0.5, n)
    res = SafetyFilter(cfg, d).solve(pos, vel, u_nom, rad, obs)
    a_max = np.broadcast_to(cfg.a_max_mps2, (n, d))
    assert np.all(np.abs(res.u_mps2) <= a_max + 1e-12)
    # TRUE h at k+1, recomputed here from the double-integrator step and the predicted obstacles.
    p1 = pos + vel * dt_s + 0.5 * dt_s**2 * res.u_mps2
    h1 = pair_h(p1, rad, res.pairs[:, 0], res.pairs[:, 1], cfg.pair_margin_m)
    h0 = pair_h(pos, rad, res.pairs[:, 0], res.pairs[:, 1], cfg.pair_margin_m)
    if obs is not None:
        a, o = res.obstacle_pairs[:, 0], res.obstacle_pairs[:, 1]
        h1 = np.concatenate([h1, obstacle_h(p1, rad, obs.predicted(dt_s), a, o)])
        h0 = np.concatenate([h0, obstacle_h(pos, rad, obs, a, o)])
    ok = res.row_satisfied
    assert np.allclose(h1, res.h_next_m) and np.allclose(h0, res.h_now_m)
    assert np.all(h1[ok] >= w_h * (1 - gamma) * h0[ok] - 1e-9)
    assert res.slack_used[~ok].all()


def test_property_recomputed_independently_for_pairs() -> None:
    rng = np.random.default_rng(7)
    for _ in range(30):
        pos, vel, u_nom, _ = _scene(rng, 5, 2, 0, spread_m=2.0)
        rad = np.full(5, 0.3)
        cfg = SafetyConfig(dt_s=0.1, a_max_mps2=3.0, v_max_mps=6.0, gamma=0.2, pair_margin_m=0.1, prune=False)
        res = SafetyFilter(cfg, 2).solve(pos, vel, u_nom, rad, None)
        p1 = pos + vel * 0.1 + 0.005 * res.u_mps2
        i, j = res.pairs[:, 0], res.pairs[:, 1]
        h1 = pair_h(p1, rad, i, j, 0.1)
        h0 = pair_h(pos, rad, i, j, 0.1)
        assert np.all(h1[res.row_satisfied] >= 0.8 * h0[res.row_satisfied] - 1e-9)


# -- closed-loop behaviour ---------------------------------------------------------------------
def test_two_uavs_head_on_are_kept_apart() -> None:
    cfg = SafetyConfig(dt_s=0.05, a_max_mps2=5.0, v_max_mps=6.0, pair_margin_m=0.2)  # braking-consistent gamma
    f = SafetyFilter(cfg, 2)
    pos = np.array([[-10.0, 0.0], [10.0, 0.02]])
    vel = np.array([[5.0, 0.0], [-5.0, 0.0]])
    goals = pos[::-1].copy()
    rad = np.full(2, 0.5)
    min_h, resetups = np.inf, 0
    for _ in range(200):
        u_nom = np.clip(1.0 * (goals - pos) - 1.5 * vel, -5, 5)  # a PD law that would fly straight through
        res = f.solve(pos, vel, u_nom, rad)
        assert res.success
        pos, vel = pos + vel * cfg.dt_s + 0.5 * cfg.dt_s**2 * res.u_mps2, vel + cfg.dt_s * res.u_mps2
        min_h = min(min_h, float(pair_h(pos, rad, np.array([0]), np.array([1]), 0.2)[0]))
        resetups += res.resetup
    assert 0.0 <= min_h < 1.0  # they came close (the filter acted) but never violated h >= 0
    assert resetups < 20  # the same pair list: the solver was reused and warm-started


def test_gamma_beyond_braking_consistency_loses_safety_in_a_fast_head_on() -> None:
    """Why gamma defaults to braking_gamma: eq 34's h has relative degree two (see its docstring)."""
    def worst_h(gamma: float | None) -> float:
        f = SafetyFilter(SafetyConfig(dt_s=0.05, a_max_mps2=5.0, v_max_mps=6.0, gamma=gamma), 2)
        pos, vel = np.array([[-10.0, 0.0], [10.0, 0.02]]), np.array([[6.0, 0.0], [-6.0, 0.0]])
        worst = np.inf
        for _ in range(120):
            res = f.solve(pos, vel, np.array([[5.0, 0.0], [-5.0, 0.0]]), 0.5)  # nominal: full throttle at each other
            pos, vel = pos + vel * 0.05 + 0.00125 * res.u_mps2, vel + 0.05 * res.u_mps2
            worst = min(worst, float(pair_h(pos, np.full(2, 0.5), np.array([0]), np.array([1]), 0.2)[0]))
        return worst

    assert braking_gamma(0.05, np.array([5.0, 5.0]), np.array([6.0, 6.0])) == pytest.approx(0.05 * 5 / np.hypot(6, 6))
    assert worst_h(None) >= 0.0
    assert worst_h(0.2) < 0.0  # gamma / dt = 4/s asks for more deceleration than a_max gives


def test_infeasible_scene_returns_a_fallback_without_raising() -> None:
    obs = Obstacles(pos_m=np.array([[0.0, 0.0]]), radius_m=np.array([2.0]))
    cfg = SafetyConfig(dt_s=0.1, a_max_mps2=0.01, v_max_mps=5.0)
    pos, vel = np.array([[0.5, 0.0], [5.0, 5.0]]), np.array([[-2.0, 0.0], [0.0, 0.0]])
    res = SafetyFilter(cfg, 2).solve(pos, vel, np.zeros((2, 2)), 0.3, obs)
    assert res.success and not res.fallback  # slack keeps the QP feasible
    assert res.min_h_now_m < 0 and not res.all_satisfied
    row = int(np.flatnonzero(res.obstacle_pairs[:, 0] == 0)[0]) + res.pairs.shape[0]
    assert res.slack_used[row] and res.slack_m[row] > 0
    assert np.all(np.abs(res.u_mps2) <= 0.01 + 1e-12)
    # If OSQP cannot finish, every UAV brakes within a_max and the status says so.
    starved = SafetyFilter(SafetyConfig(dt_s=0.1, a_max_mps2=0.01, v_max_mps=5.0,
                                        osqp_settings={"max_iter": 1, "polishing": False}), 2)
    res2 = starved.solve(pos, vel, np.zeros((2, 2)), 0.3, obs)
    assert res2.fallback and not res2.success and res2.status.startswith("brake_fallback")
    assert res2.u_mps2 == pytest.approx(np.clip(-vel / 0.1, -0.01, 0.01))


def test_pruning_keeps_nearby_pairs_and_matches_all_pairs() -> None:
    rng = np.random.default_rng(3)
    pos = rng.uniform(0, 25, (14, 2))
    vel = rng.normal(0, 2.0, (14, 2))
    u_nom = rng.normal(0, 2.0, (14, 2))
    obs = Obstacles(pos_m=rng.uniform(0, 25, (4, 2)), radius_m=np.full(4, 1.0), vel_mps=rng.normal(0, 1, (4, 2)))
    for gamma, most in ((0.3, 10), (None, 60)):  # the braking-consistent gamma reaches much further
        base = {"dt_s": 0.1, "a_max_mps2": 4.0, "v_max_mps": 8.0, "gamma": gamma}
        pruned = SafetyFilter(SafetyConfig(**base, max_neighbours=None), 2).solve(pos, vel, u_nom, 0.4, obs)
        full = SafetyFilter(SafetyConfig(**base, prune=False), 2).solve(pos, vel, u_nom, 0.4, obs)
        assert full.pairs.shape[0] == 14 * 13 // 2 and full.obstacle_pairs.shape[0] == 14 * 4
        assert 0 < pruned.pairs.shape[0] <= most and pruned.obstacle_pairs.shape[0] < full.obstacle_pairs.shape[0]
        # Every dropped pair provably cannot bind: kappa h >= the most h can shrink in one step.
        kappa = pruned.gamma  # 1 - w_h (1 - gamma) with w_h = 1
        dropped = np.array([p for p in full.pairs.tolist() if p not in pruned.pairs.tolist()])
        i, j = dropped[:, 0], dropped[:, 1]
        shrink = np.linalg.norm(vel[i] - vel[j], axis=1) * 0.1 + 0.01 * np.sqrt(2) * 4.0
        assert np.all(kappa * pair_h(pos, np.full(14, 0.4), i, j, 0.2) >= shrink)
        # ... so the pruned QP has the same answer as the all-pairs QP.
        assert np.allclose(pruned.u_mps2, full.u_mps2, atol=1e-4)
    # The K-nearest cap bounds the rows per UAV (every kept pair is someone's nearest).
    capped = SafetyFilter(SafetyConfig(dt_s=0.1, a_max_mps2=4.0, v_max_mps=8.0, max_neighbours=1), 2)
    res = capped.solve(pos, vel, u_nom, 0.4)
    assert 0 < res.pairs.shape[0] <= 14


def test_pattern_reuse_and_linear_growth_of_rows() -> None:
    rng = np.random.default_rng(5)
    rows = []
    for n in (25, 100, 400):
        side = int(np.sqrt(n))
        grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2) * 3.0
        f = SafetyFilter(SafetyConfig(dt_s=0.1, a_max_mps2=4.0, v_max_mps=5.0, gamma=0.2), 2)
        vel = rng.normal(0, 1.0, grid.shape)
        first = f.solve(grid, vel, np.zeros_like(grid), 0.4)
        again = f.solve(grid + 0.001, vel, np.ones_like(grid) * 0.1, 0.4)
        assert first.resetup and not again.resetup and f.setup_count == 1  # update + warm start only
        assert first.success and again.success
        rows.append(first.pairs.shape[0] / n)
    assert max(rows) <= 8  # K = 8 nearest: rows per UAV stay bounded as N grows


def test_single_uav_and_no_pairs_in_range() -> None:
    cfg = SafetyConfig(dt_s=0.1, a_max_mps2=np.array([2.0, 1.0]), v_max_mps=5.0)
    res = SafetyFilter(cfg, 2).solve(np.zeros((1, 2)), np.zeros((1, 2)), np.array([[3.0, -0.5]]), 0.3)
    assert res.success and res.pairs.shape == (0, 2) and res.min_h_now_m == np.inf
    assert res.u_mps2 == pytest.approx(np.array([[2.0, -0.5]]), abs=1e-6)
    far = np.array([[0.0, 0.0], [100.0, 0.0], [0.0, 100.0]])
    res = SafetyFilter(cfg, 2).solve(far, np.zeros((3, 2)), np.ones((3, 2)), 0.3)
    # Nothing active, so nothing to polish: the ADMM answer is eps-accurate.
    assert res.pairs.shape[0] == 0 and res.u_mps2 == pytest.approx(np.array([[1.0, 1.0]] * 3), abs=1e-4)


def test_velocity_limit_and_growing_moving_obstacle() -> None:
    cfg = SafetyConfig(dt_s=0.1, a_max_mps2=5.0, v_max_mps=2.0, gamma=0.3)
    f = SafetyFilter(cfg, 2)
    res = f.solve(np.zeros((1, 2)), np.array([[1.9, 0.0]]), np.array([[5.0, 0.0]]), 0.3)
    assert (np.zeros(2) + np.array([1.9, 0.0]) + 0.1 * res.u_mps2[0])[0] <= 2.0 + 1e-6
    # An obstacle that approaches and grows: the UAV (nominally hovering) backs away and stays safe.
    pos, vel = np.array([[0.0, 0.0]]), np.zeros((1, 2))
    worst = np.inf
    for k in range(60):
        obs = Obstacles(pos_m=np.array([[4.0 - 1.0 * k * 0.1, 0.0]]), radius_m=np.array([0.5 + 0.2 * k * 0.1]),
                        vel_mps=np.array([[-1.0, 0.0]]), radius_rate_mps=np.array([0.2]))
        res = f.solve(pos, vel, np.zeros((1, 2)), 0.3, obs)
        worst = min(worst, res.min_h_now_m)
        pos, vel = pos + vel * 0.1 + 0.005 * res.u_mps2, vel + 0.1 * res.u_mps2
    assert worst >= 0.0 and pos[0, 0] < -1.0


def test_next_h_is_the_true_nonlinear_value() -> None:
    pos = np.array([[0.0, 0.0], [2.0, 0.0]])
    vel = np.array([[1.0, 0.0], [0.0, 0.0]])
    u = np.array([[0.0, 10.0], [0.0, 0.0]])
    rows = uav_pair_rows(pos, vel, np.zeros(2), np.array([0]), np.array([1]), 0.2, 0.5, 1.0)
    h1 = next_h(pos, vel, u, np.zeros(2), rows, 0.2)
    p0 = np.array([0.2, 0.2])
    assert h1[0] == pytest.approx(np.linalg.norm(p0 - pos[1]))
    # The linear row under-estimates it (conservative).
    assert rows.normal[0] @ (u[0] - u[1]) * 0.02 + (rows.h_pred_m[0]) <= h1[0] + 1e-12


@pytest.mark.parametrize("seed", range(3))
def test_norm_polygon_limits_hold_as_norms_and_rows_still_hold(seed: int) -> None:
    rng = np.random.default_rng(40 + seed)
    n, dt = 12, 0.2
    pos = rng.uniform(-6, 6, (n, 2))
    vel = rng.uniform(-3, 3, (n, 2))
    u_nom = rng.uniform(-6, 6, (n, 2))  # asks for more than the limit in every direction
    cfg = SafetyConfig(dt_s=dt, a_max_mps2=3.0, v_max_mps=5.0, gamma=0.2, norm_polygon_sides=8)
    res = SafetyFilter(cfg, dim=2).solve(pos, vel, u_nom, 0.3)
    assert res.success
    assert np.linalg.norm(res.u_mps2, axis=1).max() <= 3.0 + 1e-6  # a norm, not per axis (4.24 diagonal)
    assert np.linalg.norm(vel + dt * res.u_mps2, axis=1).max() <= 5.0 + 1e-3
    assert res.all_satisfied or np.any(res.slack_used)
    # The box version lets the diagonal through: the polygon is what makes the difference.
    box = SafetyFilter(SafetyConfig(dt_s=dt, a_max_mps2=3.0, v_max_mps=5.0, gamma=0.2), dim=2).solve(
        pos, vel, u_nom, 0.3)
    assert np.linalg.norm(box.u_mps2, axis=1).max() > 3.0 + 0.1
    with pytest.raises(ControlError):
        SafetyConfig(dt_s=dt, a_max_mps2=3.0, v_max_mps=5.0, norm_polygon_sides=3)


@pytest.mark.parametrize("d", [2, 3])
def test_predicted_obstacles_give_each_steps_distance_in_one_call(d: int) -> None:
    rng = np.random.default_rng(d)
    m, steps = 4, 6
    obs = Obstacles(pos_m=rng.uniform(-5, 5, (m, d)), radius_m=rng.uniform(0.5, 2, m),
                    vel_mps=rng.uniform(-2, 2, (m, d)), radius_rate_mps=rng.uniform(-0.5, 0.5, m),
                    margin_m=rng.uniform(0, 0.5, m),
                    z_min_m=np.zeros(m) if d == 3 else None, z_max_m=np.full(m, 3.0) if d == 3 else None)
    ahead = PredictedObstacles.of(obs, 0.2, steps)
    pts = rng.uniform(-6, 6, (7, steps, d))
    idx = rng.integers(0, m, 7)
    dist, grad = ahead.distance(pts, idx)
    for k in range(steps):  # step k's obstacles are the set predicted k * dt ahead
        want_d, want_g = obstacle_distance(pts[:, k], obs.predicted(0.2 * k), idx)
        assert np.array_equal(dist[:, k], want_d) and np.array_equal(grad[:, k], want_g)
