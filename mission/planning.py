"""Where each UAV flies: coverage (lawnmower) paths, sampling routes and patrol loops, in (north, east) metres.

Pure geometry (see `mission.geo` for the coordinate convention: shapely x = north, y = east).

Coverage: sweep lines run along the area's minimum-width direction (so there are as few lines and
turns as possible). Every sweep line stands for a band `spacing` wide (at most `spacing_m`), and its
segment spans the band's part of the area, so every point of the area lies within spacing/2 of a
segment and every segment point lies within spacing/2 of the area. The area is cut across the sweep
lines into one strip per UAV; the cuts are placed so that the strips' path lengths are equal (not
merely their areas), so no UAV finishes long after the others.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
import shapely.prepared
from scipy.optimize import linear_sum_assignment
from scipy.sparse.csgraph import shortest_path
from shapely.geometry import LineString, Polygon, box
from shapely.geometry.polygon import orient

from .errors import MissionValidationError


def path_length(path: np.ndarray) -> float:
    """Length of a polyline given as (M, 2) or (M, 3) points."""
    p = np.asarray(path, dtype=float)
    if len(p) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _dedupe(path: np.ndarray, tol: float = 1e-9) -> np.ndarray:
    if len(path) < 2:
        return path
    keep = np.concatenate([[True], np.linalg.norm(np.diff(path, axis=0), axis=1) > tol])
    return path[keep]


# -- coverage ------------------------------------------------------------------------------------

# Planning cost grows faster than linearly with the segments (balancing bisects over strip paths):
# 300 segments plan in about 8 s on a loaded 2-core machine; a 1 km^2 square at 5 m spacing needs 200.
MAX_SWEEP_SEGMENTS = 300


@dataclass(frozen=True)
class _Segment:
    line: int  # sweep line index
    v: float  # across-track coordinate of the line
    lo: float  # along-track extent of the band's part of the area
    hi: float


def _sweep_angle(area: Polygon) -> float:
    """Direction (radians, in the north/east plane) of the hull edge across which the area is narrowest."""
    hull = np.asarray(area.convex_hull.exterior.coords)
    best_angle, best_width = 0.0, math.inf
    for a, b in zip(hull[:-1], hull[1:], strict=True):
        d = b - a
        if np.hypot(*d) < 1e-9:
            continue
        unit = d / np.hypot(*d)
        normal = np.array([-unit[1], unit[0]])
        width = float(np.ptp(hull @ normal))
        if width < best_width - 1e-9:
            best_angle, best_width = math.atan2(unit[1], unit[0]), width
    return best_angle


class _Sweep:
    """The area in sweep coordinates (u along the lines, v across them) and its band segments."""

    def __init__(self, area: Polygon, spacing_m: float):
        self.angle = _sweep_angle(area)
        c, s = math.cos(self.angle), math.sin(self.angle)
        self.to_uv = np.array([[c, s], [-s, c]])  # rows: unit u, unit v in (north, east)
        uv_area = shapely.transform(area, lambda p: p @ self.to_uv.T)
        umin, vmin, umax, vmax = uv_area.bounds
        self.u_range = (umin, umax)
        n_lines = max(1, math.ceil((vmax - vmin) / spacing_m - 1e-9))
        self.spacing = (vmax - vmin) / n_lines  # <= spacing_m: lines spread evenly over the width
        self.convex = area.area >= area.convex_hull.area * (1.0 - 1e-9)
        self.area = area
        self._inside = shapely.prepared.prep(area.buffer(1e-6))
        self._inside_geometry = area.buffer(1e-6)
        shapely.prepare(self._inside_geometry)  # for the vectorised covers() of _visible_from
        self._corners: np.ndarray | None = None  # visibility graph over the area's vertices, built on demand
        self._transits: dict[tuple[bytes, bytes], list[np.ndarray]] = {}
        self.segments: list[_Segment] = []
        for k in range(n_lines):
            v0 = vmin + k * self.spacing
            band = uv_area.intersection(box(umin - 1.0, v0, umax + 1.0, v0 + self.spacing))
            parts = [g for g in getattr(band, "geoms", [band]) if g.geom_type == "Polygon" and g.area > 1e-9]
            if len(self.segments) + len(parts) > MAX_SWEEP_SEGMENTS:
                raise MissionValidationError(
                    f"the area needs more than {MAX_SWEEP_SEGMENTS} survey-line segments at {spacing_m:g} m spacing "
                    "(a very intricate outline or a very fine spacing): widen the spacing, simplify the outline "
                    "or split the area")
            for part in sorted(parts, key=lambda g: g.bounds[0]):
                pu0, _, pu1, _ = part.bounds
                self.segments.append(_Segment(k, v0 + 0.5 * self.spacing, pu0, pu1))

    def to_ne(self, uv: np.ndarray) -> np.ndarray:
        return np.asarray(uv, dtype=float).reshape(-1, 2) @ self.to_uv

    def from_ne(self, ne: np.ndarray) -> np.ndarray:
        return np.asarray(ne, dtype=float).reshape(-1, 2) @ self.to_uv.T

    # A strip is [c0, c1] along u; its cells are chains of overlapping segments on consecutive lines.
    def strip_cells(self, c0: float, c1: float) -> list[list[_Segment]]:
        clipped = [_Segment(s.line, s.v, max(s.lo, c0), min(s.hi, c1)) for s in self.segments
                   if s.hi >= c0 - 1e-9 and s.lo <= c1 + 1e-9]
        cells: list[list[_Segment]] = []
        previous: list[_Segment] = []  # segments of the line before, in the order of `owner`
        owner: list[list[_Segment]] = []  # the cell each of them belongs to
        for line in sorted({s.line for s in clipped}):
            current = [s for s in clipped if s.line == line]

            def overlap(a: _Segment, b: _Segment) -> bool:
                return a.lo <= b.hi + 1e-9 and b.lo <= a.hi + 1e-9

            new_owner = []
            for seg in current:
                above = [i for i, p in enumerate(previous) if p.line == line - 1 and overlap(p, seg)]
                # Continue a cell only where the chaining is one-to-one; a split or a merge starts new
                # cells, else one boustrophedon would have to jump across a gap of the area.
                if len(above) == 1 and sum(overlap(previous[above[0]], t) for t in current) == 1:
                    cell = owner[above[0]]
                    cell.append(seg)
                else:
                    cell = [seg]
                    cells.append(cell)
                new_owner.append(cell)
            previous, owner = current, new_owner
        return cells

    def _cell_path(self, cell: list[_Segment], from_last: bool, start_high: bool) -> list[tuple[float, float]]:
        """Boustrophedon over one cell in uv, starting at its first (or last) line's low (or high) end."""
        segs = cell[::-1] if from_last else cell
        pts: list[tuple[float, float]] = []
        going_up = not start_high  # direction of travel along u on the current line
        for i, seg in enumerate(segs):
            start, end = (seg.lo, seg.hi) if going_up else (seg.hi, seg.lo)
            if i == 0:
                pts.append((start, seg.v))
            else:
                prev = segs[i - 1]
                a = pts[-1][0]  # where the previous line ended (its far end in the old direction)
                # The step across happens at the inner of the two ends (on both segments), so it stays
                # inside the area; on a convex area the direct diagonal is inside as well and shorter.
                if self.convex:
                    pass  # straight to the next line's start
                elif (going_up and start >= a) or (not going_up and start <= a):
                    pts.append((start, prev.v))  # back along the previous line to the inner end
                else:
                    pts.append((a, seg.v))  # across first, then out to the next line's end
                pts.append((start, seg.v))
            pts.append((end, seg.v))
            going_up = not going_up
        return pts

    def _visible(self, a: np.ndarray, b: np.ndarray) -> bool:
        return bool(np.abs(a - b).max() < 1e-9 or self._inside.covers(LineString([a, b])))

    def _visible_from(self, p: np.ndarray, targets: np.ndarray) -> np.ndarray:
        """Which targets the straight leg from p reaches inside the area: one vectorised predicate
        (GEOS on a prepared polygon) instead of a Python call per leg."""
        lines = shapely.linestrings(np.stack([np.broadcast_to(p, targets.shape), targets], axis=1))
        same = np.abs(targets - p).max(axis=1) < 1e-9
        return same | shapely.covers(self._inside_geometry, lines)

    def _corner_visibility(self) -> None:
        """Shortest inside paths between every two reflex vertices of the area (visibility graph, then
        all-pairs Dijkstra once), so each transit is one vectorised minimum over corner pairs. A
        shortest path inside a polygon bends only at reflex vertices, so the others can be left out."""
        self._corners = corners = _reflex_vertices(self.area)
        m = len(corners)
        graph = np.zeros((m, m))  # csgraph: 0 = no edge
        for i in range(m - 1):
            others = corners[i + 1:]
            row = np.where(self._visible_from(corners[i], others), np.hypot(*(others - corners[i]).T), 0.0)
            graph[i, i + 1:] = row
            graph[i + 1:, i] = row
        self._corner_dist, self._corner_pred = shortest_path(graph, directed=False, return_predecessors=True)

    def transit(self, a_ne: np.ndarray, b_ne: np.ndarray) -> list[np.ndarray]:
        """Intermediate waypoints of the shortest leg from a to b inside the area (visibility graph)."""
        if self.convex or self._visible(a_ne, b_ne):
            return []
        key = (a_ne.tobytes(), b_ne.tobytes())
        if key in self._transits:  # the balancing bisection asks for the same legs many times
            return [p.copy() for p in self._transits[key]]
        if self._corners is None:
            self._corner_visibility()
        corners = self._corners
        to_a = np.where(self._visible_from(a_ne, corners), np.hypot(*(corners - a_ne).T), np.inf)
        to_b = np.where(self._visible_from(b_ne, corners), np.hypot(*(corners - b_ne).T), np.inf)
        total = to_a[:, None] + self._corner_dist + to_b[None, :]
        first, last = np.unravel_index(int(np.argmin(total)), total.shape)
        if not np.isfinite(total[first, last]):
            return []  # not connected inside (should not happen for a valid polygon): fly straight
        chain, k = [last], last
        while k != first:
            k = int(self._corner_pred[first, k])
            chain.append(k)
        self._transits[key] = [corners[k].copy() for k in chain[::-1]]
        return [p.copy() for p in self._transits[key]]

    def strip_path(self, c0: float, c1: float, start_ne: np.ndarray | None, route_transits: bool = False) -> np.ndarray:
        cells = self.strip_cells(c0, c1)
        if not cells:
            return np.zeros((0, 2))
        pos = None if start_ne is None else self.from_ne(start_ne)[0]
        if pos is None:
            pos = np.array([c0, cells[0][0].v])
        pts: list[tuple[float, float]] = []
        remaining = list(range(len(cells)))
        while remaining:
            best = None
            for ci in remaining:
                cell = cells[ci]
                for from_last in (False, True):
                    seg = cell[-1] if from_last else cell[0]
                    for start_high in (False, True):
                        d = math.hypot((seg.hi if start_high else seg.lo) - pos[0], seg.v - pos[1])
                        if best is None or d < best[0] - 1e-9:
                            best = (d, ci, from_last, start_high)
            _, ci, from_last, start_high = best
            cell_pts = self._cell_path(cells[ci], from_last, start_high)
            if pts and route_transits:  # between cells, go around notches instead of over them
                legs = self.transit(self.to_ne(np.array(pts[-1]))[0], self.to_ne(np.array(cell_pts[0]))[0])
                pts.extend(tuple(self.from_ne(p)[0]) for p in legs)
            pts.extend(cell_pts)
            pos = np.array(pts[-1])
            remaining.remove(ci)
        return _dedupe(self.to_ne(np.array(pts)))


