"""The geofence a mission uploads to every vehicle it flies, as pure geometry.

The fence is the autopilot's own guard against a fly-away: an inclusion polygon around
everything the mission flies over (work paths, transits, the homes), widened by a margin, plus
an altitude ceiling. A convex hull of the points grown by a regular octagon is convex, has few
vertices (PX4 stores each as a mission item) and keeps every planned point at least `margin_m`
inside it.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial import ConvexHull

OCTAGON_SIDES = 8
MAX_VERTICES = 60  # PX4 stores at most 64 fence items


def fence_polygon(points_ne: np.ndarray, margin_m: float) -> np.ndarray:
    """Counter-clockwise (north, east) vertices of a convex polygon containing every point with at
    least margin_m to spare (the octagon's inscribed radius is margin_m)."""
    pts = np.asarray(points_ne, dtype=float).reshape(-1, 2)
    if not len(pts) or not np.all(np.isfinite(pts)):
        raise ValueError("a fence needs at least one finite point")
    if margin_m <= 0:
        raise ValueError("the fence margin must be positive")
    circumradius = margin_m / math.cos(math.pi / OCTAGON_SIDES)
    angles = (np.arange(OCTAGON_SIDES) + 0.5) * 2 * math.pi / OCTAGON_SIDES
    octagon = circumradius * np.column_stack([np.cos(angles), np.sin(angles)])
    poly = _grown_hull(pts, octagon)
    if len(poly) > MAX_VERTICES:  # a round outline has many corners: fence its bounding box instead
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        poly = _grown_hull(np.array([lo, [lo[0], hi[1]], hi, [hi[0], lo[1]]]), octagon)
    return poly


def _grown_hull(pts: np.ndarray, octagon: np.ndarray) -> np.ndarray:
    grown = (pts[:, None, :] + octagon[None, :, :]).reshape(-1, 2)
    hull = ConvexHull(grown)
    return grown[hull.vertices]  # scipy lists 2-D hull vertices counter-clockwise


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
