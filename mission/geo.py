"""Mission geometry in, local geometry out: GeoJSON (RFC 7946, lon/lat) validated and put into the fleet frame.

Coordinate convention, used by every module of `mission`: local 2-D coordinates are
(north_m, east_m) in the fleet's NED frame (`gcs.frames.FleetFrame`, origin at the fleet origin,
altitude = the frame's altitude). In shapely objects x = north and y = east; in arrays column 0 is
north and column 1 is east. (This mirrors map view, so a ring that is counter-clockwise in lon/lat is
clockwise in (north, east); nothing here depends on ring orientation.)

Accepted GeoJSON: Polygon, LineString, Point, MultiPoint geometries, and Feature / FeatureCollection
objects wrapping them; a JSON string of any of those. Anything else, or anything malformed, raises
`MissionValidationError` whose message names the offending member, e.g.
"features[1].geometry.coordinates[0][3]: latitude 95.0 is outside [-90, 90]".
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon
from shapely.validation import explain_validity

from gcs.frames import FleetFrame

from .errors import MissionValidationError

SUPPORTED_GEOMETRIES = ("Polygon", "LineString", "Point", "MultiPoint")
# Caps that bound what one request can cost, checked on the list lengths before any position is
# parsed: a valid 10,000-vertex polygon took 7.7 s and 4 GB to plan. A 1,000-vertex outline traces
# a 3 km area to better than 10 m, finer than any UAV flies it.
MAX_VERTICES = 1000  # per Polygon (all its rings together) and per LineString
MAX_POSITIONS = 1000  # sites: Points and MultiPoint positions of one GeoJSON, together
MAX_RINGS = 50  # a Polygon's outer ring and holes
_SAME_VERTEX_DEG = 1e-9  # positions closer than this (degrees, ~0.1 mm) count as the same vertex


# -- parsing -----------------------------------------------------------------------------------

def _load(geojson: Mapping[str, Any] | str) -> Mapping[str, Any]:
    if isinstance(geojson, str | bytes):
        try:
            geojson = json.loads(geojson)
        except json.JSONDecodeError as exc:
            raise MissionValidationError(f"GeoJSON is not valid JSON: {exc}") from exc
    if not isinstance(geojson, Mapping):
        raise MissionValidationError(f"GeoJSON must be an object, got {type(geojson).__name__}")
    return geojson


def _geometries(obj: Any, where: str) -> list[tuple[str, Mapping[str, Any], Mapping[str, Any]]]:
    """Flatten Feature/FeatureCollection into (path, geometry, feature properties) triples."""
    if not isinstance(obj, Mapping):
        raise MissionValidationError(f"{where or 'GeoJSON'}: expected an object, got {type(obj).__name__}")
    kind = obj.get("type")
    prefix = f"{where}." if where else ""
    if kind == "FeatureCollection":
        features = obj.get("features")
        if not isinstance(features, list):
            raise MissionValidationError(f"{prefix}features: a FeatureCollection needs a 'features' array")
        if len(features) > MAX_POSITIONS:
            raise MissionValidationError(f"{prefix}features: {len(features)} features, above the limit of "
                                         f"{MAX_POSITIONS}")
        out = []
        for k, feature in enumerate(features):
            path = f"{prefix}features[{k}]"
            if not isinstance(feature, Mapping) or feature.get("type") != "Feature":
                raise MissionValidationError(f"{path}: every member of 'features' must be a Feature")
            out.extend(_geometries(feature, path))
        return out
    if kind == "Feature":
        geometry = obj.get("geometry")
        if geometry is None:
            raise MissionValidationError(f"{prefix}geometry: the Feature has no geometry")
        properties = obj.get("properties") or {}
        if not isinstance(properties, Mapping):
            raise MissionValidationError(f"{prefix}properties: must be an object or null")
        return [(f"{prefix}geometry", _geometry_object(geometry, f"{prefix}geometry"), properties)]
    return [(where, _geometry_object(obj, where), {})]


def _geometry_object(obj: Any, where: str) -> Mapping[str, Any]:
    label = where or "GeoJSON"
    if not isinstance(obj, Mapping):
        raise MissionValidationError(f"{label}: expected a geometry object, got {type(obj).__name__}")
    kind = obj.get("type")
    if kind not in SUPPORTED_GEOMETRIES:
        raise MissionValidationError(
            f"{label}: geometry type {kind!r} is not supported; use one of {', '.join(SUPPORTED_GEOMETRIES)}"
            " (or a Feature/FeatureCollection of them)")
    if "coordinates" not in obj:
        raise MissionValidationError(f"{label}: the {kind} has no 'coordinates'")
    return obj


def _position(value: Any, where: str) -> tuple[float, float]:
    """One [lon, lat(, alt)] position, checked; altitude is ignored (missions carry their own)."""
    if not isinstance(value, Sequence) or isinstance(value, str) or not 2 <= len(value) <= 3:
        raise MissionValidationError(f"{where}: a position is [longitude, latitude] (optionally altitude), "
                                     f"got {value!r}")
    for axis, v in zip(("longitude", "latitude", "altitude"), value, strict=False):
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise MissionValidationError(f"{where}: {axis} {v!r} is not a number")
        if not math.isfinite(v):
            raise MissionValidationError(f"{where}: {axis} {v!r} is not finite")
    lon, lat = float(value[0]), float(value[1])
    if not -180.0 <= lon <= 180.0:
        raise MissionValidationError(f"{where}: longitude {lon} is outside [-180, 180] (GeoJSON is [lon, lat])")
    if not -90.0 <= lat <= 90.0:
        raise MissionValidationError(f"{where}: latitude {lat} is outside [-90, 90] (GeoJSON is [lon, lat])")
    return lon, lat


def _positions(value: Any, where: str, at_least: int, what: str, at_most: int = MAX_VERTICES) -> np.ndarray:
    if not isinstance(value, Sequence) or isinstance(value, str):
        raise MissionValidationError(f"{where}: {what} must be an array of positions")
    if len(value) > at_most:
        raise MissionValidationError(f"{where}: {what} has {len(value)} positions, above the limit of {at_most}")
    pts = np.array([_position(p, f"{where}[{k}]") for k, p in enumerate(value)], dtype=float).reshape(-1, 2)
    if len(pts) < at_least:
        raise MissionValidationError(f"{where}: {what} needs at least {at_least} positions, got {len(pts)}")
    return pts


def _distinct_count(pts: np.ndarray) -> int:
    rounded = np.round(pts / _SAME_VERTEX_DEG).astype(np.int64)
    return len(np.unique(rounded, axis=0))


def _polygon_lonlat(geometry: Mapping[str, Any], where: str) -> Polygon:
    rings_json = geometry["coordinates"]
    where = f"{where}.coordinates" if where else "coordinates"
    if not isinstance(rings_json, Sequence) or isinstance(rings_json, str) or not rings_json:
        raise MissionValidationError(f"{where}: a Polygon is an array of linear rings (outer ring first)")
    if len(rings_json) > MAX_RINGS:
        raise MissionValidationError(f"{where}: the Polygon has {len(rings_json)} rings, above the limit of "
                                     f"{MAX_RINGS}")
    total = sum(len(r) for r in rings_json if isinstance(r, Sequence) and not isinstance(r, str))
    if total > MAX_VERTICES:
        raise MissionValidationError(f"{where}: the Polygon has {total} vertices, above the limit of {MAX_VERTICES}")
    rings = []
    for k, ring_json in enumerate(rings_json):
        ring = _positions(ring_json, f"{where}[{k}]", 4, "a linear ring")
        if not np.array_equal(ring[0], ring[-1]):
            raise MissionValidationError(
                f"{where}[{k}]: the ring is not closed: first position {ring[0].tolist()} differs from the last "
                f"{ring[-1].tolist()}")
        distinct = _distinct_count(ring[:-1])
        if distinct < 3:
            raise MissionValidationError(f"{where}[{k}]: the ring has {distinct} distinct vertices, needs at least 3")
        rings.append(ring)
    polygon = Polygon(rings[0], rings[1:])
    if not polygon.is_valid:
        raise MissionValidationError(f"{where}: the polygon is invalid: {explain_validity(polygon)}")
    if polygon.area <= 0:
        raise MissionValidationError(f"{where}: the polygon has zero area")
    return polygon


def _one_of(geojson: Mapping[str, Any] | str, kinds: tuple[str, ...], what: str):
    found = _geometries(_load(geojson), "")
    items = [g for g in found if g[1]["type"] in kinds]
    others = [g for g in found if g[1]["type"] not in kinds]
    if others:
        path, geom, _ = others[0]
        raise MissionValidationError(f"{path or 'GeoJSON'}: expected {what}, got a {geom['type']}")
    if len(items) != 1:
        raise MissionValidationError(f"GeoJSON: expected exactly one {what}, got {len(items)}")
    return items[0]


def geometry_type(geojson: Mapping[str, Any] | str) -> str:
    """The single geometry type the GeoJSON holds ('Polygon', 'LineString', 'Point' or 'MultiPoint');
    Point and MultiPoint mixed count as 'MultiPoint'."""
    kinds = {g[1]["type"] for g in _geometries(_load(geojson), "")}
    if not kinds:
        raise MissionValidationError("GeoJSON: the FeatureCollection has no features")
    if kinds <= {"Point", "MultiPoint"}:
        return "MultiPoint" if len(kinds) > 1 else kinds.pop()
    if len(kinds) > 1:
        raise MissionValidationError(f"GeoJSON: mixes geometry types {sorted(kinds)}; send one kind")
    return kinds.pop()


def parse_area(geojson: Mapping[str, Any] | str) -> Polygon:
    """The one Polygon of the GeoJSON, validated, in (lon, lat)."""
    path, geometry, _ = _one_of(geojson, ("Polygon",), "a Polygon")
    return _polygon_lonlat(geometry, path)


def parse_route(geojson: Mapping[str, Any] | str) -> np.ndarray:
    """The one LineString of the GeoJSON, validated: (M, 2) array of (lon, lat)."""
    path, geometry, _ = _one_of(geojson, ("LineString",), "a LineString")
    where = f"{path}.coordinates" if path else "coordinates"
    pts = _positions(geometry["coordinates"], where, 2, "a LineString")
    if _distinct_count(pts) < 2:
        raise MissionValidationError(f"{where}: the LineString has fewer than 2 distinct positions")
    return pts


def parse_sites(geojson: Mapping[str, Any] | str) -> tuple[np.ndarray, list[dict[str, Any]]]:
    """Every Point / MultiPoint position of the GeoJSON, validated, in document order:
    (K, 2) array of (lon, lat) and, parallel to it, the properties of the Feature each came from."""
    pts: list[np.ndarray] = []
    props: list[dict[str, Any]] = []
    count = 0
    for path, geometry, properties in _geometries(_load(geojson), ""):
        where = f"{path}.coordinates" if path else "coordinates"
        if geometry["type"] == "Point":
            pts.append(np.array([_position(geometry["coordinates"], where)]))
        elif geometry["type"] == "MultiPoint":
            pts.append(_positions(geometry["coordinates"], where, 1, "a MultiPoint", MAX_POSITIONS))
        else:
            raise MissionValidationError(f"{path or 'GeoJSON'}: expected Point or MultiPoint sites, "
                                         f"got a {geometry['type']}")
        props.extend(dict(properties) for _ in range(len(pts[-1])))
        count += len(pts[-1])
        if count > MAX_POSITIONS:
            raise MissionValidationError(f"{path or 'GeoJSON'}: more than {MAX_POSITIONS} sites in all")
    if not pts:
        raise MissionValidationError("GeoJSON: no sites (Point or MultiPoint) given")
    return np.vstack(pts), props


# -- frames ------------------------------------------------------------------------------------

def lonlat_to_local(frame: FleetFrame, lonlat: np.ndarray) -> np.ndarray:
    """(M, 2) (lon, lat) -> (M, 2) (north, east) metres, on the frame's altitude."""
    lonlat = np.asarray(lonlat, dtype=float).reshape(-1, 2)
    ned = np.asarray(frame.ned(lonlat[:, 1], lonlat[:, 0], np.full(len(lonlat), frame.alt_m))).reshape(-1, 3)
    return ned[:, :2].copy()