def _reflex_vertices(area: Polygon) -> np.ndarray:
    """(K, 2) vertices where the free space turns: reflex corners of the outer ring, convex corners of
    the holes. With the outer ring counter-clockwise and the holes clockwise, the area is always on
    the left of travel, so both are the vertices where the boundary turns right."""
    oriented = orient(area, 1.0)
    out = []
    for ring in (oriented.exterior, *oriented.interiors):
        pts = np.asarray(ring.coords)[:-1]
        before, after = pts - np.roll(pts, 1, axis=0), np.roll(pts, -1, axis=0) - pts
        turn = before[:, 0] * after[:, 1] - before[:, 1] * after[:, 0]
        out.append(pts[turn < 0])
    corners = np.vstack(out)
    return corners if len(corners) else np.zeros((0, 2))


def coverage_paths(area_ne: Polygon, n_uavs: int, spacing_m: float,
                   start_ne: Sequence[float] | np.ndarray | None = None, strip_gap_m: float = 0.0) -> list[np.ndarray]:
    """Lawnmower coverage of area_ne split between n_uavs UAVs with balanced path lengths.

    Returns n_uavs paths, each an (M_i, 2) array of (north, east) waypoints. start_ne is None, one
    point (every path starts at its strip's corner nearest to it), or an (n_uavs, 2) array of
    per-UAV start points (strips are assigned to UAVs to minimise the total distance to their first
    waypoints, and path i starts near start_ne[i]). Path lengths exclude the transit from the start.
    Over a notch of a non-convex area, the transit between two cells of one strip is a straight leg.
    strip_gap_m > 0 ends the lines of neighbouring strips that far apart (each side gives up half):
    without it two UAVs can turn at the same shared point of a strip boundary at the same time.
    """
    if not isinstance(area_ne, Polygon) or area_ne.is_empty or area_ne.area <= 0:
        raise MissionValidationError("coverage needs a non-empty Polygon area")
    if not area_ne.is_valid:
        raise MissionValidationError("coverage area is not a valid polygon")
    if int(n_uavs) != n_uavs or n_uavs < 1:
        raise MissionValidationError(f"coverage needs at least 1 UAV, got {n_uavs}")
    if not math.isfinite(spacing_m) or spacing_m <= 0:
        raise MissionValidationError(f"line spacing must be positive, got {spacing_m} m")
    n_uavs = int(n_uavs)
    starts = None if start_ne is None else np.asarray(start_ne, dtype=float).reshape(-1, 2)
    if starts is not None and len(starts) not in (1, n_uavs):
        raise MissionValidationError(f"start_ne must be one point or {n_uavs} points, got {len(starts)}")
    sweep = _Sweep(area_ne, spacing_m)
    cuts = _balanced_cuts(sweep, n_uavs)
    half_gap = 0.5 * max(float(strip_gap_m), 0.0)
    umin, umax = sweep.u_range
    strips = [(c0 + (half_gap if c0 > umin + 1e-9 else 0.0), c1 - (half_gap if c1 < umax - 1e-9 else 0.0))
              for c0, c1 in zip(cuts[:-1], cuts[1:], strict=True)]
    if starts is None or len(starts) == 1:
        return [sweep.strip_path(c0, c1, starts, route_transits=True) for c0, c1 in strips]
    # Per-UAV starts: assign strips to UAVs by the distance from each start to each strip's nearest corner.
    cost = np.zeros((n_uavs, n_uavs))
    for j, (c0, c1) in enumerate(strips):
        for i in range(n_uavs):
            first = sweep.strip_path(c0, c1, starts[i])
            cost[i, j] = np.hypot(*(first[0] - starts[i])) if len(first) else 0.0
    rows, cols = linear_sum_assignment(cost)
    by_uav = dict(zip(rows, cols, strict=True))
    return [sweep.strip_path(*strips[by_uav[i]], starts[i], route_transits=True) for i in range(n_uavs)]


