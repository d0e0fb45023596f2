"""The emulator's plant without its per-vehicle Python: physics + onboard controller for many vehicles.

`Fleet` runs modes, failsafes, MAVLink state and battery for every vehicle in Python and is
capped at MAVLink's 250 system ids. A benchmark that flies thousands of independent vehicles
(every round of a scene, every method side by side) needs only what turns offboard setpoints
into motion: `QuadrotorDynamics` (RK4, eq 3) and `CascadedController` (PX4 cascade) with the
same `Gains` built from the same parameters. `BatchPlant` is exactly that loop of `Fleet.step`
for vehicles that are armed, airborne and in OFFBOARD: the position loop runs at the start of
every frame, the controller and RK4 at every physics step. No wind, no disturbance, no ground
(Fleet has them); collisions are the caller's business (benchmarks check them themselves).

Same setpoints give the same states as `Fleet` (tests/test_batch_plant.py shows it to 1e-9 m).
`physics_hz` may be set below Fleet's 250 Hz floor for speed; that test also bounds the
trajectory difference it causes.

Two backends compute the same thing, as for Fleet: "numpy" calls `CascadedController.compute` and
`QuadrotorDynamics.rk4_step` (the reference, hundreds of small array calls per physics step) and
"numba" (the default) runs autopilot_sim.compiled_plant, a compiled transcription of both that
advances every vehicle through a whole frame in one call, on the same state and controller
arrays, so `keep()` and switching between `step()` and `run_frame()` work for both.
They agree to round-off (~1e-14 m). The mixer's yaw-room test carries a 1 nN tolerance
(controller.MIXER_TOL_N) because with roll/pitch saturated along a diagonal its two sides are
equal to the last bit; a closed loop (a controller reading the plant) can still amplify round-off
elsewhere, so long benchmark runs of the two backends agree statistically, not bit for bit.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from .compiled_plant import BACKENDS, CompiledPlant
from .controller import MOTORS_FLYING, CascadedController, Gains, Setpoints
from .errors import SimError
from .fleet import _gains_from_params
from .params import ParamStore
from .physics import GRAVITY_MPS2, Airframe, FleetState, QuadrotorDynamics


class BatchPlant:
    """N independent quadrotors flying offboard setpoints given in world NED metres."""

    def __init__(self, n: int, airframe: Airframe | None = None, params: Mapping[str, float] | None = None,
                 physics_hz: float = 250.0, frame_hz: float = 50.0, backend: str = "numba") -> None:
        if backend not in BACKENDS:
            raise SimError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
        if n < 1:
            raise SimError(f"a batch plant needs at least one vehicle, got {n}")
        if not (physics_hz > 0 and frame_hz > 0 and physics_hz >= frame_hz):
            raise SimError(f"need physics_hz >= frame_hz > 0, got {physics_hz} and {frame_hz}")
        self.count = n
        self.airframe = airframe or Airframe()
        store = ParamStore(dict(params or {}))
        # One parameter set for every vehicle; _gains_from_params makes the per-vehicle arrays.
        self.gains = _gains_from_params([store] * n)
        self.dt_s = 1.0 / physics_hz
        self.steps_per_frame = max(1, int(round(physics_hz / frame_hz)))
        self.frame_dt_s = self.steps_per_frame * self.dt_s
        self.dynamics = QuadrotorDynamics(self.airframe)
        self.controller = CascadedController(self.airframe, n)
        self.setpoints = Setpoints.idle(n)
        self.setpoints.motors[:] = MOTORS_FLYING
        self.setpoints.smooth[:] = False  # OFFBOARD: no trajectory generator, as Fleet's flight task
        self.state = FleetState.at_rest(np.zeros((n, 3)))
        self.accel_ned_mps2 = np.zeros((n, 3))
        self.time_s = 0.0
        self._step_count = 0
        self.backend = backend
        self._compiled = (CompiledPlant(self.airframe, self.dynamics.mixer, self.controller.mixer_inv)
                          if backend == "numba" else None)

    def start_airborne(self, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray | None = None,
                       yaw_rad: np.ndarray | None = None) -> None:
        """Every vehicle in the air at pos (and vel), level, rotors at hover thrust, holding
        that state: Fleet.start_airborne's initial condition."""
        pos = self._rows(pos_ned_m, "pos_ned_m")
        vel = np.zeros_like(pos) if vel_ned_mps is None else self._rows(vel_ned_mps, "vel_ned_mps")
        self.state = FleetState.at_rest(pos, yaw_rad)
        self.state.vel_ned_mps[:] = vel
        self.state.rotor_thrust_n[:] = self.airframe.mass_kg * GRAVITY_MPS2 / 4
        self.controller.needs_reset[:] = True
        self.set_targets(pos, vel)

    def _rows(self, a: np.ndarray, name: str) -> np.ndarray:
        arr = np.asarray(a, dtype=float)
        if arr.shape != (self.count, 3):
            raise SimError(f"{name} must be ({self.count}, 3), got {arr.shape}")
        return arr

    def set_targets(self, pos_ned_m: np.ndarray | None = None, vel_ned_mps: np.ndarray | None = None,
                    acc_ned_mps2: np.ndarray | None = None, yaw_rad: np.ndarray | float | None = None) -> None:
        """Offboard setpoints for every vehicle (NaN or None: not commanded, as a type_mask)."""
        sp = self.setpoints
        for dst, src, name in ((sp.pos_ned_m, pos_ned_m, "pos_ned_m"), (sp.vel_ned_mps, vel_ned_mps, "vel_ned_mps"),
                               (sp.acc_ned_mps2, acc_ned_mps2, "acc_ned_mps2")):
            dst[:] = np.nan if src is None else self._rows(src, name)
        sp.yaw_rad[:] = np.nan if yaw_rad is None else np.broadcast_to(np.asarray(yaw_rad, dtype=float), (self.count,))

    def keep(self, mask: np.ndarray) -> None:
        """Drop the vehicles where mask is False (landed, crashed): the rest fly on unchanged."""
        keep = np.asarray(mask, dtype=bool)
        if keep.shape != (self.count,):
            raise SimError(f"mask must be ({self.count},), got {keep.shape}")
        st, ctl, sp, g = self.state, self.controller, self.setpoints, self.gains
        for obj, names in ((st, ("pos_ned_m", "vel_ned_mps", "quat_wxyz", "rate_frd_radps", "rotor_thrust_n")),
                           (ctl, ("vel_smooth", "acc_smooth", "vel_integral", "yaw_hold", "needs_reset", "acc_cmd",
                                  "collective_n", "_vel_des", "_acc_sp", "_yawrate_sp", "_kp", "_ki")),
                           (sp, tuple(Setpoints.__dataclass_fields__)),
                           (g, tuple(f for f in Gains.__dataclass_fields__ if f != "rate_bandwidth"))):
            for name in names:
                value = getattr(obj, name, None)
                if value is not None:
                    setattr(obj, name, value[keep])
        self.accel_ned_mps2 = self.accel_ned_mps2[keep]
        self.count = int(keep.sum())

    def step(self) -> None:
        """One physics step; the position loop runs at frame starts, as in Fleet.step."""
        if self.backend == "numba":
            self._advance(1)
            return
        frame_start = self._step_count % self.steps_per_frame == 0
        thrust_cmd = self.controller.compute(self.state, self.setpoints, self.gains, self.dt_s, outer=frame_start)
        self.accel_ned_mps2 = self.dynamics.rk4_step(self.state, thrust_cmd, self.dt_s, 0.0, 0.0)
        self.time_s += self.dt_s
        self._step_count += 1

    def run_frame(self) -> None:
        """The physics steps of one frame (setpoints held)."""
        if self.backend == "numba":
            self._advance(self.steps_per_frame)
            return
        for _ in range(self.steps_per_frame):
            self.step()

    def _advance(self, steps: int) -> None:
        """`steps` physics steps in one kernel call, the position loop where the numpy path runs it."""
        n = self.count
        outer_at = (self._step_count + np.arange(steps)) % self.steps_per_frame == 0
        no_ground = np.full(n, np.inf)  # BatchPlant flies in the air only
        self.accel_ned_mps2, _ = self._compiled.advance(
            self.state, self.controller, self.setpoints, self.gains, self.dt_s, outer_at, np.zeros((n, 3)),
            np.zeros((steps, n, 3)), no_ground, np.zeros(n, dtype=bool))
        for _ in range(steps):  # the same float sum as the numpy path's one addition per step
            self.time_s += self.dt_s
        self._step_count += steps