def local_to_lonlat(frame: FleetFrame, ne: np.ndarray) -> np.ndarray:
    """(M, 2) (north, east) metres, or (M, 3) NED -> (M, 2) (lon, lat) degrees."""
    ne = np.asarray(ne, dtype=float)
    ne = ne.reshape(-1, ne.shape[-1] if ne.ndim > 1 else ne.size)
    ned = ne if ne.shape[1] == 3 else np.column_stack([ne[:, :2], np.zeros(len(ne))])
    lat, lon, _ = frame.geodetic(ned)
    return np.column_stack([np.atleast_1d(lon), np.atleast_1d(lat)])


def area_to_local(geojson: Mapping[str, Any] | str, frame: FleetFrame) -> Polygon:
    """The GeoJSON's Polygon as a shapely Polygon in (north, east) metres of the fleet frame."""
    polygon = parse_area(geojson)
    shell = lonlat_to_local(frame, np.asarray(polygon.exterior.coords))
    holes = [lonlat_to_local(frame, np.asarray(r.coords)) for r in polygon.interiors]
    local = Polygon(shell, holes)
    if not local.is_valid:  # a lon/lat-valid polygon can fold only if it is huge or spans a pole
        raise MissionValidationError(f"the area is invalid in the local frame: {explain_validity(local)}")
    return local


