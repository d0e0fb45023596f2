"""The simulated fleet: N vehicles, one compiled physics + controller, one synchronous step.

`Fleet.step(dt_s)` advances every vehicle by one physics step, `Fleet.run_frame()` by the rest of
a frame. Per-vehicle autopilot logic (modes, failsafes, missions) runs at the frame rate
`frame_hz`, the controller, RK4 integration and ground contact at every step: the steps of a frame
in one call of the compiled kernel (autopilot_sim.compiled_plant), or, with
`FleetConfig.plant_backend="numpy"`, in the numpy reference implementation the tests compare it
with. No sockets and no clocks: time is what `step` is told, so benchmarks can fly thousands of
runs in-process and tests are deterministic.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from .compiled_plant import BACKENDS, CompiledPlant, warm_up
from .controller import MOTORS_FLYING, MOTORS_IDLE, CascadedController, Gains, Setpoints
from .errors import SimError
from .estimator_noise import EstimatorNoise
from .geo import LocalFrame
from .modes import FlightMode
from .params import ParamStore
from .physics import GRAVITY_MPS2, Airframe, FleetState, QuadrotorDynamics
from .vehicle import SEV_EMERGENCY, Vehicle
from .world import World

log = logging.getLogger("autopilot_sim")
MAX_SYSID = 250  # PX4 accepts MAV_SYS_ID 1..250; 255 and 245 are the usual GCS ids
AUTO_MODE_CODES = np.array([FlightMode.TAKEOFF, FlightMode.LOITER, FlightMode.MISSION, FlightMode.RTL,
                            FlightMode.LAND], dtype=np.int8)
TASK_PARAMS = ("MPC_ACC_HOR", "MPC_JERK_AUTO", "MPC_TKO_SPEED", "MPC_TKO_RAMP_T", "MPC_LAND_ALT1", "MPC_Z_V_AUTO_UP",
               "COM_SPOOLUP_TIME")
# mc_pos_control/Takeoff: disarmed, spooling up, ready, ramping the climb limit up, flying.
TKO_DISARMED, TKO_SPOOLUP, TKO_READY, TKO_RAMPUP, TKO_FLIGHT = range(5)


@dataclass
class FleetConfig:
    vehicles: int = 1
    sysid_base: int = 1  # vehicle k is MAVLink system sysid_base + k
    spawn_slot_base: int = 0  # vehicle k spawns at the world's slot spawn_slot_base + k
    physics_hz: float = 250.0
    frame_hz: float = 50.0
    seed: int = 0
    wind_ned_mps: tuple[float, float, float] = (0.0, 0.0, 0.0)
    disturbance_mps2: float | None = None  # F of F*sin(t); None = use each vehicle's SIM_DIST_F
    param_overrides: dict[str, float] = field(default_factory=dict)
    airframe: Airframe = field(default_factory=Airframe)
    plant_backend: str = "numba"  # "numpy": the reference implementation (tests compare the two)


def _gains_from_params(stores: list[ParamStore]) -> Gains:
    def col(name: str) -> np.ndarray:
        return np.array([s[name] for s in stores], dtype=float)

    deg = np.pi / 180.0
    return Gains(
        xy_p=col("MPC_XY_P"),
        z_p=col("MPC_Z_P"),
        xy_vel_p=col("MPC_XY_VEL_P_ACC"),
        xy_vel_i=col("MPC_XY_VEL_I_ACC"),
        z_vel_p=col("MPC_Z_VEL_P_ACC"),
        z_vel_i=col("MPC_Z_VEL_I_ACC"),
        vel_xy_max_mps=col("MPC_XY_VEL_MAX"),
        vel_up_max_mps=col("MPC_Z_VEL_MAX_UP"),
        vel_down_max_mps=col("MPC_Z_VEL_MAX_DN"),
        acc_xy_max_mps2=col("MPC_ACC_HOR_MAX"),
        acc_up_max_mps2=col("MPC_ACC_UP_MAX"),
        acc_down_max_mps2=col("MPC_ACC_DOWN_MAX"),
        jerk_max_mps3=col("MPC_JERK_MAX"),
        tilt_max_rad=col("MPC_TILTMAX_AIR") * deg,
        hover_thrust=col("MPC_THR_HOVER"),
        att_p=np.column_stack([col("MC_ROLL_P"), col("MC_PITCH_P"), col("MC_YAW_P")]),
        rate_max_radps=np.column_stack([col("MC_ROLLRATE_MAX"), col("MC_PITCHRATE_MAX"), col("MC_YAWRATE_MAX")]) * deg,
    )


class Fleet:
    def __init__(self, config: FleetConfig, world: World | None = None):
        if config.vehicles < 1:
            raise SimError("a fleet needs at least one vehicle")
        last = config.sysid_base + config.vehicles - 1
        if config.sysid_base < 1 or last > MAX_SYSID:
            raise SimError(f"system ids {config.sysid_base}..{last} leave MAVLink's 1..{MAX_SYSID} "
                           f"(PX4's MAV_SYS_ID range); run several emulators with --sysid-base and their "
                           f"own GCS ports for larger fleets")
        if config.physics_hz < 250 - 1e-9:
            raise SimError("physics must run at 250 Hz or more")
        if config.plant_backend not in BACKENDS:
            raise SimError(f"plant_backend must be one of {', '.join(BACKENDS)}, got {config.plant_backend!r}")
        self.config = config
        self.world = world or World()
        self.rng = np.random.default_rng(config.seed)
        n = config.vehicles
        self.dt_s = 1.0 / config.physics_hz
        self.steps_per_frame = max(1, int(round(config.physics_hz / config.frame_hz)))
        self.frame_dt_s = self.steps_per_frame * self.dt_s
        self.time_s = 0.0
        self._step_count = 0
        h = self.world.home
        self.frame = LocalFrame(h.lat_deg, h.lon_deg, h.alt_m)
        if config.spawn_slot_base < 0:
            raise SimError(f"spawn_slot_base must be 0 or more, got {config.spawn_slot_base}")
        spawn, yaw = self.world.spawn_positions(n, first_slot=config.spawn_slot_base)
        self.origins_ned = spawn.copy()
        self.state = FleetState.at_rest(spawn, yaw)
        self.airframe = config.airframe
        self.dynamics = QuadrotorDynamics(self.airframe)
        self.controller = CascadedController(self.airframe, n)
        self._compiled = None
        if config.plant_backend == "numba":
            warm_up()  # load (or compile) the kernel now, before the caller's clock starts
            self._compiled = CompiledPlant(self.airframe, self.dynamics.mixer, self.controller.mixer_inv)
        self.setpoints = Setpoints.idle(n)
        self.ground_down_m = spawn[:, 2].copy()
        self.vehicles: list[Vehicle] = []
        for k in range(n):
            overrides = {**config.param_overrides, "MAV_SYS_ID": config.sysid_base + k}
            self.vehicles.append(Vehicle(self, k, ParamStore(overrides)))
        self._param_versions = [-1] * n
        self._refresh_gains()
        self.resting = np.ones(n, dtype=bool)
        self.accel_ned_mps2 = np.zeros((n, 3))
        self.battery_consumed_mah = np.zeros(n)
        self.battery_current_a = np.zeros(n)
        self.battery_remaining = np.ones(n)
        self.wind = np.tile(np.asarray(config.wind_ned_mps, dtype=float), (n, 1))
        self.crash_count = 0
        self.takeoff_state = np.full(n, TKO_DISARMED, dtype=np.int8)
        self._tko_progress = np.zeros(n)
        self._spoolup_from_s = np.zeros(n)
        # Its own generator: switching the noise on leaves every other random draw unchanged.
        self.noise = EstimatorNoise(n, np.random.default_rng([config.seed, 0xE5]))

    # -- helpers -------------------------------------------------------------------------------
    @property
    def count(self) -> int:
        return len(self.vehicles)

    def _refresh_gains(self) -> None:
        """Rebuild the per-vehicle parameter arrays when any parameter changed."""
        versions = [v.params.version for v in self.vehicles]
        if versions == self._param_versions:
            return
        stores = [v.params for v in self.vehicles]
        self.gains = _gains_from_params(stores)
        self._hover_a = np.array([s["SIM_HOVER_AMPS"] for s in stores])
        self._capacity_mah = np.array([max(s["BAT1_CAPACITY"], 1.0) for s in stores])
        self._dist_f = np.array([s["SIM_DIST_F"] for s in stores])
        self._noise_scale = np.array([s["SIM_EST_NOISE"] for s in stores])
        self._task = {name: np.array([s[name] for s in stores]) for name in TASK_PARAMS}
        self._param_versions = versions

    def battery_voltage_v(self) -> np.ndarray:
        cells = np.array([v.params["BAT1_N_CELLS"] for v in self.vehicles])
        full = np.array([v.params["BAT1_V_CHARGED"] for v in self.vehicles])
        empty = np.array([v.params["BAT1_V_EMPTY"] for v in self.vehicles])
        sag = 0.004 * self.battery_current_a  # internal resistance ~4 mOhm per cell-pack
        return cells * (empty + (full - empty) * self.battery_remaining) - sag

    # -- the step ------------------------------------------------------------------------------
    def step(self, dt_s: float | None = None) -> None:
        """Advance the whole fleet by one physics step of dt_s (default 1/physics_hz)."""
        self.advance(1, dt_s)

    def run(self, seconds: float) -> None:
        self.advance(int(round(seconds / self.dt_s)))

    def run_frame(self) -> int:
        """Advance to the next frame start (a whole frame from one); returns the steps taken."""
        steps = self.steps_per_frame - self._step_count % self.steps_per_frame
        self.advance(steps)
        return steps

    def advance(self, steps: int, dt_s: float | None = None) -> None:
        """`steps` physics steps of dt_s: the autopilot logic at each frame start, the plant in
        runs of steps that stay within one frame (one kernel call each)."""
        dt = self.dt_s if dt_s is None else float(dt_s)
        while steps > 0:
            into_frame = self._step_count % self.steps_per_frame
            if into_frame == 0:
                self._frame_update()
            run = min(steps, self.steps_per_frame - into_frame)
            if self._compiled is None:
                self._reference_steps(run, dt, frame_start=into_frame == 0)
            else:
                self._compiled_steps(run, dt, frame_start=into_frame == 0)
            steps -= run

    def _compiled_steps(self, steps: int, dt: float, frame_start: bool) -> None:
        outer_at = np.zeros(steps, dtype=bool)
        outer_at[0] = frame_start
        ext = np.zeros((steps, self.count, 3))
        t = self.time_s
        for k in range(steps):  # each step's start time, summed as the reference path sums it
            amplitude = self._disturbance_mps2(t)
            if amplitude is not None:
                ext[k] = amplitude[:, None]  # the kernel applies it to vehicles off the ground only
            t += dt
        self.resting = self.resting.copy()  # a snapshot for whoever holds the old one, as the numpy path
        self.accel_ned_mps2, collective_at = self._compiled.advance(
            self.state, self.controller, self.setpoints, self.gains, dt, outer_at, self.wind, ext,
            self.ground_down_m, self.resting)
        for k in range(steps):
            self._drain_battery(dt, collective_at[k])
            self.time_s += dt
        self._step_count += steps

    def _reference_steps(self, steps: int, dt: float, frame_start: bool) -> None:
        """The same steps with CascadedController.compute and QuadrotorDynamics (numpy)."""
        for k in range(steps):
            thrust_cmd = self.controller.compute(self.state, self.setpoints, self.gains, dt,
                                                 outer=frame_start and k == 0)
            amplitude = self._disturbance_mps2(self.time_s)
            ext = 0.0 if amplitude is None else (amplitude * ~self.resting)[:, None] * np.ones((1, 3))
            self.accel_ned_mps2 = self.dynamics.rk4_step(self.state, thrust_cmd, dt, ext, self.wind)
            self.resting = self.dynamics.apply_ground(self.state, self.ground_down_m)
            self._drain_battery(dt, self.controller.collective_n)
            self.time_s += dt
            self._step_count += 1

    def _disturbance_mps2(self, time_s: float) -> np.ndarray | None:
        """The per-axis disturbance F sin(t) of every vehicle at time_s (None: none anywhere); the
        ground cancels it for a vehicle resting on it."""
        f = self._dist_f if self.config.disturbance_mps2 is None else np.full(self.count, self.config.disturbance_mps2)
        if not np.any(f):
            return None
        return f * np.sin(time_s)

    def _drain_battery(self, dt: float, collective_n: np.ndarray) -> None:
        flying = self.setpoints.motors == MOTORS_FLYING
        hover_n = self.airframe.mass_kg * GRAVITY_MPS2
        load = np.maximum(collective_n / hover_n, 0.0)
        # Electrical power grows like thrust^1.5 (momentum theory); idle and avionics draw a little.
        current = np.where(flying, self._hover_a * load**1.5, np.where(self.setpoints.motors > 0, 1.5, 0.3))
        self.battery_current_a = current
        self.battery_consumed_mah += current * dt / 3.6
        self.battery_remaining = np.clip(1.0 - self.battery_consumed_mah / self._capacity_mah, 0.0, 1.0)

    def _frame_update(self) -> None:
        self._refresh_gains()
        self._check_collisions()
        modes, armed, landed, alt = [], [], [], []
        for v, resting in zip(self.vehicles, self.resting, strict=True):
            v.update(bool(resting))
            modes.append(v.mode)
            armed.append(v.armed)
            landed.append(v.landed)
            alt.append(v.alt_rel_m)
        self._flight_tasks(np.array(modes, dtype=np.int8), np.array(armed, dtype=bool), np.array(landed, dtype=bool),
                           np.array(alt))
        self.noise.advance(self.frame_dt_s, self._noise_scale)

    def _flight_tasks(self, modes: np.ndarray, armed: np.ndarray, landed: np.ndarray, alt_m: np.ndarray) -> None:
        """What PX4 puts between a mode's target and the position controller, for every vehicle.

        Trajectory limits: the auto modes' smooth trajectory uses MPC_ACC_HOR and MPC_JERK_AUTO
        (FlightTaskAuto.cpp:696-698), not the manual-mode maxima; a takeoff below MPC_LAND_ALT1
        climbs at MPC_TKO_SPEED with its acceleration capped at MPC_TKO_SPEED/MPC_TKO_RAMP_T,
        above it at MPC_Z_V_AUTO_UP (FlightTaskAuto.cpp:712-731). OFFBOARD has no trajectory.
        Then the takeoff handling of mc_pos_control (Takeoff.cpp:49-133, MulticopterPositionControl.cpp:
        467-535): motors stay at idle for COM_SPOOLUP_TIME after arming and until the mode wants
        to climb; then the velocity loop's climb limit ramps from -g/MPC_Z_VEL_P_ACC to
        MPC_Z_VEL_MAX_UP over MPC_TKO_RAMP_T, without vertical feed-forward. Vectorised: it runs
        every frame for the whole fleet.
        """
        sp, t, g = self.setpoints, self._task, self.gains
        sp.smooth[:] = modes != FlightMode.OFFBOARD
        auto = np.isin(modes, AUTO_MODE_CODES)
        sp.acc_xy_mps2[:] = np.where(auto, t["MPC_ACC_HOR"], np.inf)
        sp.jerk_mps3[:] = np.where(auto, t["MPC_JERK_AUTO"], np.inf)
        takeoff = modes == FlightMode.TAKEOFF
        low = takeoff & (alt_m < t["MPC_LAND_ALT1"])
        ramp_t = t["MPC_TKO_RAMP_T"]
        sp.acc_up_mps2[:] = np.where(low, t["MPC_TKO_SPEED"] / np.maximum(ramp_t, 1e-3), np.inf)
        high = takeoff & ~low
        sp.speed_up_mps[high] = t["MPC_Z_V_AUTO_UP"][high]

        # The takeoff state machine, each transition in Takeoff.cpp's order.
        state, progress = self.takeoff_state, self._tko_progress
        want = sp.motors == MOTORS_FLYING
        state[~armed] = TKO_DISARMED
        new = armed & (state == TKO_DISARMED)
        state[new] = TKO_SPOOLUP
        self._spoolup_from_s[new] = self.time_s
        state[armed & (state < TKO_RAMPUP) & ~landed] = TKO_FLIGHT  # armed in the air: nothing to ramp
        spooled = self.time_s - self._spoolup_from_s >= t["COM_SPOOLUP_TIME"] - 1e-9
        state[(state == TKO_SPOOLUP) & spooled] = TKO_READY
        start = (state == TKO_READY) & want
        state[start] = TKO_RAMPUP
        progress[start] = 0.0
        ramping = state == TKO_RAMPUP
        step = np.where(ramp_t > self.frame_dt_s, self.frame_dt_s / np.maximum(ramp_t, 1e-9), 1.0)
        progress[ramping] += step[ramping]
        state[ramping & (progress >= 1.0)] = TKO_FLIGHT
        state[(state == TKO_FLIGHT) & landed & ~want] = TKO_READY

        held = (state < TKO_RAMPUP) & want
        sp.motors[held] = MOTORS_IDLE
        # Until the ramp starts PX4 re-activates the flight task every cycle (FlightModeManager.cpp:
        # 356-360), which on the ground resets its trajectory to rest but 0.7 m/s downwards
        # (FlightTaskAuto.cpp:83-87): the climb starts from there.
        reset = held & sp.smooth
        if reset.any():
            self.controller.vel_smooth[reset] = (0.0, 0.0, 0.7)
            self.controller.acc_smooth[reset] = 0.0
        vz_init = -GRAVITY_MPS2 / np.maximum(g.z_vel_p, 0.01)
        sp.climb_limit_mps[:] = np.where(state == TKO_RAMPUP, vz_init + progress * (g.vel_up_max_mps - vz_init),
                                         np.inf)

    def estimated_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity as the vehicles' estimators report them (NED, world frame):
        the true state plus SIM_EST_NOISE times the estimator noise (zero when off)."""
        return self.noise.apply(self.state.pos_ned_m, self.state.vel_ned_mps)

    def start_airborne(self, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray | None = None) -> None:
        """Put every vehicle in the air at the given world positions (and velocities), armed
        and in OFFBOARD holding that state: the initial condition of a benchmark scenario.

        The vehicles keep their local origins (spawn points); their next offboard setpoint
        takes over from here.
        """
        from .vehicle import OffboardTarget

        pos = np.asarray(pos_ned_m, dtype=float).reshape(self.count, 3)
        vel = np.zeros((self.count, 3)) if vel_ned_mps is None else np.asarray(vel_ned_mps, float).reshape(-1, 3)
        self.state.pos_ned_m[:] = pos
        self.state.vel_ned_mps[:] = vel
        self.state.rate_frd_radps[:] = 0.0
        hover = self.airframe.mass_kg * GRAVITY_MPS2 / 4
        self.state.rotor_thrust_n[:] = hover
        nan3 = np.full(3, np.nan)
        for v in self.vehicles:
            v.armed = True
            v.landed = False
            v._rest_s = 0.0
            v._airborne_since_arm = True
            v.set_offboard_target(OffboardTarget(v.pos_local.copy(), vel[v.index].copy(), nan3.copy(), np.nan,
                                                 np.nan, self.time_s))
            v.mode = FlightMode.OFFBOARD
            self.controller.reset(v.index)
            self.setpoints.smooth[v.index] = False
        self.resting[:] = False
        self.takeoff_state[:] = TKO_FLIGHT

    # -- collisions ----------------------------------------------------------------------------
    def _check_collisions(self) -> None:
        pos = self.state.pos_ned_m
        r = self.world.vehicle_radius_m
        airborne = np.array([not v.landed and not v.crashed for v in self.vehicles])
        if not airborne.any():
            return
        idx = np.flatnonzero(airborne)
        hits: dict[int, str] = {}
        if len(idx) > 1:
            pairs = cKDTree(pos[idx]).query_pairs(2 * r, output_type="ndarray")
            for a, b in pairs:
                i, j = int(idx[a]), int(idx[b])
                hits.setdefault(i, f"Collision with vehicle {self.vehicles[j].sysid}")
                hits.setdefault(j, f"Collision with vehicle {self.vehicles[i].sysid}")
        obs = self.world.obstacles
        if len(obs):
            d = np.hypot(pos[idx, None, 0] - obs[None, :, 0], pos[idx, None, 1] - obs[None, :, 1])
            inside = (d < obs[None, :, 2] + r) & ((-pos[idx, None, 2]) < obs[None, :, 3])
            for a, o in zip(*np.nonzero(inside), strict=True):
                hits.setdefault(int(idx[a]), f"Collision with obstacle {int(o) + 1}")
        for intruder, ipos, _ivel in self.world.intruder_states(self.time_s):
            d = np.linalg.norm(pos[idx] - ipos, axis=1)
            for a in np.flatnonzero(d < intruder.radius_m + r):
                hits.setdefault(int(idx[a]), f"Collision with intruder {intruder.callsign}")
        for i, why in hits.items():
            self.crash(i, why)

    def crash(self, index: int, why: str) -> None:
        v = self.vehicles[index]
        if v.crashed:
            return
        v.crashed = True
        self.crash_count += 1
        log.warning("CRASH vehicle %d: %s", v.sysid, why)
        v.events.append(("statustext", SEV_EMERGENCY, f"CRASH: {why}"[:50]))
        v.events.append(("crash", why))
        v.armed = False
