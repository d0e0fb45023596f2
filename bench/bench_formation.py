"""`uavcluster bench formation`: the paper's Table 1 formation experiment, flown on the emulator's plant.

Setup (documented choices where the paper is silent):
- UAVs start at Table 1's positions (x north, y east, metres), 20 m up, cruising at the
  reference velocity. Formation: each UAV's slot lies at its Table 1 "expected angle" off the
  virtual leader's rear axis (positive = right), 0, 10, 20, 10, 20 m behind it (UAV 1 leads).
- Reference trajectory: a virtual leader flying east at 7.5 m/s (the middle of the paper's
  5-10 m/s speed range) at 20 m. Its start is the point that minimises the worst UAV's lower
  bound below (a grid search), i.e. where the formation can be joined soonest.
- Control: complete communication graph, consensus law eq 15 (see gcs/control/consensus.py),
  sampled every 0.2 s, PSO velocity over 7 steps of 0.2 s with the chain's own response as
  its model and the rest of the join as its tail cost (gcs/control/pso.py); with a PSO
  velocity the law's position terms act inside a 1 m band. The chains are integrated on the
  GCS side and streamed as position/velocity setpoints every 20 ms to the emulator's vehicles
  (nonlinear eq 3 physics with their PX4-style onboard controller, MPC_XY_VEL_MAX set to the
  10 m/s limit), with a PID acceleration correction on each vehicle's tracking error and a
  drag feed-forward (gcs/control/tracking.py). The chain's acceleration is not sent as
  feed-forward: the emulator's cascade derives it from its own smoothed velocity setpoint and
  would count it twice.
- The UAVs fly 8 s of trimmed straight cruise before t = 0 and pass Table 1's positions then.
- Limits (eq 18): speed 5-10 m/s (5 m/s as a minimum along the track), 5 m/s^2 horizontal
  acceleration (PX4's MPC_ACC_HOR_MAX), 8 m/s^3 jerk, 45 deg tilt. They are checked on the
  vehicles (max_speed_mps, min_along_track_speed_mps, max_accel_mps2); the chains fly inside
  them (9.65 m/s, 5.3 m/s along, 4.2 m/s^2) because the vehicles lag their chains a little.

Lower bound: for each UAV, the relative displacement d to its slot (the slot moves with the
reference). Any manoeuvre's average relative velocity d/T lies in the convex set of feasible
velocities minus the reference's, which bounds T from below; so do the time-optimal rest-to-rest
bounds of the issue (T = 2 sqrt(d/a) if d <= v^2/a, else d/v + v/a) on the along-track axis
(relative speed limit 10 - 7.5 ahead, 7.5 - 5 behind) and on the cross-track axis (relative
speed limit sqrt(10^2 - 5^2), the largest cross-track speed in the set). The bound is the
largest of these, for the worst UAV, with the full eq 18 limits (not the chains' margins).

Prints one JSON object last: converge_time_s, lower_bound_s, ratio, final_error_m,
disturbed_final_error_m, no_pso_converge_time_s, max_speed_mps, max_accel_mps2, and more.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gcs.control.consensus import ConsensusFormation, ConsensusGains, Leader, Limits, ReferenceState
from gcs.control.formation import Formation
from gcs.control.graph import Graph
from gcs.control.pso import PsoSettings, VelocityPso
from gcs.control.tracking import TrackingPid

TABLE1 = Path(__file__).parent / "data" / "paper_table1_initial_conditions.csv"
RANGES_M = (0.0, 10.0, 20.0, 10.0, 20.0)
ALTITUDE_M = 20.0
REF_SPEED_MPS = 7.5
HEADING_RAD = math.pi / 2  # east
CONTROL_DT_S = 0.2
TOLERANCE_M = 0.5


def load_table1(path: Path = TABLE1) -> tuple[np.ndarray, np.ndarray]:
    rows = [r for r in csv.reader(line for line in path.read_text().splitlines() if not line.startswith("#"))]
    header, data = rows[0], rows[1:]
    ix = {name: header.index(name) for name in ("expected_angle_rad", "x_m", "y_m")}
    angles = np.array([float(r[ix["expected_angle_rad"]]) for r in data])
    pos = np.array([[float(r[ix["x_m"]]), float(r[ix["y_m"]])] for r in data])
    return angles, pos


def rest_to_rest_s(d: float, v: float, a: float) -> float:
    d = abs(d)
    return 2 * math.sqrt(d / a) if d <= v * v / a else d / v + v / a


def average_velocity_bound_s(d: np.ndarray, limits: Limits, ref_vel: np.ndarray, heading: float) -> float:
    """Smallest T with ref_vel + d/T feasible (speed <= max, along-track >= min).

    In s = 1/T both conditions are convex and hold at s = 0 (the reference itself is feasible),
    so the feasible s form an interval [s_lo, s_hi] around 0 and T = 1/s_hi in closed form:
    |ref + s d|^2 <= v_max^2 is a quadratic's upper root, the along-track minimum a half-line."""
    e = np.array([math.cos(heading), math.sin(heading)])
    a, b = float(d @ d), 2.0 * float(ref_vel @ d)
    c = float(ref_vel @ ref_vel) - (limits.speed_max_mps + 1e-12) ** 2
    s_hi = math.inf if a == 0.0 else (-b + math.sqrt(max(b * b - 4.0 * a * c, 0.0))) / (2.0 * a)
    along = float(d @ e)
    if limits.along_track_min_mps is not None and along < 0.0:
        s_hi = min(s_hi, (float(ref_vel @ e) - limits.along_track_min_mps + 1e-12) / -along)
    return 0.0 if s_hi >= 1e6 else 1.0 / s_hi