def _balanced_cuts(sweep: _Sweep, n: int) -> np.ndarray:
    """Cut positions along u so that the n strips' path lengths are equal (nested bisection)."""
    umin, umax = sweep.u_range
    if n == 1:
        return np.array([umin, umax])

    def length(c0: float, c1: float) -> float:
        return path_length(sweep.strip_path(c0, c1, None, route_transits=True))

    tol = 1e-3 * sweep.spacing

    def cuts_for(target: float) -> list[float]:
        cuts = [umin]
        for _ in range(n - 1):
            lo, hi = cuts[-1], umax
            if length(lo, hi) <= target:
                cuts.append(umax)
                continue
            while hi - lo > tol:
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if length(cuts[-1], mid) < target else (lo, mid)
            cuts.append(0.5 * (lo + hi))
        return cuts + [umax]

    total = length(umin, umax)
    t_lo, t_hi = 0.0, total
    best = cuts_for(total / n)
    best_spread = math.inf
    for _ in range(40):
        target = 0.5 * (t_lo + t_hi)
        cuts = cuts_for(target)
        lengths = [length(a, b) for a, b in zip(cuts[:-1], cuts[1:], strict=True)]
        spread = max(lengths) - min(lengths)
        if spread < best_spread:
            best, best_spread = cuts, spread
        if lengths[-1] > target:
            t_lo = target
        else:
            t_hi = target
        if t_hi - t_lo < 1e-4 * total:
            break
    return np.array(best)


