"""EventTriggeredMpc: the cluster controller of the event-triggered DCBF-MPC (eq 35-38)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .barrier import FloatArray, IntArray, Obstacles
from .errors import ControlError
from .geometry import close_pairs
from .mpc_model import MpcConfig, MpcResult, Traffic, reach_m
from .mpc_planner import DcbfMpc
from .mpc_solver import QpObserver
from .mpc_trigger import TRIGGER_REASONS, EventTrigger, trigger_batch
from .safety import BoolArray

# A reference given per UAV: an (n, H+1, d) array, or a function of the UAV indices re-planned
# this wave that returns theirs (len(idx), H+1, d): a costly reference is then built only for the
# few UAVs whose trigger fired.
Reference = FloatArray | Callable[[IntArray], FloatArray]


@dataclass(frozen=True)
class StallDetour:
    """Breaks the DCBF-MPC's deadlocks: a UAV held still short of its goal (head-on against
    another UAV, or square in front of a cylinder: the barriers balance the pull of the reference
    exactly, so an exact QP solver keeps it there for good) turns its reference to the right for
    a while, and the pair, or the UAV and the cylinder, come apart the same way (every UAV turns
    right). Right is a positive rotation from the first horizontal axis towards the second (from
    north towards east)."""

    speed_mps: float = 0.25  # slower than this ...
    distance_m: float = 1.0  # ... while farther than this from its goal ...
    steps: int = 5  # ... for this many steps in a row: stalled
    detour_steps: int = 10  # its reference then turns by angle_rad for this many steps
    angle_rad: float = float(np.pi / 3)

    def __post_init__(self) -> None:
        if self.speed_mps <= 0 or self.distance_m < 0 or self.steps < 1 or self.detour_steps < 1:
            raise ControlError("need speed_mps > 0, distance_m >= 0, steps >= 1 and detour_steps >= 1")
        if not 0 < abs(self.angle_rad) < np.pi:
            raise ControlError("need 0 < |angle_rad| < pi")

    def turn(self, about: FloatArray, points: FloatArray) -> FloatArray:
        """points (n, ..., d) turned by angle_rad about (n, d) in the horizontal plane."""
        c, s = np.cos(self.angle_rad), np.sin(self.angle_rad)
        centre = about.reshape(about.shape[0], *([1] * (points.ndim - 2)), about.shape[1])
        rel = points - centre
        out = points.copy()
        out[..., 0] = centre[..., 0] + c * rel[..., 0] - s * rel[..., 1]
        out[..., 1] = centre[..., 1] + s * rel[..., 0] + c * rel[..., 1]
        return out


@dataclass(frozen=True)
class ControlStep:
    u_mps2: FloatArray  # (n, d) inputs to apply now
    fired: BoolArray  # (n,) which UAVs' triggers fired
    reasons: tuple[tuple[str, ...], ...]
    results: tuple[MpcResult, ...]  # MPC solves of this step (one per priority wave)
    ref_pos_m: FloatArray | None = None  # (n, d) plan state the input starts from (a setpoint to track)
    ref_vel_mps: FloatArray | None = None
    fallback: BoolArray | None = None  # (n,) active UAVs without an optimised plan: braking this step
    u_ahead_mps2: FloatArray | None = None  # (n, H, d) the plan's inputs from this step on, 0 past its end


class EventTriggeredMpc:
    """Cluster controller: checks every UAV's trigger, re-solves the fired ones, plays cached
    plans otherwise.

    Cooperative priority (the GCS is central): fired UAVs are solved in waves by index. A fired
    UAV waits for every fired lower-index UAV that could meet it within a horizon, and then plans
    against their FRESH plans (and everybody else's published plans); so of any two UAVs the
    higher-index one always sees the other's current plan and no two fresh plans are made
    against each other's stale ones. Fired UAVs without such a conflict share a wave, so all
    rounds of a benchmark (laid out far apart) and non-interacting UAVs are solved in one
    block-diagonal QP per wave. A UAV whose plan still conflicts with a lower-index
    UAV's after the waves re-solves once more in the same step (max_waves bounds the calls).

    Re-plans start from the measured state. With continuous_replan a UAV that still tracks its
    cached plan (no 'state_deviation') re-plans from the plan's state at this step instead, so
    the setpoint stream stays continuous and the vehicle's position loop keeps correcting its
    tracking lag. Measured on 240 tuning rounds of bench avoidance (seed 2): re-solving every step
    from the measured state hands the lag to each new plan (CSR 0.8875, CCR 0.1125), from the
    plan's state it does far better (0.9792 / 0.0208); the event-triggered controller, which
    re-plans rarely and mostly when something changed, did better from the measured state
    (1.0 / 0 against 0.9833 / 0.0042, with 22 % more solves), hence the default.

    solve_count counts MPC solves (QP batches); uav_solve_count the UAV plans they produced.
    Everything per UAV is an array; `active` leaves UAVs out (landed, retired): they are neither
    checked, solved nor published. `observer` sees every QP solved (see DcbfMpc)."""

    def __init__(self, config: MpcConfig, n_uav: int, trigger: EventTrigger | None = None,
                 max_waves: int = 8, continuous_replan: bool = False, observer: QpObserver | None = None,
                 stall_detour: StallDetour | None = None) -> None:
        if n_uav < 1 or max_waves < 1:
            raise ControlError("n_uav and max_waves must be >= 1")
        self.config, self.n_uav, self.max_waves = config, n_uav, max_waves
        self.continuous_replan = continuous_replan
        self.trigger = trigger or EventTrigger(dt_s=config.dt_s, pair_margin_m=config.pair_margin_m,
                                               min_remaining_steps=max(1, config.horizon // 2))
        if abs(self.trigger.dt_s - config.dt_s) > 1e-12:
            raise ControlError("trigger and MPC must use the same dt_s")
        self.mpc = DcbfMpc(config, observer)
        self._has_plan = np.zeros(n_uav, dtype=bool)
        self._plan_pos: FloatArray | None = None
        self._plan_vel: FloatArray | None = None
        self._plan_u: FloatArray | None = None
        self._dual: FloatArray | None = None
        self._offset = np.zeros(n_uav, dtype=np.int64)
        self._u_last: FloatArray | None = None
        self.trigger_counts: Counter[str] = Counter()
        self.uav_solve_count = 0
        self.steps = 0
        self.fallback_count = 0
        self.slack_plans = 0  # plans that had to relax a D-CBF row (s > 1 cm)
        self.stall_detour = stall_detour  # None: no deadlock breaking
        self._slow_steps = np.zeros(n_uav, dtype=np.int64)
        self._detour_left = np.zeros(n_uav, dtype=np.int64)

    @property
    def solve_count(self) -> int:
        return self.mpc.solve_count

    def _published(self, pos: FloatArray, vel: FloatArray) -> FloatArray:
        """(n, H+1, d): the rest of each plan from its current step, continued at the plan's final
        velocity past its end; constant velocity for a UAV without a plan."""
        hor, dt = self.config.horizon, self.config.dt_s
        ks = np.arange(hor + 1)
        out = pos[:, None] + ks[None, :, None] * dt * vel[:, None]
        has = np.flatnonzero(self._has_plan)
        if has.size:
            assert self._plan_pos is not None and self._plan_vel is not None
            idx = np.clip(self._offset[has], 0, hor)[:, None] + ks[None, :]
            inside = np.minimum(idx, hor)
            tail = self._plan_pos[has[:, None], inside]
            extra = np.maximum(idx - hor, 0)[..., None] * dt * self._plan_vel[has, hor][:, None]
            out[has] = tail + extra
        return out

    def _shifted_u(self, idx: IntArray, d: int) -> FloatArray:
        """(len(idx), H, d) the cached inputs from each plan's current step on, zero past its end."""
        hor = self.config.horizon
        out = np.zeros((idx.size, hor, d))
        if self._plan_u is None:
            return out
        has = self._has_plan[idx]
        k = np.clip(self._offset[idx], 0, hor)[:, None] + np.arange(hor)[None]
        tail = self._plan_u[idx[:, None], np.minimum(k, hor - 1)]
        out[has] = np.where((k < hor)[..., None], tail, 0.0)[has]
        return out

    def _candidates(self, pos: FloatArray, vel: FloatArray, rad: FloatArray,
                    act: IntArray) -> tuple[IntArray, IntArray]:
        """UAV pairs (both orders, among `act`) that could meet within a horizon."""
        if act.size < 2:
            z = np.zeros(0, dtype=np.int64)
            return z, z
        reach = reach_m(self.config, vel[act], pos.shape[1])
        radius = 2.0 * float(reach.max()) + 2.0 * float(rad[act].max()) + self.config.pair_margin_m + 1e-9
        pairs = close_pairs(pos[act], radius)
        i, j = act[pairs[:, 0]], act[pairs[:, 1]]
        return np.concatenate([i, j]), np.concatenate([j, i])

    def _solve(self, idx: IntArray, act: IntArray, pos: FloatArray, vel: FloatArray, goal: FloatArray,
               rad: FloatArray, obstacles: Obstacles | None, ref_pos_m: Reference | None,
               start: tuple[FloatArray, FloatArray]) -> MpcResult:
        assert self._u_last is not None
        hor, n, d = self.config.horizon, pos.shape[0], pos.shape[1]
        pub = self._published(pos, vel)
        where = np.full(n, -1, dtype=np.int64)
        where[idx] = np.arange(idx.size)
        if ref_pos_m is None:
            ref = None
        elif callable(ref_pos_m):
            ref = np.asarray(ref_pos_m(idx), dtype=float)
        else:
            ref = np.asarray(ref_pos_m, dtype=float)[idx]
        warm = None if self._dual is None else self._dual[idx]
        start_pos, start_vel = start
        goal_idx = goal[idx]
        turning = np.flatnonzero(self._detour_left[idx] > 0)
        if turning.size and self.stall_detour is not None:
            about = start_pos[idx[turning]]
            if ref is None:  # the carrot runs straight at the goal: turn the goal
                goal_idx = goal_idx.copy()
                goal_idx[turning] = self.stall_detour.turn(about, goal_idx[turning][:, None])[:, 0]
            else:
                ref = ref.copy()
                ref[turning] = self.stall_detour.turn(about, ref[turning])
        res = self.mpc.solve(start_pos[idx], start_vel[idx], goal_idx, rad[idx], obstacles=obstacles,
                             traffic=Traffic(pub[act], rad[act], where[act]), u_prev_mps2=self._u_last[idx],
                             ref_pos_m=ref, guess_pos_m=pub[idx], guess_u_mps2=self._shifted_u(idx, d),
                             warm_dual=warm)
        self.uav_solve_count += idx.size
        self.fallback_count += int(res.fallback.sum())
        self.slack_plans += int((res.slack_max_m > 0.01).sum())
        if self._plan_pos is None:
            self._plan_pos, self._plan_vel = np.zeros((n, hor + 1, d)), np.zeros((n, hor + 1, d))
            self._plan_u = np.zeros((n, hor, d))
        if res.dual is not None:
            if self._dual is None or self._dual.shape[1] != res.dual.shape[1]:
                self._dual = np.zeros((n, res.dual.shape[1]))
            self._dual[idx] = res.dual
        assert self._plan_vel is not None and self._plan_u is not None
        self._plan_pos[idx], self._plan_vel[idx], self._plan_u[idx] = res.pos_m, res.vel_mps, res.u_mps2
        self._has_plan[idx] = True
        # A braking plan is played for this step but not cached: the UAV re-solves next tick.
        self._offset[idx] = np.where(res.fallback, -1, 0)
        return res

    def _start_states(self, pos: FloatArray, vel: FloatArray, deviated: BoolArray) -> tuple[FloatArray, FloatArray]:
        """Initial states of this step's re-plans: the cached plan's state now for UAVs that
        track it (see continuous_replan), the measured state for the others."""
        start_pos, start_vel = pos.copy(), vel.copy()
        if not self.continuous_replan or self._plan_pos is None or self._plan_vel is None:
            return start_pos, start_vel
        hor = self.config.horizon
        keep = np.flatnonzero(self._has_plan & ~deviated & (self._offset >= 0) & (self._offset <= hor))
        start_pos[keep] = self._plan_pos[keep, self._offset[keep]]
        start_vel[keep] = self._plan_vel[keep, self._offset[keep]]
        return start_pos, start_vel

    def _stalls(self, pos: FloatArray, vel: FloatArray, goal: FloatArray, on: BoolArray) -> BoolArray:
        """(n,) UAVs that start a detour now (see StallDetour); counts the slow steps of the rest."""
        rule = self.stall_detour
        if rule is None:
            return np.zeros(pos.shape[0], dtype=bool)
        slow = (on & (self._detour_left == 0) & (np.linalg.norm(vel, axis=1) < rule.speed_mps)
                & (np.linalg.norm(goal - pos, axis=1) > rule.distance_m))
        self._slow_steps = np.where(slow, self._slow_steps + 1, 0)
        start = self._slow_steps >= rule.steps
        self._slow_steps[start] = 0
        self._detour_left[start] = rule.detour_steps + 1  # this step's plan included
        return start

    def _conflicted(self, pos: FloatArray, vel: FloatArray, rad: FloatArray, ci: IntArray, cj: IntArray) -> BoolArray:
        """(n,) UAVs i whose published plan comes within the pair distance of a plan of j < i."""
        bad = np.zeros(pos.shape[0], dtype=bool)
        if ci.size:
            pub = self._published(pos, vel)
            gap = (np.linalg.norm(pub[ci] - pub[cj], axis=2).min(axis=1)
                   - (rad[ci] + rad[cj] + self.config.pair_margin_m))
            bad[ci[gap <= 0]] = True
        return bad

    def step(self, pos_m: FloatArray, vel_mps: FloatArray, goal_m: FloatArray, radius_m: float | FloatArray,
             obstacles: Obstacles | None = None, ref_pos_m: Reference | None = None,
             active: BoolArray | None = None) -> ControlStep:
        """One control step of the n UAVs. ref_pos_m: the reference of each UAV (see Reference);
        None: each MPC's own carrot to its goal."""
        pos = np.asarray(pos_m, dtype=float)
        if pos.ndim != 2 or pos.shape[0] != self.n_uav:
            raise ControlError(f"pos_m must be ({self.n_uav}, d), got {pos.shape}")
        n, d = pos.shape
        hor = self.config.horizon
        vel = np.asarray(vel_mps, dtype=float).reshape(n, d)
        goal = np.broadcast_to(np.asarray(goal_m, dtype=float), (n, d))
        rad = np.broadcast_to(np.asarray(radius_m, dtype=float), (n,))
        on = np.ones(n, dtype=bool) if active is None else np.asarray(active, dtype=bool).reshape(n)
        if self._u_last is None or self._u_last.shape != (n, d):
            self._u_last = np.zeros((n, d))
        if self._plan_pos is not None and self._plan_pos.shape[2] != d:
            raise ControlError(f"the controller's plans are {self._plan_pos.shape[2]}-D, got {d}-D states")
        braked = self._offset < 0
        self._has_plan[braked | ~on] = False  # last step braked (or retired): no plan to keep
        self._offset[braked] = 0
        act = np.flatnonzero(on)
        cand = self._candidates(pos, vel, rad, act)
        if self._plan_pos is None:
            plan_pos = plan_vel = np.zeros((n, hor + 1, d))
        else:
            plan_pos, plan_vel = self._plan_pos, self._plan_vel
        assert plan_vel is not None
        predicted = None if obstacles is None else self.mpc.predicted_obstacles(obstacles)
        masks = trigger_batch(self.trigger, self.config, self._has_plan, self._offset, plan_pos, plan_vel, pos,
                              vel, rad, predicted, self._published(pos, vel), cand, on)
        masks["stalled"] = self._stalls(pos, vel, goal, on)
        names = [r for r in TRIGGER_REASONS if masks[r].any()]
        for r in names:
            self.trigger_counts[r] += int(masks[r].sum())
        fired = np.zeros(n, dtype=bool)
        for r in names:
            fired |= masks[r]
        reasons = tuple(tuple(r for r in names if masks[r][i]) for i in range(n))
        start = self._start_states(pos, vel, masks["state_deviation"])
        results: list[MpcResult] = []
        ci, cj = cand
        lower = cj < ci  # j < i: j has priority over i
        ci, cj = ci[lower], cj[lower]
        todo = fired.copy()
        times = np.zeros(n, dtype=np.int64)  # solves of each UAV in this step
        while len(results) < self.max_waves:
            if not todo.any():
                # Fresh plans can still conflict (a slack, a lower-index UAV that changed plan
                # after a higher one was planned against it): re-solve those once more.
                todo = self._conflicted(pos, vel, rad, ci, cj) & on & (times < 2)
                if not todo.any():
                    break
            waiting = np.zeros(n, dtype=bool)
            waiting[ci[todo[ci] & todo[cj]]] = True
            wave = np.flatnonzero(todo & ~waiting)
            results.append(self._solve(wave, act, pos, vel, goal, rad, obstacles, ref_pos_m, start))
            times[wave] += 1
            todo[wave] = False
        u = np.zeros((n, d))
        ref_p, ref_v = pos.copy(), vel.copy()
        braking = on & (~self._has_plan | (self._offset < 0))
        ahead = self._shifted_u(np.arange(n), d)
        ahead[~on] = 0.0
        has = np.flatnonzero(self._has_plan & on)
        if has.size:
            assert self._plan_u is not None and self._plan_pos is not None and self._plan_vel is not None
            k = np.maximum(self._offset[has], 0)
            u[has] = self._plan_u[has, np.minimum(k, hor - 1)]
            ref_p[has] = self._plan_pos[has, np.minimum(k, hor)]
            ref_v[has] = self._plan_vel[has, np.minimum(k, hor)]
            self._offset[has] = np.where(self._offset[has] >= 0, self._offset[has] + 1, self._offset[has])
        self._u_last = u
        self._detour_left = np.maximum(self._detour_left - 1, 0)
        self.steps += 1
        return ControlStep(u, fired, reasons, tuple(results), ref_p, ref_v, braking, ahead)
