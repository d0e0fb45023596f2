"""The plant both `Fleet` and `BatchPlant` fly: autopilot_sim.batch_kernel called on their arrays.

`CompiledPlant.advance` runs a run of physics steps (controller, RK4, ground contact) in one
compiled call on the caller's `FleetState`, `CascadedController` state, `Setpoints` and `Gains`.
`CascadedController.compute`, `QuadrotorDynamics.rk4_step` and `.apply_ground` are the reference
implementation of the same arithmetic: `backend="numpy"` of Fleet and BatchPlant flies them, and
tests/test_batch_plant.py holds the two backends to round-off of each other.

Importing this module costs nothing; constructing a `CompiledPlant` imports numba and loads the
kernel from numba's on-disk cache (about a second), or compiles it when the cache is missing or
stale (tens of seconds on a loaded machine: `make` does that once, see `warm_up`).
"""

from __future__ import annotations

import functools
import logging
import time
from types import ModuleType

import numpy as np

from .controller import CascadedController, Gains, Setpoints
from .errors import SimError
from .physics import Airframe, FleetState

BACKENDS = ("numba", "numpy")  # numba: the compiled kernel; numpy: the reference it is tested against
SLOW_START_S = 3.0  # a first call slower than this compiled the kernel: say so, once

log = logging.getLogger("autopilot_sim")


class CompiledPlant:
    """The compiled controller + physics + ground contact for vehicles of one airframe."""

    def __init__(self, airframe: Airframe, mixer: np.ndarray, mixer_inv: np.ndarray) -> None:
        kernel = _batch_kernel()
        self._kernel = kernel
        self._constants = kernel.kernel_constants(airframe)
        self._mixers = (np.ascontiguousarray(mixer), np.ascontiguousarray(mixer_inv))

    def advance(self, state: FleetState, ctl: CascadedController, sp: Setpoints, g: Gains, dt_s: float,
                outer_at: np.ndarray, wind_ned_mps: np.ndarray, external_accel: np.ndarray,
                ground_down_m: np.ndarray, on_ground: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """len(outer_at) physics steps of dt_s; the position loop runs where outer_at is True.

        wind (N,3) holds for all steps, external_accel is (steps,N,3), on_ground (N,) bool is
        updated in place. Returns the last step's mean acceleration (N,3) and each step's
        collective thrust (steps,N); controller.collective_n becomes the last step's.
        """
        kernel, n = self._kernel, state.count
        if sp.motors.dtype != np.int8 or g.rate_bandwidth.shape != (3,):
            raise SimError("the numba backend needs int8 motor codes and one (3,) rate_bandwidth for all vehicles")
        outer_at = np.array(outer_at, dtype=bool)
        if ctl._vel_des is None:  # compute() runs its position loop when it has none yet
            outer_at[0] = True
            for name in ("_vel_des", "_acc_sp", "_kp", "_ki"):
                setattr(ctl, name, np.zeros((n, 3)))
            ctl._yawrate_sp = np.zeros(n)
        # The numpy path leaves new state arrays after every step, so a caller's reference to an
        # old one is a snapshot; copying before updating in place keeps that.
        for name in kernel.STATE_FIELDS:
            setattr(state, name, np.array(getattr(state, name), dtype=float, order="C"))
        accel = np.empty((n, 3))
        collective_at = np.empty((len(outer_at), n))
        inputs = (np.ascontiguousarray(wind_ned_mps, dtype=float), np.ascontiguousarray(external_accel, dtype=float),
                  np.ascontiguousarray(ground_down_m, dtype=float))
        if on_ground.dtype != np.bool_ or not on_ground.flags.c_contiguous:
            raise SimError("on_ground must be a contiguous bool array (the kernel updates it in place)")
        kernel.advance_plant(outer_at, dt_s, *(getattr(state, f) for f in kernel.STATE_FIELDS), accel,
                             *inputs, on_ground, collective_at,
                             *_contiguous(ctl, kernel.CONTROLLER_FIELDS), *_contiguous(sp, kernel.SETPOINT_FIELDS),
                             *_contiguous(g, kernel.GAIN_FIELDS), *self._mixers, self._constants)
        ctl.collective_n = collective_at[-1]
        return accel, collective_at


@functools.cache
def warm_up() -> float:
    """Load (or compile and cache) the kernel by flying one vehicle one step, once per process;
    returns the seconds that took. `make` calls it after installing, so the first emulator start
    does not compile, and every Fleet before its first step, so no frame of a running clock does."""
    from .controller import MOTORS_FLYING
    from .physics import QuadrotorDynamics

    t0 = time.perf_counter()
    airframe = Airframe()
    ctl = CascadedController(airframe, 1)
    plant = CompiledPlant(airframe, QuadrotorDynamics(airframe).mixer, ctl.mixer_inv)
    sp = Setpoints.idle(1)
    sp.motors[:] = MOTORS_FLYING
    gains = _default_gains()
    plant.advance(FleetState.at_rest(np.array([[0.0, 0.0, -10.0]])), ctl, sp, gains, 0.004, np.ones(1, dtype=bool),
                  np.zeros((1, 3)), np.zeros((1, 1, 3)), np.zeros(1), np.zeros(1, dtype=bool))
    spent = time.perf_counter() - t0
    if spent > SLOW_START_S:
        log.warning("compiled the flight kernel in %.1f s (numba caches it: later starts load it in about 1 s)",
                    spent)
    return spent


def _default_gains() -> Gains:
    from .fleet import _gains_from_params
    from .params import ParamStore

    return _gains_from_params([ParamStore({})])


def _batch_kernel() -> ModuleType:
    """autopilot_sim.batch_kernel, imported on first use: numba's import and the kernel's (cached)
    compilation cost only the numba backend's users."""
    from . import batch_kernel

    return batch_kernel


def _contiguous(obj: object, names: tuple[str, ...]) -> list[np.ndarray]:
    """obj's arrays by name, each made C-contiguous in place if it is not (the kernel writes into
    them and is compiled for contiguous layouts; bool and int8 arrays keep their dtype)."""
    out = []
    for name in names:
        arr = getattr(obj, name)
        if not (isinstance(arr, np.ndarray) and arr.flags.c_contiguous):
            arr = np.ascontiguousarray(arr)
            setattr(obj, name, arr)
        out.append(arr)
    return out
