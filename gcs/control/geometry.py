"""Geometry shared by the controllers: norm clipping, k-d-tree neighbour pairs and the inscribed
polygons that stand in for norm limits in a QP."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


def clip_norm(vec: FloatArray, limit: float | FloatArray) -> FloatArray:
    """vec scaled down along its last axis to norm <= limit (a scalar, or one per row)."""
    norm = np.linalg.norm(vec, axis=-1, keepdims=True)
    return vec * np.minimum(1.0, np.asarray(limit, dtype=float)[..., None] / np.maximum(norm, 1e-12))


def ball_pairs(points: FloatArray, radius: float | FloatArray, targets: FloatArray) -> tuple[IntArray, IntArray]:
    """(i, j) with |points[i] - targets[j]| <= radius (scalar or radius[i]), i ascending (a k-d
    tree on the targets)."""
    if points.shape[0] == 0 or targets.shape[0] == 0:
        z = np.zeros(0, dtype=np.int64)
        return z, z
    hits = cKDTree(targets).query_ball_point(points, radius)
    counts = np.fromiter((len(h) for h in hits), dtype=np.int64, count=points.shape[0])
    i = np.repeat(np.arange(points.shape[0], dtype=np.int64), counts)
    j = np.fromiter((x for h in hits for x in h), dtype=np.int64, count=int(counts.sum()))
    return i, j


def inscribed_polygon(way_xy: FloatArray, sides: int) -> tuple[FloatArray, float]:
    """Outward face normals (n, sides, 2) of a regular polygon inscribed in the unit circle with
    a vertex along each row's `way_xy` (so a plan at the limit keeps full length along its way),
    and the distance of its faces from the centre: n^T x <= limit * face keeps |x| <= limit."""
    heading = np.arctan2(way_xy[:, 1], way_xy[:, 0])
    ang = heading[:, None] + (np.arange(sides) + 0.5) * (2 * np.pi / sides)
    return np.stack([np.cos(ang), np.sin(ang)], axis=2), float(np.cos(np.pi / sides))


def close_pairs(points: FloatArray, radius: float) -> IntArray:
    """(P, 2) index pairs i < j with |points[i] - points[j]| <= radius (a k-d tree)."""
    return cKDTree(points).query_pairs(radius, output_type="ndarray").astype(np.int64).reshape(-1, 2)


def nearest_distance(points: FloatArray) -> float:
    """The smallest distance between two of the points (inf for fewer than two; a k-d tree, so a
    200-vehicle fleet costs microseconds where the full distance matrix cost milliseconds a tick)."""
    if points.shape[0] < 2:
        return float("inf")
    return float(cKDTree(points).query(points, k=2)[0][:, 1].min())
