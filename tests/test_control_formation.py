"""Pure tests of the consensus formation core: graphs, formations, chains, stability, PSO."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.linalg import expm

from gcs.control.consensus import ConsensusFormation, ConsensusGains, Leader, Limits, ReferenceState
from gcs.control.errors import ControlError
from gcs.control.formation import Formation
from gcs.control.graph import Graph
from gcs.control.linear_model import actual_inputs, chain_matrices, tilt_for_acceleration
from gcs.control.pso import PsoSettings, VelocityPso
from gcs.control.stability import (
    check_gains,
    closed_loop_matrix,
    lyapunov_z,
    lyapunov_z_rate,
    second_order_matrix,
    spectrum,
)


def random_connected_graph(rng: np.random.Generator, n: int) -> Graph:
    """A random spanning tree plus random extra edges, random positive weights."""
    a = np.zeros((n, n))
    order = rng.permutation(n)
    for k in range(1, n):
        i, j = order[k], order[rng.integers(0, k)]
        a[i, j] = a[j, i] = rng.uniform(0.2, 2.0)
    for _ in range(n):
        i, j = rng.integers(0, n, 2)
        if i != j:
            a[i, j] = a[j, i] = rng.uniform(0.2, 2.0)
    return Graph(a)


def test_graph_laplacian_and_connectivity():
    g = Graph.ring(5)
    assert np.allclose(g.laplacian.sum(axis=1), 0.0)
    assert g.is_connected() and g.algebraic_connectivity() > 0
    split = Graph.from_edges(4, [(0, 1), (2, 3)])
    assert split.components() == 2 and split.algebraic_connectivity() == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ControlError):
        Graph(np.array([[0, 1], [0, 0]]))  # not symmetric
    with pytest.raises(ControlError):
        Graph(np.array([[1.0, 0], [0, 0]]))  # self loop


def test_formations_are_data_and_relative_matrices_follow_eq17():
    f = Formation.wedge(5, 10.0)
    rel = f.relative(0.3)
    off = f.offsets_ned(0.3)
    assert np.allclose(rel[2, 4], off[2] - off[4])
    assert np.allclose(rel + np.transpose(rel, (1, 0, 2)), 0.0)
    assert Formation.line(4, 5.0).min_separation_m() == pytest.approx(5.0)
    assert Formation.circle(6, 10.0).min_separation_m() == pytest.approx(10.0)
    assert Formation.grid(9, 4.0).n == 9 and Formation.column(3, 7.0).offsets_m[2, 0] == -14.0
    # Rotating by the heading keeps the shape.
    assert np.allclose(np.linalg.norm(f.offsets_ned(1.0), axis=1), np.linalg.norm(f.offsets_ned(0.0), axis=1))
    with pytest.raises(ControlError):
        Formation.custom(np.array([[np.nan, 0.0]]))


def test_chain_discretisation_matches_the_matrix_exponential():
    dt = 0.2
    a, b = chain_matrices(4, dt)
    cont = np.zeros((5, 5))
    cont[0:4, 1:5] = np.eye(4)  # augmented [x; u] with the input held
    ex = expm(cont * dt)
    assert np.allclose(a, ex[:4, :4])
    assert np.allclose(b, ex[:4, 4])


def test_eq13_inverse_and_eq7_tilt():
    u = actual_inputs(np.array([[0.0, 0.0, 0.0, 0.0]]), np.array([0.0]), np.array([0.0]), 1.5, (0.03, 0.03, 0.05))
    assert u[0, 0] == pytest.approx(1.5 * 9.80665)  # hover: U1 = m g (eq 4)
    assert tilt_for_acceleration(np.array([[9.80665, 0.0, 0.0]]))[0] == pytest.approx(math.pi / 4)


def test_paper_eq20_common_mode_is_unstable_and_the_damped_law_is_not():
    lap = Graph.complete(4).laplacian
    paper = spectrum((1.0, 2.0, 3.0, 2.0), lap, velocity=(1.0, 0.0, 0.0), leader=0.0)
    assert not paper.stable  # s(s^3 + m) on the consensus mode: the paper's eq 20 as written
    gains = ConsensusGains.pole_placed(1.0)
    ours = spectrum(gains.gamma_xy, lap, gains.velocity, gains.leader)
    assert ours.stable and ours.zero_modes == 0


def test_gain_check_refuses_unstable_gains():
    g = Graph.complete(3)
    bad = ConsensusGains(gamma_xy=(1.0, 1.0, 1.0, -1.0), velocity=(1.0, 1.0, 1.0))
    with pytest.raises(ControlError):
        check_gains(bad, g)
    with pytest.raises(ControlError):
        ConsensusFormation(g, Formation.line(3, 5.0), bad)
    assert check_gains(ConsensusGains.pole_placed(1.5), g).stable


def test_closed_loop_matrix_shape_and_zero_mode_without_leader():
    lap = Graph.path(3).laplacian
    gains = ConsensusGains.pole_placed(1.0)
    m = closed_loop_matrix(gains.gamma_xy, lap, gains.velocity, leader=0.0)
    assert m.shape == (12, 12)
    rep = spectrum(gains.gamma_xy, lap, gains.velocity, 0.0)
    assert rep.zero_modes == 1 and rep.stable  # a free translation, nothing growing


@settings(max_examples=25, deadline=None)
@given(st.integers(2, 8), st.integers(0, 2**31 - 1), st.floats(0.2, 3.0), st.floats(0.2, 3.0))
def test_lyapunov_function_never_increases_on_the_second_order_subsystem(n, seed, g0, g1):
    rng = np.random.default_rng(seed)
    graph = random_connected_graph(rng, n)
    lap = graph.laplacian
    step = expm(second_order_matrix(lap, g0, g1) * 0.05)
    x = rng.normal(0, 5, 2 * n)
    v_prev = lyapunov_z(x[:n], x[n:], lap, g0)
    for _ in range(200):
        assert lyapunov_z_rate(x[n:], lap, g1) <= 1e-12
        x = step @ x
        v = lyapunov_z(x[:n], x[n:], lap, g0)
        assert v <= v_prev * (1 + 1e-9) + 1e-12
        v_prev = v


def _fly_chains(graph: Graph, seconds: float = 60.0, leader_gain: float = 1.0):
    n = graph.n
    form = Formation.wedge(n, 8.0)
    gains = ConsensusGains.pole_placed(1.0, leader=leader_gain)
    ctrl = ConsensusFormation(graph, form, gains, Limits(along_track_min_mps=None), check_stability=False)
    rng = np.random.default_rng(3)
    s = ReferenceState(np.column_stack([rng.uniform(-30, 30, (n, 2)), np.full(n, -20.0)]), np.zeros((n, 3)))
    lead = Leader(np.array([0.0, 0.0, -20.0]), np.zeros(3), 0.0)
    t = 0.0
    for _ in range(int(seconds / 0.2)):
        s = ctrl.advance(s, lambda _t: lead, t, 0.2, 10)
        t += 0.2
    return ctrl, s, lead


def test_consensus_converges_on_a_connected_graph_without_a_leader():
    ctrl, s, lead = _fly_chains(Graph.ring(5), leader_gain=0.0)
    rel_err = (s.pos_m[:, None, :2] - s.pos_m[None, :, :2]) - ctrl.formation.relative()[:, :, :2]
    assert np.abs(rel_err).max() < 0.05


def test_consensus_does_not_converge_on_a_disconnected_graph():
    ctrl, s, lead = _fly_chains(Graph.from_edges(4, [(0, 1), (2, 3)]), leader_gain=0.0)
    rel_err = (s.pos_m[:, None, :2] - s.pos_m[None, :, :2]) - ctrl.formation.relative()[:, :, :2]
    assert np.abs(rel_err[0, 2]).max() > 1.0  # the two halves never learn about each other
    assert np.abs(rel_err[0, 1]).max() < 0.05  # but each half forms up


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10_000))
def test_every_output_satisfies_the_eq18_limits(seed):
    rng = np.random.default_rng(seed)
    n = 4
    limits = Limits(speed_max_mps=9.0, along_track_min_mps=4.0, acc_max_mps2=3.0, jerk_max_mps3=6.0)
    ctrl = ConsensusFormation(Graph.complete(n), Formation.line(n, 6.0), ConsensusGains.pole_placed(1.5), limits)
    heading = rng.uniform(-math.pi, math.pi)
    vel = 6.0 * np.array([math.cos(heading), math.sin(heading), 0.0])
    lead = Leader(np.zeros(3), vel, heading)
    s = ReferenceState(np.column_stack([rng.uniform(-80, 80, (n, 2)), rng.uniform(-40, -5, n)]),
                       np.tile(vel, (n, 1)))
    e = vel[:2] / 6.0
    for k in range(40):
        s = ctrl.advance(s, lambda t: Leader(lead.pos_m + vel * t, vel, heading), k * 0.2, 0.2, 5)
        assert np.all(np.linalg.norm(s.vel_mps[:, :2], axis=1) <= limits.speed_max_mps + 1e-9)
        assert np.all(s.vel_mps[:, :2] @ e >= limits.along_track_min_mps - 1e-9)
        assert np.all(np.linalg.norm(s.acc_mps2[:, :2], axis=1) <= limits.acc_max_mps2 + 1e-9)
        assert np.all(np.linalg.norm(s.jerk_mps3[:, :2], axis=1) <= limits.jerk_max_mps3 + 1e-9)
        assert np.all(s.vel_mps[:, 2] >= -limits.climb_max_mps - 1e-9)
        assert np.all(s.vel_mps[:, 2] <= limits.descent_max_mps + 1e-9)


def test_pso_finds_a_velocity_toward_the_slot_within_limits():
    limits = Limits(along_track_min_mps=None)
    pso = VelocityPso(limits, PsoSettings(particles=32, iterations=25))
    rng = np.random.default_rng(0)
    pos = np.array([[0.0, 0.0], [0.0, 50.0]])
    vel = np.zeros((2, 2))
    slots = np.stack([np.column_stack([np.full(8, 40.0), np.zeros(8)]),
                      np.column_stack([np.full(8, 0.0), np.full(8, 50.0)])])
    res = pso.solve(pos, vel, slots, np.zeros(2), 0.0, rng)
    assert res.velocity_mps.shape == (2, 2)
    assert np.linalg.norm(res.velocity_mps, axis=1).max() <= limits.speed_max_mps + 1e-9
    assert res.velocity_mps[0, 0] > 6.0 and abs(res.velocity_mps[0, 1]) < 1.0  # dash north, far away
    assert np.linalg.norm(res.velocity_mps[1]) < 1.0  # already there: stay
    # The optimum is better than the naive "hold" candidate it was seeded with.
    hold = pso.cost(vel[:, None, :], pos, vel, slots, np.zeros(2), None, None, None)[:, 0]
    assert np.all(res.cost <= hold + 1e-9)


@settings(max_examples=50, deadline=None)
@given(st.floats(-30, 30), st.floats(-30, 30), st.floats(-math.pi, math.pi))
def test_velocity_projection_lands_in_the_feasible_set_and_is_nearest(vx, vy, heading):
    from gcs.control.consensus import project_velocity

    limits = Limits(speed_max_mps=10.0, along_track_min_mps=5.0)
    v = np.array([vx, vy])
    p = project_velocity(v, limits, heading)
    e = np.array([math.cos(heading), math.sin(heading)])
    assert np.linalg.norm(p) <= 10.0 + 1e-9 and p @ e >= 5.0 - 1e-9
    # No feasible point on a fine polar grid is closer.
    r, ang = np.meshgrid(np.linspace(0, 10, 60), np.linspace(-math.pi, math.pi, 240))
    grid = np.column_stack([(r * np.cos(ang)).ravel(), (r * np.sin(ang)).ravel()])
    grid = grid[grid @ e >= 5.0]
    assert np.linalg.norm(p - v) <= np.min(np.linalg.norm(grid - v, axis=1)) + 1e-9


def test_pso_rejects_bad_shapes():
    pso = VelocityPso()
    with pytest.raises(ControlError):
        pso.solve(np.zeros((2, 2)), np.zeros((2, 2)), np.zeros((2, 3, 2)), np.zeros(2), 0.0,
                  np.random.default_rng(0))


def test_max_relative_speed_respects_the_speed_disc_and_the_along_track_minimum():
    from gcs.control.pso import max_relative_speed

    limits = Limits()  # 10 m/s, 5 m/s along the heading
    lead = np.array([0.0, 7.5])  # east
    dirs = np.array([[-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
    r = max_relative_speed(dirs, lead, limits, math.pi / 2)
    assert r == pytest.approx([math.sqrt(100 - 56.25), 2.5, 2.5])
    diag = np.array([[-1.0, -1.0]]) / math.sqrt(2)
    v = lead + max_relative_speed(diag, lead, limits, math.pi / 2)[0] * diag[0]
    assert v[1] == pytest.approx(5.0) and np.linalg.norm(v) <= 10.0  # the along-track minimum binds


def test_pso_crosses_to_an_abeam_slot_fast_without_dropping_back_to_the_minimum():
    """A slot 80 m abeam: cross at speed, but keep near the leader's along-track speed (the
    tail cost counts the along-track error that dropping back to 5 m/s would leave)."""
    limits = Limits()
    lead = np.array([0.0, 7.5])
    pso = VelocityPso(limits, PsoSettings(particles=32, iterations=25))
    steps = np.arange(8) * 0.2
    slots = (np.array([-80.0, 0.0]) + lead * steps[:, None])[None]
    res = pso.solve(np.zeros((1, 2)), lead[None], slots, lead, math.pi / 2, np.random.default_rng(1))
    v = res.velocity_mps[0]
    assert v[0] < -5.0  # crossing fast
    assert v[1] > 6.5  # but not at the along-track minimum (5 m/s)
    assert np.linalg.norm(v) <= 10.0 + 1e-9


def test_pso_prediction_keeps_the_chain_limits():
    limits = Limits(along_track_min_mps=None)
    pso = VelocityPso(limits)
    rng = np.random.default_rng(0)
    cand = rng.uniform(-20, 20, (3, 10, 2))
    traj, v_end = pso.predict(cand, np.zeros((3, 2)), rng.uniform(-5, 5, (3, 2)), np.zeros((3, 2)),
                              np.zeros((3, 2)), 0.0)
    assert traj.shape == (3, 10, 7, 2)
    assert np.linalg.norm(v_end, axis=-1).max() <= limits.speed_max_mps + 1e-9
    steps = np.diff(np.concatenate([np.zeros((3, 10, 1, 2)), traj], axis=2), axis=2) / 0.2
    assert np.linalg.norm(steps, axis=-1).max() <= limits.speed_max_mps + 1e-9


def test_chain_follows_an_optimiser_velocity_far_from_the_slot_and_settles_inside_the_band():
    """With v* given, the position terms are saturated: 60 m from the slot the chain flies v*
    (not the velocity a 60 m position error would demand); at the slot it is eq 15 again."""
    n = 2
    limits = Limits(along_track_min_mps=None)
    ctrl = ConsensusFormation(Graph.complete(n), Formation.line(n, 10.0), ConsensusGains.pole_placed(2.0), limits,
                              join_band_m=1.0)
    lead = Leader(np.zeros(3), np.zeros(3), 0.0)
    s = ReferenceState(np.array([[-60.0, -5.0, -20.0], [-60.0, 5.0, -20.0]]), np.zeros((n, 3)))
    v_star = np.array([[3.0, 0.0], [3.0, 0.0]])
    for k in range(50):
        s = ctrl.advance(s, lambda _t: lead, k * 0.2, 0.2, 10, v_star=v_star)
    # The saturated position term adds at most b g0 band / (m1 + b g1) = 16 * 1 / 32 m/s to v*.
    kv = ctrl.velocity_response()[0]
    offset = ctrl.gains.leader * ctrl.gains.gamma_xy[0] * 1.0 / kv
    assert np.all(np.abs(s.vel_mps[:, :2] - v_star) <= offset + 0.02)
    assert np.all(s.vel_mps[:, 0] < 4.0)  # eq 15 alone would fly at the 10 m/s limit here
    with pytest.raises(ControlError):
        ConsensusFormation(Graph.complete(n), Formation.line(n, 10.0), ConsensusGains.pole_placed(2.0), limits,
                           join_band_m=0.0)


def test_projection_drops_the_jerk_that_winds_up_a_saturated_acceleration():
    limits = Limits(along_track_min_mps=None)
    ctrl = ConsensusFormation(Graph.complete(1), Formation.line(1, 1.0), ConsensusGains.pole_placed(1.0), limits)
    s = ReferenceState(np.zeros((1, 3)), np.zeros((1, 3)), acc_mps2=[[5.0, 0.0, 0.0]], jerk_mps3=[[6.0, 3.0, 0.0]])
    ctrl.project(s, 0.0)
    assert s.jerk_mps3[0, 0] == pytest.approx(0.0) and s.jerk_mps3[0, 1] == pytest.approx(3.0)
    assert np.linalg.norm(s.acc_mps2[0, :2]) == pytest.approx(5.0)
