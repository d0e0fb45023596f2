"""Event-triggered DCBF-MPC with the CLF relaxation (gcs.control.mpc)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gcs.control.barrier import Obstacles, obstacle_h
from gcs.control.errors import ControlError
from gcs.control.mpc import (
    TRIGGER_REASONS,
    DcbfMpc,
    EventTrigger,
    EventTriggeredMpc,
    MpcConfig,
    StallDetour,
    Traffic,
    rollout,
    trigger_batch,
)
from gcs.control.qp import QpProblem, QpResult
from tests.test_control_safety import check_against_scipy

CFG = MpcConfig(dt_s=0.2, horizon=12, a_max_mps2=3.0, v_max_mps=4.0)
OBSTACLE = Obstacles(pos_m=np.array([[10.0, 0.3]]), radius_m=np.array([2.0]), margin_m=0.3)


def _fly(cfg: MpcConfig, pos: np.ndarray, goal: np.ndarray, obs: Obstacles, steps: int, rad: float = 0.4):
    """Closed loop: re-solve every step, apply u_0 to an exact double integrator."""
    mpc = DcbfMpc(cfg)
    vel, u_prev, guess = np.zeros_like(pos), np.zeros_like(pos), None
    hs = []
    for _ in range(steps):
        res = mpc.solve(pos, vel, goal, rad, obstacles=obs, u_prev_mps2=u_prev, guess_pos_m=guess)
        assert res.success, res.status
        u_prev = res.u_mps2[:, 0]
        pos, vel = pos + vel * cfg.dt_s + 0.5 * cfg.dt_s**2 * u_prev, vel + cfg.dt_s * u_prev
        guess = np.concatenate([res.pos_m[:, 1:], res.pos_m[:, -1:]], axis=1)
        hs.append(obstacle_h(pos, np.full(len(pos), rad), obs, np.arange(len(pos)), np.zeros(len(pos), dtype=int)))
    return pos, vel, np.array(hs), mpc


def test_osqp_matches_scipy_on_the_mpc_qp() -> None:
    cfg = MpcConfig(dt_s=0.2, horizon=5, a_max_mps2=3.0, v_max_mps=4.0, sqp_iterations=1, slots=3, qp_backend="osqp",
                    osqp_settings={"eps_abs": 1e-8, "eps_rel": 1e-8, "max_iter": 200000, "polishing": True})
    seen: list[tuple[QpProblem, QpResult]] = []
    mpc = DcbfMpc(cfg, observer=lambda prob, warm, ans, uavs: seen.append((prob, ans)))
    traffic = Traffic(np.array([[[6.0, -2.0 + 0.8 * k] for k in range(6)]]), np.array([0.4]), np.array([-1]))
    res = mpc.solve(np.array([[3.0, 0.0]]), np.array([[2.0, 0.0]]), np.array([[20.0, 0.0]]), 0.4,
                    obstacles=OBSTACLE, traffic=traffic)
    assert res.success and res.sqp_iterations == 1 and len(seen) == 1
    prob, ans = seen[0]
    assert ans.success and prob.violation(ans.x) < 1e-6
    check_against_scipy(_Observed(prob, ans), atol=1e-3, rtol=1e-4)


class _Observed:
    """An observed QP in the shape check_against_scipy reads (problem() and last.x / last.y)."""

    def __init__(self, prob: QpProblem, ans: QpResult) -> None:
        self._prob, self.last = prob, ans

    def problem(self):
        p = self._prob
        return p.p_upper(), p.q, p.a, p.l, p.u


@pytest.mark.parametrize(("backend", "setups"), [("osqp", 3), ("ipm", 1)])
def test_fixed_sparsity_one_setup_per_batch_bucket_and_norm_limits(backend: str, setups: int) -> None:
    # OSQP sets up once per batch bucket (a block-diagonal QP); ipm once per layout.
    mpc = DcbfMpc(replace(CFG, qp_backend=backend))
    rng = np.random.default_rng(4)
    for n in (1, 3, 3, 4, 1, 3):  # buckets 1, 3, 4
        pos = rng.uniform(-5, 5, (n, 2))
        res = mpc.solve(pos, rng.uniform(-2, 2, (n, 2)), pos + [25.0, 3.0], 0.4, obstacles=OBSTACLE)
        assert res.success
        # |u| <= a_max and |v| <= v_max as norms (the inscribed polygon), not per axis.
        assert np.linalg.norm(res.u_mps2, axis=2).max() <= 3.0 + 1e-6
        assert np.linalg.norm(res.vel_mps[:, 1:], axis=2).max() <= 4.0 + 1e-2
    assert mpc.setup_count == setups


def test_reaches_goal_around_static_obstacle_without_entering_the_margin() -> None:
    pos, vel, hs, mpc = _fly(CFG, np.array([[0.0, 0.0]]), np.array([[20.0, 0.0]]), OBSTACLE, 70)
    assert hs.min() >= 0.0  # eq 34's h (distance - radius - margins) never negative
    assert hs.min() < 0.5  # and it did have to go around
    assert np.linalg.norm(pos[0] - [20.0, 0.0]) < 0.1 and np.linalg.norm(vel) < 0.1
    assert mpc.setup_count == 1  # SQP iterations and later ticks reuse the one fixed pattern


def test_3d_capped_cylinder_and_moving_obstacle() -> None:
    cfg = MpcConfig(dt_s=0.2, horizon=10, a_max_mps2=3.0, v_max_mps=np.array([4.0, 4.0, 2.0]))
    obs = Obstacles(pos_m=np.array([[8.0, 0.2, 0.0], [14.0, -6.0, -5.0]]), radius_m=np.array([1.5, 1.0]),
                    vel_mps=np.array([[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]]), margin_m=0.3,
                    z_min_m=np.array([-30.0, -30.0]), z_max_m=np.array([0.0, 0.0]))
    pos, _, hs, _ = _fly(cfg, np.array([[0.0, 0.0, -5.0]]), np.array([[20.0, 0.0, -5.0]]), obs, 60)
    assert hs.min() >= 0.0
    assert np.linalg.norm(pos[0] - [20.0, 0.0, -5.0]) < 0.3


def test_cluster_block_problem_equals_separate_problems() -> None:
    cfg = MpcConfig(dt_s=0.2, horizon=12, a_max_mps2=3.0, v_max_mps=4.0, qp_backend="osqp",
                    osqp_settings={"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iter": 100000})
    pos = np.array([[0.0, 0.0], [0.0, 5.0], [3.0, -6.0]])
    vel = np.array([[1.0, 0.0], [0.5, -0.5], [0.0, 1.0]])
    goal = np.array([[20.0, 0.0], [20.0, 6.0], [18.0, -4.0]])
    plans = pos[:, None] + np.arange(cfg.horizon + 1)[None, :, None] * cfg.dt_s * vel[:, None]
    block = DcbfMpc(cfg).solve(pos, vel, goal, 0.4, obstacles=OBSTACLE, traffic=Traffic(plans, 0.4, np.arange(3)))
    assert block.success
    for i in range(3):
        own = np.where(np.arange(3) == i, 0, -1)
        single = DcbfMpc(cfg).solve(pos[i:i + 1], vel[i:i + 1], goal[i:i + 1], 0.4, obstacles=OBSTACLE,
                                    traffic=Traffic(plans, 0.4, own))
        assert np.allclose(single.u_mps2[0], block.u_mps2[i], atol=2e-3)


def test_unavoidable_obstacle_gives_least_violating_plan_without_raising() -> None:
    cfg = MpcConfig(dt_s=0.2, horizon=6, a_max_mps2=0.2, v_max_mps=8.0)
    wall = Obstacles(pos_m=np.array([[3.0, 0.0]]), radius_m=np.array([2.0]))
    res = DcbfMpc(cfg).solve(np.array([[0.0, 0.0]]), np.array([[8.0, 0.0]]), np.array([[20.0, 0.0]]), 0.4,
                             obstacles=wall)
    # Slack keeps the QP feasible: a plan that brakes as hard as it can, reported as violating.
    assert res.success and res.min_h_m[0] < 0.0 and res.slack_max_m[0] > 0.0
    assert res.u_mps2[0, 0, 0] == pytest.approx(-0.2, abs=1e-2)
    with pytest.raises(ControlError):
        DcbfMpc(cfg).solve(np.zeros((1, 4)), np.zeros((1, 4)), np.zeros((1, 4)), 0.4)


# -- event triggering ---------------------------------------------------------------------------
TRIG_CFG = MpcConfig(dt_s=0.2, horizon=10, a_max_mps2=3.0, v_max_mps=4.0)


def _straight_plan(speed: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """(H+1, d) positions and velocities of a plan along the x axis at `speed`."""
    u = np.zeros((1, TRIG_CFG.horizon, 2))
    p, v = rollout(np.zeros((1, 2)), np.array([[speed, 0.0]]), u, TRIG_CFG.dt_s)
    return p[0], v[0]


def _reasons(trig: EventTrigger, plan: tuple[np.ndarray, np.ndarray] | None, offset: int, pos: np.ndarray,
             vel: np.ndarray, obstacles: Obstacles | None = None, other_plan: np.ndarray | None = None,
             other_owner: int = 1) -> tuple[str, ...]:
    """trigger_batch's reasons for UAV 0 (checked; rad 0.4); UAV 1 (not checked) publishes
    other_plan, and other_owner = 0 makes that plan UAV 0's own."""
    hor = TRIG_CFG.horizon
    plan_pos, plan_vel = (np.zeros((hor + 1, 2)),) * 2 if plan is None else plan
    published = np.zeros((2, hor + 1, 2))
    published[0] = np.concatenate([plan_pos[offset:], np.repeat(plan_pos[-1:], offset, 0)])
    if other_plan is not None:
        extra = hor + 1 - other_plan.shape[0]  # continued at its last velocity past its end
        step = other_plan[-1] - other_plan[-2]
        published[1] = np.concatenate([other_plan, other_plan[-1] + np.arange(1, extra + 1)[:, None] * step])
    pairs = (np.array([0, 1]), np.array([1, 0])) if other_owner == 1 else (np.array([0]), np.array([0]))
    if other_plan is None:
        pairs = (np.zeros(0, dtype=int), np.zeros(0, dtype=int))
    masks = trigger_batch(trig, TRIG_CFG, np.array([plan is not None, False]), np.array([offset, 0]),
                          np.stack([plan_pos, plan_pos]), np.stack([plan_vel, plan_vel]),
                          np.stack([pos, pos]), np.stack([vel, vel]), np.full(2, 0.4), obstacles, published,
                          pairs, np.array([True, False]))
    assert not any(m[1] for m in masks.values())  # UAV 1 is not checked
    return tuple(r for r in TRIGGER_REASONS if masks[r][0])


