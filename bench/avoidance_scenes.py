"""Scenes and campaigns of `bench avoidance` (bench/bench_avoidance.py): the constants every part
shares, the scenario file, the scene generator and each round's perturbation, and where the moving
obstacles are (and what the controllers are told about them).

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
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

ARENA = {"x_min": -30.0, "x_max": 30.0, "y_min": -20.0, "y_max": 20.0, "altitude_m": 10.0, "moving_walls": "bounce"}
UAV = {"radius_m": 0.4, "v_max_mps": 5.0, "a_max_mps2": 3.0}
DT_S = 0.2
TIME_LIMIT_S = 30.0
N_UAV = 5
# Clearance every method keeps beyond the radii: the plant (PX4 cascade, jerk-limited smoothing)
# lags a double-integrator plan with 3 m/s^2 steps by up to ~0.9 m (0.44 m on average).
CTRL_MARGIN_M = 0.8


class ScenarioError(ValueError):
    """A scenario file or option that cannot be used, with what is wrong."""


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

