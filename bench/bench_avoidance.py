"""`uavcluster bench avoidance`: the paper's obstacle-avoidance campaign (section III.B.5, eq 39-40).

Random scenes of static cylinders and moving obstacles; in every scene a 5-UAV cluster flies
from its starts to its goals, `rounds` times with a per-round perturbation. Every method flies
the same rounds on the emulator's nonlinear plant (autopilot_sim.batch_plant: RK4 eq 3 and the
PX4 cascade, the code `Fleet` runs) at a fixed altitude; avoidance is horizontal (2-D), the
obstacles are vertical cylinders.

Methods (one control step of DT_S = 0.2 s for all; each output becomes position / velocity /
acceleration setpoints streamed to the plant at its 50 Hz frame rate):
  dcbf_mpc_event  gcs.control.mpc.EventTriggeredMpc (eq 35-38): re-plan only when a trigger fires
  dcbf_mpc_time   the same MPC re-solved at every control step (EventTrigger(always=True))
  cbf_qp          goal-seeking nominal law + gcs.control.safety.SafetyFilter (eq 31-34)
  orca            pyrvo (RVO2's ORCA): static cylinders as circumscribed 12-gons, moving obstacles as
                  agents whose state is overwritten every step; ORCA's new velocity is the setpoint
  apf             artificial potential field: attractive goal velocity + repulsion from every
                  obstacle / UAV surface closer than its influence distance
  none            the goal-seeking nominal law alone
The acceleration methods stream p(t) = p0 + v0 t + u t^2/2, v(t) = v0 + u t, a = u over the step
(p0, v0: the MPC plan's state, or the measured state for cbf_qp/apf/none); ORCA streams
p(t) = p_measured + v_orca t with v = v_orca. Every method's acceleration feed-forward also carries the
plant's linear drag at the commanded velocity (drag / mass x v: feedback linearisation of the
one force the double-integrator models leave out; PX4 SIH's 1 N/(m/s) on 1 kg is 5 m/s^2 at 5 m/s).

Shared guidance and knowledge (the same for every method, so methods differ only in how they
avoid): GuideField, a shortest-path field over the static map (Dijkstra, 0.5 m grid, cylinders
grown by r + CTRL_MARGIN_M + 0.2 m cost 40x, see its docstring), gives each UAV its direction to
the goal; a straight line to the goal would lead every local method into the dead ends of a dense
field. Moving obstacles are reported with their current velocity plus their mirror images across
the walls they head for (seen_moving): after a bounce an obstacle flies its image's straight line.

Nominal law (none, cbf_qp, apf's attraction, ORCA's preferred velocity): v_des = min(V_MAX,
sqrt(2 0.8 a d), d / 1 s) along the guide direction (d the path distance); acceleration
(v_des - v) / 0.4 s, norm-clipped to A_MAX. Every method is held to |v| <= V_MAX and |a| <= A_MAX as
NORMS (the MPC and cbf_qp by inscribed octagons, the others by clipping).
Baseline parameters (tuned on seed-2 scenes, 8 scenes x 4 rounds, before any reported run):
  cbf_qp: gamma 0.13 (CSR 0.91, CCR 0; braking_gamma's worst case 0.06 timed out 78 % of rounds,
          0.08: CSR 0.69, 0.2: CSR 0.56 CCR 0.28, 0.3: CCR 0.63), pair margin CTRL_MARGIN_M, octagons;
  ORCA:   neighbour distance 15 m, 10 neighbours, time horizon 3 s (agents) and 2.5 s (obstacles),
          every agent and obstacle polygon grown by CTRL_MARGIN_M / 2 (pairs keep r + r' + margin as
          for the others), max speed V_MAX, preferred velocity = nominal plus a 1e-3 m/s random
          perturbation (RVO2's own examples do this to break symmetric deadlocks). Moving obstacles
          (and images) are agents whose position and velocity are overwritten every step. Limitation:
          ORCA assumes every agent takes half of each avoidance, so against a moving obstacle (which
          never yields) a UAV only plans half the manoeuvre; pyrvo exposes no per-pair responsibility.
  APF:    repulsion gain 100 and influence distance 0.8 m + closing^2 / (2 A_MAX) beyond the margin
          (speed-dependent); sweep (base, gain) over (0.5-5 m, 3-300): best CSR 0.19 at (0.8, 100),
          e.g. (1.5, 3) 0.06, (3, 3) 0.0. A potential field cannot out-brake obstacles as fast as the UAV.
  dcbf_mpc_*: bench.mpc_config (horizon 15 x 0.2 s, 8 D-CBF slots, per-UAV QPs, tracking of the
          guide's carrot); trigger tolerances 0.5 m / 1 m/s, plan renewed when half is used.
  For sweeps, environment variables override these: CBF_GAMMA, APF_BASE, APF_GAIN, MPC_TUNE (a
  JSON object of MpcConfig fields) and CBF_TUNE (SafetyConfig fields). cbf_qp keeps OSQP's 1e-5
  tolerances: 1e-4 (backoff 5 mm) and 1e-3 (2 cm) were 40 % cheaper but dropped its CSR from 0.94
  to 0.89 and 0.88 on 160 seed-2 rounds.

Episode rules: a UAV within GOAL_TOL_M of its goal has arrived and is retired from the round
(it lands: no longer flown, checked or avoided). A round is a success when all 5 UAVs arrive
by time_limit_s with no collision, a crash at the first collision (UAV-UAV distance < 2 r or
UAV-obstacle horizontal distance < r + obstacle r, checked on the plant's true positions after
every 50 Hz frame), a timeout otherwise. CSR = successes / rounds (eq 39), CCR = crashes /
rounds (eq 40).

Scenario file (JSON; --write-scenario-file writes the generated scenes, --scenario-file reads):
  {"arena": {"x_min": -30, "x_max": 30, "y_min": -20, "y_max": 20, "altitude_m": 10,
             "moving_walls": "bounce"},            # moving obstacles reflect off the arena walls
   "uav": {"radius_m": 0.4, "v_max_mps": 5.0, "a_max_mps2": 3.0},
   "dt_s": 0.2, "time_limit_s": 30.0,
   "scenes": [{"static": [{"x": .., "y": .., "r": ..}, ...],
               "moving": [{"x": .., "y": .., "vx": .., "vy": .., "r": ..}, ...],
               "starts": [[x, y], ...], "goals": [[x, y], ...],     # one per UAV, same count
               "rounds": {"count": 50, "seed": 123}}, ...]}
  x is north, y east (metres, arena frame); positions are the obstacles' state at t = 0.
  Round k of a scene draws, from numpy default_rng([seed, k]): start jitter U(-1, 1) m per axis,
  each moving obstacle's phase (shift along its velocity) U(-3, 3) m, heading jitter U(-15, 15)
  degrees, speed factor U(0.9, 1.1) (capped at v_max). Round 0 included: no round is unperturbed.

Generated scenes (sanity rules, so every round is solvable and fair): 8-16 static cylinders of
radius 1-2.5 m with centres in x in [-18, 18]; 2-5 moving obstacles of radius 0.5-1.2 m at
0.5-1.0 v_max (never faster than the UAVs) that start at least 10 m from every start; starts in
a column at x = -25 (4 m apart), goals in a column at x = +25 shifted by up to 5 m in y; every
static cylinder's surface stays >= 3 m from every start and goal; every start reaches its goal
through the static field with the UAV inflated by r + 0.6 m (grid search at 0.5 m); a scene
failing a rule is re-drawn. Moving obstacles pass through static ones.

Metrics: per method {csr, ccr, timeout_rate, mean_time_s (mean completion time of successful
rounds), min_separation_m (smallest clearance, distance minus both radii, seen in any round;
negative = a collision), solves_per_uav_s (optimisation solves per UAV per flown second: one per
UAV per MPC plan produced; cbf_qp: every UAV is in the cluster QP each step; orca: ORCA solves one
2-D linear program per agent per step, counted likewise; apf, none: 0), max_speed_mps (plant),
wall_s, per_scene_csr, per_scene_ccr}. wall_s per method = its controller time + its share
(vehicle-steps) of the shared plant and collision-check time, summed over workers (CPU seconds,
not elapsed); the top-level wall_s is elapsed time.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from autopilot_sim.batch_plant import BatchPlant
from gcs.control.barrier import Obstacles
from gcs.control.geometry import clip_norm
from gcs.control.mpc import EventTrigger, EventTriggeredMpc, MpcConfig
from gcs.control.mpc_solver import QpObserver
from gcs.control.safety import SafetyConfig, SafetyFilter

METHODS = ("dcbf_mpc_event", "dcbf_mpc_time", "cbf_qp", "orca", "apf", "none")
ARENA = {"x_min": -30.0, "x_max": 30.0, "y_min": -20.0, "y_max": 20.0, "altitude_m": 10.0, "moving_walls": "bounce"}
UAV = {"radius_m": 0.4, "v_max_mps": 5.0, "a_max_mps2": 3.0}
DT_S = 0.2
TIME_LIMIT_S = 30.0
N_UAV = 5
GOAL_TOL_M = 1.0
# Clearance every method keeps beyond the radii: the plant (PX4 cascade, jerk-limited smoothing)
# lags a double-integrator plan with 3 m/s^2 steps by up to ~0.9 m (0.44 m on average).
CTRL_MARGIN_M = 0.8
ROUND_SPACING_M = 1.0e4  # controllers see the rounds of a scene side by side, this far apart
PHYSICS_HZ = 100.0  # see tests/test_batch_plant.py for the difference to 250 Hz
FRAME_HZ = 50.0
TASK_ROUNDS = 50  # rounds per Dask task (--dask)


class ScenarioError(ValueError):
    """A scenario file or option that cannot be used, with what is wrong."""


# -- scenes ------------------------------------------------------------------------------------------
@dataclass
class Scene:
    static: np.ndarray  # (S, 3) x, y, r
    moving: np.ndarray  # (M, 5) x, y, vx, vy, r
    starts: np.ndarray  # (n, 2)
    goals: np.ndarray  # (n, 2)
    rounds: int
    seed: int

    def to_json(self) -> dict:
        return {"static": [{"x": float(x), "y": float(y), "r": float(r)} for x, y, r in self.static],
                "moving": [{"x": float(a), "y": float(b), "vx": float(c), "vy": float(d), "r": float(e)}
                           for a, b, c, d, e in self.moving],
                "starts": self.starts.tolist(), "goals": self.goals.tolist(),
                "rounds": {"count": self.rounds, "seed": self.seed}}


@dataclass
class Campaign:
    arena: dict
    uav: dict
    dt_s: float
    time_limit_s: float
    scenes: list[Scene]

    def to_json(self) -> dict:
        return {"arena": self.arena, "uav": self.uav, "dt_s": self.dt_s, "time_limit_s": self.time_limit_s,
                "scenes": [s.to_json() for s in self.scenes]}


def _num(obj: dict, key: str, where: str) -> float:
    if not isinstance(obj, dict) or key not in obj:
        raise ScenarioError(f"{where}: missing '{key}'")
    try:
        value = float(obj[key])
    except (TypeError, ValueError):
        raise ScenarioError(f"{where}.{key} must be a number, got {obj[key]!r}") from None
    if not math.isfinite(value):
        raise ScenarioError(f"{where}.{key} must be finite")
    return value


def campaign_from_json(data: Any) -> Campaign:
    if not isinstance(data, dict):
        raise ScenarioError("scenario file must hold a JSON object")
    arena = data.get("arena")
    a = {k: _num(arena, k, "arena") for k in ("x_min", "x_max", "y_min", "y_max")}
    if a["x_min"] >= a["x_max"] or a["y_min"] >= a["y_max"]:
        raise ScenarioError("arena: need x_min < x_max and y_min < y_max")
    a["altitude_m"] = _num(arena, "altitude_m", "arena") if "altitude_m" in arena else ARENA["altitude_m"]
    walls = arena.get("moving_walls", "bounce")
    if walls not in ("bounce", "pass"):
        raise ScenarioError(f"arena.moving_walls must be 'bounce' or 'pass', got {walls!r}")
    a["moving_walls"] = walls
    uav = {k: _num(data.get("uav"), k, "uav") for k in ("radius_m", "v_max_mps", "a_max_mps2")}
    if min(uav.values()) <= 0:
        raise ScenarioError("uav: radius_m, v_max_mps and a_max_mps2 must be > 0")
    dt, limit = _num(data, "dt_s", "file"), _num(data, "time_limit_s", "file")
    if dt <= 0 or limit <= dt:
        raise ScenarioError("need dt_s > 0 and time_limit_s > dt_s")
    scenes_raw = data.get("scenes")
    if not isinstance(scenes_raw, list) or not scenes_raw:
        raise ScenarioError("'scenes' must be a non-empty list")
    scenes = []
    for k, sc in enumerate(scenes_raw):
        w = f"scenes[{k}]"
        if not isinstance(sc, dict):
            raise ScenarioError(f"{w} must be an object")
        static = np.array([[_num(o, f, f"{w}.static") for f in ("x", "y", "r")] for o in sc.get("static", [])],
                          dtype=float).reshape(-1, 3)
        moving = np.array([[_num(o, f, f"{w}.moving") for f in ("x", "y", "vx", "vy", "r")]
                           for o in sc.get("moving", [])], dtype=float).reshape(-1, 5)
        try:
            starts = np.array(sc["starts"], dtype=float)
            goals = np.array(sc["goals"], dtype=float)
        except (KeyError, TypeError, ValueError):
            raise ScenarioError(f"{w}: 'starts' and 'goals' must be lists of [x, y]") from None
        if starts.ndim != 2 or starts.shape[1] != 2 or starts.shape != goals.shape or starts.shape[0] < 1:
            raise ScenarioError(f"{w}: starts and goals must both be (n, 2) with n >= 1, got {starts.shape} "
                                f"and {goals.shape}")
        if not (np.all(np.isfinite(starts)) and np.all(np.isfinite(goals))):
            raise ScenarioError(f"{w}: starts and goals must be finite")
        if np.any(static[:, 2] <= 0) or np.any(moving[:, 4] <= 0):
            raise ScenarioError(f"{w}: obstacle radii must be > 0")
        rounds = sc.get("rounds", {})
        count, seed = int(_num(rounds, "count", f"{w}.rounds")), int(_num(rounds, "seed", f"{w}.rounds"))
        if count < 1:
            raise ScenarioError(f"{w}.rounds.count must be >= 1")
        scenes.append(Scene(static, moving, starts, goals, count, seed))
    return Campaign(a, uav, dt, limit, scenes)


def _reachable(static: np.ndarray, start: np.ndarray, goal: np.ndarray, inflate: float, arena: dict,
               cell: float = 0.5) -> bool:
    """Grid search: is goal reachable from start with the static cylinders grown by `inflate`?"""
    xs = np.arange(arena["x_min"], arena["x_max"] + 1e-9, cell)
    ys = np.arange(arena["y_min"], arena["y_max"] + 1e-9, cell)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    free = np.ones(gx.shape, dtype=bool)
    for x, y, r in static:
        free &= np.hypot(gx - x, gy - y) > r + inflate
    def cell_of(p: np.ndarray) -> tuple[int, int]:
        return int(round((p[0] - xs[0]) / cell)), int(round((p[1] - ys[0]) / cell))
    s, g = cell_of(start), cell_of(goal)
    if not (free[s] and free[g]):
        return False
    seen = np.zeros_like(free)
    seen[s] = True
    frontier = [s]
    while frontier:
        nxt = []
        for i, j in frontier:
            for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                a, b = i + di, j + dj
                if 0 <= a < free.shape[0] and 0 <= b < free.shape[1] and free[a, b] and not seen[a, b]:
                    if (a, b) == g:
                        return True
                    seen[a, b] = True
                    nxt.append((a, b))
        frontier = nxt
    return False


def generate_campaign(n_scenes: int, rounds: int, seed: int) -> Campaign:
    rng = np.random.default_rng(seed)
    v_max, r_uav = UAV["v_max_mps"], UAV["radius_m"]
    scenes = []
    while len(scenes) < n_scenes:
        ys = np.linspace(-8.0, 8.0, N_UAV)
        starts = np.column_stack([np.full(N_UAV, -25.0), ys])
        goals = np.column_stack([np.full(N_UAV, 25.0), ys + rng.uniform(-5, 5)])
        n_static = int(rng.integers(8, 17))
        static = np.column_stack([rng.uniform(-18, 18, n_static), rng.uniform(-18, 18, n_static),
                                  rng.uniform(1.0, 2.5, n_static)])
        ends = np.vstack([starts, goals])
        surface = np.hypot(ends[:, None, 0] - static[None, :, 0], ends[:, None, 1] - static[None, :, 1]) - static[:, 2]
        if surface.min() < 3.0:
            continue
        inflate = r_uav + CTRL_MARGIN_M + 0.2
        if not all(_reachable(static, s, g, inflate, ARENA) for s, g in zip(starts, goals, strict=True)):
            continue
        n_moving = int(rng.integers(2, 6))
        moving = []
        while len(moving) < n_moving:
            p = rng.uniform([-15.0, -18.0], [15.0, 18.0])
            if np.min(np.hypot(*(starts - p).T)) < 10.0:
                continue
            heading = rng.uniform(-math.pi, math.pi)
            speed = rng.uniform(0.5, 1.0) * v_max
            moving.append([p[0], p[1], speed * math.cos(heading), speed * math.sin(heading), rng.uniform(0.5, 1.2)])
        scenes.append(Scene(static, np.array(moving).reshape(-1, 5), starts, goals, rounds,
                            int(rng.integers(0, 2**31 - 1))))
    return Campaign(dict(ARENA), dict(UAV), DT_S, TIME_LIMIT_S, scenes)


def round_perturbation(scene: Scene, k: int, v_max: float) -> tuple[np.ndarray, np.ndarray]:
    """Round k's start positions (n, 2) and moving obstacles (M, 5) at t = 0."""
    rng = np.random.default_rng([scene.seed, k])
    starts = scene.starts + rng.uniform(-1.0, 1.0, scene.starts.shape)
    mov = scene.moving.copy()
    m = mov.shape[0]
    if m:
        speed = np.hypot(mov[:, 2], mov[:, 3])
        heading = np.arctan2(mov[:, 3], mov[:, 2]) + np.radians(rng.uniform(-15, 15, m))
        new_speed = np.minimum(speed * rng.uniform(0.9, 1.1, m), v_max)
        unit = np.column_stack([np.cos(heading), np.sin(heading)])
        mov[:, :2] += unit * rng.uniform(-3.0, 3.0, m)[:, None]
        mov[:, 2:4] = unit * new_speed[:, None]
    return starts, mov


