"""Physics and onboard control, in-process: hover, limits, frames, energy (no sockets)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from autopilot_sim import Fleet, FleetConfig, World
from autopilot_sim.controller import MOTORS_OFF, Setpoints
from autopilot_sim.physics import GRAVITY_MPS2, Airframe, FleetState, QuadrotorDynamics, quat_to_euler


def airborne_fleet(n: int = 1, alt_m: float = 10.0, world: World | None = None, **params) -> Fleet:
    fleet = Fleet(FleetConfig(vehicles=n, param_overrides=params), world)
    for v in fleet.vehicles:
        assert v.arm().ok
        assert v.takeoff(v.home_alt_amsl_m + alt_m).ok
    fleet.run(14.0)
    return fleet


def tilt_deg(fleet: Fleet) -> np.ndarray:
    e = quat_to_euler(fleet.state.quat_wxyz)
    return np.degrees(np.arccos(np.clip(np.cos(e[:, 0]) * np.cos(e[:, 1]), -1, 1)))


def test_takeoff_climbs_at_px4_takeoff_speed_and_hovers_steadily():
    fleet = Fleet(FleetConfig(vehicles=1))
    v = fleet.vehicles[0]
    v.arm()
    v.takeoff(v.home_alt_amsl_m + 10.0)
    climb = []
    for _ in range(int(14 / fleet.dt_s)):
        fleet.step()
        climb.append(-v.vel_ned[2])
    assert max(climb) <= v.params["MPC_TKO_SPEED"] + 0.05
    assert max(climb) > v.params["MPC_TKO_SPEED"] - 0.1
    alts, drift = [], []
    for _ in range(int(10 / fleet.dt_s)):
        fleet.step()
        alts.append(v.alt_rel_m)
        drift.append(np.hypot(*v.pos_local[:2]))
    assert abs(np.mean(alts) - 10.0) < 0.05
    assert np.std(alts) < 0.02
    assert max(drift) < 0.05


def test_hover_thrust_matches_eq4_at_level_attitude():
    # Eq 4: U1 = m g / (cos theta cos phi); level hover needs exactly the weight.
    fleet = airborne_fleet()
    fleet.run(5.0)
    weight = fleet.airframe.mass_kg * GRAVITY_MPS2
    assert fleet.controller.collective_n[0] == pytest.approx(weight, rel=0.02)


def test_position_step_respects_px4_limits_without_overshoot():
    fleet = airborne_fleet()
    v = fleet.vehicles[0]
    lat, lon, _ = fleet.frame.to_geodetic(fleet.origins_ned[:1] + [[60.0, 0.0, 0.0]])
    assert v.reposition(float(lat[0]), float(lon[0]), v.home_alt_amsl_m + 10.0, 12.0).ok
    speeds, tilts, sp_acc, norths = [], [], [], []
    prev = fleet.controller.vel_smooth[0].copy()
    for _ in range(int(30 / fleet.dt_s)):  # SIH's drag: the integrator's tail takes ~15 s after arrival
        fleet.step()
        speeds.append(np.hypot(*v.vel_ned[:2]))
        tilts.append(tilt_deg(fleet)[0])
        sp_acc.append(np.hypot(*(fleet.controller.vel_smooth[0, :2] - prev[:2])) / fleet.dt_s)
        prev = fleet.controller.vel_smooth[0].copy()
        norths.append(v.pos_local[0])
    p = v.params
    assert max(speeds) <= p["MPC_XY_VEL_MAX"] + 0.1
    assert max(speeds) > 8.0  # it really flew fast, not a crawl
    assert max(sp_acc) <= p["MPC_ACC_HOR_MAX"] + 1e-6
    assert max(tilts) <= p["MPC_TILTMAX_AIR"] + 0.5
    # SIH's airframe (1 N/(m/s) of drag on 1 kg) cannot fly the asked 12 m/s: at 45 deg it tops out
    # at 9.8 m/s, the velocity integrator holds the drag during the cruise and carries into the
    # stop, as PX4's does (its anti-windup only acts at the tilt limit): a few metres, not 0.6.
    assert max(norths) - 60.0 < 2.5
    assert abs(norths[-1] - 60.0) < 0.3
    # rise time: 90 % of the step within what the speed/acc limits allow plus the P-loop tail
    # (auto modes accelerate at MPC_ACC_HOR 3 m/s^2 with MPC_JERK_AUTO, against 1 N/(m/s) of drag)
    t90 = next(i for i, n in enumerate(norths) if n > 54.0) * fleet.dt_s
    assert t90 < 11.0


def test_vertical_speed_limits_in_offboard_velocity():
    from autopilot_sim.modes import FlightMode
    from autopilot_sim.vehicle import OffboardTarget

    fleet = airborne_fleet(alt_m=30.0)
    v = fleet.vehicles[0]
    nan3 = np.full(3, np.nan)

    def fly_velocity(vz: float, seconds: float) -> list[float]:
        out = []
        for _ in range(int(seconds / fleet.dt_s)):
            if fleet._step_count % fleet.steps_per_frame == 0:
                v.set_offboard_target(OffboardTarget(nan3, np.array([0.0, 0.0, vz]), nan3, math.nan, math.nan,
                                                     fleet.time_s))
            fleet.step()
            out.append(v.vel_ned[2])
        return out

    fly_velocity(0.0, 0.1)
    assert v.set_mode(FlightMode.OFFBOARD).ok
    up = fly_velocity(-8.0, 5.0)
    assert min(up) >= -v.params["MPC_Z_VEL_MAX_UP"] - 0.05
    down = fly_velocity(8.0, 6.0)
    assert max(down) <= v.params["MPC_Z_VEL_MAX_DN"] + 0.05


def test_ned_frame_pitch_forward_accelerates_north_and_gravity_is_down():
    dyn = QuadrotorDynamics(Airframe())
    s = FleetState.at_rest(np.array([[0.0, 0.0, -50.0]]))
    pitch = math.radians(-10)  # nose down
    s.quat_wxyz = np.array([[math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0]])
    hover = Airframe().mass_kg * GRAVITY_MPS2 / 4 / math.cos(pitch)
    s.rotor_thrust_n[:] = hover
    acc = dyn.rk4_step(s, np.full((1, 4), hover), 0.004, 0.0, np.zeros((1, 3)))
    assert acc[0, 0] > 1.0  # north
    assert abs(acc[0, 1]) < 1e-9
    assert abs(acc[0, 2]) < 0.05  # vertical balance by design of the thrust
    s2 = FleetState.at_rest(np.array([[0.0, 0.0, -50.0]]))
    acc2 = dyn.rk4_step(s2, np.zeros((1, 4)), 0.004, 0.0, np.zeros((1, 3)))
    # Motors off: falls down (+z in NED); the mean over the step includes the drag it builds up
    # (SIH's 1 N/(m/s) on 1 kg: about 0.02 m/s^2 at the 0.02 m/s it reaches within the step).
    assert acc2[0, 2] == pytest.approx(GRAVITY_MPS2, rel=3e-3)


def test_energy_is_conserved_without_drag_or_thrust():
    af = Airframe(drag_linear_nspm=0.0, drag_quadratic_ns2pm2=0.0)
    dyn = QuadrotorDynamics(af)
    s = FleetState.at_rest(np.array([[0.0, 0.0, -100.0]]))
    s.vel_ned_mps[:] = [3.0, -2.0, -5.0]
    s.rate_frd_radps[:] = [0.3, -0.2, 0.5]

    def energy() -> float:
        kinetic = 0.5 * af.mass_kg * float(s.vel_ned_mps[0] @ s.vel_ned_mps[0])
        rotational = 0.5 * float(np.sum(np.array(af.inertia_kgm2) * s.rate_frd_radps[0] ** 2))
        potential = -af.mass_kg * GRAVITY_MPS2 * float(s.pos_ned_m[0, 2])
        return kinetic + rotational + potential

    e0 = energy()
    for _ in range(1000):
        dyn.rk4_step(s, np.zeros((1, 4)), 0.004, 0.0, np.zeros((1, 3)))
    assert energy() == pytest.approx(e0, rel=1e-7)
    assert np.linalg.norm(s.quat_wxyz[0]) == pytest.approx(1.0)


def test_drag_and_wind_push_a_hovering_vehicle_downwind_until_the_integrator_holds_it():
    fleet = Fleet(FleetConfig(vehicles=1, wind_ned_mps=(0.0, 5.0, 0.0)))
    v = fleet.vehicles[0]
    v.arm()
    v.takeoff(v.home_alt_amsl_m + 10.0)
    fleet.run(40.0)
    assert abs(v.pos_local[1]) < 0.3  # held against 5 m/s wind
    e = quat_to_euler(fleet.state.quat_wxyz)[0]
    assert e[0] < -0.01  # rolled left, into a wind from the west blowing east


@settings(max_examples=4, deadline=None)
@given(st.lists(st.tuples(st.floats(-40, 40), st.floats(-40, 40), st.floats(5, 25)), min_size=4, max_size=4))
def test_random_targets_are_reached_within_limits(targets):
    spawn = [{"north_m": 0.0, "east_m": 200.0 * k} for k in range(len(targets))]
    fleet = airborne_fleet(len(targets), world=World(spawn=spawn))
    for v, (dn, de, alt) in zip(fleet.vehicles, targets, strict=True):
        lat, lon, _ = fleet.frame.to_geodetic(fleet.origins_ned[v.index:v.index + 1] + [[dn, de, 0.0]])
        assert v.reposition(float(lat[0]), float(lon[0]), v.home_alt_amsl_m + alt, 12.0).ok
    max_speed = max_tilt = 0.0
    for _ in range(int(25 / fleet.dt_s)):
        fleet.step()
        max_speed = max(max_speed, float(np.max(np.linalg.norm(fleet.state.vel_ned_mps[:, :2], axis=1))))
        max_tilt = max(max_tilt, float(np.max(tilt_deg(fleet))))
    assert max_speed <= 12.1
    assert max_tilt <= 45.5
    for v, (dn, de, alt) in zip(fleet.vehicles, targets, strict=True):
        assert math.dist(v.pos_local, (dn, de, -alt)) < 0.5


def test_motors_off_means_no_thrust():
    fleet = Fleet(FleetConfig(vehicles=2))
    sp = Setpoints.idle(2)
    sp.motors[:] = MOTORS_OFF
    thrust = fleet.controller.compute(fleet.state, sp, fleet.gains, fleet.dt_s)
    assert np.all(thrust == 0.0)