def test_event_trigger_fires_on_exactly_its_conditions() -> None:
    trig = EventTrigger(dt_s=0.2, pair_margin_m=0.2, min_remaining_steps=3, pos_tol_m=0.3, vel_tol_mps=0.5)
    plan = _straight_plan()  # x = 0.4 k along the axis, k = 0..10
    at = (plan, 2, plan[0][2], plan[1][2])
    far = Obstacles(pos_m=np.array([[2.0, 5.0]]), radius_m=np.array([1.0]), margin_m=0.3)
    near = Obstacles(pos_m=np.array([[3.0, 1.9]]), radius_m=np.array([1.0]), margin_m=0.3)  # clear by 0.2 m
    assert _reasons(trig, *at) == ()
    assert _reasons(trig, *at, obstacles=far) == ()
    assert _reasons(trig, *at, obstacles=near) == ()
    # Condition 1 (eq 37): an obstacle on the rest of the path ...
    on_path = Obstacles(pos_m=np.array([[3.0, 1.5]]), radius_m=np.array([1.0]), margin_m=0.3)
    assert _reasons(trig, *at, obstacles=on_path) == ("obstacle",)
    # ... also one that is only predicted to get there (moving) or to grow into it.
    moving = Obstacles(pos_m=np.array([[3.0, 6.0]]), radius_m=np.array([1.0]), vel_mps=np.array([[0.0, -5.0]]))
    growing = Obstacles(pos_m=np.array([[3.0, 2.0]]), radius_m=np.array([1.0]), radius_rate_mps=np.array([1.0]))
    assert _reasons(trig, *at, obstacles=moving) == ("obstacle",)
    assert _reasons(trig, *at, obstacles=growing) == ("obstacle",)
    # An obstacle behind the UAV (only on the part of the plan already flown) does not count.
    behind = Obstacles(pos_m=np.array([[0.0, 0.0]]), radius_m=np.array([0.3]))
    assert _reasons(trig, *at, obstacles=behind) == ()
    # Condition 2 (eq 38): another UAV's plan comes within r_i + r_j + margin.
    k = np.arange(9)[:, None]
    crossing = np.array([4.0, -4.0]) + k * [0.0, 0.5]  # at (4, 0) when we are
    parallel = np.array([0.8, 1.1]) + k * [0.4, 0.0]  # 1.1 m abeam: clear
    assert _reasons(trig, *at, other_plan=crossing) == ("uav_conflict",)
    assert _reasons(trig, *at, other_plan=parallel) == ()
    # Our own published plan is not a conflict.
    assert _reasons(trig, *at, other_plan=plan[0][2:], other_owner=0) == ()
    # Additions: no plan, plan running out, state off the plan.
    assert _reasons(trig, None, 0, np.zeros(2), np.zeros(2)) == ("no_plan",)
    assert _reasons(trig, plan, 8, plan[0][8], plan[1][8]) == ("plan_exhausted",)
    assert _reasons(trig, plan, 2, plan[0][2] + [0.0, 0.5], plan[1][2]) == ("state_deviation",)
    assert _reasons(trig, plan, 2, plan[0][2], plan[1][2] + 1.0) == ("state_deviation",)
    assert _reasons(trig, *at, obstacles=on_path, other_plan=crossing) == ("obstacle", "uav_conflict")
    always = EventTrigger(dt_s=0.2, min_remaining_steps=3, always=True)
    assert _reasons(always, *at) == ("always",)