def lower_bound_s(start_xy: np.ndarray, slots_xy: np.ndarray, limits: Limits, ref_speed: float, heading: float
                  ) -> tuple[float, list[float]]:
    e = np.array([math.cos(heading), math.sin(heading)])
    c = np.array([-e[1], e[0]])
    ref_vel = ref_speed * e
    a = limits.horizontal_acc_max_mps2
    v_ahead = limits.speed_max_mps - ref_speed
    v_behind = ref_speed - (limits.along_track_min_mps or 0.0)
    # Across the track the relative speed is the absolute one: at most sqrt(v_max^2 - v_min^2),
    # reached while dropping back at the along-track minimum (sqrt(v_max^2 - v_ref^2), used
    # before, is no bound: it let UAV 4's bound, 12.36 s, exceed a feasible 10.3 s join).
    v_min = min(limits.along_track_min_mps or 0.0, limits.speed_max_mps)
    v_cross = math.sqrt(max(limits.speed_max_mps**2 - v_min**2, 0.0))
    per_uav = []
    for d in slots_xy - start_xy:
        along, cross = float(d @ e), float(d @ c)
        t_along = rest_to_rest_s(along, v_ahead if along > 0 else v_behind, a)
        t_cross = rest_to_rest_s(cross, v_cross, a)
        per_uav.append(max(t_along, t_cross, average_velocity_bound_s(d, limits, ref_vel, heading)))
    return max(per_uav), per_uav


def best_leader_start(start_xy: np.ndarray, formation: Formation, limits: Limits) -> np.ndarray:
    off = formation.offsets_ned(HEADING_RAD)[:, :2]
    best, best_t = None, math.inf
    for x in np.arange(-80.0, 80.1, 2.0):
        for y in np.arange(-40.0, 100.1, 2.0):
            t, _ = lower_bound_s(start_xy, np.array([x, y]) + off, limits, REF_SPEED_MPS, HEADING_RAD)
            if t < best_t:
                best, best_t = np.array([x, y]), t
    return best


