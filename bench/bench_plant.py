"""Cost of one 50 Hz frame of `BatchPlant` (100 Hz physics, as bench avoidance flies it) per backend.

Both backends fly the same setpoints (a per-vehicle circle, position + velocity commanded) from
the same start; only `run_frame` is timed. The numba kernel's first call (compilation, or loading
it from numba's on-disk cache) is timed separately as compile_s and excluded from the frame times.
Each figure is the best of `--repeats` runs of `--frames` frames (the machine is shared; the best
run is the least disturbed one). The last line printed is one JSON object.

    .venv/bin/uavcluster bench plant [--vehicles 50,250,1500] [--frames 50] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from autopilot_sim.batch_plant import BatchPlant

PHYSICS_HZ = 100.0
FRAME_HZ = 50.0


def _start(n: int) -> np.ndarray:
    grid = np.arange(n)
    return np.column_stack([3.0 * (grid % 40), 3.0 * (grid // 40), np.full(n, -10.0)])


def _targets(start: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    phase = 0.1 * np.arange(start.shape[0])
    pos = start + np.column_stack([2 * np.sin(0.8 * t + phase), 2 * np.cos(0.8 * t + phase) - 2, np.zeros(len(start))])
    vel = np.column_stack([1.6 * np.cos(0.8 * t + phase), -1.6 * np.sin(0.8 * t + phase), np.zeros(len(start))])
    return pos, vel


def _ms_per_frame(n: int, backend: str, frames: int, repeats: int) -> float:
    best = np.inf
    for _ in range(repeats):
        plant = BatchPlant(n, physics_hz=PHYSICS_HZ, frame_hz=FRAME_HZ, backend=backend)
        start = _start(n)
        plant.start_airborne(start)
        spent = 0.0
        for f in range(frames):
            plant.set_targets(*_targets(start, f * plant.frame_dt_s))
            t0 = time.perf_counter()
            plant.run_frame()
            spent += time.perf_counter() - t0
        best = min(best, spent / frames)
    return 1e3 * best


def _first_call_s() -> tuple[float, bool]:
    """Time of the kernel's first call in this process, and whether it compiled (no usable cache)."""
    from autopilot_sim import batch_kernel

    plant = BatchPlant(2, physics_hz=PHYSICS_HZ, frame_hz=FRAME_HZ, backend="numba")
    plant.start_airborne(_start(2))
    t0 = time.perf_counter()
    plant.run_frame()
    spent = time.perf_counter() - t0
    compiled = sum(batch_kernel.advance_plant.stats.cache_misses.values()) > 0
    return spent, compiled


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--vehicles", default="50,250,1500", help="comma-separated fleet sizes")
    parser.add_argument("--frames", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", action="store_true", help="accepted for symmetry: the JSON line is always printed")


def run(args: argparse.Namespace) -> int:
    try:
        sizes = [int(v) for v in str(args.vehicles).split(",")]
    except ValueError:
        print(f"bench plant: --vehicles must be comma-separated integers, got {args.vehicles!r}")
        return 2
    if not sizes or min(sizes) < 1 or args.frames < 1 or args.repeats < 1:
        print("bench plant: --vehicles, --frames and --repeats must be positive")
        return 2
    compile_s, compiled = _first_call_s()
    out = {"vehicles": sizes, "physics_hz": PHYSICS_HZ, "frame_hz": FRAME_HZ, "numpy_ms_per_frame": [],
           "numba_ms_per_frame": [], "speedup": [], "compile_s": round(compile_s, 3), "compiled": compiled}
    for n in sizes:
        ref = _ms_per_frame(n, "numpy", args.frames, args.repeats)
        fast = _ms_per_frame(n, "numba", args.frames, args.repeats)
        out["numpy_ms_per_frame"].append(round(ref, 4))
        out["numba_ms_per_frame"].append(round(fast, 4))
        out["speedup"].append(round(ref / fast, 1))
        print(f"N={n:5d}  numpy {ref:8.3f} ms/frame  numba {fast:8.4f} ms/frame  x{ref / fast:.1f}", flush=True)
    print(f"first kernel call {compile_s:.2f} s ({'compiled' if compiled else 'loaded from cache'})")
    print(json.dumps(out))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench_plant", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