def test_a_moving_obstacle_is_checked_a_full_horizon_ahead_past_the_plan_end() -> None:
    trig = EventTrigger(dt_s=0.2, min_remaining_steps=3)
    plan = _straight_plan()  # ends at x = 4.0; at offset 2 eight steps are left, continued at 2 m/s past them
    at = (plan, 2, plan[0][2], plan[1][2])
    # Crosses the axis at x = 4.6 two seconds from now: clear of the rest of the plan, not of its continuation.
    crossing = Obstacles(pos_m=np.array([[4.6, 10.0]]), radius_m=np.array([1.0]), vel_mps=np.array([[0.0, -5.0]]),
                         margin_m=0.3)
    assert _reasons(trig, *at, obstacles=crossing) == ("obstacle",)
    # A static obstacle beyond the plan's end waits for the next plan (it sees it a full horizon ahead).
    beyond = Obstacles(pos_m=np.array([[5.6, 0.0]]), radius_m=np.array([0.3]), margin_m=0.3)
    assert _reasons(trig, *at, obstacles=beyond) == ()


def _two_uav_scene(trigger_always: bool, cfg: MpcConfig = CFG,
                   detour: StallDetour | None = None) -> tuple[EventTriggeredMpc, float, float, np.ndarray]:
    trig = EventTrigger(dt_s=cfg.dt_s, pair_margin_m=cfg.pair_margin_m, min_remaining_steps=6, always=trigger_always)
    ctl = EventTriggeredMpc(cfg, 2, trig, stall_detour=detour)
    pos = np.array([[0.0, 0.0], [10.0, -10.0]])
    vel = np.zeros((2, 2))
    goal = np.array([[20.0, 0.0], [10.0, 10.0]])
    min_pair, min_obs = np.inf, np.inf
    for _ in range(90):
        out = ctl.step(pos, vel, goal, 0.4, OBSTACLE)
        pos, vel = pos + vel * CFG.dt_s + 0.5 * CFG.dt_s**2 * out.u_mps2, vel + CFG.dt_s * out.u_mps2
        min_pair = min(min_pair, float(np.linalg.norm(pos[0] - pos[1])) - 0.8 - CFG.pair_margin_m)
        min_obs = min(min_obs, float(obstacle_h(pos, np.full(2, 0.4), OBSTACLE, np.arange(2), np.zeros(2, int)).min()))
    return ctl, min_pair, min_obs, pos