@dataclass
class RunTrace:
    t_s: np.ndarray
    err_m: np.ndarray  # (T, n) distance to slot
    err_xy_m: np.ndarray  # (T, n, 2) signed north/east error
    vel_err_mps: np.ndarray  # (T, n)
    pos_m: np.ndarray  # (T, n, 3)
    speed_mps: np.ndarray  # (T, n) plant, horizontal
    along_mps: np.ndarray  # (T, n) plant, along the reference heading
    accel_mps2: np.ndarray  # (T, n) plant, horizontal
    sp_speed_mps: np.ndarray  # (T, n) setpoints
    sp_accel_mps2: np.ndarray
    chain_err_m: np.ndarray  # (T, n) GCS chain to slot
    lag_m: np.ndarray  # (T, n) vehicle to its chain
    slots_m: np.ndarray  # (T, n, 3)

    def converge_time_s(self, tol: float = TOLERANCE_M, err: np.ndarray | None = None) -> float | None:
        bad = np.nonzero(((self.err_m if err is None else err) > tol).any(axis=1))[0]
        if len(bad) == 0:
            return 0.0
        if bad[-1] == len(self.t_s) - 1:
            return None  # never settled
        return float(self.t_s[bad[-1] + 1])


def _send(fleet, pos_m: np.ndarray, vel_mps: np.ndarray, acc_mps2: np.ndarray) -> None:
    """One frame: every vehicle's offboard setpoint (fleet frame -> its local frame), then the physics."""
    from autopilot_sim.vehicle import OffboardTarget

    for v in fleet.vehicles:
        i = v.index
        v.set_offboard_target(OffboardTarget(pos_m[i] - fleet.origins_ned[i], vel_mps[i].copy(), acc_mps2[i].copy(),
                                             HEADING_RAD, math.nan, fleet.time_s))
    for _s in range(fleet.steps_per_frame):
        fleet.step()


@dataclass(frozen=True)
class FlyOptions:
    """How the GCS side flies the join (the plant and its PX4 cascade are the emulator's)."""

    # The chains' limits sit a little inside eq 18's so that the vehicles, which lag their
    # chains by a few tenths of a second, stay inside them too.
    chain_speed_max_mps: float = 9.65
    chain_acc_max_mps2: float = 4.2
    chain_along_min_mps: float = 5.3
    # Share of the chain acceleration sent as feed-forward. The emulator's cascade already
    # accelerates its own jerk-limited copy of the velocity setpoint and adds the setpoint's
    # acceleration on top, so sending the chain's counted it twice (9.7 m/s^2 measured).
    acc_feedforward: float = 0.0
    tracking: bool = True
    onboard_params: tuple[tuple[str, float], ...] = (("MPC_XY_VEL_MAX", 10.0),)
    join_band_m: float = 1.0
    preroll_s: float = 8.0


