"""autopilot_sim.batch_plant: the Fleet's physics + onboard controller without per-vehicle Python."""

from __future__ import annotations

import math

import numpy as np
import pytest

from autopilot_sim import Fleet, FleetConfig, SimError, World
from autopilot_sim.batch_plant import BatchPlant
from autopilot_sim.vehicle import OffboardTarget

START = np.array([[0.0, 0.0, -10.0], [5.0, 3.0, -12.0], [-4.0, 6.0, -8.0]])


def _setpoints(t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A weave per vehicle plus a climb: position, velocity and acceleration all commanded."""
    k = np.arange(START.shape[0])
    pos = START + np.column_stack([3 * np.sin(0.5 * t + k), np.full(3, 2 * t), np.full(3, 0.5 * np.cos(t))])
    vel = np.column_stack([1.5 * np.cos(0.5 * t + k), np.full(3, 2.0), np.full(3, -0.5 * np.sin(t))])
    acc = np.column_stack([-0.75 * np.sin(0.5 * t + k), np.zeros(3), np.full(3, -0.5 * np.cos(t))])
    return pos, vel, acc


def test_same_setpoints_give_the_fleets_trajectories() -> None:
    world = World(spawn=[{"north_m": float(x), "east_m": float(y)} for x, y, _ in START])
    fleet = Fleet(FleetConfig(vehicles=3), world)
    fleet.start_airborne(START)
    plant = BatchPlant(3)
    plant.start_airborne(START)
    worst, moved = 0.0, 0.0
    for f in range(250):  # 5 s of 50 Hz frames
        p, v, a = _setpoints(f * fleet.frame_dt_s)
        for veh in fleet.vehicles:
            i = veh.index
            veh.set_offboard_target(OffboardTarget(p[i] - fleet.origins_ned[i], v[i].copy(), a[i].copy(), 0.3,
                                                   math.nan, fleet.time_s))
        for _ in range(fleet.steps_per_frame):
            fleet.step()
        plant.set_targets(p, v, a, 0.3)
        plant.run_frame()
        worst = max(worst, float(np.abs(fleet.state.pos_ned_m - plant.state.pos_ned_m).max()),
                    float(np.abs(fleet.state.quat_wxyz - plant.state.quat_wxyz).max()))
        moved = max(moved, float(np.abs(plant.state.pos_ned_m - START).max()))
    assert fleet.crash_count == 0
    assert moved > 5.0  # the vehicles really flew
    assert worst < 1e-9


def _aggressive(physics_hz: float) -> np.ndarray:
    """8 s: a 10 m position step, a 5 m/s ramp, a circle, a velocity-only acceleration."""
    n = 4
    start = np.array([[0.0, 0.0, -10.0], [5.0, 3.0, -12.0], [-4.0, 6.0, -8.0], [0.0, 0.0, -10.0]])
    plant = BatchPlant(n, physics_hz=physics_hz)
    plant.start_airborne(start)
    out = []
    for f in range(400):
        t = f * 0.02
        p, v = start.copy(), np.zeros((n, 3))
        p[0, 0] += 10.0 if t > 0.5 else 0.0
        p[1, 0] += 5 * t
        v[1, 0] = 5.0
        p[2, :2] += [3 * np.sin(t), 3 * np.cos(t)]
        v[2, :2] = [3 * np.cos(t), -3 * np.sin(t)]
        p[3] = np.nan
        v[3, 0] = np.clip(t - 1, 0, 5)
        plant.set_targets(p, v)
        plant.run_frame()
        out.append(plant.state.pos_ned_m.copy())
    return np.array(out)


def test_100_hz_physics_stays_within_a_few_centimetres_of_250_hz() -> None:
    # The avoidance benchmark steps the plant at 100 Hz (2.4x cheaper); this bounds what it costs.
    ref = _aggressive(250.0)
    diff = np.linalg.norm(_aggressive(100.0) - ref, axis=2).max()
    assert 0.0 < diff < 0.2
    assert np.linalg.norm(_aggressive(50.0) - ref, axis=2).max() > diff  # coarser is worse: the bound is real


def test_keep_drops_vehicles_without_disturbing_the_others() -> None:
    both, one = BatchPlant(3), BatchPlant(3)
    both.start_airborne(START)
    one.start_airborne(START)
    for f in range(100):
        p, v, a = _setpoints(f * 0.02)
        if f == 30:
            one.keep(np.array([True, False, True]))
        keep = [0, 2] if f >= 30 else [0, 1, 2]
        both.set_targets(p, v, a)
        one.set_targets(p[keep], v[keep], a[keep])
        both.run_frame()
        one.run_frame()
    assert one.count == 2
    assert np.abs(one.state.pos_ned_m - both.state.pos_ned_m[[0, 2]]).max() < 1e-12
    with pytest.raises(SimError):
        one.set_targets(np.zeros((3, 3)))
    with pytest.raises(SimError):
        BatchPlant(0)