def route_to_local(geojson: Mapping[str, Any] | str, frame: FleetFrame) -> np.ndarray:
    """The GeoJSON's LineString as (M, 2) (north, east) metres."""
    return lonlat_to_local(frame, parse_route(geojson))


def sites_to_local(geojson: Mapping[str, Any] | str, frame: FleetFrame) -> np.ndarray:
    """The GeoJSON's sampling sites as (K, 2) (north, east) metres (properties: `parse_sites`)."""
    return lonlat_to_local(frame, parse_sites(geojson)[0])


def area_or_route_to_local(geojson: Mapping[str, Any] | str, frame: FleetFrame) -> Polygon | np.ndarray:
    """A patrol's geometry: a Polygon area, or a LineString route as (M, 2) array."""
    kind = geometry_type(geojson)
    if kind == "Polygon":
        return area_to_local(geojson, frame)
    if kind == "LineString":
        return route_to_local(geojson, frame)
    raise MissionValidationError(f"GeoJSON: a patrol needs a Polygon area or a LineString route, got {kind}")


# -- checks --------------------------------------------------------------------------------------

def _as_geometry(geometry_ne: shapely.Geometry | np.ndarray) -> shapely.Geometry:
    if isinstance(geometry_ne, shapely.Geometry):
        return geometry_ne
    pts = np.asarray(geometry_ne, dtype=float).reshape(-1, 2)
    return LineString(pts) if len(pts) >= 2 else Point(pts[0])