def fly(seconds: float, use_pso: bool, disturbance: float | None, seed: int = 0,
        options: FlyOptions | None = None) -> tuple[RunTrace, dict]:
    from autopilot_sim import Fleet, FleetConfig, World

    opt = options or FlyOptions()
    angles, start_xy = load_table1()
    n = len(angles)
    formation = Formation.from_bearings(angles, RANGES_M, "table1")
    limits = Limits()  # eq 18, what is checked and what the bound uses
    chain_limits = Limits(speed_max_mps=opt.chain_speed_max_mps, along_track_min_mps=opt.chain_along_min_mps,
                          acc_max_mps2=opt.chain_acc_max_mps2)
    graph = Graph.complete(n)
    gains = ConsensusGains.pole_placed(2.0, velocity_share=0.3)
    ctrl = ConsensusFormation(graph, formation, gains, chain_limits, join_band_m=opt.join_band_m)
    pso = VelocityPso(chain_limits, PsoSettings(response_gains=ctrl.velocity_response()))
    lead0 = np.append(best_leader_start(start_xy, formation, limits), -ALTITUDE_M)
    ref_vel = np.array([math.cos(HEADING_RAD), math.sin(HEADING_RAD), 0.0]) * REF_SPEED_MPS

    def leader_at(t: float) -> Leader:
        return Leader(lead0 + ref_vel * t, ref_vel, HEADING_RAD)

    world = World(spawn=[{"north_m": float(x), "east_m": float(y)} for x, y in start_xy])
    fleet = Fleet(FleetConfig(vehicles=n, seed=seed, disturbance_mps2=disturbance,
                              param_overrides=dict(opt.onboard_params)), world)
    start = np.column_stack([start_xy, np.full(n, -ALTITUDE_M)])
    tracker = TrackingPid(n, speed_max_mps=limits.speed_max_mps)
    # Trimmed cruise: the UAVs fly straight at the reference velocity for `preroll_s` and pass
    # Table 1's positions at t = 0, so the onboard integrators and the drag estimate have settled
    # (teleporting them there at 7.5 m/s with zero integrators starts with drag unbalanced).
    fleet.start_airborne(start - ref_vel * opt.preroll_s, np.tile(ref_vel, (n, 1)))
    frame = fleet.frame_dt_s
    for k in range(int(round(opt.preroll_s / frame))):
        cruise = start - ref_vel * (opt.preroll_s - k * frame)
        corr = tracker.update(cruise, np.tile(ref_vel, (n, 1)), fleet.state.pos_ned_m, fleet.state.vel_ned_mps, frame)
        _send(fleet, cruise + ref_vel * frame, np.tile(ref_vel, (n, 1)), corr)
    chain = ReferenceState(start, np.tile(ref_vel, (n, 1)))
    rng = np.random.default_rng(seed)
    frames_per_tick = int(round(CONTROL_DT_S / frame))
    ticks = int(round(seconds / CONTROL_DT_S))
    rows: dict[str, list] = {k: [] for k in RunTrace.__dataclass_fields__}
    v_star = None
    t = 0.0
    for _ in range(ticks):
        # Feedback: a chain that lost its vehicle restarts from the measured state.
        far = tracker.needs_reseed(chain.pos_m, fleet.state.pos_ned_m)
        chain.pos_m[far] = fleet.state.pos_ned_m[far]
        chain.vel_mps[far] = fleet.state.vel_ned_mps[far]
        if use_pso:
            traj = np.stack([ctrl.slots(leader_at(t + h * CONTROL_DT_S))[:, :2]
                             for h in range(pso.settings.horizon_steps + 1)], axis=1)
            v_star = pso.solve(chain.pos_m, chain.vel_mps, traj, ref_vel, HEADING_RAD, rng, graph.adjacency,
                               formation.relative(HEADING_RAD), warm_start_mps=v_star, acc_mps2=chain.acc_mps2,
                               jerk_mps3=chain.jerk_mps3).velocity_mps
        for _f in range(frames_per_tick):
            # The tracking correction compares the chain and the vehicle at the same instant
            # (now); the setpoint is then the chain one frame ahead plus the correction.
            corr = (tracker.update(chain.pos_m, chain.vel_mps, fleet.state.pos_ned_m, fleet.state.vel_ned_mps, frame,
                                   chain.acc_mps2)
                    if opt.tracking else np.zeros((n, 3)))
            chain = ctrl.advance(chain, leader_at, t, frame, substeps=2, v_star=v_star)
            sp_acc = opt.acc_feedforward * chain.acc_mps2 + corr
            _send(fleet, chain.pos_m, chain.vel_mps, sp_acc)
            t += frame
            slots = ctrl.slots(leader_at(t))
            e = fleet.state.pos_ned_m - slots
            rows["t_s"].append(t)
            rows["err_m"].append(np.linalg.norm(e, axis=1))
            rows["err_xy_m"].append(e[:, :2])
            rows["vel_err_mps"].append(np.linalg.norm(fleet.state.vel_ned_mps - ref_vel, axis=1))
            rows["pos_m"].append(fleet.state.pos_ned_m.copy())
            rows["speed_mps"].append(np.linalg.norm(fleet.state.vel_ned_mps[:, :2], axis=1))
            rows["along_mps"].append(fleet.state.vel_ned_mps[:, :2] @ ref_vel[:2] / REF_SPEED_MPS)
            rows["accel_mps2"].append(np.linalg.norm(fleet.accel_ned_mps2[:, :2], axis=1))
            rows["sp_speed_mps"].append(np.linalg.norm(chain.vel_mps[:, :2], axis=1))
            rows["sp_accel_mps2"].append(np.linalg.norm(chain.acc_mps2[:, :2], axis=1))
            rows["chain_err_m"].append(np.linalg.norm(chain.pos_m - slots, axis=1))
            rows["lag_m"].append(np.linalg.norm(fleet.state.pos_ned_m - chain.pos_m, axis=1))
            rows["slots_m"].append(slots)
    trace = RunTrace(**{k: np.array(v) for k, v in rows.items()})
    bound, per_uav = lower_bound_s(start_xy, ctrl.slots(leader_at(0.0))[:, :2], limits, REF_SPEED_MPS, HEADING_RAD)
    info = {"lower_bound_s": bound, "lower_bound_per_uav_s": per_uav, "leader_start_m": lead0.tolist(),
            "crashes": fleet.crash_count, "limits": limits}
    return trace, info


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=40.0, help="flight time per run (paper: 8 s)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--plots", help="directory for PNG plots like the paper's Figures 2-6")
    p.add_argument("--seed", type=int, default=0)


