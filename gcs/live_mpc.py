"""The event-triggered DCBF-MPC (gcs.control.mpc) driven by the live loop's clock.

The loop ticks at its own rate (20 Hz by default); the MPC plans in steps of MpcConfig.dt_s
(0.2 s) over its horizon. Planning runs beside the loop, by default in a planner process of its
own, so a slow solve never holds a tick: every dt_s the loop hands the planner the fleet's state
and goes on flying the plans it has. The planner checks every UAV's trigger (eq 37-38), re-solves
the fired UAVs and sends back each UAV's inputs from that step on. The loop flies each plan
exactly (the double integrator under its piecewise-constant inputs), so every tick's setpoint is
the plan's own state at that instant: position, velocity and the input as acceleration
feed-forward.

The reference each plan tracks is the formation law's chain, continued at its velocity over
the horizon: consensus says where the formation wants each UAV, the MPC gets it there clear of
the others, the map and the intruders.

A UAV flies the safety filter instead, and the loop counts a fallback, when its plan failed (the
MPC gave it a braking plan), when no plan has arrived yet, or when its plan is older than
MAX_UNCHECKED_STEPS steps since the planner last checked it (the planner fell behind).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import time
from dataclasses import dataclass, field
from multiprocessing.connection import Connection

import numpy as np

from .control.barrier import Obstacles
from .control.consensus import Limits
from .control.mpc import EventTrigger, EventTriggeredMpc, MpcConfig, StallDetour
from .errors import GcsError

log = logging.getLogger(__name__)

MPC_DT_S = 0.2
MPC_HORIZON = 10
# A real vehicle trails its setpoints by a few tenths of a metre (its position loop, the link's
# latency, wind): the bench's 0.3 m / 0.5 m/s would re-plan every UAV at every step.
LIVE_POS_TOL_M = 1.0
LIVE_VEL_TOL_MPS = 1.0
# The planner re-checks every plan at every step; a plan whose last check is older than half the
# horizon (when the trigger would have replaced it anyway) no longer describes the fleet around it.
MAX_UNCHECKED_STEPS = MPC_HORIZON // 2
# Plans accelerate at most this share of the airframe's limit: the rest is the position loop's
# headroom to correct its tracking error (a plan at the limit cannot be followed, only trailed).
PLAN_ACC_SHARE = 0.6
PLANNER_START_S = 30.0  # the planner process imports numpy/scipy/osqp before it answers


@dataclass(frozen=True)
class PlanRequest:
    t_s: float  # vehicle time of the state
    pos_m: np.ndarray  # (n, 2)
    vel_mps: np.ndarray
    ref_m: np.ndarray  # (n, H+1, 2) what each plan tracks
    radius_m: float
    obstacles: Obstacles | None
    active: np.ndarray  # (n,) bool: vehicles still in the formation


@dataclass(frozen=True)
class PlanReply:
    t_s: float  # vehicle time of the state the plans start from
    start_pos_m: np.ndarray  # (n, 2) plan state at t_s
    start_vel_mps: np.ndarray
    u_ahead_mps2: np.ndarray  # (n, H, 2) inputs from t_s on
    fired: np.ndarray  # (n,) bool: re-solved at this step
    failed: np.ndarray  # (n,) bool: no optimised plan (braking)
    uav_solves: int
    solve_wall_s: float
    error: str | None = None


def plan_step(controller: EventTriggeredMpc, req: PlanRequest) -> PlanReply:
    """One MPC step for the whole formation (runs in the planner)."""
    solves0 = controller.uav_solve_count
    wall0 = time.perf_counter()
    step = controller.step(req.pos_m, req.vel_mps, req.ref_m[:, -1], req.radius_m, obstacles=req.obstacles,
                           ref_pos_m=req.ref_m, active=req.active)
    return PlanReply(req.t_s, step.ref_pos_m, step.ref_vel_mps, step.u_ahead_mps2, step.fired, step.fallback,
                     controller.uav_solve_count - solves0, time.perf_counter() - wall0)


def plan_state_at(pos_m: np.ndarray, vel_mps: np.ndarray, u_mps2: np.ndarray, dt_s: float,
                  tau_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(position, velocity, input) tau_s into plans that start at (pos, vel) with inputs u (n, H, d)
    held dt_s each, exactly; past the horizon the last state coasts."""
    hor = u_mps2.shape[1]
    tau = min(max(tau_s, 0.0), hor * dt_s)
    whole = min(int(np.floor(tau / dt_s + 1e-9)), hor)  # a whole step is whole despite round-off
    p, v = pos_m.copy(), vel_mps.copy()
    for k in range(whole):
        p += v * dt_s + 0.5 * u_mps2[:, k] * dt_s * dt_s
        v += u_mps2[:, k] * dt_s
    if whole >= hor:
        return p, v, np.zeros_like(p)
    u = u_mps2[:, whole]
    r = max(tau - whole * dt_s, 0.0)
    return p + v * r + 0.5 * u * r * r, v + u * r, u.copy()