def test_a_uav_held_square_in_front_of_a_cylinder_turns_right_and_gets_past() -> None:
    # UAV 1 flies from (10, -10) to (10, 10) straight through the cylinder's centre line (x = 10):
    # the barrier balances the carrot's pull exactly, and an exact QP solver (ipm) keeps it there.
    exact = replace(CFG, qp_backend="ipm")
    stuck, _, _, end = _two_uav_scene(False, exact)
    assert stuck.trigger_counts["stalled"] == 0 and np.linalg.norm(end[1] - [10.0, 10.0]) > 0.5
    freed, pair, obs, end = _two_uav_scene(False, exact, StallDetour())
    assert freed.trigger_counts["stalled"] >= 1
    assert pair >= 0.0 and obs >= 0.0
    assert np.allclose(end, [[20.0, 0.0], [10.0, 10.0]], atol=0.2)


def test_event_triggering_cuts_solves_and_stays_safe() -> None:
    lazy, pair_l, obs_l, end_l = _two_uav_scene(False)
    eager, pair_e, obs_e, end_e = _two_uav_scene(True)
    assert eager.solve_count >= 90
    assert lazy.solve_count < eager.solve_count / 3
    assert set(lazy.trigger_counts) <= {"no_plan", "plan_exhausted", "uav_conflict", "obstacle", "state_deviation"}
    assert lazy.trigger_counts["stalled"] == 0  # no StallDetour given
    assert lazy.trigger_counts["no_plan"] == 2 and lazy.uav_solve_count >= lazy.solve_count
    for p, o, end in ((pair_l, obs_l, end_l), (pair_e, obs_e, end_e)):
        assert p >= 0.0 and o >= 0.0
        assert np.allclose(end, [[20.0, 0.0], [10.0, 10.0]], atol=0.2)


