"""One scene of `bench avoidance` (bench/bench_avoidance.py) flown by every method on every round
at once: the controllers' steps, the setpoints streamed to one batch plant, and the collision and
arrival checks of every frame.

Episode rules: a UAV within GOAL_TOL_M of its goal has arrived and is retired from the round
(it lands: no longer flown, checked or avoided). A round is a success when all 5 UAVs arrive
by time_limit_s with no collision, a crash at the first collision (UAV-UAV distance < 2 r or
UAV-obstacle horizontal distance < r + obstacle r, checked on the plant's true positions after
every 50 Hz frame), a timeout otherwise. CSR = successes / rounds (eq 39), CCR = crashes /
rounds (eq 40).
"""

from __future__ import annotations

import math
import time

import numpy as np

from autopilot_sim.batch_plant import BatchPlant
from bench.avoidance_methods import GuideField, World, make_method
from bench.avoidance_scenes import ARENA, N_UAV, campaign_from_json, moving_state, round_perturbation, seen_moving
from gcs.control.mpc_solver import QpObserver

GOAL_TOL_M = 1.0
PHYSICS_HZ = 100.0  # see tests/test_batch_plant.py for the difference to 250 Hz
FRAME_HZ = 50.0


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

