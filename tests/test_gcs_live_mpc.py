"""The live loop's MPC adapter (gcs.live_mpc): exact plan states between steps, requests on whole
steps, and which UAVs fly their plans."""

from __future__ import annotations

import time

import numpy as np

from gcs.control.barrier import Obstacles
from gcs.control.consensus import Limits
from gcs.control.mpc import rollout
from gcs.live_mpc import MAX_UNCHECKED_STEPS, MPC_DT_S, LiveMpc, plan_state_at

LIMITS = Limits(along_track_min_mps=None, speed_max_mps=6.0)


def test_plan_state_between_steps_is_the_exact_rollout():
    rng = np.random.default_rng(3)
    pos, vel = rng.normal(size=(4, 2)), rng.normal(size=(4, 2))
    u = rng.normal(size=(4, 10, 2))
    p_ref, v_ref = rollout(pos, vel, u, MPC_DT_S)
    for k in (0, 3, 10):
        p, v, a = plan_state_at(pos, vel, u, MPC_DT_S, k * MPC_DT_S)
        assert np.allclose(p, p_ref[:, k]) and np.allclose(v, v_ref[:, k])
    # half-way through step 3: constant input 3 for 0.1 s from the state at step 3
    p, v, a = plan_state_at(pos, vel, u, MPC_DT_S, 3.5 * MPC_DT_S)
    h = 0.5 * MPC_DT_S
    assert np.allclose(p, p_ref[:, 3] + v_ref[:, 3] * h + 0.5 * u[:, 3] * h * h)
    assert np.allclose(v, v_ref[:, 3] + u[:, 3] * h) and np.allclose(a, u[:, 3])
    # past the horizon: coasting at the final velocity, no input
    p, v, a = plan_state_at(pos, vel, u, MPC_DT_S, 12 * MPC_DT_S)
    assert np.allclose(v, v_ref[:, 10]) and not a.any()


def _fly(mpc: LiveMpc, ticks: int, tick_s: float, obstacles: Obstacles | None = None):
    n = mpc.n
    pos = np.column_stack([np.zeros(n), 6.0 * np.arange(n)])
    vel = np.tile([2.0, 0.0], (n, 1))
    out = []
    for k in range(ticks):
        t = k * tick_s
        tick = mpc.tick(t, pos, vel, pos + [1.0, 0.0], vel, 0.5, obstacles)
        out.append(tick)
        pos = np.where(tick.planned[:, None], tick.pos_m, pos + vel * tick_s)
        vel = np.where(tick.planned[:, None], tick.vel_mps, vel)
    return out


def test_requests_fall_on_whole_steps_whatever_the_tick():
    mpc = LiveMpc(3, LIMITS, in_process=True)
    asked = []
    real = mpc._planner.submit
    mpc._planner.submit = lambda req: (asked.append(req.t_s), real(req))
    _fly(mpc, 40, 0.15)  # a 20 Hz loop at 3x: 0.15 vehicle-s ticks against 0.2 s steps
    steps = np.diff(asked)
    assert np.allclose(steps, MPC_DT_S), asked
    assert mpc.record.steps == len(asked) and mpc.record.uav_solves >= 3


def test_every_uav_flies_its_plan_once_planned_and_the_obstacle_fires_a_resolve():
    mpc = LiveMpc(3, LIMITS, in_process=True)
    wall = Obstacles(np.array([[6.0, 6.0]]), np.array([1.5]), margin_m=1.0)
    ticks = _fly(mpc, 60, 0.05, wall)
    assert all(t.planned.all() for t in ticks)  # in-process: the first plan is there on the first tick
    counts = mpc._planner.controller.trigger_counts
    assert counts["no_plan"] == 3 and mpc.record.plan_age_ms
    # The middle UAV flies at the obstacle: its plan keeps the margin and the radius.
    track = np.array([t.pos_m[1] for t in ticks])
    assert np.min(np.linalg.norm(track - [6.0, 6.0], axis=1)) - 1.5 >= 1.0 + 0.5 - 0.05


def test_a_plan_the_planner_has_not_rechecked_for_half_a_horizon_is_not_flown():
    mpc = LiveMpc(2, LIMITS, in_process=True)
    _fly(mpc, 1, 0.05)
    mpc._planner.submit = lambda req: None  # the planner stops answering
    mpc._pending = False
    pos, vel = np.zeros((2, 2)), np.zeros((2, 2))
    fresh = mpc.tick(MAX_UNCHECKED_STEPS * MPC_DT_S, pos, vel, pos, vel, 0.5, None)
    stale = mpc.tick(MAX_UNCHECKED_STEPS * MPC_DT_S + 0.05, pos, vel, pos, vel, 0.5, None)
    assert fresh.planned.all() and not stale.planned.any()


def test_the_planner_process_answers_and_stops():
    mpc = LiveMpc(2, LIMITS)
    try:
        pos, vel = np.array([[0.0, 0.0], [0.0, 6.0]]), np.zeros((2, 2))
        deadline = time.monotonic() + 30.0
        tick = mpc.tick(0.0, pos, vel, pos + [1.0, 0.0], vel, 0.5, None)
        while not tick.planned.all() and time.monotonic() < deadline:
            time.sleep(0.02)
            tick = mpc.tick(0.0, pos, vel, pos + [1.0, 0.0], vel, 0.5, None)
        assert tick.planned.all() and mpc.record.errors == 0
    finally:
        mpc.close()
    assert not mpc._planner._proc.is_alive()