def _r(x: float | None, nd: int = 3) -> float | None:
    return None if x is None else round(float(x), nd)


def run(args: argparse.Namespace) -> int:
    ideal, info = fly(args.seconds, use_pso=True, disturbance=None, seed=args.seed)
    disturbed, _ = fly(args.seconds, use_pso=True, disturbance=0.6, seed=args.seed)
    no_pso, _ = fly(args.seconds, use_pso=False, disturbance=None, seed=args.seed)
    conv = ideal.converge_time_s()
    limits: Limits = info["limits"]
    settled = ideal.t_s > (conv or 0.0)
    last5 = disturbed.t_s > disturbed.t_s[-1] - 5.0
    violations = int(np.sum(ideal.sp_speed_mps > limits.speed_max_mps + 1e-6)
                     + np.sum(ideal.sp_accel_mps2 > limits.horizontal_acc_max_mps2 + 1e-6))
    result = {
        "converge_time_s": _r(conv, 2),
        "lower_bound_s": _r(info["lower_bound_s"], 2),
        "ratio": _r(conv / info["lower_bound_s"], 3) if conv is not None else None,
        "final_error_m": _r(ideal.err_m[-1].max()),
        "settled_max_error_m": _r(ideal.err_m[settled].max()) if settled.any() else None,
        "disturbed_final_error_m": _r(disturbed.err_m[last5].max()),
        "disturbed_converge_time_s": _r(disturbed.converge_time_s(), 2),
        "no_pso_converge_time_s": _r(no_pso.converge_time_s(), 2),
        "no_pso_final_error_m": _r(no_pso.err_m[-1].max()),
        "chain_converge_time_s": _r(ideal.converge_time_s(err=ideal.chain_err_m), 2),
        "max_speed_mps": _r(ideal.speed_mps.max()),
        "min_along_track_speed_mps": _r(ideal.along_mps.min()),
        "max_accel_mps2": _r(ideal.accel_mps2.max()),
        "max_lag_m": _r(ideal.lag_m.max()),
        "disturbed_max_speed_mps": _r(disturbed.speed_mps.max()),
        "disturbed_max_accel_mps2": _r(disturbed.accel_mps2.max()),
        "no_pso_max_speed_mps": _r(no_pso.speed_mps.max()),
        "no_pso_max_accel_mps2": _r(no_pso.accel_mps2.max()),
        "max_setpoint_speed_mps": _r(ideal.sp_speed_mps.max()),
        "max_setpoint_accel_mps2": _r(ideal.sp_accel_mps2.max()),
        "setpoint_constraint_violations": violations,
        "crashes": info["crashes"],
        "leader_start_m": [round(x, 1) for x in info["leader_start_m"]],
        "lower_bound_per_uav_s": [round(x, 2) for x in info["lower_bound_per_uav_s"]],
        "seconds": args.seconds,
    }
    if args.plots:
        from bench.plots import formation_plots

        formation_plots(Path(args.plots), ideal, disturbed, no_pso)
    if not args.json:
        print(f"formation converged in {result['converge_time_s']} s "
              f"(bound {result['lower_bound_s']} s)", file=sys.stderr)
    print(json.dumps(result))
    return 0