def live_controller(config: MpcConfig, n: int) -> EventTriggeredMpc:
    trigger = EventTrigger(dt_s=config.dt_s, pair_margin_m=config.pair_margin_m,
                           min_remaining_steps=max(1, config.horizon // 2), pos_tol_m=LIVE_POS_TOL_M,
                           vel_tol_mps=LIVE_VEL_TOL_MPS)
    # A UAV held still behind a cylinder square on its formation's path turns right (StallDetour).
    return EventTriggeredMpc(config, n, trigger=trigger, stall_detour=StallDetour())


def _serve(conn: Connection, config: MpcConfig, n: int) -> None:
    """The planner process: one EventTriggeredMpc, answering each request in turn."""
    controller = live_controller(config, n)
    if config.qp_backend == "ipm":  # load the compiled solver now, not in the first step
        from .control.mpc_ipm import warm_up

        warm_up()
    conn.send("ready")
    while True:
        try:
            req = conn.recv()
        except EOFError:
            return
        if req is None:
            return
        try:
            conn.send(plan_step(controller, req))
        except Exception as exc:  # noqa: BLE001 - a failed step must reach the loop as "fly the filter"
            z = np.zeros((n, config.horizon, 2))
            conn.send(PlanReply(req.t_s, req.pos_m, req.vel_mps, z, np.zeros(n, bool), np.ones(n, bool), 0, 0.0,
                                error=f"{type(exc).__name__}: {exc}"))


class _InlinePlanner:
    """Plans in the loop's own thread: deterministic and easy to profile, but a slow solve holds the tick."""

    def __init__(self, config: MpcConfig, n: int):
        self.controller = live_controller(config, n)
        self._reply: PlanReply | None = None

    def submit(self, req: PlanRequest) -> None:
        self._reply = plan_step(self.controller, req)

    def poll(self) -> PlanReply | None:
        reply, self._reply = self._reply, None
        return reply

    def close(self) -> None:
        pass


class _ProcessPlanner:
    """Plans in a process of its own (spawned: no state of the loop's process is inherited)."""

    def __init__(self, config: MpcConfig, n: int):
        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, config, n), daemon=True, name="uavcluster-mpc")
        self._proc.start()
        child.close()
        try:
            ready = self._conn.poll(PLANNER_START_S) and self._conn.recv() == "ready"
        except (EOFError, OSError):
            ready = False
        if not ready:
            self.close()
            raise GcsError(f"the MPC planner process did not start (exit code {self._proc.exitcode})")

    def submit(self, req: PlanRequest) -> None:
        self._conn.send(req)

    def poll(self) -> PlanReply | None:
        if not self._proc.is_alive():
            raise GcsError(f"the MPC planner process died (exit code {self._proc.exitcode})")
        latest = None
        while self._conn.poll():
            latest = self._conn.recv()
        return latest

    def close(self) -> None:
        with contextlib.suppress(BrokenPipeError, OSError):
            self._conn.send(None)
        self._proc.join(2.0)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(2.0)
        self._conn.close()


@dataclass
class MpcTick:
    """Setpoints for this tick; `planned` marks the UAVs flying their plan (the rest fall back)."""

    planned: np.ndarray  # (n,) bool
    pos_m: np.ndarray  # (n, 2) plan state now
    vel_mps: np.ndarray
    acc_mps2: np.ndarray


@dataclass
class MpcRecord:
    uav_solves: int = 0  # UAV plans solved
    steps: int = 0  # MPC steps answered
    errors: int = 0  # steps the planner failed outright
    solve_wall_s: list[float] = field(default_factory=list)  # per step
    plan_age_ms: list[float] = field(default_factory=list)  # per UAV flying a plan, per tick