# -- sampling routes --------------------------------------------------------------------------------

def _tour_length(dist: np.ndarray, tour: Sequence[int]) -> float:
    return float(sum(dist[a, b] for a, b in zip(tour[:-1], tour[1:], strict=True)))


def order_route(sites_ne: np.ndarray, start_ne: Sequence[float] = (0.0, 0.0), improve: bool = True) -> list[int]:
    """Visiting order (indices into sites_ne) of a closed tour start -> sites -> start:
    nearest neighbour, then 2-opt (improve=True) until no reversal shortens it."""
    pts = np.asarray(sites_ne, dtype=float).reshape(-1, 2)
    if len(pts) == 0:
        return []
    nodes = np.vstack([np.asarray(start_ne, dtype=float).reshape(1, 2), pts])  # node 0 is the start
    dist = np.linalg.norm(nodes[:, None, :] - nodes[None, :, :], axis=-1)
    tour = [0]
    left = set(range(1, len(nodes)))
    while left:
        here = tour[-1]
        nxt = min(left, key=lambda j: (dist[here, j], j))
        tour.append(nxt)
        left.remove(nxt)
    tour.append(0)
    if improve:
        improved = True
        while improved:
            improved = False
            for i in range(1, len(tour) - 2):
                for j in range(i + 1, len(tour) - 1):
                    a, b, c, d = tour[i - 1], tour[i], tour[j], tour[j + 1]
                    if dist[a, c] + dist[b, d] < dist[a, b] + dist[c, d] - 1e-9:
                        tour[i:j + 1] = tour[i:j + 1][::-1]
                        improved = True
    return [k - 1 for k in tour[1:-1]]