def moving_state(mov0: np.ndarray, t: float, arena: dict) -> tuple[np.ndarray, np.ndarray]:
    """(..., M, 2) positions and velocities at time t: constant velocity, reflected at the walls
    ('bounce') or straight through them ('pass')."""
    p = mov0[..., :2] + mov0[..., 2:4] * t
    v = mov0[..., 2:4].copy()
    if arena.get("moving_walls", "bounce") == "bounce":
        for ax, (lo, hi) in enumerate(((arena["x_min"], arena["x_max"]), (arena["y_min"], arena["y_max"]))):
            span = hi - lo
            u = np.mod(p[..., ax] - lo, 2 * span)
            back = u > span
            p[..., ax] = lo + np.where(back, 2 * span - u, u)
            v[..., ax] = np.where(back, -v[..., ax], v[..., ax])
    return p, v


def seen_moving(mov0: np.ndarray, t: float, arena: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What every controller is told about the moving obstacles: (R, M', 2) positions and
    velocities and (M',) radii. With bouncing walls each obstacle also comes with its mirror
    images across the x wall and the y wall it is heading for: after a bounce the obstacle flies
    exactly its image's straight line, so a constant-velocity prediction of the images foresees
    the bounce (an image is always outside the arena, so it only matters near the wall)."""
    pos, vel = moving_state(mov0, t, arena)
    radius = mov0[0, :, 4] if mov0.ndim == 3 and mov0.shape[0] else np.zeros(0)
    if arena.get("moving_walls", "bounce") != "bounce" or pos.shape[-2] == 0:
        return pos, vel, radius
    views_p, views_v = [pos], [vel]
    for ax, (lo, hi) in enumerate(((arena["x_min"], arena["x_max"]), (arena["y_min"], arena["y_max"]))):
        wall = np.where(vel[..., ax] > 0, hi, lo)
        ip, iv = pos.copy(), vel.copy()
        ip[..., ax] = 2.0 * wall - pos[..., ax]
        iv[..., ax] = -vel[..., ax]
        views_p.append(ip)
        views_v.append(iv)
    return np.concatenate(views_p, axis=-2), np.concatenate(views_v, axis=-2), np.tile(radius, 3)


# -- methods -------------------------------------------------------------------------------------------
@dataclass
class World:
    """What a controller knows at a control step, for the n = rounds * N_UAV UAVs of one method."""

    pos: np.ndarray  # (n, 2) measured
    vel: np.ndarray  # (n, 2)
    goal: np.ndarray  # (n, 2)
    active: np.ndarray  # (n,) still flying
    round_of: np.ndarray  # (n,)
    static: np.ndarray  # (S, 3)
    moving_pos: np.ndarray  # (R, M, 2)
    moving_vel: np.ndarray  # (R, M, 2)
    moving_r: np.ndarray  # (M,)
    guide: GuideField | None = None
    uav_index: np.ndarray | None = None  # (n,) index within the round (its goal in the guide)


@dataclass
class Command:
    kind: str  # "acc": ref_pos/ref_vel + u ; "vel": velocity setpoint
    ref_pos: np.ndarray
    ref_vel: np.ndarray
    u: np.ndarray


class GuideField:
    """The static map's shortest-path guidance, the same for every method: for each goal a
    path-distance field (Dijkstra on an 8-connected 0.5 m grid over the arena; cells within
    r_uav + CTRL_MARGIN_M + 0.2 m of a static cylinder cost 40x, a 1 m band around that up to 3x,
    so paths keep off the cylinders and pass only gaps the generator's sanity rule calls open).
    A UAV's guide direction is the negative gradient of its goal's field, bilinearly interpolated;
    within 1.5 m of the goal it is the straight line. Moving obstacles and other UAVs are NOT in
    it: avoiding them is what the methods are compared on."""

    cell_m = 0.5

    def __init__(self, static: np.ndarray, goals: np.ndarray, arena: dict, r_uav: float) -> None:
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import dijkstra

        self.x0, self.y0 = arena["x_min"], arena["y_min"]
        xs = np.arange(arena["x_min"], arena["x_max"] + 1e-9, self.cell_m)
        ys = np.arange(arena["y_min"], arena["y_max"] + 1e-9, self.cell_m)
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        clear = np.full(gx.shape, np.inf)
        for x, y, r in static:
            clear = np.minimum(clear, np.hypot(gx - x, gy - y) - r)
        c = clear - (r_uav + CTRL_MARGIN_M + 0.2)
        cost = np.where(c < 0, 40.0, 1.0 + 2.0 * np.clip(1.0 - c, 0.0, 1.0)).ravel()
        shape = gx.shape
        ids = np.arange(gx.size).reshape(shape)
        rows, cols, w = [], [], []
        for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
            a = ids[max(0, -di): shape[0] - max(0, di), max(0, -dj): shape[1] - max(0, dj)]
            b = ids[max(0, di): shape[0] + min(0, di) or None, max(0, dj): shape[1] + min(0, dj) or None]
            a, b = a.ravel(), b.ravel()
            length = self.cell_m * math.hypot(di, dj)
            rows += [a, b]
            cols += [b, a]
            w += [0.5 * length * (cost[a] + cost[b])] * 2
        graph = coo_matrix((np.concatenate(w), (np.concatenate(rows), np.concatenate(cols))),
                           shape=(gx.size, gx.size)).tocsr()
        src = [int(round((g[0] - self.x0) / self.cell_m)) * shape[1] + int(round((g[1] - self.y0) / self.cell_m))
               for g in goals]
        dist = dijkstra(graph, indices=src).reshape(len(goals), *shape)
        # Exact Euclidean distance from the goal's cell centre to the goal itself is negligible (< cell).
        self.dist = dist
        ang = np.arange(32) * (2 * math.pi / 32)
        self._ring = np.column_stack([np.cos(ang), np.sin(ang)])
        self.goals = np.asarray(goals, dtype=float)
        self.shape = shape

    def _interp(self, field: np.ndarray, pos: np.ndarray, gi: np.ndarray) -> np.ndarray:
        fx = np.clip((pos[:, 0] - self.x0) / self.cell_m, 0, self.shape[0] - 1.001)
        fy = np.clip((pos[:, 1] - self.y0) / self.cell_m, 0, self.shape[1] - 1.001)
        i, j = fx.astype(int), fy.astype(int)
        tx, ty = fx - i, fy - j
        return ((1 - tx) * (1 - ty) * field[gi, i, j] + tx * (1 - ty) * field[gi, i + 1, j]
                + (1 - tx) * ty * field[gi, i, j + 1] + tx * ty * field[gi, i + 1, j + 1])

    def query(self, pos: np.ndarray, gi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n,) path distance to goal gi and (n, 2) unit guide direction at pos (arena frame).
        The direction is the best of 32 headings, by the field 1 m ahead: a gradient is ill-defined
        in the one-cell valleys that narrow gaps leave."""
        to_goal = self.goals[gi] - pos
        euclid = np.linalg.norm(to_goal, axis=1)
        n = pos.shape[0]
        probe = pos[:, None] + self._ring[None] * 1.0  # (n, 32, 2)
        ahead = self._interp(self.dist, probe.reshape(-1, 2), np.repeat(gi, self._ring.shape[0])).reshape(n, -1)
        unit = self._ring[np.argmin(ahead, axis=1)].copy()
        near = euclid < 1.5
        unit[near] = to_goal[near] / np.maximum(euclid[near], 1e-9)[:, None]
        dist = np.where(near, euclid, np.maximum(self._interp(self.dist, pos, gi), euclid))
        return dist, unit

    def reference(self, pos: np.ndarray, vel: np.ndarray, gi: np.ndarray, steps: int, dt: float,
                  uav: dict) -> np.ndarray:
        """(n, steps+1, 2) carrot along the guide from pos: speed ramping from the UAV's speed
        along the guide at 0.7 a_max up to v_max, braking to stop on the goal."""
        n = pos.shape[0]
        out = np.empty((n, steps + 1, 2))
        out[:, 0] = pos
        dist, unit = self.query(pos, gi)
        speed = np.maximum(np.einsum("nd,nd->n", vel, unit), 0.0)
        acc, v_max = 0.7 * uav["a_max_mps2"], uav["v_max_mps"]
        p, left = pos.copy(), dist.copy()
        for k in range(steps):
            nxt = np.minimum(np.minimum(speed + acc * dt, v_max), np.sqrt(2.0 * acc * np.maximum(left, 0.0)))
            seg = np.minimum(0.5 * (speed + nxt) * dt, left)
            _, u = self.query(p, gi)
            p = p + u * seg[:, None]
            done = np.linalg.norm(self.goals[gi] - p, axis=1) < 0.05
            p[done] = self.goals[gi][done]
            left, speed = left - seg, nxt
            out[:, k + 1] = p
        return out


def nominal_velocity(pos: np.ndarray, goal: np.ndarray, uav: dict, guide: GuideField | None = None,
                     gi: np.ndarray | None = None) -> np.ndarray:
    """The shared goal-seeking law: speed min(V_MAX, sqrt(2 0.8 a d), d / 1 s) along the guide
    direction (straight at the goal without a guide), d the path distance."""
    if guide is None or gi is None:
        d_vec = goal - pos
        d = np.linalg.norm(d_vec, axis=1, keepdims=True)
        unit = d_vec / np.maximum(d, 1e-9)
    else:
        dd, unit = guide.query(pos, gi)
        d = dd[:, None]
    speed = np.minimum(np.minimum(uav["v_max_mps"], np.sqrt(2 * 0.8 * uav["a_max_mps2"] * d)), d / 1.0)
    return unit * speed


def accel_towards(v_des: np.ndarray, vel: np.ndarray, uav: dict) -> np.ndarray:
    return clip_norm((v_des - vel) / 0.4, uav["a_max_mps2"])


class NoneMethod:
    solves_per_step = 0.0

    def __init__(self, uav: dict, **_: Any) -> None:
        self.uav = uav

    def command(self, w: World) -> Command:
        u = accel_towards(nominal_velocity(w.pos, w.goal, self.uav, w.guide, w.uav_index), w.vel, self.uav)
        return Command("acc", w.pos, w.vel, u)


class ApfMethod(NoneMethod):
    """Artificial potential field on the shared nominal velocity. Repulsion from every object whose
    clearance beyond CTRL_MARGIN_M is below a SPEED-DEPENDENT influence distance
    rho0 = base_m + closing^2 / (2 a_max) (closing: the approach speed towards the object, its own
    velocity included), magnitude gain (1/c - 1/rho0) / c^2 along the away direction, capped at
    2 V_MAX; the sum is norm-clipped to V_MAX. base_m and gain were tuned on seed-2 scenes (a
    sweep, see the module docstring)."""

    base_m = float(os.environ.get("APF_BASE", 0.8))
    gain = float(os.environ.get("APF_GAIN", 100.0))

    def command(self, w: World) -> Command:
        r = self.uav["radius_m"] + CTRL_MARGIN_M
        v = nominal_velocity(w.pos, w.goal, self.uav, w.guide, w.uav_index)
        rep = np.zeros_like(v)
        n = w.pos.shape[0]
        s = w.static.shape[0]
        centres = np.concatenate([np.broadcast_to(w.static[None, :, :2], (n, s, 2)), w.moving_pos[w.round_of]], 1)
        c_vel = np.concatenate([np.zeros((n, s, 2)), w.moving_vel[w.round_of]], 1)
        radii = np.concatenate([w.static[:, 2], w.moving_r])
        if centres.shape[1]:
            diff = w.pos[:, None] - centres
            rep += self._push(diff, np.linalg.norm(diff, axis=2) - radii[None] - r, w.vel[:, None] - c_vel)
        grp = w.pos.reshape(-1, N_UAV, 2)
        gvel = w.vel.reshape(-1, N_UAV, 2)
        act = w.active.reshape(-1, N_UAV)
        diff = grp[:, :, None] - grp[:, None, :]
        dist = np.linalg.norm(diff, axis=3)
        clear = np.where(act[:, None, :] & ~np.eye(N_UAV, dtype=bool)[None],
                         dist - 2 * self.uav["radius_m"] - CTRL_MARGIN_M, np.inf)
        rel = gvel[:, :, None] - gvel[:, None, :]
        rep += self._push(diff.reshape(n, N_UAV, 2), clear.reshape(n, N_UAV), rel.reshape(n, N_UAV, 2))
        v_des = clip_norm(v + clip_norm(rep, 2 * self.uav["v_max_mps"]), self.uav["v_max_mps"])
        return Command("acc", w.pos, w.vel, accel_towards(v_des, w.vel, self.uav))

    def _push(self, diff: np.ndarray, clear: np.ndarray, rel_vel: np.ndarray) -> np.ndarray:
        unit = diff / np.maximum(np.linalg.norm(diff, axis=-1, keepdims=True), 1e-9)
        closing = np.maximum(-np.einsum("nmd,nmd->nm", rel_vel, unit), 0.0)
        rho0 = self.base_m + closing**2 / (2.0 * self.uav["a_max_mps2"])
        rho = np.maximum(clear, 0.05)
        mag = np.where(clear < rho0, self.gain * (1.0 / rho - 1.0 / rho0) / rho**2, 0.0)
        return (unit * mag[..., None]).sum(axis=1)


def _offset_obstacles(w: World, rounds: int, margin: float, dim: int = 2) -> Obstacles:
    """All rounds' obstacles in the laid-out frame (round r shifted by r * ROUND_SPACING_M in x)."""
    off = np.arange(rounds)[:, None] * ROUND_SPACING_M
    s = w.static.shape[0]
    st = w.static[None, :, :2] + np.stack([off, np.zeros_like(off)], -1) if s else np.zeros((rounds, 0, 2))
    mv = w.moving_pos + np.stack([off, np.zeros_like(off)], -1)
    pos = np.concatenate([st.reshape(-1, 2), mv.reshape(-1, 2)])
    vel = np.concatenate([np.zeros((rounds * s, 2)), w.moving_vel.reshape(-1, 2)])
    rad = np.concatenate([np.tile(w.static[:, 2], rounds), np.tile(w.moving_r, rounds)])
    return Obstacles(pos_m=pos, radius_m=rad, vel_mps=vel, margin_m=margin)


class CbfQpMethod(NoneMethod):
    gamma = float(os.environ.get("CBF_GAMMA", 0.13))
    def __init__(self, uav: dict, rounds: int, **_: Any) -> None:
        super().__init__(uav)
        self.rounds = rounds
        tune = {"norm_polygon_sides": 8, **json.loads(os.environ.get("CBF_TUNE", "{}"))}
        self.filter = SafetyFilter(SafetyConfig(dt_s=DT_S, a_max_mps2=uav["a_max_mps2"], v_max_mps=uav["v_max_mps"],
                                                pair_margin_m=CTRL_MARGIN_M, gamma=self.gamma, **tune), dim=2)
        self.solves = 0

    def command(self, w: World) -> Command:
        u = np.zeros_like(w.pos)
        act = np.flatnonzero(w.active)
        if act.size:
            off = np.column_stack([w.round_of * ROUND_SPACING_M, np.zeros_like(w.round_of)]).astype(float)
            u_nom = accel_towards(nominal_velocity(w.pos, w.goal, self.uav, w.guide, w.uav_index), w.vel, self.uav)
            res = self.filter.solve((w.pos + off)[act], w.vel[act], u_nom[act], self.uav["radius_m"],
                                    _offset_obstacles(w, self.rounds, CTRL_MARGIN_M))
            u[act] = res.u_mps2
            self.solves += act.size  # every active UAV is part of this step's cluster QP
        return Command("acc", w.pos, w.vel, u)


class MpcMethod(NoneMethod):
    def __init__(self, uav: dict, rounds: int, always: bool = False, qp_observer: QpObserver | None = None,
                 **_: Any) -> None:
        super().__init__(uav)
        self.rounds = rounds
        self.config = mpc_config(uav)
        trig = EventTrigger(dt_s=DT_S, pair_margin_m=CTRL_MARGIN_M, min_remaining_steps=self.config.horizon // 2,
                            pos_tol_m=0.5, vel_tol_mps=1.0, always=always)
        self.ctl = EventTriggeredMpc(self.config, rounds * N_UAV, trig, observer=qp_observer)

    @property
    def solves(self) -> int:
        return self.ctl.uav_solve_count

    def command(self, w: World) -> Command:
        off = np.column_stack([w.round_of * ROUND_SPACING_M, np.zeros_like(w.round_of)]).astype(float)
        obs = _offset_obstacles(w, self.rounds, CTRL_MARGIN_M)
        ref = None
        if w.guide is not None and w.uav_index is not None:
            guide, uav_index = w.guide, w.uav_index

            def ref(idx: np.ndarray) -> np.ndarray:  # only the UAVs re-planned (the guide walk is costly)
                return guide.reference(w.pos[idx], w.vel[idx], uav_index[idx], self.config.horizon, DT_S,
                                       self.uav) + off[idx, None]
        out = self.ctl.step(w.pos + off, w.vel, w.goal + off, self.uav["radius_m"], obs, ref_pos_m=ref,
                            active=w.active)
        return Command("acc", out.ref_pos_m - off, out.ref_vel_mps, out.u_mps2)


def mpc_config(uav: dict) -> MpcConfig:
    tune = {"horizon": 15, "w_track": 0.1, "w_terminal": 0.5, "w_vel": 1.0, "slack_linear": 1e4,
            "slack_quadratic": 1e3, "per_uav_solves": True, "backoff_m": 0.03,
            "osqp_settings": {"eps_abs": 3e-3, "eps_rel": 3e-3, "adaptive_rho_interval": 25},
            **json.loads(os.environ.get("MPC_TUNE", "{}"))}
    return MpcConfig(dt_s=DT_S, a_max_mps2=uav["a_max_mps2"], v_max_mps=uav["v_max_mps"],
                     pair_margin_m=CTRL_MARGIN_M, **tune)


class OrcaMethod(NoneMethod):
    neighbor_dist_m, max_neighbors, time_horizon_s, time_horizon_obst_s = 15.0, 10, 3.0, 2.5

    def __init__(self, uav: dict, rounds: int, static: np.ndarray, moving_r: np.ndarray, **_: Any) -> None:
        import pyrvo

        super().__init__(uav)
        self.rng = np.random.default_rng(0)
        self.sims = []
        # Every pair keeps r_a + r_b + CTRL_MARGIN_M like the other methods: ORCA adds both agents'
        # radii, so each agent (and each obstacle polygon) carries half the margin.
        half = 0.5 * CTRL_MARGIN_M
        rad = uav["radius_m"] + half
        for _r in range(rounds):
            sim = pyrvo.RVOSimulator()
            sim.set_time_step(DT_S)
            sim.set_agent_defaults(self.neighbor_dist_m, self.max_neighbors, self.time_horizon_s,
                                   self.time_horizon_obst_s, rad, uav["v_max_mps"])
            for _i in range(N_UAV):
                sim.add_agent((0.0, 0.0))
            for mr in moving_r:
                sim.add_agent((1e6, 1e6))
                sim.set_agent_radius(sim.get_num_agents() - 1, float(mr) + half)
                sim.set_agent_max_speed(sim.get_num_agents() - 1, 2 * uav["v_max_mps"])
            ang = np.arange(12) * 2 * math.pi / 12
            for x, y, r in static:
                big = (r + half) / math.cos(math.pi / 12)  # circumscribed: covers the cylinder + half margin
                sim.add_obstacle([(float(x + big * math.cos(a)), float(y + big * math.sin(a))) for a in ang])
            sim.process_obstacles()
            self.sims.append(sim)
        self.solves = 0

    def command(self, w: World) -> Command:
        v_pref = nominal_velocity(w.pos, w.goal, self.uav, w.guide, w.uav_index)
        v_pref += self.rng.uniform(-1e-3, 1e-3, v_pref.shape)
        v_new = np.zeros_like(w.pos)
        for r, sim in enumerate(self.sims):
            base = r * N_UAV
            if not w.active[base:base + N_UAV].any():
                continue
            for i in range(N_UAV):
                k = base + i
                if w.active[k]:
                    sim.set_agent_position(i, (float(w.pos[k, 0]), float(w.pos[k, 1])))
                    sim.set_agent_velocity(i, (float(w.vel[k, 0]), float(w.vel[k, 1])))
                    sim.set_agent_pref_velocity(i, (float(v_pref[k, 0]), float(v_pref[k, 1])))
                else:  # retired: parked far away, out of everyone's neighbourhood
                    sim.set_agent_position(i, (1e6 + 100.0 * (r * N_UAV + i), -1e6))
                    sim.set_agent_pref_velocity(i, (0.0, 0.0))
            for j in range(w.moving_r.shape[0]):
                p, v = w.moving_pos[r, j], w.moving_vel[r, j]
                sim.set_agent_position(N_UAV + j, (float(p[0]), float(p[1])))
                sim.set_agent_velocity(N_UAV + j, (float(v[0]), float(v[1])))
                sim.set_agent_pref_velocity(N_UAV + j, (float(v[0]), float(v[1])))
            sim.do_step()
            for i in range(N_UAV):
                if w.active[base + i]:
                    nv = sim.get_agent_velocity(i)
                    v_new[base + i] = (nv.x, nv.y)
                    self.solves += 1
        return Command("vel", w.pos, v_new, np.zeros_like(w.pos))


def make_method(name: str, uav: dict, rounds: int, scene: Scene, arena: dict | None = None,
                qp_observer: QpObserver | None = None) -> Any:
    """qp_observer: sees every QP the MPC methods solve (bench qp records its corpus so)."""
    n_views = 3 if (arena or ARENA).get("moving_walls", "bounce") == "bounce" else 1
    kw = {"uav": uav, "rounds": rounds, "static": scene.static, "moving_r": np.tile(scene.moving[:, 4], n_views),
          "qp_observer": qp_observer}
    factories: dict[str, Callable[..., Any]] = {
        "dcbf_mpc_event": lambda **k: MpcMethod(always=False, **k),
        "dcbf_mpc_time": lambda **k: MpcMethod(always=True, **k),
        "cbf_qp": CbfQpMethod, "orca": OrcaMethod, "apf": ApfMethod, "none": NoneMethod}
    return factories[name](**kw)


# -- one scene: every method, every round, one plant ------------------------------------------------------
def simulate_scene(job: tuple[dict, dict, dict, float, float, list[str], float],
                   qp_observer: QpObserver | None = None) -> dict:
    arena, uav, scene_json, dt, limit, methods, physics_hz = job
    scene = campaign_from_json({"arena": arena, "uav": uav, "dt_s": dt, "time_limit_s": limit,
                                "scenes": [scene_json]}).scenes[0]
    n_m, rounds, r_uav = len(methods), scene.rounds, uav["radius_m"]
    per = rounds * N_UAV
    starts, movs = zip(*(round_perturbation(scene, k, uav["v_max_mps"]) for k in range(rounds)), strict=True)
    start_xy = np.concatenate(starts)  # (per, 2), round-major
    mov0 = np.stack(movs) if scene.moving.shape[0] else np.zeros((rounds, 0, 5))
    goal_xy = np.tile(scene.goals, (rounds, 1))
    round_of = np.repeat(np.arange(rounds), N_UAV)
    uav_index = np.tile(np.arange(N_UAV), rounds)
    guide = GuideField(scene.static, scene.goals, arena, r_uav)
    ctrls = [make_method(m, uav, rounds, scene, arena, qp_observer) for m in methods]
    alt = -arena.get("altitude_m", ARENA["altitude_m"])
    total = n_m * per
    plant = BatchPlant(total, physics_hz=physics_hz, frame_hz=FRAME_HZ)
    drag_per_s = plant.airframe.drag_linear_nspm / plant.airframe.mass_kg
    plant.start_airborne(np.column_stack([np.tile(start_xy, (n_m, 1)), np.full(total, alt)]))
    slot = np.arange(total)  # plant row -> vehicle id (method-major, then round, then UAV)
    active = np.ones(total, dtype=bool)
    arrived = np.zeros(total, dtype=bool)
    crashed = np.zeros((n_m, rounds), dtype=bool)
    finish_t = np.full((n_m, rounds), np.nan)
    min_clear = np.full((n_m, rounds), np.inf)
    crash_kind = np.full((n_m, rounds), "", dtype=object)
    max_speed = np.zeros(n_m)
    flown_s = np.zeros(n_m)
    ctrl_s = np.zeros(n_m)
    shared_s, vehicle_steps = 0.0, np.zeros(n_m)
    static = scene.static
    frames = int(round(dt / plant.frame_dt_s))
    t = 0.0
    steps = int(math.ceil(limit / dt - 1e-9))
    for _k in range(steps):
        if not active.any():
            break
        pos3 = np.full((total, 3), np.nan)
        vel3 = np.zeros((total, 3))
        pos3[slot], vel3[slot] = plant.state.pos_ned_m, plant.state.vel_ned_mps
        mp_pos, mp_vel, mp_r = seen_moving(mov0, t, arena)
        sp_pos = np.full((total, frames, 3), np.nan)
        sp_vel = np.zeros((total, frames, 3))
        sp_acc = np.full((total, frames, 3), np.nan)
        tau = np.arange(frames) * plant.frame_dt_s
        for m, ctrl in enumerate(ctrls):
            sl = slice(m * per, (m + 1) * per)
            act = active[sl]
            if not act.any():
                continue
            w = World(np.nan_to_num(pos3[sl, :2], nan=0.0) + np.where(act, 0.0, 1e6 * (1 + np.arange(per)))[:, None],
                      vel3[sl, :2], goal_xy, act, round_of, static, mp_pos, mp_vel, mp_r, guide,
                      uav_index)
            t0 = time.perf_counter()
            cmd = ctrl.command(w)
            ctrl_s[m] += time.perf_counter() - t0
            if cmd.kind == "acc":
                p = cmd.ref_pos[:, None] + cmd.ref_vel[:, None] * tau[None, :, None] \
                    + 0.5 * cmd.u[:, None] * tau[None, :, None] ** 2
                v = cmd.ref_vel[:, None] + cmd.u[:, None] * tau[None, :, None]
                sp_acc[sl, :, :2] = cmd.u[:, None]
                sp_acc[sl, :, 2] = 0.0
            else:
                p = w.pos[:, None] + cmd.ref_vel[:, None] * tau[None, :, None]
                v = np.broadcast_to(cmd.ref_vel[:, None], p.shape)
            sp_pos[sl, :, :2], sp_vel[sl, :, :2] = p, v
        sp_pos[:, :, 2] = alt
        # Feedback linearisation of the airframe's linear drag (known here: the bench owns its plant):
        # each method's acceleration is what the vehicle should do, so the drag the plant will feel
        # at the commanded velocity goes into the feed-forward. PX4's velocity integrator would
        # otherwise have to learn it anew at every turn, a lag every method pays in tracking error.
        # Velocity methods (ORCA) have no feed-forward of their own: theirs is the drag alone.
        sp_acc[:, :, :2] = np.nan_to_num(sp_acc[:, :, :2]) + drag_per_s * sp_vel[:, :, :2]
        t0 = time.perf_counter()
        for f in range(frames):
            plant.set_targets(sp_pos[slot, f], sp_vel[slot, f], sp_acc[slot, f])
            plant.run_frame()
            method_of = slot // per
            np.add.at(vehicle_steps, method_of, 1)
            tf = t + (f + 1) * plant.frame_dt_s
            p = plant.state.pos_ned_m[:, :2]
            rnd = (slot % per) // N_UAV
            flat_round = method_of * rounds + rnd
            kinds = np.full((3, slot.shape[0]), np.inf)  # clearance to static, moving, other UAVs
            if static.shape[0]:
                d = np.hypot(p[:, None, 0] - static[None, :, 0], p[:, None, 1] - static[None, :, 1]) - static[:, 2]
                kinds[0] = d.min(axis=1) - r_uav
            if mov0.shape[1]:
                mpp, _ = moving_state(mov0, tf, arena)
                d = np.linalg.norm(p[:, None] - mpp[rnd], axis=2) - scene.moving[None, :, 4]
                kinds[1] = d.min(axis=1) - r_uav
            # UAV-UAV within a round: scatter into (method*round, N_UAV) with NaN for gone UAVs.
            grid = np.full((n_m * rounds, N_UAV, 3), np.nan)
            grid[flat_round, slot % N_UAV] = plant.state.pos_ned_m
            dd = np.linalg.norm(grid[:, :, None] - grid[:, None, :], axis=3) - 2 * r_uav
            dd[:, np.arange(N_UAV), np.arange(N_UAV)] = np.inf
            kinds[2] = np.nan_to_num(dd, nan=np.inf).min(axis=2)[flat_round, slot % N_UAV]
            clear = kinds.min(axis=0)
            np.minimum.at(min_clear.reshape(-1), flat_round, clear)
            speed = np.linalg.norm(plant.state.vel_ned_mps[:, :2], axis=1)
            np.maximum.at(max_speed, method_of, speed)
            np.add.at(flown_s, method_of, plant.frame_dt_s)
            hit = clear < 0.0
            if hit.any():
                for row in np.flatnonzero(hit):
                    mm, rr = divmod(int(flat_round[row]), rounds)
                    if not crashed[mm, rr]:
                        crashed[mm, rr] = True
                        finish_t[mm, rr] = tf
                        crash_kind[mm, rr] = ("static", "moving", "uav")[int(np.argmin(kinds[:, row]))]
            home = np.linalg.norm(p - goal_xy[slot % per], axis=1) < GOAL_TOL_M
            arrived[slot[home]] = True
            gone = crashed.reshape(-1)[flat_round] | home
            if gone.any():
                active[slot[gone]] = False
                plant.keep(~gone)
                slot = slot[~gone]
                # A round whose last UAV just arrived (no crash) is a success at tf.
                for fr in np.unique(flat_round[gone]):
                    mm, rr = divmod(int(fr), rounds)
                    ids = mm * per + rr * N_UAV + np.arange(N_UAV)
                    if not crashed[mm, rr] and arrived[ids].all() and np.isnan(finish_t[mm, rr]):
                        finish_t[mm, rr] = tf
            if slot.size == 0:
                break
        shared_s += time.perf_counter() - t0
        t += dt
    success = ~crashed & ~np.isnan(finish_t)
    share = vehicle_steps / max(vehicle_steps.sum(), 1)
    out = {}
    for m, name in enumerate(methods):
        solves = getattr(ctrls[m], "solves", 0)
        out[name] = {"success": success[m].tolist(), "crash": crashed[m].tolist(),
                     "time_s": np.where(success[m], finish_t[m], np.nan).tolist(),
                     "crash_kind": [str(k) for k in crash_kind[m]],
                     "crash_time_s": np.where(crashed[m], finish_t[m], np.nan).tolist(),
                     "min_clear_m": min_clear[m].tolist(), "solves": int(solves), "flown_s": float(flown_s[m]),
                     "max_speed_mps": float(max_speed[m]), "wall_s": float(ctrl_s[m] + share[m] * shared_s),
                     "ctrl_s": float(ctrl_s[m])}
    out["_plant_s"] = shared_s
    return out


# -- the campaign ----------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenes", type=int, default=100)
    p.add_argument("--rounds", type=int, default=50, help="rounds per generated scene")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated subset of {','.join(METHODS)}")
    p.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                   help="worker processes (the local pool, or a --dask local cluster)")
    p.add_argument("--dask", metavar="SCHEDULER",
                   help="run the scenes as Dask tasks: 'local' starts a LocalCluster of --workers processes, "
                        "an address (tcp://HOST:8786) uses a running `dask scheduler` and its workers")
    p.add_argument("--scenario-file", help="read the scenes from this JSON file instead of generating them")
    p.add_argument("--write-scenario-file", help="write the scenes (generated or read) to this JSON file")
    p.add_argument("--time-limit", type=float, default=None, help="override time_limit_s (s)")
    p.add_argument("--physics-hz", type=float, default=PHYSICS_HZ)
    p.add_argument("--json", action="store_true")
    p.add_argument("--plots", help="directory for per-scene CSR/CCR plots like the paper's Figures 8-9")


def _load(args: argparse.Namespace) -> Campaign:
    if args.scenario_file:
        try:
            data = json.loads(Path(args.scenario_file).read_text())
        except OSError as exc:
            raise ScenarioError(f"cannot read scenario file {args.scenario_file}: {exc}") from None
        except json.JSONDecodeError as exc:
            raise ScenarioError(f"scenario file {args.scenario_file} is not JSON: {exc}") from None
        return campaign_from_json(data)
    if args.scenes < 1 or args.rounds < 1:
        raise ScenarioError("--scenes and --rounds must be >= 1")
    return generate_campaign(args.scenes, args.rounds, args.seed)


def summarise(methods: list[str], results: list[dict]) -> dict[str, dict]:
    summary = {}
    for name in methods:
        rs = [r[name] for r in results]
        succ = np.concatenate([r["success"] for r in rs])
        crash = np.concatenate([r["crash"] for r in rs])
        times = np.concatenate([r["time_s"] for r in rs])
        n = succ.size
        flown = sum(r["flown_s"] for r in rs)
        summary[name] = {
            "csr": round(float(succ.mean()), 4), "ccr": round(float(crash.mean()), 4),
            "timeout_rate": round(float((~succ.astype(bool) & ~crash.astype(bool)).mean()), 4),  # counted: no -0.0
            "mean_time_s": round(float(np.nanmean(times)), 3) if succ.any() else None,
            "min_separation_m": round(float(min(min(r["min_clear_m"]) for r in rs)), 3),
            "median_round_min_separation_m": round(float(np.median(np.concatenate([r["min_clear_m"] for r in rs]))), 3),
            "solves_per_uav_s": round(sum(r["solves"] for r in rs) / max(flown, 1e-9), 3),
            "max_speed_mps": round(max(r["max_speed_mps"] for r in rs), 3),
            "wall_s": round(sum(r["wall_s"] for r in rs), 2),
            "controller_s": round(sum(r["ctrl_s"] for r in rs), 2),
            "rounds": n,
            "per_scene_csr": [round(float(np.mean(r["success"])), 4) for r in rs],
            "per_scene_ccr": [round(float(np.mean(r["crash"])), 4) for r in rs],
        }
    return summary


def plot(out: Path, summary: dict[str, dict]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    paths = []
    figures = (("per_scene_csr", "cluster success rate", 8), ("per_scene_ccr", "cluster crash rate", 9))
    for key, label, fig_no in figures:
        fig, ax = plt.subplots(figsize=(9, 4))
        for name, s in summary.items():
            vals = s[key]
            ax.plot(np.arange(1, len(vals) + 1), vals, marker="o", markersize=3, linewidth=1,
                    label=f"{name} (mean {np.mean(vals):.3f})")
        ax.set_xlabel("scene")
        ax.set_ylabel(label)
        ax.set_title(f"{label.capitalize()} of each scene (cf. the paper's Figure {fig_no})")
        ax.set_ylim(-0.02, 1.02)
        ax.legend(fontsize=7)
        path = out / f"avoidance_{key}.png"
        fig.savefig(path, dpi=120, bbox_inches="tight")
        plt.close(fig)
        paths.append(path)
    return paths


def run_on_dask(scheduler: str, jobs: list[tuple], workers: int, rounds: list[int],
                progress: Callable[[int], None]) -> tuple[list[dict], int]:
    """The scenes as Dask tasks of about TASK_ROUNDS rounds each (consecutive scenes grouped until they
    hold that many; a scene is never split, it is one batch of its rounds), so Dask's ~1 ms per task is
    noise; results in scene order. The rounds are deterministic and each scene is batched exactly as in
    the process pool, so the JSON is the pool run's (but for the timings). Returns the results and the
    number of workers that served them."""
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise ScenarioError("--dask needs the 'distributed' package: pip install -e '.[dask]'") from None
    with contextlib.ExitStack() as stack:
        if scheduler == "local":
            cluster = stack.enter_context(LocalCluster(n_workers=max(1, workers), threads_per_worker=1,
                                                       processes=True, dashboard_address=None))
            client = stack.enter_context(Client(cluster))
        else:
            try:
                client = stack.enter_context(Client(scheduler, timeout=10))
            except OSError as exc:
                raise ScenarioError(f"no Dask scheduler at {scheduler}: {exc}") from None
        # pure=False: two scenes with equal parameters are still two tasks
        n_workers = len(client.scheduler_info().get("workers", {}))
        groups: list[list[int]] = [[]]
        for k in range(len(rounds)):
            if sum(rounds[i] for i in groups[-1]) >= TASK_ROUNDS:
                groups.append([])
            groups[-1].append(k)
        futures = client.map(simulate_scenes, [[jobs[k] for k in g] for g in groups], pure=False)
        index = {f.key: g for f, g in zip(futures, groups, strict=True)}
        results: list[dict | None] = [None] * len(jobs)
        for fut in as_completed(futures):
            for k, result in zip(index[fut.key], fut.result(), strict=True):
                results[k] = result
                progress(rounds[k])
    return [r for r in results if r is not None], n_workers


def simulate_scenes(jobs: list[tuple]) -> list[dict]:
    """One Dask task: several scenes one after the other."""
    return [simulate_scene(job) for job in jobs]


def run(args: argparse.Namespace) -> int:
    methods = [m.strip() for m in str(args.methods).split(",") if m.strip()]
    unknown = [m for m in methods if m not in METHODS]
    if not methods or unknown:
        print(f"bench avoidance: unknown method(s) {unknown}; choose from {','.join(METHODS)}")
        return 2
    try:
        camp = _load(args)
    except ScenarioError as exc:
        print(f"bench avoidance: {exc}")
        return 2
    if args.time_limit is not None:
        camp.time_limit_s = float(args.time_limit)
    if args.write_scenario_file:
        Path(args.write_scenario_file).write_text(json.dumps(camp.to_json(), indent=1))
    jobs = [(camp.arena, camp.uav, s.to_json(), camp.dt_s, camp.time_limit_s, methods, float(args.physics_hz))
            for s in camp.scenes]
    # Compile (or load) the plant's numba kernel once here: forked workers inherit it instead of
    # each compiling its own, and the compile stays out of the measured time.
    BatchPlant(1, physics_hz=float(args.physics_hz), frame_hz=FRAME_HZ).run_frame()
    t0 = time.perf_counter()
    workers = max(1, min(int(args.workers), len(jobs)))
    # Progress over rounds on stderr (drawn only on a terminal, disable=None), so stdout keeps
    # the JSON as its last line.
    bar = tqdm(total=sum(s.rounds for s in camp.scenes), desc="bench avoidance", unit="round", file=sys.stderr,
               disable=None)
    results: list[dict] = []
    with bar, contextlib.ExitStack() as stack:
        if args.dask:
            try:
                results, workers = run_on_dask(str(args.dask), jobs, workers, [s.rounds for s in camp.scenes],
                                               bar.update)
            except ScenarioError as exc:
                print(f"bench avoidance: {exc}")
                return 2
        else:
            if workers == 1:
                answers = map(simulate_scene, jobs)
            else:
                answers = stack.enter_context(mp.get_context("fork").Pool(workers)).imap(simulate_scene, jobs,
                                                                                         chunksize=1)
            for scene, result in zip(camp.scenes, answers, strict=True):
                results.append(result)
                bar.update(scene.rounds)
    wall = time.perf_counter() - t0
    summary = summarise(methods, results)
    report: dict[str, Any] = {"scenes": len(camp.scenes), "rounds": int(sum(s.rounds for s in camp.scenes)),
                              "wall_s": round(wall, 2), "workers": workers, "physics_hz": float(args.physics_hz),
                              "plant_s": round(sum(r["_plant_s"] for r in results), 2), "methods": summary}
    if "dcbf_mpc_event" in summary and "dcbf_mpc_time" in summary and summary["dcbf_mpc_time"]["solves_per_uav_s"]:
        report["event_solve_saving"] = round(1.0 - summary["dcbf_mpc_event"]["solves_per_uav_s"]
                                             / summary["dcbf_mpc_time"]["solves_per_uav_s"], 4)
    if args.plots:
        report["plots"] = [str(p) for p in plot(Path(args.plots), summary)]
    if not args.json:
        for name, s in summary.items():
            print(f"{name:15s} csr {s['csr']:.3f} ccr {s['ccr']:.3f} timeout {s['timeout_rate']:.3f} "
                  f"t {s['mean_time_s']} minsep {s['min_separation_m']} solves/uav/s {s['solves_per_uav_s']} "
                  f"wall {s['wall_s']} s")
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="bench_avoidance")
    add_arguments(parser)
    sys.exit(run(parser.parse_args(sys.argv[1:])))
