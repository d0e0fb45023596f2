"""`uavcluster bench qp`: the QP backends of gcs.control.qp on QPs the campaign's own MPC solved.

The corpus (bench/data/mpc_qp_corpus.npz) holds QPs of the event-triggered DCBF-MPC flying
`bench avoidance` scenes (its per-UAV QPs: one sparsity pattern, so one persistent solver per
backend, as in the MPC), with the warm start the MPC gave each. Regenerate it with
    uavcluster bench qp --record bench/data/mpc_qp_corpus.npz --scenes 1 --rounds 2 --seed 5
(every QP of the run is recorded, then --max-qps of them kept, evenly spaced over the run).

Replay: every backend gets the QPs in recorded order on one persistent solver (set up on the
first, then given new values), with the MPC's settings (bench_avoidance.mpc_config plus
gcs.control.mpc_solver.MPC_QP_SETTINGS) and the recorded warm start. Per backend:
  time_us_p50 / _p99 / _mean  wall time of the layer's solve() call (what the MPC pays, data
                      conversion included), microseconds
  iterations_p50 / _max / _mean
  max_violation       largest violation of l <= A x <= u over the QPs
  objective_gap_p50 / _max  |f(x) - f_ref| / max(1, |f_ref|), f_ref from the reference
  success_rate        the backend's own "converged" (OSQP: solved; DAQP: optimal; PIQP: solved)
Reference: PIQP at eps 1e-10 (abs and rel), cross-checked against OSQP at 1e-10 with polishing:
`reference_disagreement_max` is their largest relative objective difference.
--condensed replays the same QPs with the states eliminated (condense(): the double integrator's
positions and velocities are affine in the inputs, so 240 variables and 585 rows become 180
variables (30 inputs, 15 slacks, 15 Theta, 120 omega) and 525 rows, denser); the reference and
the checks are then on the condensed QPs, whose optimum is the recorded QP's (tested).
Last line of stdout: one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from gcs.control.mpc_model import MPC_BACKENDS
from gcs.control.qp import QpProblem, QpResult, QpSolver, make_solver

CORPUS = Path(__file__).parent / "data" / "mpc_qp_corpus.npz"
REFERENCE = ("piqp", {"eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 500})
CROSS_CHECK = ("osqp", {"eps_abs": 1e-10, "eps_rel": 1e-10, "polishing": True, "max_iter": 200000,
                        "warm_starting": False})


class Corpus:
    """QPs of one sparsity pattern: shared P and A pattern, per-QP values and warm starts."""

    def __init__(self, data: Any) -> None:
        self.p = sp.csc_matrix((data["p_data"], data["p_indices"], data["p_indptr"]), shape=tuple(data["p_shape"]))
        self._a_pattern = (np.asarray(data["a_indices"]), np.asarray(data["a_indptr"]), tuple(data["a_shape"]))
        self.a_data, self.q, self.l, self.u = data["a_data"], data["q"], data["l"], data["u"]
        self.x0, self.y0 = data["x0"], data["y0"]
        self.meta = json.loads(str(data["meta"]))

    @classmethod
    def load(cls, path: Path) -> Corpus:
        with np.load(path) as data:
            return cls({k: data[k] for k in data.files})

    def __len__(self) -> int:
        return int(self.q.shape[0])

    def problems(self, limit: int | None = None) -> list[tuple[QpProblem, tuple[np.ndarray, np.ndarray]]]:
        """(problem, warm start) in recorded order; all share P and A's index arrays (one pattern
        to the solvers)."""
        indices, indptr, shape = self._a_pattern
        out = []
        for k in range(len(self) if limit is None else min(limit, len(self))):
            a = sp.csc_matrix((self.a_data[k], indices, indptr), shape=shape)
            a.indices, a.indptr = indices, indptr  # keep the shared arrays (scipy may copy them)
            out.append((QpProblem(self.p, self.q[k], a, self.l[k], self.u[k]), (self.x0[k], self.y0[k])))
        return out


def record(path: Path, scenes: int, rounds: int, seed: int, max_qps: int) -> dict:
    """Flies the event-triggered MPC over generated scenes and writes the corpus."""
    from bench import bench_avoidance as ba

    seen: list[tuple[QpProblem, tuple[np.ndarray, np.ndarray]]] = []
    pattern: list[Any] = []

    def keep(prob: QpProblem, warm: tuple[np.ndarray, np.ndarray], _ans: QpResult, uavs: int) -> None:
        key = (prob.n, prob.m, prob.a.nnz, prob.p.nnz)
        if not pattern:
            pattern.append(key)
        if key == pattern[0]:
            seen.append((prob, warm))

    camp = ba.generate_campaign(scenes, rounds, seed)
    for s in camp.scenes:
        job = (camp.arena, camp.uav, s.to_json(), camp.dt_s, camp.time_limit_s, ["dcbf_mpc_event"], ba.PHYSICS_HZ)
        ba.simulate_scene(job, qp_observer=keep)
    if not seen:
        raise SystemExit("bench qp: the run solved no QP to record")
    pick = np.unique(np.linspace(0, len(seen) - 1, min(max_qps, len(seen))).round().astype(int))
    first = seen[0][0]
    meta = {"scenes": scenes, "rounds": rounds, "seed": seed, "recorded": len(seen), "kept": int(pick.size),
            "n": first.n, "m": first.m, "mpc": "bench_avoidance.mpc_config, dcbf_mpc_event, per-UAV QPs"}
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(
        path, p_data=first.p.data, p_indices=first.p.indices, p_indptr=first.p.indptr, p_shape=first.p.shape,
        a_indices=first.a.indices, a_indptr=first.a.indptr, a_shape=first.a.shape,
        a_data=np.stack([seen[k][0].a.data for k in pick]), q=np.stack([seen[k][0].q for k in pick]),
        l=np.stack([seen[k][0].l for k in pick]), u=np.stack([seen[k][0].u for k in pick]),
        x0=np.stack([seen[k][1][0] for k in pick]), y0=np.stack([seen[k][1][1] for k in pick]),
        meta=json.dumps(meta))
    return {**meta, "path": str(path), "bytes": path.stat().st_size}


def _campaign_layout() -> tuple[Any, Any, np.ndarray]:
    """The campaign MPC's config, its per-UAV QP layout (2-D) and the variables a condensed QP
    keeps (u, s, Theta, omega, in that order)."""
    from bench.bench_avoidance import UAV, mpc_config
    from gcs.control.mpc_layout import QpLayout

    cfg = mpc_config(UAV)
    lay = QpLayout(cfg.horizon, 2, cfg.slots, cfg.polygon_sides)
    return cfg, lay, np.concatenate([lay.ucol.ravel(), lay.scol, lay.tcol, lay.wcol.ravel()])


def condensed_variables() -> np.ndarray:
    """Which variables of a recorded QP its condensed QP keeps (in the condensed order)."""
    return _campaign_layout()[2]


def condense(problems: list[tuple[QpProblem, tuple[np.ndarray, np.ndarray]]]
             ) -> list[tuple[QpProblem, tuple[np.ndarray, np.ndarray]]]:
    """The recorded QPs with the states eliminated (exactly): p_{k+1} and v_{k+1} of the double
    integrator are affine in the inputs, x = T z + t0(v_0) with z = (u, s, Theta, omega), so the
    dynamics rows go and every row on a position or velocity becomes a row over the inputs of the
    steps before it. One sparsity pattern for all (the structural one), as the solvers keep it."""
    cfg, lay, keep = _campaign_layout()
    first = problems[0][0]
    if (lay.nv, lay.m) != (first.n, first.m):
        raise SystemExit(f"bench qp --condensed: the corpus ({first.n} x {first.m}) is not this MPC's layout")
    hor, dt = cfg.horizon, cfg.dt_s
    t_map = np.zeros((lay.nv, keep.size))
    t_map[keep, np.arange(keep.size)] = 1.0
    for k in range(hor):  # p_{k+1} = (k+1) dt v0 + sum_i dt^2 (k - i + 1/2) u_i, v_{k+1} = v0 + dt sum_i u_i
        for i in range(k + 1):
            t_map[lay.pcol[k], lay.ucol[i] - lay.ucol[0, 0]] = dt * dt * (k - i + 0.5)
            t_map[lay.vcol[k], lay.ucol[i] - lay.ucol[0, 0]] = dt
    rows = np.setdiff1d(np.arange(lay.m), np.concatenate([lay.r_dp.ravel(), lay.r_dv.ravel()]))
    pattern_a = sp.csc_matrix((sp.csc_matrix((np.ones(first.a.nnz), first.a.indices, first.a.indptr),
                                             shape=first.a.shape)[rows] @ sp.csc_matrix(t_map != 0)) != 0)
    pattern_a.sort_indices()
    a_rows, a_cols = pattern_a.nonzero()
    order = np.lexsort((a_rows, a_cols))
    a_rows, a_cols = a_rows[order], a_cols[order]
    out = []
    p_cond = None
    for prob, (x0, y0) in problems:
        v0 = prob.l[lay.r_dv[0]]
        t0 = np.zeros(lay.nv)
        t0[lay.pcol] = (np.arange(1, hor + 1)[:, None] * dt) * v0[None]
        t0[lay.vcol] = v0[None]
        p_full = prob.p_full()
        if p_cond is None:  # P is the same for every QP of the corpus
            p_cond = sp.csc_matrix(np.triu(t_map.T @ (p_full @ t_map)))
        a_dense = prob.a[rows].toarray()
        a_cond = (a_dense @ t_map)[a_rows, a_cols]
        shift = a_dense @ t0
        a = sp.csc_matrix((a_cond, pattern_a.indices, pattern_a.indptr), shape=pattern_a.shape)
        a.indices, a.indptr = pattern_a.indices, pattern_a.indptr  # one pattern to the solvers
        q = t_map.T @ (p_full @ t0 + prob.q)
        out.append((QpProblem(p_cond, q, a, prob.l[rows] - shift, prob.u[rows] - shift), (x0[keep], y0[rows])))
    return out


def mpc_settings(backend: str) -> dict[str, Any]:
    """The settings the campaign's MPC solves with on this backend."""
    from bench.bench_avoidance import UAV, mpc_config
    from gcs.control.mpc_solver import MPC_QP_SETTINGS

    cfg = mpc_config(UAV)
    extra = cfg.osqp_settings if backend == "osqp" else cfg.qp_settings
    return {**MPC_QP_SETTINGS.get(backend, {}), **dict(extra)}


