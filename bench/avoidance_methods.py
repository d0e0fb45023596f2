"""The methods `bench avoidance` compares (bench/bench_avoidance.py), their shared guidance and
nominal law, and what a controller sees and answers at a control step (World, Command).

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
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from bench.avoidance_scenes import ARENA, CTRL_MARGIN_M, DT_S, N_UAV, Scene
from gcs.control.barrier import Obstacles
from gcs.control.geometry import clip_norm
from gcs.control.mpc import EventTrigger, EventTriggeredMpc, MpcConfig
from gcs.control.mpc_solver import QpObserver
from gcs.control.safety import SafetyConfig, SafetyFilter

METHODS = ("dcbf_mpc_event", "dcbf_mpc_time", "cbf_qp", "orca", "apf", "none")
ROUND_SPACING_M = 1.0e4  # controllers see the rounds of a scene side by side, this far apart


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
    A UAV's guide direction is the negative gradient of its goal's field, bilinearly interpolated
    (outside the arena: the field at the nearest point of it plus the distance there, see _interp);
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
        """The field at pos, bilinear on the grid. Beyond the grid (the arena) it goes on as the
        straight way back: the value at the nearest grid point plus the distance to it. Clipped
        alone, the field would be flat outside, so a UAV pushed out of the arena (by a moving
        obstacle, or cutting a corner) was steered along the wall outside and then away for good
        (ties among the 32 headings); now the field rises outward and leads it back in."""
        lo = np.array([self.x0, self.y0])
        inside = np.clip(pos, lo, lo + (np.array(self.shape) - 1) * self.cell_m)
        beyond = np.linalg.norm(pos - inside, axis=1)
        fx = np.clip((inside[:, 0] - self.x0) / self.cell_m, 0, self.shape[0] - 1.001)
        fy = np.clip((inside[:, 1] - self.y0) / self.cell_m, 0, self.shape[1] - 1.001)
        i, j = fx.astype(int), fy.astype(int)
        tx, ty = fx - i, fy - j
        return ((1 - tx) * (1 - ty) * field[gi, i, j] + tx * (1 - ty) * field[gi, i + 1, j]
                + (1 - tx) * ty * field[gi, i, j + 1] + tx * ty * field[gi, i + 1, j + 1]) + beyond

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
            "slack_quadratic": 1e3, "per_uav_solves": True, "backoff_m": 0.03, "qp_backend": "ipm",
            # for MPC_TUNE='{"qp_backend": "osqp"}' (the campaign's backend before ipm)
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