def test_trigger_replans_when_an_unforeseen_obstacle_appears() -> None:
    ctl = EventTriggeredMpc(CFG, 1, EventTrigger(dt_s=CFG.dt_s, min_remaining_steps=2))
    pos, vel = np.array([[0.0, 0.0]]), np.zeros((1, 2))
    goal = np.array([[20.0, 0.0]])
    worst = np.inf
    popup = Obstacles(pos_m=np.array([[14.0, -0.2]]), radius_m=np.array([1.5]), margin_m=0.2)
    for t in range(70):
        obs = popup if t >= 12 else None  # appears in front of the UAV mid-flight
        out = ctl.step(pos, vel, goal, 0.4, obs)
        if t == 12:
            assert out.fired[0] and "obstacle" in out.reasons[0]
        pos, vel = pos + vel * CFG.dt_s + 0.5 * CFG.dt_s**2 * out.u_mps2, vel + CFG.dt_s * out.u_mps2
        if obs is not None:
            worst = min(worst, float(obstacle_h(pos, np.array([0.4]), popup, np.array([0]), np.array([0]))[0]))
    assert worst >= 0.0 and np.linalg.norm(pos[0] - goal[0]) < 0.3


def test_per_uav_solves_equal_the_block_problem() -> None:
    tight = {"eps_abs": 1e-7, "eps_rel": 1e-7, "max_iter": 100000}
    pos = np.array([[0.0, 0.0], [0.0, 5.0], [3.0, -6.0]])
    vel = np.array([[1.0, 0.0], [0.5, -0.5], [0.0, 1.0]])
    goal = np.array([[20.0, 0.0], [20.0, 6.0], [18.0, -4.0]])
    out = []
    for each in (False, True):
        cfg = MpcConfig(dt_s=0.2, horizon=10, a_max_mps2=3.0, v_max_mps=4.0, per_uav_solves=each, qp_backend="osqp",
                        osqp_settings=tight)
        mpc = DcbfMpc(cfg)
        res = mpc.solve(pos, vel, goal, 0.4, obstacles=OBSTACLE)
        assert res.success
        out.append(res.u_mps2)
        assert mpc.setup_count == 1
    assert np.allclose(out[0], out[1], atol=2e-3)


