"""`uavcluster bench avoidance`: the paper's obstacle-avoidance campaign (section III.B.5, eq 39-40).

Random scenes of static cylinders and moving obstacles; in every scene a 5-UAV cluster flies
from its starts to its goals, `rounds` times with a per-round perturbation. Every method flies
the same rounds on the emulator's nonlinear plant (autopilot_sim.batch_plant: RK4 eq 3 and the
PX4 cascade, the code `Fleet` runs) at a fixed altitude; avoidance is horizontal (2-D), the
obstacles are vertical cylinders.

The campaign's parts, by job: bench/avoidance_scenes.py (scenes, the scenario file, the generator,
each round's perturbation), bench/avoidance_methods.py (the six methods, their guidance and
parameters), bench/avoidance_episode.py (one scene's rounds flown on the plant, the episode
rules); this module is the command line, the process pool or Dask cluster, and the summary.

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
import multiprocessing as mp
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from autopilot_sim.batch_plant import BatchPlant
from bench.avoidance_episode import FRAME_HZ, PHYSICS_HZ, simulate_scene
from bench.avoidance_methods import METHODS, mpc_config
from bench.avoidance_scenes import (
    ARENA,
    UAV,
    Campaign,
    ScenarioError,
    campaign_from_json,
    generate_campaign,
)

__all__ = ["ARENA", "METHODS", "PHYSICS_HZ", "UAV", "ScenarioError", "add_arguments", "campaign_from_json",
           "generate_campaign", "mpc_config", "run", "simulate_scene", "simulate_scenes"]

TASK_ROUNDS = 50  # rounds per Dask task (--dask)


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