def diameter_m(geometry_ne: shapely.Geometry | np.ndarray) -> float:
    """The greatest distance between two points of the geometry, metres: the widest antipodal pair of
    its convex hull (rotating calipers), O(h) in the hull's h vertices instead of an h x h matrix."""
    hull = _as_geometry(geometry_ne).convex_hull
    pts = np.asarray(shapely.get_coordinates(hull), dtype=float)
    if isinstance(hull, Polygon):
        pts = pts[:-1]  # the ring's closing vertex repeats the first
    if len(pts) < 2:
        return 0.0
    if len(pts) <= 3:  # a segment or a triangle: every pair is antipodal
        return float(max(math.dist(a, b) for a in pts for b in pts))
    return _calipers_diameter(pts)


def _calipers_diameter(hull: np.ndarray) -> float:
    """hull: the vertices of a convex polygon in order (either orientation), no repeats."""
    n = len(hull)

    def twice_area(a: int, b: int, c: int) -> float:  # of triangle (a, b, c), unsigned
        (ax, ay), (bx, by), (cx, cy) = hull[a], hull[b], hull[c]
        return abs((bx - ax) * (cy - ay) - (by - ay) * (cx - ax))

    best, j = 0.0, 1
    for i in range(n):
        k = (i + 1) % n
        # advance j to the vertex farthest from edge (i, k): the area grows until it passes it
        while twice_area(i, k, (j + 1) % n) > twice_area(i, k, j):
            j = (j + 1) % n
        best = max(best, math.dist(hull[i], hull[j]), math.dist(hull[k], hull[j]))
    return best


def check_area(polygon_ne: Polygon, max_area_m2: float, max_extent_m: float) -> None:
    """Reject an area larger than max_area_m2, or wider (greatest distance across) than max_extent_m."""
    area = float(polygon_ne.area)
    if area > max_area_m2:
        raise MissionValidationError(f"area is {area:.0f} m^2, above the {max_area_m2:.0f} m^2 limit")
    extent = diameter_m(polygon_ne)
    if extent > max_extent_m:
        raise MissionValidationError(f"area is {extent:.0f} m across, above the {max_extent_m:.0f} m limit")


def check_inside_fence(geometry_ne: shapely.Geometry | np.ndarray, fence_ne: Polygon | None,
                       what: str = "area") -> None:
    """Reject geometry that leaves the geofence; None = no fence.

    geometry_ne: an area Polygon, or a route / sites as an (M, 2) array (taken as a polyline, so the
    legs between sites must be inside too). `what` names it in the message.
    """
    if fence_ne is None:
        return
    geometry = _as_geometry(geometry_ne)
    if fence_ne.covers(geometry):
        return
    outside = geometry.difference(fence_ne)
    # Distance to the fence is largest at a vertex of the part outside it (the parts are polygonal).
    coords = np.asarray(shapely.get_coordinates(outside if not outside.is_empty else geometry))
    worst = float(shapely.distance(fence_ne, shapely.points(coords)).max())
    extra = f" ({outside.area:.0f} m^2 outside)" if outside.area > 0 else ""
    raise MissionValidationError(f"{what} leaves the geofence by up to {worst:.1f} m{extra}")
