"""Patrol evaluation: what the UAVs' tracks covered, how often, how close they came to each other and to intruders.

Pure numerics. A track is a (T, 4) array of rows (t_s, north_m, east_m, down_m), time increasing,
taken as piecewise linear between samples (that is how the separations are computed: exactly, on
every interval between the two tracks' sample times, not on a resampled grid).

- coverage: the area is rasterised into cell_m cells (centres inside the area); a cell is seen
  whenever a UAV is within sensor_radius_m of its centre horizontally. The tracks are resampled on a
  common time base fine enough that no UAV moves more than a quarter of the sensor radius (or half a
  cell) between two instants, so a fast pass cannot skip a cell.
- revisit: per cell, the unwatched gaps between two visits (from the instant it leaves every sensor to
  the instant it is seen again); mean and max over every gap of every cell, and the fraction of seen
  cells that were seen again after a gap.
- separation: 3-D distance between every pair of UAVs while both are flying (their time ranges overlap).
- intruders: per intruder, the closest approach of any UAV (3-D) and the number of encounters
  (separate intervals during which some UAV is within encounter_radius_m of it).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
import shapely
from scipy.spatial import cKDTree
from shapely.geometry import Polygon

from .errors import MissionValidationError

MAX_TIME_STEPS = 2_000_000  # samples of the common time base, over all UAVs
MAX_CELLS = 1_000_000


def _check_track(uav: int, track: np.ndarray, what: str = "track") -> np.ndarray:
    a = np.asarray(track, dtype=float)
    if a.ndim != 2 or a.shape[1] != 4 or len(a) == 0:
        raise MissionValidationError(f"{what} of {uav} must be a non-empty (T, 4) array of t_s, north, east, down; "
                                     f"got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise MissionValidationError(f"{what} of {uav} has non-finite values")
    backwards = np.diff(a[:, 0]) < 0
    if backwards.any():
        raise MissionValidationError(f"{what} of {uav}: times must not decrease (row {int(np.argmax(backwards)) + 1})")
    # Repeated time stamps: keep the last sample of each instant, so interpolation stays single-valued.
    keep = np.concatenate([np.diff(a[:, 0]) > 0, [True]])
    return a[keep]


def _positions_at(track: np.ndarray, t: np.ndarray) -> np.ndarray:
    return np.column_stack([np.interp(t, track[:, 0], track[:, k]) for k in (1, 2, 3)])


def _closest_on_intervals(a: np.ndarray, b: np.ndarray) -> tuple[float, float, np.ndarray, np.ndarray]:
    """Exact minimum distance of two piecewise-linear tracks over their common time span.

    Returns (min distance, time of it, knot times, relative positions at the knots), or (inf, nan, ...)
    if the tracks do not overlap in time."""
    t0, t1 = max(a[0, 0], b[0, 0]), min(a[-1, 0], b[-1, 0])
    if t1 < t0:
        return math.inf, math.nan, np.zeros(0), np.zeros((0, 3))
    knots = np.unique(np.concatenate([[t0, t1], a[:, 0], b[:, 0]]))
    knots = knots[(knots >= t0) & (knots <= t1)]
    rel = _positions_at(a, knots) - _positions_at(b, knots)
    if len(knots) == 1:
        return float(np.linalg.norm(rel[0])), float(knots[0]), knots, rel
    p0, d = rel[:-1], np.diff(rel, axis=0)
    dd = (d * d).sum(axis=1)
    s = np.where(dd > 0, np.clip(-(p0 * d).sum(axis=1) / np.where(dd > 0, dd, 1.0), 0.0, 1.0), 0.0)
    closest = np.linalg.norm(p0 + s[:, None] * d, axis=1)
    k = int(np.argmin(closest))
    return float(closest[k]), float(knots[k] + s[k] * (knots[k + 1] - knots[k])), knots, rel


def _within_intervals(knots: np.ndarray, rel: np.ndarray, radius: float) -> list[tuple[float, float]]:
    """Time intervals during which |rel(t)| <= radius, rel piecewise linear between knots (exact roots)."""
    if len(knots) == 0:
        return []
    if len(knots) == 1:
        return [(float(knots[0]), float(knots[0]))] if np.linalg.norm(rel[0]) <= radius else []
    out: list[tuple[float, float]] = []
    for k in range(len(knots) - 1):
        p, d, dt = rel[k], rel[k + 1] - rel[k], knots[k + 1] - knots[k]
        qa, qb, qc = float(d @ d), float(2 * p @ d), float(p @ p - radius * radius)
        if qa <= 1e-15:
            lo, hi = (0.0, 1.0) if qc <= 0 else (1.0, 0.0)
        else:
            disc = qb * qb - 4 * qa * qc
            if disc < 0:
                continue
            r = math.sqrt(disc)
            lo, hi = max((-qb - r) / (2 * qa), 0.0), min((-qb + r) / (2 * qa), 1.0)
        if lo > hi:
            continue
        start, end = float(knots[k] + lo * dt), float(knots[k] + hi * dt)
        if out and start <= out[-1][1] + 1e-9:
            out[-1] = (out[-1][0], max(out[-1][1], end))
        else:
            out.append((start, end))
    return out


@dataclass
class IntruderReport:
    intruder_id: int
    closest_approach_m: float
    closest_uav: int | None
    closest_time_s: float
    encounter_count: int = 0  # separate intervals with some UAV within the encounter radius
    encounters: list[dict] = field(default_factory=list)  # per UAV: {"uav", "start_s", "end_s"}

    def to_dict(self) -> dict:
        return {"intruder_id": self.intruder_id, "closest_approach_m": _num(self.closest_approach_m),
                "closest_uav": self.closest_uav, "closest_time_s": _num(self.closest_time_s),
                "encounter_count": self.encounter_count,
                "encounters": [{k: (_num(v) if isinstance(v, float) else v) for k, v in e.items()}
                               for e in self.encounters]}


def _num(x: float | None, digits: int = 3) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), digits)


@dataclass
class PatrolResult:
    coverage_percent: float | None  # of the area's cells seen at least once; None without an area
    cell_count: int
    revisit_mean_s: float | None  # mean unwatched gap between visits, over every gap of every cell
    revisit_max_s: float | None
    revisited_fraction: float | None  # of the seen cells, those seen again after a gap
    min_separation_m: float | None  # None with fewer than two UAVs flying at the same time
    min_separation_pair: tuple[int, int] | None
    min_separation_time_s: float | None
    pair_min_separation_m: dict[tuple[int, int], float]
    distance_m: dict[int, float]  # 3-D distance flown per UAV
    duration_s: dict[int, float]
    intruders: list[IntruderReport]
    encounter_count: int
    sensor_radius_m: float
    encounter_radius_m: float

    def to_dict(self) -> dict:
        return {
            "coverage_percent": _num(self.coverage_percent, 2),
            "cell_count": self.cell_count,
            "revisit_mean_s": _num(self.revisit_mean_s, 2),
            "revisit_max_s": _num(self.revisit_max_s, 2),
            "revisited_fraction": _num(self.revisited_fraction, 4),
            "min_separation_m": _num(self.min_separation_m),
            "min_separation_pair": list(self.min_separation_pair) if self.min_separation_pair else None,
            "min_separation_time_s": _num(self.min_separation_time_s),
            "pair_min_separation_m": [{"uavs": list(p), "min_m": _num(d)}
                                      for p, d in sorted(self.pair_min_separation_m.items())],
            "distance_m": {str(k): _num(v, 2) for k, v in sorted(self.distance_m.items())},
            "duration_s": {str(k): _num(v, 2) for k, v in sorted(self.duration_s.items())},
            "intruders": [i.to_dict() for i in self.intruders],
            "encounter_count": self.encounter_count,
            "sensor_radius_m": self.sensor_radius_m,
            "encounter_radius_m": self.encounter_radius_m,
        }


def _coverage(tracks: dict[int, np.ndarray], area: Polygon, sensor_radius_m: float, cell_m: float):
    n0, e0, n1, e1 = area.bounds
    rows, cols = max(1, math.ceil((n1 - n0) / cell_m)), max(1, math.ceil((e1 - e0) / cell_m))
    if rows * cols > MAX_CELLS:
        raise MissionValidationError(f"a {cell_m} m raster of the area has {rows * cols} cells, above {MAX_CELLS}; "
                                     "use a larger cell")
    nn, ee = np.meshgrid(n0 + (np.arange(rows) + 0.5) * cell_m, e0 + (np.arange(cols) + 0.5) * cell_m, indexing="ij")
    inside = shapely.intersects_xy(area, nn, ee)
    if not inside.any():  # an area thinner than a cell: its centroid stands for it
        centres = np.array([[area.centroid.x, area.centroid.y]])
    else:
        centres = np.column_stack([nn[inside], ee[inside]])

    # Common time base: fine enough that nobody moves more than step_m between instants.
    step_m = min(0.25 * sensor_radius_m, 0.5 * cell_m)
    speeds = [np.linalg.norm(np.diff(tr[:, 1:3], axis=0), axis=1) / np.diff(tr[:, 0])
              for tr in tracks.values() if len(tr) > 1]
    v_max = max((float(s.max()) for s in speeds if len(s)), default=0.0)
    t_start = min(tr[0, 0] for tr in tracks.values())
    t_end = max(tr[-1, 0] for tr in tracks.values())
    dt = step_m / v_max if v_max > 0 else max(t_end - t_start, 1.0)
    steps = int(math.ceil((t_end - t_start) / dt)) + 1
    if steps * len(tracks) > MAX_TIME_STEPS:
        dt = (t_end - t_start) / max(MAX_TIME_STEPS // len(tracks) - 1, 1)
        steps = int(math.ceil((t_end - t_start) / dt)) + 1
    times = t_start + dt * np.arange(steps)

    tree = cKDTree(centres)
    pairs_cell, pairs_step = [], []
    for tr in tracks.values():
        live = (times >= tr[0, 0] - 1e-9) & (times <= tr[-1, 0] + 1e-9)
        idx = np.flatnonzero(live)
        if len(idx) == 0:
            continue
        pos = _positions_at(tr, times[idx])[:, :2]
        for step, cells in zip(idx, tree.query_ball_point(pos, sensor_radius_m), strict=True):
            pairs_cell.extend(cells)
            pairs_step.extend([step] * len(cells))
    seen = np.zeros(len(centres), dtype=bool)
    gaps = np.zeros(0)
    revisited = np.zeros(len(centres), dtype=bool)
    if pairs_cell:
        cell_step = np.unique(np.column_stack([pairs_cell, pairs_step]), axis=0)  # sorted by cell then step
        seen[cell_step[:, 0]] = True
        same_cell = cell_step[1:, 0] == cell_step[:-1, 0]
        jump = np.diff(cell_step[:, 1])
        is_gap = same_cell & (jump > 1)
        gaps = (jump[is_gap] - 1) * dt  # instants unseen between two seen instants
        revisited[cell_step[1:, 0][is_gap]] = True
    n_seen = int(seen.sum())
    return (100.0 * n_seen / len(centres), len(centres),
            float(gaps.mean()) if len(gaps) else None, float(gaps.max()) if len(gaps) else None,
            float(revisited.sum() / n_seen) if n_seen else None)


def evaluate_patrol(tracks: Mapping[int, np.ndarray], area_ne: Polygon | None, sensor_radius_m: float,
                    intruder_tracks: Mapping[int, np.ndarray] | None = None, encounter_radius_m: float = 30.0,
                    cell_m: float = 5.0) -> PatrolResult:
    """Evaluate the flown tracks of a patrol (see the module docstring for every figure's definition).

    For a route patrol without an area, pass e.g. `LineString(route).buffer(sensor_radius_m)` as area_ne
    for the coverage of its corridor, or None to skip coverage.
    """
    if not tracks:
        raise MissionValidationError("no tracks to evaluate")
    for name, value in (("sensor radius", sensor_radius_m), ("encounter radius", encounter_radius_m),
                        ("cell", cell_m)):
        if not math.isfinite(value) or value <= 0:
            raise MissionValidationError(f"{name} must be positive, got {value} m")
    if area_ne is not None and (not isinstance(area_ne, Polygon) or area_ne.is_empty or area_ne.area <= 0):
        raise MissionValidationError("the patrol area must be a non-empty Polygon (or None)")
    clean = {int(k): _check_track(k, v) for k, v in tracks.items()}
    intruders = {int(k): _check_track(k, v, "intruder track") for k, v in (intruder_tracks or {}).items()}

    coverage = _coverage(clean, area_ne, sensor_radius_m, cell_m) if area_ne is not None else \
        (None, 0, None, None, None)

    pair_min: dict[tuple[int, int], float] = {}
    best: tuple[float, tuple[int, int], float] | None = None
    for a, b in itertools.combinations(sorted(clean), 2):
        d, t, _, _ = _closest_on_intervals(clean[a], clean[b])
        if math.isfinite(d):
            pair_min[(a, b)] = d
            if best is None or d < best[0]:
                best = (d, (a, b), t)

    reports = []
    for iid, itrack in sorted(intruders.items()):
        report = IntruderReport(iid, math.inf, None, math.nan)
        for uav, track in sorted(clean.items()):
            d, t, knots, rel = _closest_on_intervals(track, itrack)
            if d < report.closest_approach_m:
                report.closest_approach_m, report.closest_uav, report.closest_time_s = d, uav, t
            report.encounters.extend({"uav": uav, "start_s": s, "end_s": e}
                                     for s, e in _within_intervals(knots, rel, encounter_radius_m))
        report.encounters.sort(key=lambda e: (e["start_s"], e["uav"]))
        # Several UAVs of a formation near the intruder at once make one encounter, not several.
        merged_end = -math.inf
        for e in report.encounters:
            if e["start_s"] > merged_end + 1e-9:
                report.encounter_count += 1
            merged_end = max(merged_end, e["end_s"])
        reports.append(report)

    return PatrolResult(
        coverage_percent=coverage[0], cell_count=coverage[1], revisit_mean_s=coverage[2],
        revisit_max_s=coverage[3], revisited_fraction=coverage[4],
        min_separation_m=best[0] if best else None, min_separation_pair=best[1] if best else None,
        min_separation_time_s=best[2] if best else None, pair_min_separation_m=pair_min,
        distance_m={k: float(np.linalg.norm(np.diff(v[:, 1:], axis=0), axis=1).sum()) for k, v in clean.items()},
        duration_s={k: float(v[-1, 0] - v[0, 0]) for k, v in clean.items()},
        intruders=reports, encounter_count=sum(r.encounter_count for r in reports),
        sensor_radius_m=float(sensor_radius_m), encounter_radius_m=float(encounter_radius_m))