def reference(problems: list[tuple[QpProblem, Any]]) -> tuple[np.ndarray, float]:
    """Each QP's high-accuracy objective, and the largest relative disagreement of the cross-check."""
    ref_solver, check_solver = make_solver(*REFERENCE), make_solver(*CROSS_CHECK)
    f_ref, worst = np.full(len(problems), np.nan), 0.0
    for k, (prob, _) in enumerate(problems):
        ref = ref_solver.solve(prob)
        f_ref[k] = prob.objective(ref.x) if ref.success else np.nan
        chk = check_solver.solve(prob)
        if ref.success and chk.success:
            worst = max(worst, abs(prob.objective(chk.x) - f_ref[k]) / max(1.0, abs(f_ref[k])))
    return f_ref, worst


def backend_solver(backend: str, condensed: bool) -> QpSolver:
    """The backend with the campaign MPC's settings; "ipm" on the campaign's QP layout (it is
    written for that structure, so it does not take the condensed QPs)."""
    if backend != "ipm":
        return make_solver(backend, mpc_settings(backend))
    if condensed:
        raise SystemExit("bench qp: the ipm backend solves the MPC's own QPs, not --condensed ones")
    from gcs.control.mpc_ipm import LayoutQpSolver, warm_up

    warm_up()  # load the compiled solver first: once per process, not a cost of any QP
    return LayoutQpSolver(_campaign_layout()[1], mpc_settings(backend))


