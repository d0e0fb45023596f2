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


def _varied_targets(t: float, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per vehicle a different mix of commanded and NaN ('not commanded') setpoints."""
    pos, vel, acc = np.full((n, 3), np.nan), np.full((n, 3), np.nan), np.full((n, 3), np.nan)
    yaw = np.full(n, np.nan)
    base = np.column_stack([4.0 * np.arange(n), np.zeros(n), np.full(n, -10.0)])
    pos[0] = base[0] + ([8.0, -3.0, -2.0] if t > 0.3 else 0.0)  # position only, a step
    vel[1] = [2.0 * np.sin(t), 1.5, -0.5 * np.cos(2 * t)]  # velocity only
    w = 0.9
    pos[2] = base[2] + [3 * np.sin(w * t), 3 * np.cos(w * t), 0.5 * np.sin(t)]  # pos + vel + acc
    vel[2] = [3 * w * np.cos(w * t), -3 * w * np.sin(w * t), 0.5 * np.cos(t)]
    acc[2] = [-3 * w * w * np.sin(w * t), -3 * w * w * np.cos(w * t), -0.5 * np.sin(t)]
    pos[3, [0, 2]] = base[3, [0, 2]] + [5.0, 1.0]  # x and z commanded, y not; y velocity, x acc
    vel[3, 1] = 1.0
    acc[3, 0] = 0.5
    pos[4, 2] = -12.0  # altitude only, horizontal velocity
    vel[4, :2] = [1.0, -1.0] if t < 1.5 else [0.0, 0.0]
    pos[5, :2] = base[5, :2] + [-6.0, 6.0]  # far target: braking profile and speed caps; z velocity
    vel[5, 2] = -1.0 if t < 1.0 else 0.5
    pos[6] = base[6] + [2.0, 2.0, 0.0]
    pos[7] = base[7] + [0.0, 4.0 * t, 0.0]
    vel[7] = [0.0, 4.0, 0.0]
    vel[8] = [20.0, 5.0, -8.0] if t < 1.5 else [0.0, 0.0, 0.0]  # beyond the speed limits
    yaw[0] = 1.2 if t > 0.5 else np.nan  # yaw set, then held
    yaw[2] = 3.1 if t < 1.0 else -3.1  # across the +-pi wrap
    yaw[5] = -2.0
    return pos, vel, acc, yaw


def _fly_varied(backend: str, physics_hz: float, tweak_kernel: bool = False) -> list[np.ndarray]:
    """3 s of varied setpoints for 9 vehicles, with every path BatchPlant has: run_frame, single
    step() calls (also across a frame boundary), keep() midway, a controller reset, a yaw rate,
    idle and stopped motors and an attitude-mode interval. Returns the states after every frame."""
    from autopilot_sim.controller import MOTORS_FLYING, MOTORS_IDLE, MOTORS_OFF
    from autopilot_sim.physics import quat_multiply

    n = 9
    plant = BatchPlant(n, physics_hz=physics_hz, frame_hz=50.0, backend=backend)
    plant.gains.xy_vel_i[3] = plant.gains.z_vel_i[3] = 40.0  # drives the vertical integrator into its +-g clamp
    if tweak_kernel:
        from autopilot_sim.batch_kernel import C_SETTLE

        plant._compiled._constants[C_SETTLE] *= 1.01
    start = np.column_stack([4.0 * np.arange(n), np.zeros(n), np.full(n, -10.0)])
    start_yaw = np.linspace(-3.0, 3.0, n)
    plant.start_airborne(start, yaw_rad=start_yaw)
    heading = np.array([[np.cos(start_yaw[7] / 2), 0.0, 0.0, np.sin(start_yaw[7] / 2)]])
    roll_46_deg = quat_multiply(heading, np.array([[np.cos(0.4), np.sin(0.4), 0.0, 0.0]]))[0]
    ids = np.arange(n)  # plant row -> original vehicle
    out = []
    for f in range(150):
        t = f * plant.frame_dt_s
        pos, vel, acc, yaw = _varied_targets(t, n)
        plant.set_targets(pos[ids], vel[ids], acc[ids], yaw[ids])
        sp = plant.setpoints
        sp.yawrate_radps[:] = np.where(ids == 6, 0.8, np.nan)
        # Both controller paths: OFFBOARD's unsmoothed setpoint (even ids) and an auto mode's
        # smoothed one (odd), with the auto limits, a takeoff's climb acceleration and climb ramp.
        sp.smooth[:] = ids % 2 == 1
        sp.acc_xy_mps2[:] = np.where(ids % 4 == 1, 3.0, np.inf)
        sp.jerk_mps3[:] = np.where(ids % 4 == 1, 4.0, np.inf)
        sp.acc_up_mps2[:] = np.where(ids == 3, 0.5, np.inf)
        sp.climb_limit_mps[:] = np.where((ids == 8) & (f < 60), -2.0 + 0.06 * f, np.inf)
        sp.motors[:] = np.where((ids == 4) & (40 <= f < 50), MOTORS_IDLE, MOTORS_FLYING)
        sp.motors[(ids == 6) & (20 <= f < 25)] = MOTORS_OFF
        in_attitude = (ids == 7) & (60 <= f < 75)
        sp.attitude_mode[:] = in_attitude
        sp.attitude_quat[in_attitude] = roll_46_deg  # a step large enough for the rate and rotor limits
        sp.attitude_thrust[in_attitude] = 0.55
        if f == 50:
            plant.controller.reset(int(np.flatnonzero(ids == 4)[0]))
        if f == 70:
            keep = ~np.isin(ids, [1, 5])
            plant.keep(keep)
            ids = ids[keep]
        if f % 10 == 3:  # a frame in single steps
            for _ in range(plant.steps_per_frame):
                plant.step()
        elif f % 10 == 6:  # half a step now, the rest (crossing the next frame start) after
            plant.step()
        else:
            plant.run_frame()
        st = plant.state
        out.append(np.hstack([st.pos_ned_m, st.vel_ned_mps, st.quat_wxyz, plant.controller.yaw_hold[:, None]]))
    return out


@pytest.mark.parametrize("physics_hz", [100.0, 250.0])
def test_numba_backend_equals_the_numpy_backend(physics_hz: float) -> None:
    ref, fast = _fly_varied("numpy", physics_hz), _fly_varied("numba", physics_hz)
    worst_pos = max(float(np.abs(a[:, 0:3] - b[:, 0:3]).max()) for a, b in zip(ref, fast, strict=True))
    worst_vel = max(float(np.abs(a[:, 3:6] - b[:, 3:6]).max()) for a, b in zip(ref, fast, strict=True))
    worst_att = max(float(np.abs(a[:, 6:] - b[:, 6:]).max()) for a, b in zip(ref, fast, strict=True))
    assert ref[-1].shape[0] == 7  # keep() dropped two
    assert worst_pos <= 1e-9 and worst_vel <= 1e-9 and worst_att <= 1e-9
    # The comparison is sensitive: the flights are not trivial and a 1 % change of one constant
    # in the kernel shows up far above the tolerance.
    assert np.abs(ref[-1][0, 0:3] - ref[0][0, 0:3]).max() > 5.0  # vehicle 0's 8 m step
    tweaked = _fly_varied("numba", physics_hz, tweak_kernel=True)
    assert max(float(np.abs(a[:, 0:3] - b[:, 0:3]).max()) for a, b in zip(ref, tweaked, strict=True)) > 1e-4


def test_numba_backend_keeps_the_numpy_paths_array_semantics() -> None:
    plant = BatchPlant(2, physics_hz=100.0)
    plant.start_airborne(START[:2])
    before = plant.state.pos_ned_m
    snapshot = before.copy()
    plant.set_targets(START[:2] + 3.0)
    plant.run_frame()
    assert np.array_equal(before, snapshot)  # a reference kept by a caller is not overwritten
    assert not np.array_equal(plant.state.pos_ned_m, snapshot)
    assert plant.accel_ned_mps2.shape == (2, 3) and np.isfinite(plant.accel_ned_mps2).all()
    assert plant.time_s == pytest.approx(plant.frame_dt_s)
    with pytest.raises(SimError, match="backend"):
        BatchPlant(2, backend="cuda")


def _fly_fleet(backend: str, wind: tuple[float, float, float] = (2.0, -1.0, 0.3),
               disturbance: float = 0.6) -> list[np.ndarray]:
    """20 s of four vehicles from the ground in wind and the F sin(t) disturbance: spool-up, the
    takeoff ramp and lift-off, a reposition (the auto modes' smoothed trajectory), a landing to
    touchdown, a kill in the air (a free fall onto the ground) and an OFFBOARD velocity climb,
    stepped by step(), run_frame() and run(). Returns the state after every frame."""
    from autopilot_sim.modes import FlightMode

    spawn = [{"north_m": 0.0, "east_m": 0.0}, {"north_m": 8.0, "east_m": 0.0}, {"north_m": 0.0, "east_m": 8.0},
             {"north_m": 8.0, "east_m": 8.0}]
    fleet = Fleet(FleetConfig(vehicles=4, wind_ned_mps=wind, disturbance_mps2=disturbance, plant_backend=backend),
                  World(spawn=spawn))
    for v in fleet.vehicles:
        assert v.arm().ok
        assert v.takeoff(v.home_alt_amsl_m + 6.0).ok
    nan3 = np.full(3, np.nan)
    out = []
    for f in range(1000):
        v0, v1, v2, v3 = fleet.vehicles
        if f == 450:
            lat, lon, _ = fleet.frame.to_geodetic(fleet.origins_ned[:1] + [[15.0, -5.0, 0.0]])
            assert v0.reposition(float(lat[0]), float(lon[0]), v0.home_alt_amsl_m + 8.0, 6.0).ok
            assert v1.land().ok
            assert v2.disarm(force=True).ok
        if f >= 440:
            v3.set_offboard_target(OffboardTarget(nan3, np.array([1.0, 0.5, -1.0]), nan3, math.nan, 0.3,
                                                  fleet.time_s))
        if f == 450:
            assert v3.set_mode(FlightMode.OFFBOARD).ok
        if f % 10 == 3:  # a frame in single steps
            for _ in range(fleet.steps_per_frame):
                fleet.step()
        elif f % 10 == 6:  # one step, then the rest of the frame
            fleet.step()
            assert fleet.run_frame() == fleet.steps_per_frame - 1
        elif f % 10 == 8:
            fleet.run(fleet.frame_dt_s)
        else:
            fleet.run_frame()
        st = fleet.state
        out.append(np.hstack([st.pos_ned_m, st.vel_ned_mps, st.quat_wxyz, st.rotor_thrust_n,
                              fleet.battery_consumed_mah[:, None], fleet.resting[:, None], fleet.accel_ned_mps2]))
    return out


def test_the_fleets_compiled_plant_equals_its_numpy_reference() -> None:
    ref, fast = _fly_fleet("numpy"), _fly_fleet("numba")
    worst = max(float(np.abs(a - b).max()) for a, b in zip(ref, fast, strict=True))
    assert worst <= 1e-9
    alt = [-a[:, 2] for a in ref]
    assert max(alt[449]) > 5.0 and min(alt[449]) > 5.0  # all four took off (the ground's spool-up and ramp)
    assert alt[-1][1] == alt[0][1] and alt[-1][2] == alt[0][2]  # landed, and fell, back onto the ground
    assert ref[0][:, 15].all() and not ref[449][:, 15].any() and ref[-1][1:3, 15].all()  # resting on it
    assert np.hypot(*(ref[-1][0, :2] - ref[0][0, :2])) > 10.0  # the reposition flew
    # Wind and disturbance are real inputs of the kernel: without them the flight differs far
    # beyond the tolerance.
    calm = _fly_fleet("numba", wind=(0.0, 0.0, 0.0), disturbance=0.0)
    assert max(float(np.abs(a[:, :3] - b[:, :3]).max()) for a, b in zip(ref, calm, strict=True)) > 0.05