def test_priority_waves_plan_the_higher_index_against_the_fresh_plan() -> None:
    # Head-on on one line: both fire at t = 0 (no plan); UAV 1 must wait for UAV 0's plan.
    ctl = EventTriggeredMpc(CFG, 2, EventTrigger(dt_s=CFG.dt_s, pair_margin_m=CFG.pair_margin_m))
    pos = np.array([[0.0, 0.0], [12.0, 0.05]])
    goal = np.array([[12.0, 0.0], [0.0, 0.0]])
    out = ctl.step(pos, np.array([[3.0, 0.0], [-3.0, 0.0]]), goal, 0.4)
    assert out.fired.all() and len(out.results) >= 2
    assert out.results[0].u_mps2.shape[0] == 1  # wave 1: UAV 0 alone
    plans = ctl._published(pos, np.zeros((2, 2)))
    gap = np.linalg.norm(plans[0] - plans[1], axis=1).min() - 0.8 - CFG.pair_margin_m
    assert gap >= -0.05  # the fresh plans do not conflict


@pytest.mark.parametrize("continuous", [False, True])
def test_replan_starts_from_the_plan_state_only_when_continuous(continuous: bool) -> None:
    trig = EventTrigger(dt_s=CFG.dt_s, always=True, pos_tol_m=0.5, vel_tol_mps=1.0)
    ctl = EventTriggeredMpc(CFG, 1, trig, continuous_replan=continuous)
    goal = np.array([[20.0, 0.0]])
    first = ctl.step(np.zeros((1, 2)), np.zeros((1, 2)), goal, 0.4)
    planned_pos = first.results[0].pos_m[0, 1]  # where the plan is one step later
    planned_vel = first.results[0].vel_mps[0, 1]
    # The vehicle lags its plan by 0.2 m (inside the tolerance): no state_deviation.
    measured = planned_pos[None] - np.array([[0.2, 0.0]])
    out = ctl.step(measured, planned_vel[None], goal, 0.4)
    assert "state_deviation" not in out.reasons[0]
    start = out.results[0].pos_m[0, 0]
    assert np.allclose(start, planned_pos if continuous else measured[0], atol=1e-9)
    # Off the plan by more than the tolerance: always from the measured state.
    far = planned_pos[None] + np.array([[0.0, 1.5]])
    out = ctl.step(far, planned_vel[None], goal, 0.4)
    assert "state_deviation" in out.reasons[0]
    assert np.allclose(out.results[0].pos_m[0, 0], far[0], atol=1e-9)


