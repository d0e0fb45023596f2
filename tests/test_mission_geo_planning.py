"""GeoJSON validation and frames (mission.geo); coverage paths, sampling routes, patrol loops (mission.planning)."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shapely import affinity
from shapely.geometry import LineString, Polygon, box

from gcs.frames import FleetFrame
from mission.errors import MissionError, MissionValidationError
from mission.geo import (
    area_or_route_to_local,
    area_to_local,
    check_area,
    check_inside_fence,
    diameter_m,
    geometry_type,
    local_to_lonlat,
    lonlat_to_local,
    parse_sites,
    route_to_local,
    sites_to_local,
)
from mission.planning import (
    coverage_paths,
    order_route,
    path_length,
    patrol_route,
    route_length,
    sampling_routes,
)

FRAME = FleetFrame(30.2741, 120.1551, 10.0)
M_PER_DEG_LAT = 110_850.0  # near 30 deg N; good to ~0.2 % for the tolerance checks below


def polygon_geojson(ne_ring: np.ndarray) -> dict:
    ring = local_to_lonlat(FRAME, ne_ring).tolist()
    return {"type": "Polygon", "coordinates": [ring + [ring[0]]]}


RECT_NE = np.array([[0.0, 0.0], [300.0, 0.0], [300.0, 200.0], [0.0, 200.0]])
L_SHAPE = Polygon([(0, 0), (300, 0), (300, 100), (100, 100), (100, 250), (0, 250)])
U_SHAPE = Polygon([(0, 0), (200, 0), (200, 200), (140, 200), (140, 60), (60, 60), (60, 200), (0, 200)])


# -- GeoJSON validation ----------------------------------------------------------------------------

def _square(lon=120.15, lat=30.27, d=0.001):
    return [[lon, lat], [lon + d, lat], [lon + d, lat + d], [lon, lat + d], [lon, lat]]


BAD_AREAS = [
    ("not json {", "not valid JSON"),
    ([1, 2], "must be an object"),
    ({"type": "MultiPolygon", "coordinates": []}, "'MultiPolygon' is not supported"),
    ({"type": "Polygon"}, "has no 'coordinates'"),
    ({"type": "Polygon", "coordinates": [_square()[:-1]]}, "coordinates[0]: the ring is not closed"),
    ({"type": "Polygon", "coordinates": [[[120.15, 30.27], [120.151, 30.27], [120.15, 30.27]]]},
     "at least 4 positions, got 3"),
    ({"type": "Polygon", "coordinates": [[[120.15, 30.27], [120.151, 30.27], [120.151, 30.27], [120.15, 30.27]]]},
     "2 distinct vertices, needs at least 3"),
    ({"type": "Polygon", "coordinates": [[[120.15, 30.27], [120.151, 30.271], [120.151, 30.27], [120.15, 30.271],
                                          [120.15, 30.27]]]}, "Self-intersection"),
    ({"type": "Polygon", "coordinates": [[[120.15, 30.27], [120.151, 30.27], [120.151, 95.0], [120.15, 30.27]]]},
     "coordinates[0][2]: latitude 95.0 is outside [-90, 90]"),
    ({"type": "Polygon", "coordinates": [[[190.0, 30.27], [120.151, 30.27], [120.151, 30.28], [190.0, 30.27]]]},
     "longitude 190.0 is outside [-180, 180]"),
    ({"type": "Polygon", "coordinates": [[["120.15", 30.27], [120.151, 30.27], [120.151, 30.28], ["120.15", 30.27]]]},
     "longitude '120.15' is not a number"),
    ({"type": "Polygon", "coordinates": [[[True, 30.27], [120.151, 30.27], [120.151, 30.28], [True, 30.27]]]},
     "longitude True is not a number"),
    ({"type": "Polygon", "coordinates": [[[120.15, math.nan], [120.151, 30.27], [120.151, 30.28], [120.15, 30.27]]]},
     "is not finite"),
    ({"type": "Polygon", "coordinates": [[[120.15], [120.151, 30.27], [120.151, 30.28], [120.15]]]},
     "a position is [longitude, latitude]"),
    ({"type": "Point", "coordinates": [120.15, 30.27]}, "expected a Polygon, got a Point"),
    ({"type": "FeatureCollection", "features": [{"type": "Feature", "geometry": {"type": "Polygon",
                                                                                 "coordinates": [_square()]}}] * 2},
     "exactly one a Polygon, got 2"),
    ({"type": "FeatureCollection", "features": [{"type": "Polygon", "coordinates": [_square()]}]},
     "features[0]: every member of 'features' must be a Feature"),
    ({"type": "Feature", "geometry": None}, "the Feature has no geometry"),
    ({"type": "FeatureCollection", "features": [{"type": "Feature", "properties": {}, "geometry": {
        "type": "Polygon", "coordinates": [[[120.15, 30.27], [120.151, 30.27], [120.151, -91], [120.15, 30.27]]]}}]},
     "features[0].geometry.coordinates[0][2]: latitude -91"),
]


@pytest.mark.parametrize(("geojson", "message"), BAD_AREAS)
def test_invalid_areas_are_rejected_with_a_message_that_says_why(geojson, message):
    with pytest.raises(MissionValidationError) as err:
        area_to_local(geojson, FRAME)
    assert message in str(err.value)
    assert isinstance(err.value, ValueError) and isinstance(err.value, MissionError)


def test_feature_and_feature_collection_wrappers_and_json_text_are_accepted():
    plain = polygon_geojson(RECT_NE)
    feature = {"type": "Feature", "properties": {"name": "road"}, "geometry": plain}
    collection = {"type": "FeatureCollection", "features": [feature]}
    for geojson in (plain, feature, collection, json.dumps(collection)):
        area = area_to_local(geojson, FRAME)
        assert area.area == pytest.approx(60_000.0, abs=0.5)
        assert area.bounds == pytest.approx((0.0, 0.0, 300.0, 200.0), abs=1e-3)  # x = north, y = east
    assert geometry_type(collection) == "Polygon"


def test_polygon_with_a_hole_keeps_the_hole():
    hole = np.array([[100.0, 50.0], [200.0, 50.0], [200.0, 150.0], [100.0, 150.0]])
    outer = polygon_geojson(RECT_NE)
    inner = local_to_lonlat(FRAME, hole).tolist()
    outer["coordinates"].append(inner + [inner[0]])
    assert area_to_local(outer, FRAME).area == pytest.approx(60_000.0 - 10_000.0, abs=1.0)


def test_routes_and_sites():
    route_ne = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 50.0]])
    route = {"type": "LineString", "coordinates": local_to_lonlat(FRAME, route_ne).tolist()}
    np.testing.assert_allclose(route_to_local(route, FRAME), route_ne, atol=1e-3)
    assert isinstance(area_or_route_to_local(route, FRAME), np.ndarray)
    assert isinstance(area_or_route_to_local(polygon_geojson(RECT_NE), FRAME), Polygon)
    with pytest.raises(MissionValidationError, match="fewer than 2 distinct positions"):
        route_to_local({"type": "LineString", "coordinates": [[120.15, 30.27], [120.15, 30.27]]}, FRAME)
    with pytest.raises(MissionValidationError, match="at least 2 positions, got 1"):
        route_to_local({"type": "LineString", "coordinates": [[120.15, 30.27]]}, FRAME)

    sites_ne = np.array([[10.0, 20.0], [-60.0, 40.0], [5.0, -5.0]])
    ll = local_to_lonlat(FRAME, sites_ne).tolist()
    collection = {"type": "FeatureCollection", "features": [
        {"type": "Feature", "properties": {"id": 6}, "geometry": {"type": "Point", "coordinates": ll[0]}},
        {"type": "Feature", "properties": {"id": 12}, "geometry": {"type": "MultiPoint", "coordinates": ll[1:]}}]}
    np.testing.assert_allclose(sites_to_local(collection, FRAME), sites_ne, atol=1e-3)
    assert [p["id"] for p in parse_sites(collection)[1]] == [6, 12, 12]
    assert geometry_type(collection) == "MultiPoint"
    with pytest.raises(MissionValidationError, match="expected Point or MultiPoint sites, got a Polygon"):
        sites_to_local(polygon_geojson(RECT_NE), FRAME)
    with pytest.raises(MissionValidationError, match="no sites"):
        sites_to_local({"type": "FeatureCollection", "features": []}, FRAME)
    with pytest.raises(MissionValidationError, match="needs a Polygon area or a LineString route, got Point"):
        area_or_route_to_local({"type": "Point", "coordinates": ll[0]}, FRAME)


@settings(max_examples=60, deadline=None)
@given(st.floats(-5000, 5000), st.floats(-5000, 5000))
def test_lonlat_to_ned_and_back_is_within_a_centimetre(north, east):
    lonlat = local_to_lonlat(FRAME, np.array([[north, east]]))
    ne = lonlat_to_local(FRAME, lonlat)
    assert np.hypot(*(ne[0] - [north, east])) < 0.01
    back = local_to_lonlat(FRAME, ne)
    d_north = (back[0, 1] - lonlat[0, 1]) * M_PER_DEG_LAT
    d_east = (back[0, 0] - lonlat[0, 0]) * M_PER_DEG_LAT * math.cos(math.radians(lonlat[0, 1]))
    assert math.hypot(d_north, d_east) < 0.01


def test_local_axes_point_north_and_east():
    lonlat = local_to_lonlat(FRAME, np.array([[1000.0, 0.0], [0.0, 1000.0]]))
    assert lonlat[0, 1] > FRAME.lat_deg and lonlat[0, 0] == pytest.approx(FRAME.lon_deg, abs=1e-6)
    assert lonlat[1, 0] > FRAME.lon_deg and lonlat[1, 1] == pytest.approx(FRAME.lat_deg, abs=1e-5)
    assert (lonlat[0, 1] - FRAME.lat_deg) * M_PER_DEG_LAT == pytest.approx(1000.0, rel=3e-3)


def test_area_limits_and_geofence():
    big = box(0, 0, 700, 600)
    with pytest.raises(MissionValidationError, match=r"area is 420000 m\^2, above the 250000 m\^2 limit"):
        check_area(big, 250_000, 2000)
    thin = box(0, 0, 1000, 10)
    with pytest.raises(MissionValidationError, match="area is 1000 m across, above the 800 m limit"):
        check_area(thin, 250_000, 800)
    check_area(box(0, 0, 300, 200), 250_000, 800)
    assert diameter_m(box(0, 0, 300, 400)) == pytest.approx(500.0)

    fence = box(-50, -50, 350, 250)
    check_inside_fence(box(0, 0, 300, 200), fence)
    check_inside_fence(box(0, 0, 300, 200), None)
    with pytest.raises(MissionValidationError, match=r"area leaves the geofence by up to 30.0 m \(6000 m\^2 outside\)"):
        check_inside_fence(box(0, 0, 380, 200), fence)
    with pytest.raises(MissionValidationError, match="route leaves the geofence by up to 50.0 m"):
        check_inside_fence(np.array([[0.0, 0.0], [0.0, 300.0]]), fence, what="route")


# -- coverage ------------------------------------------------------------------------------------------

def _segment_samples(paths: list[np.ndarray], per_m: float = 1.0) -> np.ndarray:
    out = []
    for p in paths:
        for a, b in itertools.pairwise(p):
            k = max(2, int(np.hypot(*(b - a)) * per_m) + 1)
            s = np.linspace(0.0, 1.0, k)[:, None]
            out.append(a + s * (b - a))
    return np.vstack(out)


def _area_samples(area: Polygon, n: int = 3000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n0, e0, n1, e1 = area.bounds
    q = np.column_stack([rng.uniform(n0, n1, n), rng.uniform(e0, e1, n)])
    boundary = np.asarray(area.exterior.coords)
    q = np.vstack([q[shapely.contains_xy(area, q[:, 0], q[:, 1])], boundary])  # corners are the hardest points
    return q


def check_coverage(area: Polygon, paths: list[np.ndarray], spacing: float) -> None:
    on_paths = _segment_samples(paths)
    assert shapely.distance(area, shapely.points(on_paths)).max() <= spacing / 2 + 1e-6
    lines = shapely.MultiLineString([p for p in paths if len(p) > 1])
    assert shapely.distance(lines, shapely.points(_area_samples(area))).max() <= spacing / 2 + 1e-6


AREAS = {"rectangle": box(0, 0, 300, 200), "rotated": affinity.rotate(box(0, 0, 300, 120), 27, origin=(0, 0)),
         "L": L_SHAPE, "U": U_SHAPE}


@pytest.mark.parametrize("name", AREAS)
@pytest.mark.parametrize("n_uavs", [1, 2, 3, 4])
def test_coverage_paths_stay_inside_cover_the_area_and_are_balanced(name, n_uavs):
    area = AREAS[name]
    paths = coverage_paths(area, n_uavs, 20.0, start_ne=(-10.0, -10.0))
    assert len(paths) == n_uavs
    check_coverage(area, paths, 20.0)
    lengths = [path_length(p) for p in paths]
    assert max(lengths) / min(lengths) < 1.3
    # Total work stays close to area / spacing (no UAV sweeps another's strip twice).
    assert sum(lengths) < 1.35 * area.area / 20.0 + 2 * n_uavs * diameter_m(area)


def test_sweep_lines_run_along_the_long_side():
    (path,) = coverage_paths(box(0, 0, 300, 200), 1, 25.0)
    legs = np.diff(path, axis=0)
    long_legs = legs[np.linalg.norm(legs, axis=1) > 100]
    assert len(long_legs) == 8  # 200 m / 25 m lines, each along north
    assert np.all(np.abs(long_legs[:, 1]) < 1e-9)


def test_each_path_starts_near_its_uav():
    starts = np.array([[310.0, 100.0], [-10.0, 100.0]])  # UAV 0 north of the area, UAV 1 south
    paths = coverage_paths(box(0, 0, 300, 200), 2, 20.0, start_ne=starts)
    for path, start in zip(paths, starts, strict=True):
        assert np.hypot(*(path[0] - start)) < 110.0  # its own strip's corner, not the far strip's
        assert abs(path[:, 0].mean() - start[0]) < 150.0


def test_coverage_rejects_bad_input():
    with pytest.raises(MissionValidationError, match="at least 1 UAV"):
        coverage_paths(box(0, 0, 10, 10), 0, 5.0)
    with pytest.raises(MissionValidationError, match="spacing must be positive"):
        coverage_paths(box(0, 0, 10, 10), 1, 0.0)
    with pytest.raises(MissionValidationError, match="one point or 3 points, got 2"):
        coverage_paths(box(0, 0, 10, 10), 3, 5.0, start_ne=np.zeros((2, 2)))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(length=st.floats(40, 400), width=st.floats(20, 300), angle=st.floats(0, 180),
       n_uavs=st.integers(1, 4), spacing=st.floats(8, 40))
def test_coverage_property_on_random_rectangles(length, width, angle, n_uavs, spacing):
    area = affinity.rotate(box(0, 0, length, width), angle, origin=(0, 0))
    paths = coverage_paths(area, n_uavs, spacing)
    check_coverage(area, paths, spacing)
    lengths = [path_length(p) for p in paths]
    assert max(lengths) / min(lengths) < 1.3


# -- sampling routes -----------------------------------------------------------------------------------

@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), k=st.integers(1, 25), n_uavs=st.integers(1, 5))
def test_sampling_routes_visit_every_site_exactly_once(seed, k, n_uavs):
    sites = np.random.default_rng(seed).uniform(-300, 300, (k, 2))
    routes = sampling_routes(sites, n_uavs, (0.0, 0.0))
    assert len(routes) == n_uavs
    assert sorted(i for r in routes for i in r) == list(range(k))
    sizes = [len(r) for r in routes]
    assert max(sizes) - min(sizes) <= 1


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10_000), k=st.integers(1, 30))
def test_two_opt_is_never_longer_than_nearest_neighbour(seed, k):
    sites = np.random.default_rng(seed).uniform(-500, 500, (k, 2))
    nearest = order_route(sites, (0.0, 0.0), improve=False)
    improved = order_route(sites, (0.0, 0.0), improve=True)
    assert sorted(improved) == list(range(k))
    assert route_length(sites, improved) <= route_length(sites, nearest) + 1e-9


def test_two_opt_untangles_a_crossing():
    # Nearest neighbour from the origin goes 0 -> 1 -> 2 -> 3 and crosses itself on the way back.
    sites = np.array([[10.0, 0.0], [10.0, 10.0], [0.0, 11.0], [20.0, 12.0]])
    nearest = order_route(sites, (0.0, 0.0), improve=False)
    improved = order_route(sites, (0.0, 0.0))
    assert route_length(sites, improved) < route_length(sites, nearest) - 1.0
    tour = np.vstack([[0, 0], sites[improved], [0, 0]])
    legs = [LineString(tour[i:i + 2]) for i in range(len(tour) - 1)]
    assert not any(legs[i].crosses(legs[j]) for i in range(len(legs)) for j in range(i + 2, len(legs)))


def test_sampling_routes_split_by_direction_around_the_start():
    # Two clusters on opposite sides of home: each UAV should take one cluster.
    rng = np.random.default_rng(3)
    west = rng.normal([0, -400], 20, (10, 2))
    east = rng.normal([0, 400], 20, (10, 2))
    sites = np.vstack([west, east])
    routes = sampling_routes(sites, 2, (0.0, 0.0))
    assert sorted(sorted(r) for r in routes) == [list(range(10)), list(range(10, 20))]


def test_sampling_routes_with_more_uavs_than_sites_and_bad_input():
    routes = sampling_routes(np.array([[10.0, 0.0], [0.0, 10.0]]), 3)
    assert sorted(len(r) for r in routes) == [0, 1, 1]
    with pytest.raises(MissionValidationError, match=r"non-empty \(K, 2\) array"):
        sampling_routes(np.zeros((0, 2)), 2)
    with pytest.raises(MissionValidationError, match="finite"):
        sampling_routes(np.array([[0.0, math.inf]]), 1)


# -- patrol --------------------------------------------------------------------------------------------

def test_patrol_route_on_a_polygon_is_the_inset_perimeter_repeated():
    area = box(0, 0, 300, 200)
    route = patrol_route(area, laps=3, inset_m=20.0, start_ne=(0.0, 0.0))
    assert path_length(route) == pytest.approx(3 * 2 * (260 + 160), rel=1e-9)
    assert np.allclose(route[0], [20.0, 20.0]) and np.allclose(route[-1], route[0])
    distances = shapely.distance(area.exterior, shapely.points(route))
    np.testing.assert_allclose(distances, 20.0, atol=1e-9)


def test_patrol_route_on_a_polyline_goes_back_and_forth_or_loops():
    line = np.array([[0.0, 0.0], [100.0, 0.0], [100.0, 50.0]])
    there_and_back = patrol_route(line, laps=2, inset_m=0.0)
    assert path_length(there_and_back) == pytest.approx(2 * 2 * 150.0)
    np.testing.assert_allclose(there_and_back[0], there_and_back[-1])
    looped = patrol_route(line, laps=2, inset_m=0.0, loop=True)
    assert path_length(looped) == pytest.approx(2 * (150.0 + math.hypot(100, 50)))
    closed = np.vstack([line, line[:1]])
    assert path_length(patrol_route(closed, laps=1, inset_m=0.0)) == pytest.approx(path_length(closed))


def test_patrol_route_errors():
    with pytest.raises(MissionValidationError, match="leaves nothing of the area"):
        patrol_route(box(0, 0, 30, 30), laps=1, inset_m=20.0)
    with pytest.raises(MissionValidationError, match="laps must be a whole number >= 1"):
        patrol_route(box(0, 0, 30, 30), laps=0, inset_m=1.0)
    with pytest.raises(MissionValidationError, match="at least 2 distinct points"):
        patrol_route(np.array([[1.0, 1.0], [1.0, 1.0]]), laps=1, inset_m=0.0)


def test_path_length():
    assert path_length(np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 10.0]])) == pytest.approx(11.0)
    assert path_length(np.zeros((1, 2))) == 0.0
