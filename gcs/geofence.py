"""The geofence a mission uploads to every vehicle it flies, as pure geometry.

The fence is the autopilot's own guard against a fly-away: an inclusion polygon around
everything the mission flies over (work paths, transits, the homes), widened by a margin, plus
an altitude ceiling. It is the smallest-area rectangle around those points, each side moved out
by the margin: four vertices, because PX4 stores each vertex as an item of its own mission
transfer (one request and answer each: on a lossy radio link every vertex costs time before the
first setpoint), and a fly-away guard needs no tighter outline. The smallest rectangle has a side
on the convex hull (rotating calipers), so only the hull's edge directions are tried.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import ConvexHull, QhullError


def fence_polygon(points_ne: np.ndarray, margin_m: float) -> np.ndarray:
    """Counter-clockwise (north, east) vertices of a rectangle containing every point with exactly
    margin_m to spare on each side."""
    pts = np.asarray(points_ne, dtype=float).reshape(-1, 2)
    if not len(pts) or not np.all(np.isfinite(pts)):
        raise ValueError("a fence needs at least one finite point")
    if margin_m <= 0:
        raise ValueError("the fence margin must be positive")
    best = None
    for angle in _candidate_angles(pts):
        axes = np.array([[np.cos(angle), np.sin(angle)], [-np.sin(angle), np.cos(angle)]])
        uv = pts @ axes.T
        lo, hi = uv.min(axis=0) - margin_m, uv.max(axis=0) + margin_m
        area = float(np.prod(hi - lo))
        if best is None or area < best[0] - 1e-9:
            best = (area, axes, lo, hi)
    _, axes, lo, hi = best
    corners_uv = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    return corners_uv @ axes  # a rotation keeps the corners' counter-clockwise order


def _candidate_angles(pts: np.ndarray) -> np.ndarray:
    """The directions of the convex hull's edges (folded into [0, pi/2): a rectangle's sides are
    those directions and their normals); 0 when the points have no area (one point, a line)."""
    centred = pts - pts.mean(axis=0)
    try:
        hull = pts[ConvexHull(pts).vertices] if len(pts) >= 3 else None
    except QhullError:  # collinear or coincident points
        hull = None
    if hull is None:
        if len(pts) < 2 or not np.any(centred):
            return np.array([0.0])
        _, _, vt = np.linalg.svd(centred, full_matrices=False)  # the line's direction
        return np.array([np.arctan2(vt[0, 1], vt[0, 0]) % (np.pi / 2)])
    edges = np.roll(hull, -1, axis=0) - hull
    return np.unique(np.round(np.arctan2(edges[:, 1], edges[:, 0]) % (np.pi / 2), 12))


def signed_distance_m(polygon_ne: np.ndarray, point_ne: np.ndarray) -> float:
    """Distance from point to the polygon's boundary: positive inside, negative outside."""
    poly = np.asarray(polygon_ne, dtype=float)
    p = np.asarray(point_ne, dtype=float)[:2]
    a, b = poly, np.roll(poly, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0.0, 1.0)
    nearest = a + t[:, None] * ab
    d = float(np.min(np.linalg.norm(nearest - p, axis=1)))
    return d if contains(poly, p) else -d


def contains(polygon_ne: np.ndarray, point_ne: np.ndarray) -> bool:
    """Even-odd rule, so it holds for any simple polygon, not only the convex ones built here."""
    poly = np.asarray(polygon_ne, dtype=float)
    x, y = float(point_ne[0]), float(point_ne[1])
    inside = False
    for (x1, y1), (x2, y2) in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        if (y1 > y) != (y2 > y) and x < x1 + (y - y1) * (x2 - x1) / (y2 - y1):
            inside = not inside
    return inside