@pytest.mark.parametrize("backend", ["daqp", "piqp", "ipm"])
def test_every_qp_backend_plans_the_same_as_tight_osqp(backend: str) -> None:
    pos = np.array([[0.0, 0.0], [0.0, 5.0], [3.0, -6.0]])
    vel = np.array([[1.0, 0.0], [0.5, -0.5], [0.0, 1.0]])
    goal = np.array([[20.0, 0.0], [20.0, 6.0], [18.0, -4.0]])
    plans = []
    for name in ("osqp", backend):
        cfg = MpcConfig(dt_s=0.2, horizon=10, a_max_mps2=3.0, v_max_mps=4.0, qp_backend=name,
                        osqp_settings={"eps_abs": 1e-8, "eps_rel": 1e-8, "max_iter": 100000, "polishing": True},
                        qp_settings={"eps_abs": 1e-8, "eps_rel": 1e-8} if name == "piqp" else {})
        res = DcbfMpc(cfg).solve(pos, vel, goal, 0.4, obstacles=OBSTACLE)
        assert res.success, res.status
        plans.append(res.u_mps2)
    assert np.allclose(plans[0], plans[1], atol=1e-3)
    with pytest.raises(ControlError):
        MpcConfig(qp_backend="quadprog")


def test_a_reference_function_is_asked_only_for_the_replanned_uavs_and_plans_as_the_array() -> None:
    # Three UAVs, a reference straight along +x at 3 m/s; UAV 2 is retired (not active).
    pos = np.array([[0.0, 0.0], [0.0, 6.0], [0.0, -6.0]])
    goal = pos + np.array([20.0, 0.0])
    ts = np.arange(CFG.horizon + 1) * CFG.dt_s
    ref_all = pos[:, None] + 3.0 * ts[None, :, None] * np.array([1.0, 0.0])
    asked: list[np.ndarray] = []

    def ref_of(idx: np.ndarray) -> np.ndarray:
        asked.append(idx.copy())
        return ref_all[idx]

    active = np.array([True, True, False])
    steps = []
    for ref in (ref_all, ref_of):
        ctl = EventTriggeredMpc(CFG, 3)
        steps.append(ctl.step(pos, np.zeros((3, 2)), goal, 0.4, OBSTACLE, ref_pos_m=ref, active=active))
    assert np.array_equal(np.concatenate(asked), [0, 1])  # each active UAV once (its wave), the retired never
    assert np.array_equal(steps[0].u_mps2, steps[1].u_mps2)
    assert np.array_equal(steps[0].u_ahead_mps2, steps[1].u_ahead_mps2)


def test_a_qp_the_backend_does_not_converge_on_is_rescued_by_the_other() -> None:
    # OSQP stopped after 2 iterations converges on nothing; PIQP re-solves every such QP.
    pos = np.array([[0.0, 0.0], [0.0, 5.0]])
    vel = np.array([[1.0, 0.0], [0.5, -0.5]])
    goal = np.array([[20.0, 0.0], [20.0, 6.0]])
    plans, answers = [], []
    for cfg in (MpcConfig(dt_s=0.2, horizon=10, a_max_mps2=3.0, v_max_mps=4.0, per_uav_solves=True,
                          qp_backend="osqp", osqp_settings={"max_iter": 2}, qp_rescue_backend="piqp"),
                MpcConfig(dt_s=0.2, horizon=10, a_max_mps2=3.0, v_max_mps=4.0, per_uav_solves=True,
                          qp_backend="piqp")):
        mpc = DcbfMpc(cfg, observer=lambda prob, warm, ans, uavs: answers.append(ans))
        res = mpc.solve(pos, vel, goal, 0.4, obstacles=OBSTACLE)
        assert res.success and not res.fallback.any()
        plans.append(res.u_mps2)
        if not plans[1:]:  # two OSQP iterations converge on nothing: every answer is PIQP's
            assert answers and all(a.success and a.iterations > 2 for a in answers)
    assert np.allclose(plans[0], plans[1], atol=1e-4)
    with pytest.raises(ControlError):
        MpcConfig(qp_rescue_backend="quadprog")