def route_length(sites_ne: np.ndarray, order: Sequence[int], start_ne: Sequence[float] = (0.0, 0.0),
                 closed: bool = True) -> float:
    """Length of start -> sites[order] (-> start when closed)."""
    pts = np.asarray(sites_ne, dtype=float).reshape(-1, 2)[list(order)]
    start = np.asarray(start_ne, dtype=float).reshape(1, 2)
    return path_length(np.vstack([start, pts, start] if closed else [start, pts]))


def sampling_routes(sites_ne: np.ndarray, n_uavs: int, start_ne: Sequence[float] = (0.0, 0.0)) -> list[list[int]]:
    """Split sites between n_uavs UAVs and order each route; every site appears exactly once.

    The sites are sorted by bearing from the start and cut into n contiguous sectors with equal site
    counts (within one); of all rotations of the cut, the one whose longest closed tour
    (start -> sites -> start, nearest neighbour + 2-opt) is shortest wins. With more UAVs than sites,
    the extra UAVs get empty routes.
    """
    pts = np.asarray(sites_ne, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) == 0:
        raise MissionValidationError(f"sites must be a non-empty (K, 2) array of north/east, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise MissionValidationError("site coordinates must be finite numbers")
    if int(n_uavs) != n_uavs or n_uavs < 1:
        raise MissionValidationError(f"sampling needs at least 1 UAV, got {n_uavs}")
    n_uavs = int(n_uavs)
    start = np.asarray(start_ne, dtype=float).reshape(2)
    bearing = np.arctan2(pts[:, 1] - start[1], pts[:, 0] - start[0])
    by_bearing = list(np.argsort(bearing, kind="stable"))
    k = len(pts)
    sizes = [k // n_uavs + (1 if i < k % n_uavs else 0) for i in range(n_uavs)]
    best: tuple[float, float, list[list[int]]] | None = None
    for shift in range(k if n_uavs > 1 else 1):
        ring = by_bearing[shift:] + by_bearing[:shift]
        groups, at = [], 0
        for size in sizes:
            groups.append([int(i) for i in ring[at:at + size]])
            at += size
        routes = [[g[j] for j in order_route(pts[g], start)] if g else [] for g in groups]
        lengths = [route_length(pts, r, start) if r else 0.0 for r in routes]
        key = (max(lengths), sum(lengths))
        if best is None or key < best[:2]:
            best = (*key, routes)
    return best[2]


# -- patrol ----------------------------------------------------------------------------------------

def patrol_route(area_or_route: Polygon | np.ndarray | LineString, laps: int, inset_m: float = 0.0,
                 loop: bool | None = None, start_ne: Sequence[float] | None = None) -> np.ndarray:
    """The path of a patrol, (M, 2) north/east.

    Polygon: its perimeter inset by inset_m, flown laps times (starting at the vertex nearest
    start_ne, if given). Route (polyline): flown out and back laps times, or, when loop is True (or
    None and the route is closed), looped laps times; inset_m is ignored.
    """
    if int(laps) != laps or laps < 1:
        raise MissionValidationError(f"laps must be a whole number >= 1, got {laps}")
    laps = int(laps)
    if isinstance(area_or_route, Polygon):
        if inset_m < 0 or not math.isfinite(inset_m):
            raise MissionValidationError(f"inset must be >= 0 m, got {inset_m}")
        inner = area_or_route.buffer(-inset_m, join_style="mitre") if inset_m > 0 else area_or_route
        if inner.is_empty or inner.area <= 0:
            raise MissionValidationError(f"an inset of {inset_m} m leaves nothing of the area")
        if inner.geom_type != "Polygon":  # a waist pinched off: patrol the largest part
            inner = max(inner.geoms, key=lambda g: g.area)
        ring = np.asarray(inner.exterior.coords)[:-1]
        if start_ne is not None:
            first = int(np.argmin(np.linalg.norm(ring - np.asarray(start_ne, dtype=float).reshape(1, 2), axis=1)))
            ring = np.roll(ring, -first, axis=0)
        one_lap = np.vstack([ring, ring[:1]])
        return np.vstack([one_lap] + [one_lap[1:]] * (laps - 1))
    pts = np.asarray(area_or_route.coords if isinstance(area_or_route, LineString) else area_or_route, dtype=float)
    pts = _dedupe(pts.reshape(-1, 2))
    if len(pts) < 2:
        raise MissionValidationError("a patrol route needs at least 2 distinct points")
    closed = np.linalg.norm(pts[0] - pts[-1]) < 1e-6
    if loop is None:
        loop = bool(closed)
    if loop:
        one_lap = pts if closed else np.vstack([pts, pts[:1]])
    else:
        one_lap = np.vstack([pts, pts[-2::-1]])
    return np.vstack([one_lap] + [one_lap[1:]] * (laps - 1))
