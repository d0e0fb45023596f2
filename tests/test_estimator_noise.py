"""Estimator noise (SIM_EST_NOISE / `uavcluster sim --noise`): off by default, seeded, report-only."""

from __future__ import annotations

import numpy as np

from autopilot_sim import Fleet, FleetConfig
from autopilot_sim.estimator_noise import POS_SIGMA_M, VEL_SIGMA_MPS
from autopilot_sim.telemetry import FrameSnapshot


def _hover(seed: int, noise: float, seconds: float = 20.0) -> tuple[Fleet, np.ndarray, np.ndarray]:
    fleet = Fleet(FleetConfig(vehicles=2, seed=seed, param_overrides={"SIM_EST_NOISE": noise}))
    for v in fleet.vehicles:
        v.arm()
        v.takeoff(v.home_alt_amsl_m + 5.0)
    fleet.run(14.0)
    pos, vel = [], []
    for _ in range(int(seconds * fleet.config.frame_hz)):
        for _ in range(fleet.steps_per_frame):
            fleet.step()
        snap = FrameSnapshot.take(fleet)
        pos.append(snap.pos_local - (fleet.state.pos_ned_m - fleet.origins_ned))
        vel.append(snap.vel - fleet.state.vel_ned_mps)
    return fleet, np.array(pos), np.array(vel)


def test_noise_is_off_by_default_and_seeded_when_on():
    _, pos0, vel0 = _hover(1, 0.0, 2.0)
    assert not pos0.any() and not vel0.any()  # reports are the truth
    fleet_a, pos_a, _ = _hover(1, 1.0, 2.0)
    fleet_b, pos_b, _ = _hover(1, 1.0, 2.0)
    _, pos_c, _ = _hover(2, 1.0, 2.0)
    assert np.array_equal(pos_a, pos_b)
    assert not np.allclose(pos_a, pos_c)
    # Only the reports are noisy: the flight itself is the same with the noise on or off.
    fleet_0 = _hover(1, 0.0, 2.0)[0]
    assert np.array_equal(fleet_a.state.pos_ned_m, fleet_0.state.pos_ned_m)


def test_noise_level_is_the_measured_px4_hover_jitter():
    _, pos, vel = _hover(4, 1.0, 60.0)
    pos_std = pos.reshape(-1, 3).std(axis=0)
    vel_std = vel.reshape(-1, 3).std(axis=0)
    assert np.all(np.abs(pos_std / POS_SIGMA_M - 1.0) < 0.5), pos_std
    assert np.all(np.abs(vel_std / VEL_SIGMA_MPS - 1.0) < 0.5), vel_std
    _, pos2, _ = _hover(4, 2.0, 5.0)  # SIM_EST_NOISE scales it
    assert pos2.std() > 1.2 * pos[:250].std()
