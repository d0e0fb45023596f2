"""The event trigger of the DCBF-MPC (paper eq 37-38): which UAVs re-solve this step and why."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .barrier import FloatArray, IntArray, Obstacles, PredictedObstacles
from .errors import ControlError
from .geometry import ball_pairs
from .mpc_model import MpcConfig, reach_m
from .safety import BoolArray

# "stalled" is set by EventTriggeredMpc itself (see StallDetour), not by trigger_batch.
TRIGGER_REASONS = ("no_plan", "always", "plan_exhausted", "state_deviation", "obstacle", "uav_conflict", "stalled")


@dataclass(frozen=True)
class EventTrigger:
    """Decides whether a UAV re-solves its MPC or keeps playing its cached plan.

    Paper conditions: 'obstacle' (eq 37: g = d_safe - d_pred >= 0 anywhere on the rest of the
    cached plan, d_pred the distance from the planned position to the obstacle surface as the
    obstacle is predicted now, d_safe = obstacle margin + UAV radius, i.e. h <= 0) and
    'uav_conflict' (eq 38: ||p_i^pred - p_j^plan|| - d_safe^uav_ij <= 0 for another UAV's
    published plan, d_safe^uav_ij = r_i + r_j + pair margin; the paper's "g >= 0 fires" sign
    would fire on every conflict-FREE pair, so the conflict side is taken).
    Against a MOVING obstacle eq 37 is checked a full horizon ahead (the plan continued at its
    final velocity past its end), not only on the rest of the plan.
    Additions (not in the paper): 'no_plan', 'plan_exhausted' (fewer than min_remaining_steps
    inputs left, so the plan still looks far enough ahead when it is replaced),
    'state_deviation' (|p - p_plan| > pos_tol_m or |v - v_plan| > vel_tol_mps: the vehicle is
    not where the plan assumed, e.g. wind) and 'always' (a re-solve-every-step baseline).
    """

    dt_s: float
    pair_margin_m: float = 0.2
    min_remaining_steps: int = 1
    pos_tol_m: float = 0.3
    vel_tol_mps: float = 0.5
    always: bool = False

    def __post_init__(self) -> None:
        if not self.dt_s > 0 or self.min_remaining_steps < 1 or self.pos_tol_m < 0 or self.vel_tol_mps < 0:
            raise ControlError("need dt_s > 0, min_remaining_steps >= 1 and non-negative tolerances")



def trigger_batch(trigger: EventTrigger, config: MpcConfig, has_plan: BoolArray, offset: IntArray,
                  plan_pos: FloatArray, plan_vel: FloatArray, pos: FloatArray, vel: FloatArray, rad: FloatArray,
                  obstacles: Obstacles | PredictedObstacles | None, published: FloatArray,
                  candidates: tuple[IntArray, IntArray], check: BoolArray) -> dict[str, BoolArray]:
    """Why each UAV re-solves now: reason -> (n,) mask (set only where `check`; a UAV with no
    reason plays its cached plan).

    plan_* are (n, H+1, d) cached plans (rows without a plan are ignored), offset the step each
    plan is at, published (n, H+1, d) every UAV's published plan, candidates the UAV pairs (i, j)
    that can come within reach of each other this horizon (both orders); obstacles as they are now,
    or already predicted over the horizon (PredictedObstacles of H+1 steps)."""
    if isinstance(obstacles, Obstacles):
        obstacles = PredictedObstacles.of(obstacles, trigger.dt_s, config.horizon + 1)
    n, hor = pos.shape[0], config.horizon
    none = np.zeros(n, dtype=bool)
    out = {r: none.copy() for r in TRIGGER_REASONS}
    out["no_plan"] = check & ~has_plan
    live = check & has_plan
    if trigger.always:
        out["always"] = live.copy()
    remaining = hor - offset
    out["plan_exhausted"] = live & (remaining < trigger.min_remaining_steps)
    live &= remaining >= 0
    k_now = np.clip(offset, 0, hor)
    rows = np.arange(n)
    out["state_deviation"] = live & ((np.linalg.norm(pos - plan_pos[rows, k_now], axis=1) > trigger.pos_tol_m)
                                     | (np.linalg.norm(vel - plan_vel[rows, k_now], axis=1) > trigger.vel_tol_mps))
    # ahead[i, k] = plan position k steps from now; valid while k_now + k <= H.
    ks = np.arange(hor + 1)
    idx = k_now[:, None] + ks[None, :]
    valid = idx <= hor
    ahead = plan_pos[rows[:, None], np.minimum(idx, hor)]
    if obstacles is not None and obstacles.count and live.any():
        now = obstacles.at[0]
        reach = reach_m(config, vel, pos.shape[1])
        speed = np.linalg.norm(now.vel_mps, axis=1) + np.maximum(now.radius_rate_mps, 0.0)
        drift = hor * trigger.dt_s * speed
        ball = reach + rad + float(np.max(now.radius_m + now.margin_m + drift)) + 1e-9
        live_idx = np.flatnonzero(live)
        ii, oo = ball_pairs(pos[live_idx, :2], ball[live_idx], now.pos_m[:, :2])
        ii = live_idx[ii]
        if ii.size:
            # Against a moving obstacle the plan is checked a full horizon ahead, continued at its
            # final velocity past its end (as other UAVs see it, EventTriggeredMpc._published):
            # a half-used plan looks only H/2 steps ahead, too short to sidestep an obstacle that
            # closes at up to twice v_max, which then showed up only in the next plan, too late.
            tail = np.maximum(idx - hor, 0)[..., None] * trigger.dt_s * plan_vel[:, hor][:, None]
            d_pred, _ = obstacles.distance((ahead + tail)[ii], oo)  # (pairs, H+1): the plan ahead vs the obstacle then
            g = now.margin_m[oo, None] + rad[ii, None] - d_pred  # eq 37 fires at g >= 0
            checked = valid[ii] | (speed[oo] > 0.0)[:, None]
            hit = np.any(checked & (g >= 0.0), axis=1)
            out["obstacle"][ii[hit]] = True
    ci, cj = candidates
    sel = live[ci] & (ci != cj)
    ci, cj = ci[sel], cj[sel]
    if ci.size:
        steps = np.minimum(hor + 1 - k_now[ci], published.shape[1])
        gap = (np.linalg.norm(ahead[ci] - published[cj], axis=2)
               - (rad[ci] + rad[cj] + trigger.pair_margin_m)[:, None])
        gap[ks[None, :] >= steps[:, None]] = np.inf
        conflict = gap.min(axis=1) <= 0.0  # eq 38
        out["uav_conflict"][ci[conflict]] = True
    return out