class LiveMpc:
    """The MPC of the n UAVs of a formation (2-D, fleet frame), fed by the live loop."""

    def __init__(self, n: int, limits: Limits, record: MpcRecord | None = None, in_process: bool = False,
                 config: MpcConfig | None = None):
        """record: where solves and plan ages accumulate (kept across re-builds of the loop);
        in_process: plan in the loop's thread instead of a planner process."""
        self.config = config or MpcConfig(dt_s=MPC_DT_S, horizon=MPC_HORIZON,
                                          a_max_mps2=PLAN_ACC_SHARE * limits.horizontal_acc_max_mps2,
                                          v_max_mps=limits.speed_max_mps)
        self.n = n
        self.record = record if record is not None else MpcRecord()
        self._planner = _InlinePlanner(self.config, n) if in_process else _ProcessPlanner(self.config, n)
        self._pending = False
        self._asked_t: float | None = None  # vehicle time of the last request
        self._plan: PlanReply | None = None
        self._born = np.full(n, np.nan)  # vehicle time of the state each UAV's current plan was made from

    def close(self) -> None:
        self._planner.close()

    def reference(self, chain_pos_m: np.ndarray, chain_vel_mps: np.ndarray) -> np.ndarray:
        """(n, H+1, 2): the chain continued at its velocity, one point per MPC step."""
        ks = np.arange(self.config.horizon + 1) * self.config.dt_s
        return chain_pos_m[:, None, :] + chain_vel_mps[:, None, :] * ks[None, :, None]

    def tick(self, t_s: float, pos_m: np.ndarray, vel_mps: np.ndarray, chain_pos_m: np.ndarray,
             chain_vel_mps: np.ndarray, radius_m: float, obstacles: Obstacles | None,
             active: np.ndarray | None = None) -> MpcTick:
        """t_s: vehicle seconds since the flight started; arrays (n, 2) in the fleet frame; active:
        which vehicles are still in the formation (default all)."""
        active = np.ones(self.n, dtype=bool) if active is None else np.asarray(active, dtype=bool)
        dt = self.config.dt_s
        reply = self._planner.poll() if self._pending else None
        if reply is not None:
            self._pending = False
            self._adopt(reply)
        due = self._next_step_time(t_s)
        if due is not None:
            # The planner advances its plans one step per request, so requests describe the fleet
            # at whole steps: the state is taken back to the step's time (less than a tick).
            back = t_s - due
            self._planner.submit(PlanRequest(due, pos_m - vel_mps * back, vel_mps.copy(),
                                             self.reference(chain_pos_m - chain_vel_mps * back, chain_vel_mps),
                                             radius_m, obstacles, active.copy()))
            self._pending, self._asked_t = True, due
            reply = self._planner.poll()  # the in-process planner has answered already
            if reply is not None:
                self._pending = False
                self._adopt(reply)
        if self._plan is None:
            z = np.zeros((self.n, 2))
            return MpcTick(np.zeros(self.n, dtype=bool), z, z.copy(), z.copy())
        plan = self._plan
        tau = t_s - plan.t_s
        pos, vel, acc = plan_state_at(plan.start_pos_m, plan.start_vel_mps, plan.u_ahead_mps2, dt, tau)
        planned = ~plan.failed & active & (tau <= MAX_UNCHECKED_STEPS * dt + 1e-9)
        self.record.plan_age_ms.extend(((t_s - self._born[planned]) * 1e3).tolist())
        return MpcTick(planned, pos, vel, acc)

    def _next_step_time(self, t_s: float) -> float | None:
        """The vehicle time of the MPC step to request now, None while one is pending or not due."""
        if self._pending:
            return None
        if self._asked_t is None:
            return t_s
        due = self._asked_t + self.config.dt_s
        if t_s < due - 1e-9:
            return None
        # More than a step late (the planner was slow): start counting steps from now.
        return due if t_s - due < self.config.dt_s else t_s

    def _adopt(self, reply: PlanReply) -> None:
        if reply.error is not None:
            self.record.errors += 1
            log.warning("MPC step failed, the formation flies the safety filter: %s", reply.error)
        self._plan = reply
        self._born[reply.fired & ~reply.failed] = reply.t_s
        self.record.steps += 1
        self.record.uav_solves += reply.uav_solves
        self.record.solve_wall_s.append(reply.solve_wall_s)