def replay(backend: str, problems: list[tuple[QpProblem, tuple[np.ndarray, np.ndarray]]],
           f_ref: np.ndarray, condensed: bool = False) -> dict[str, Any]:
    solver = backend_solver(backend, condensed)
    wall, its, viol, gap, ok = [], [], [], [], []
    for k, (prob, (x0, y0)) in enumerate(problems):
        t0 = time.perf_counter()
        res = solver.solve(prob, x0, y0)
        wall.append(time.perf_counter() - t0)
        its.append(res.iterations)
        ok.append(res.success)
        finite = bool(np.all(np.isfinite(res.x)))
        viol.append(prob.violation(res.x) if finite else np.inf)
        if finite and np.isfinite(f_ref[k]):
            gap.append(abs(prob.objective(res.x) - f_ref[k]) / max(1.0, abs(f_ref[k])))
    w = np.array(wall) * 1e6
    return {"qps": len(problems), "time_us_p50": round(float(np.percentile(w, 50)), 1),
            "time_us_p99": round(float(np.percentile(w, 99)), 1), "time_us_mean": round(float(np.mean(w)), 1),
            "iterations_p50": float(np.percentile(its, 50)), "iterations_max": int(np.max(its)),
            "iterations_mean": round(float(np.mean(its)), 1),
            "max_violation": float(f"{np.max(viol):.3g}"),
            "objective_gap_p50": float(f"{np.percentile(gap, 50):.3g}") if gap else None,
            "objective_gap_max": float(f"{np.max(gap):.3g}") if gap else None,
            "success_rate": round(float(np.mean(ok)), 4)}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--corpus", default=str(CORPUS), help="the .npz corpus to replay")
    p.add_argument("--backends", default=None,
                   help=f"comma-separated subset of {','.join(MPC_BACKENDS)} (default: all; no ipm with --condensed)")
    p.add_argument("--limit", type=int, default=None, help="replay only the first N QPs")
    p.add_argument("--record", help="instead: fly bench avoidance scenes and write a corpus to this path")
    p.add_argument("--scenes", type=int, default=1, help="with --record")
    p.add_argument("--rounds", type=int, default=2, help="with --record")
    p.add_argument("--seed", type=int, default=5, help="with --record")
    p.add_argument("--max-qps", type=int, default=300, help="with --record: QPs kept")
    p.add_argument("--condensed", action="store_true",
                   help="replay the QPs with the states eliminated (inputs, slacks, Theta, omega only)")
    p.add_argument("--json", action="store_true")


