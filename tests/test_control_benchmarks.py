"""Small, fast versions of the control benchmarks: they check correctness, not speed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bench import bench_control, bench_formation
from gcs.control.consensus import Limits
from gcs.control.tracking import TrackingIntegrator


def test_vendored_table1_is_the_papers():
    # bench/data/paper_table1_initial_conditions.csv: the paper's Table 1 (bearings and start points).
    angles, pos = bench_formation.load_table1()
    assert np.allclose(angles, [0.0, math.pi / 6, math.pi / 9, -math.pi / 6, -math.pi / 9])
    assert pos.tolist() == [[-70.0, 10.0], [-30.0, 10.0], [10.0, 50.0], [50.0, 50.0], [60.0, 10.0]]


def test_rest_to_rest_bound_is_the_issue_formula():
    assert bench_formation.rest_to_rest_s(5.0, 10.0, 5.0) == pytest.approx(2 * math.sqrt(1.0))
    assert bench_formation.rest_to_rest_s(100.0, 10.0, 5.0) == pytest.approx(10.0 + 2.0)


def test_average_velocity_bound_is_the_first_feasible_time():
    limits = Limits()
    ref = np.array([0.0, 7.5])
    d = np.array([50.0, 30.0])
    t = bench_formation.average_velocity_bound_s(d, limits, ref, math.pi / 2)
    v = ref + d / t
    assert np.linalg.norm(v) == pytest.approx(10.0, abs=1e-6)  # on the boundary of the speed set
    assert np.linalg.norm(ref + d / (t * 0.99)) > 10.0


def test_formation_benchmark_small_run_converges_on_the_plant_within_limits():
    trace, info = bench_formation.fly(26.0, use_pso=False, disturbance=None)
    conv = trace.converge_time_s()
    assert conv is not None and info["lower_bound_s"] < conv < 26.0
    assert trace.err_m[-1].max() < 0.5
    assert trace.sp_speed_mps.max() <= 10.0 + 1e-6 and trace.sp_accel_mps2.max() <= 5.0 + 1e-6
    assert info["crashes"] == 0


def test_control_benchmark_small_run_keeps_the_cluster_apart():
    r = bench_control.measure(30, ticks=5, seed=1)
    assert r["vehicles"] == 30 and r["fallbacks"] == 0
    assert r["min_separation_m"] > 2 * bench_control.RADIUS_M
    assert r["tick_ms_median"] > 0


def test_tracking_integrator_removes_a_steady_lag_and_reseeds_far_vehicles():
    tr = TrackingIntegrator(2, gain_per_s=1.0)
    ref = np.array([[10.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    lagging = ref - [[0.5, 0.0, 0.0], [6.0, 0.0, 0.0]]
    for _ in range(100):
        off = tr.update(ref, lagging, 0.05)
    assert off[0, 0] > 0.5 * 0.9 * 5  # kept integrating the small lag
    assert off[1, 0] == 0.0  # too far to chase: not integrated
    assert tr.needs_reseed(ref, lagging).tolist() == [False, True]


def _fly_soft_loop(tracker, seconds: float = 30.0, dt: float = 0.02) -> float:
    """A vehicle with a soft position/velocity loop (P 0.95 -> P 1.8, like the emulator's cascade)
    holding a point under a 0.6 sin(t) m/s^2 disturbance; returns the last 10 s's worst error."""
    pos, vel = np.zeros((1, 3)), np.zeros((1, 3))
    ref = np.zeros((1, 3))
    worst = 0.0
    for k in range(int(seconds / dt)):
        t = k * dt
        corr = np.zeros((1, 3)) if tracker is None else tracker.update(ref, np.zeros((1, 3)), pos, vel, dt)
        acc = 1.8 * (0.95 * (ref - pos) - vel) + corr + 0.6 * math.sin(t)
        vel = vel + acc * dt
        pos = pos + vel * dt
        if t > seconds - 10:
            worst = max(worst, float(np.linalg.norm(pos)))
    return worst


def test_tracking_pid_rejects_a_sinusoidal_disturbance_a_soft_loop_does_not():
    from gcs.control.tracking import TrackingPid

    alone = _fly_soft_loop(None)
    corrected = _fly_soft_loop(TrackingPid(1))
    assert alone > 0.5  # the onboard loop alone leaves more than the 0.5 m tolerance
    assert corrected < 0.7 * alone and corrected < 0.4


def test_tracking_pid_learns_drag_and_does_not_push_past_the_speed_limit():
    from gcs.control.tracking import TrackingPid

    tr = TrackingPid(1, speed_max_mps=10.0)
    ref_v = np.array([[10.0, 0.0, 0.0]])
    for _ in range(200):
        corr = tr.update(np.array([[0.5, 0.0, 0.0]]), ref_v, np.zeros((1, 3)), ref_v, 0.02)
    assert tr.drag_per_s[0] > 0.0  # a steady lag along the velocity became drag feed-forward
    # At the speed limit only the drag feed-forward pushes forward, the PID part does not.
    assert corr[0, 0] == pytest.approx(tr.drag_per_s[0] * 10.0)
    with pytest.raises(ValueError):
        tr.update(np.zeros((1, 3)), ref_v, np.zeros((1, 3)), ref_v, 0.0)


def test_lower_bound_is_below_a_feasible_join():
    """UAV 4's join: a point mass with the eq 18 limits does it in about 10.3 s (LP); the bound must be lower."""
    limits = Limits()
    bound, _ = bench_formation.lower_bound_s(np.zeros((1, 2)), np.array([[-73.0, -22.66]]), limits, 7.5, math.pi / 2)
    assert 9.0 < bound < 10.3
