"""What bounds one request's planning cost: list caps checked before any position is parsed, the
diameter from the convex hull in O(h), and a cap on the survey's line segments."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from shapely.geometry import LineString, Polygon, box

from mission import geo, planning
from mission.errors import MissionValidationError


def _ring(n: int, radius_deg: float = 0.003) -> list[list[float]]:
    t = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
    ring = [[120.155 + radius_deg * math.cos(a), 30.274 + radius_deg * math.sin(a)] for a in t]
    return ring + [ring[0]]


def test_a_10000_vertex_polygon_is_refused_by_its_length_before_its_positions_are_read():
    ring = _ring(10_000)
    ring[5] = "not a position"  # never reached: the length is checked first
    with pytest.raises(MissionValidationError, match="10001 vertices, above the limit of 1000"):
        geo.parse_area({"type": "Polygon", "coordinates": [ring]})


def test_a_polygon_at_the_vertex_cap_is_accepted():
    polygon = geo.parse_area({"type": "Polygon", "coordinates": [_ring(geo.MAX_VERTICES - 1)]})
    assert len(polygon.exterior.coords) == geo.MAX_VERTICES


def test_holes_count_towards_the_vertex_cap_and_rings_are_capped():
    outer, hole = _ring(600), _ring(600, radius_deg=0.001)
    with pytest.raises(MissionValidationError, match="1202 vertices"):
        geo.parse_area({"type": "Polygon", "coordinates": [outer, hole]})
    with pytest.raises(MissionValidationError, match="rings, above the limit"):
        geo.parse_area({"type": "Polygon", "coordinates": [_ring(4)] * (geo.MAX_RINGS + 1)})


def test_routes_and_site_lists_are_capped():
    line = [[120.0 + 1e-5 * k, 30.0] for k in range(geo.MAX_VERTICES + 1)]
    with pytest.raises(MissionValidationError, match="above the limit of 1000"):
        geo.parse_route({"type": "LineString", "coordinates": line})
    with pytest.raises(MissionValidationError, match="above the limit of 1000"):
        geo.parse_sites({"type": "MultiPoint", "coordinates": line})
    point = {"type": "Feature", "properties": {}, "geometry": {"type": "Point", "coordinates": [120.0, 30.0]}}
    with pytest.raises(MissionValidationError, match="1001 features"):
        geo.parse_sites({"type": "FeatureCollection", "features": [point] * 1001})
    many = {"type": "Feature", "properties": {}, "geometry": {"type": "MultiPoint", "coordinates": line[:600]}}
    with pytest.raises(MissionValidationError, match="more than 1000 sites in all"):
        geo.parse_sites({"type": "FeatureCollection", "features": [many, many]})


@given(st.lists(st.tuples(st.floats(-5000, 5000), st.floats(-5000, 5000)), min_size=1, max_size=40))
def test_diameter_is_the_largest_pairwise_distance(points):
    pts = np.array(points, dtype=float)
    brute = max(math.dist(a, b) for a, b in itertools.product(pts, pts))
    assert geo.diameter_m(pts) == pytest.approx(brute, rel=1e-9, abs=1e-9)


def test_diameter_of_polygons_and_a_10000_vertex_circle():
    assert geo.diameter_m(box(0, 0, 300, 400)) == pytest.approx(500.0)
    t = np.linspace(0.0, 2 * math.pi, 10_000, endpoint=False)
    circle = Polygon(np.column_stack([500 * np.cos(t), 500 * np.sin(t)]))
    assert geo.diameter_m(circle) == pytest.approx(1000.0, rel=1e-6)
    assert geo.diameter_m(np.array([[1.0, 2.0]])) == 0.0


def _comb(teeth: int) -> Polygon:
    xs = np.linspace(0.0, 900.0, 2 * teeth)
    top = np.column_stack([xs, np.where(np.arange(2 * teeth) % 2 == 0, 600.0, 300.0)])
    return Polygon(np.vstack([[0.0, 0.0], [900.0, 0.0], top[::-1]]))


def test_an_intricate_area_is_refused_by_its_segment_count():
    with pytest.raises(MissionValidationError, match=f"more than {planning.MAX_SWEEP_SEGMENTS} survey-line segments"):
        planning.coverage_paths(_comb(125), 5, 25.0, start_ne=np.zeros(2))


def test_transits_around_notches_stay_inside_and_bend_only_at_reflex_corners():
    u_shape = Polygon([(0, 0), (300, 0), (300, 300), (200, 300), (200, 100), (100, 100), (100, 300), (0, 300)])
    sweep = planning._Sweep(u_shape, 25.0)
    legs = sweep.transit(np.array([50.0, 250.0]), np.array([250.0, 250.0]))
    # around the notch's two inner corners, nothing else
    assert [tuple(p) for p in legs] in ([(100.0, 100.0), (200.0, 100.0)], [(200.0, 100.0), (100.0, 100.0)])
    path = [np.array([50.0, 250.0]), *legs, np.array([250.0, 250.0])]
    inside = u_shape.buffer(1e-6)
    assert all(inside.covers(LineString([a, b])) for a, b in zip(path[:-1], path[1:], strict=True))


@pytest.mark.parametrize("raw", [2**31, -1, 2**70, float("inf"), float("nan"), 1.5, "7", True])
def test_site_ids_must_be_integers_a_database_column_holds(raw):
    from mission.planner import _site_ids

    with pytest.raises(MissionValidationError, match="site 1: property 'id'"):
        _site_ids([{"id": raw}])
    assert _site_ids([{"id": 2**31 - 1}, {"id": 0}, {}]) == [2**31 - 1, 0, 3]