def run(args: argparse.Namespace) -> int:
    if args.record:
        print(json.dumps(record(Path(args.record), args.scenes, args.rounds, args.seed, args.max_qps)))
        return 0
    default = [b for b in MPC_BACKENDS if not (args.condensed and b == "ipm")]
    backends = default if args.backends is None else [b.strip() for b in str(args.backends).split(",") if b.strip()]
    if not backends or any(b not in MPC_BACKENDS for b in backends):
        print(f"bench qp: unknown backend in {backends}; choose from {','.join(MPC_BACKENDS)}")
        return 2
    corpus = Corpus.load(Path(args.corpus))
    problems = corpus.problems(args.limit)
    if args.condensed:
        problems = condense(problems)
    f_ref, disagreement = reference(problems)
    report: dict[str, Any] = {"corpus": Path(args.corpus).name, "qps": len(problems), "condensed": bool(args.condensed),
                              "n": problems[0][0].n, "m": problems[0][0].m, "reference": REFERENCE[0],
                              "reference_disagreement_max": float(f"{disagreement:.3g}"),
                              "backends": {b: replay(b, problems, f_ref, args.condensed) for b in backends}}
    if not args.json:
        for name, r in report["backends"].items():
            print(f"{name:5s} p50 {r['time_us_p50']:8.1f} us  p99 {r['time_us_p99']:8.1f} us  "
                  f"it {r['iterations_p50']:6.1f}  viol {r['max_violation']:.2e}  gap {r['objective_gap_max']}  "
                  f"ok {r['success_rate']:.3f}")
    print(json.dumps(report))
    return 0
