"""From a validated request and the live fleet to a MissionPlan, or a MissionValidationError saying why not.

Nothing here flies or stores anything: a request that fails any check leaves no trace.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from shapely.geometry import Polygon

from gcs.control.barrier import Obstacles
from gcs.frames import FleetFrame
from gcs.state import VehicleState

from . import geo, planning
from .errors import MissionValidationError
from .plan import MissionPlan, VehicleLeg, assign_layers
from .spec import DustSpec, MissionBase, PatrolSpec, WaterSpec

MAX_SITE_ID = 2**31 - 1  # site ids are stored in an INTEGER column (PostgreSQL's is 32-bit)
STRIP_GAP_M = 10.0  # neighbouring survey strips end their lines this far apart (no shared turn points)


@dataclass(frozen=True)
class MissionLimits:
    min_alt_m: float = 3.0
    max_alt_m: float = 120.0  # the usual legal ceiling for small UAVs
    min_speed_mps: float = 1.0
    max_speed_mps: float = 12.0  # PX4's MPC_XY_VEL_MAX
    max_area_m2: float = 1.0e6
    max_extent_m: float = 3000.0
    max_sites: int = 100
    # No waypoint farther than this from its vehicle's home: within a police multicopter's link and
    # battery reach, and a mistyped coordinate 55 km away is refused instead of flown.
    max_range_m: float = 3000.0
    min_battery: float = 0.3  # fraction
    stale_s: float = 3.0  # a vehicle not heard for this long is not available
    fence_ne: Polygon | None = None  # fleet frame, north/east
    obstacles: Obstacles | None = None  # the known obstacle map in the fleet frame (2-D discs)
    obstacle_clearance_m: float = 5.0  # waypoint legs keep at least this beyond an obstacle's radius


@dataclass(frozen=True)
class FleetView:
    """What the planner needs to know about the fleet right now."""

    vehicles: Mapping[int, VehicleState]
    busy: Mapping[int, int]  # sysid -> id of the mission it is flying
    now_s: float


def _availability(v: VehicleState, view: FleetView, limits: MissionLimits) -> str | None:
    if view.now_s - v.last_heard_s > limits.stale_s:
        return f"vehicle {v.sysid} not heard for {view.now_s - v.last_heard_s:.1f} s"
    if v.sysid in view.busy:
        return f"vehicle {v.sysid} is busy with mission {view.busy[v.sysid]}"
    if not v.healthy:
        bad = sorted(k for k, ok in v.health.items() if not ok) or ["no SYS_STATUS yet"]
        return f"vehicle {v.sysid} is not healthy ({', '.join(bad)})"
    if not math.isnan(v.battery_remaining) and v.battery_remaining < limits.min_battery:
        return f"vehicle {v.sysid} battery at {v.battery_remaining:.0%}, below {limits.min_battery:.0%}"
    if v.mode in ("EMERGENCY", "TERMINATION"):
        return f"vehicle {v.sysid} is in {v.mode}"
    if math.isnan(v.home_lat_deg):
        return f"vehicle {v.sysid} has not reported its home position yet"
    return None


def select_vehicles(selection: int | list[int], view: FleetView, limits: MissionLimits) -> list[int]:
    if isinstance(selection, list):
        unknown = [s for s in selection if s not in view.vehicles]
        if unknown:
            known = ", ".join(str(s) for s in sorted(view.vehicles)) or "none"
            raise MissionValidationError(f"unknown vehicle {', '.join(map(str, unknown))} (known: {known})")
        problems = [p for s in selection if (p := _availability(view.vehicles[s], view, limits))]
        if problems:
            raise MissionValidationError("; ".join(problems))
        return list(selection)
    ok, problems = [], []
    for s in sorted(view.vehicles):
        p = _availability(view.vehicles[s], view, limits)
        (problems if p else ok).append(p or s)
    if len(ok) < selection:
        why = f": {'; '.join(problems)}" if problems else ""
        if not ok:
            raise MissionValidationError(f"no healthy vehicles available (need {selection}){why}")
        raise MissionValidationError(f"need {selection} healthy idle vehicles, {len(ok)} available{why}")
    return ok[:selection]


def _check_common(spec: MissionBase, limits: MissionLimits) -> None:
    if not limits.min_alt_m <= spec.altitude_m <= limits.max_alt_m:
        raise MissionValidationError(
            f"altitude_m {spec.altitude_m:g} is outside the limits {limits.min_alt_m:g}-{limits.max_alt_m:g} m")
    if not limits.min_speed_mps <= spec.speed_mps <= limits.max_speed_mps:
        raise MissionValidationError(
            f"speed_mps {spec.speed_mps:g} is outside the limits {limits.min_speed_mps:g}-{limits.max_speed_mps:g} m/s")


def _check_area(area: Polygon, limits: MissionLimits) -> None:
    geo.check_area(area, limits.max_area_m2, limits.max_extent_m)
    geo.check_inside_fence(area, limits.fence_ne)


def _starts(sysids: Iterable[int], view: FleetView, frame: FleetFrame) -> dict[int, np.ndarray]:
    """Where each vehicle is now (fleet frame, north/east): its flight starts there."""
    out = {}
    for s in sysids:
        v = view.vehicles[s]
        p = frame.vehicle_origin(v) + (v.pos_ned_m if np.all(np.isfinite(v.pos_ned_m)) else v.home_ned_m)
        out[s] = p[:2]
    return out


def _homes(sysids: Iterable[int], view: FleetView, frame: FleetFrame) -> dict[int, np.ndarray]:
    """Where each vehicle's RTL ends: its home (not where it is; it may be returning from another job)."""
    return {s: (frame.vehicle_origin(view.vehicles[s]) + view.vehicles[s].home_ned_m)[:2] for s in sysids}


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = 0.0 if not ab.any() else float(np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def check_obstacle_clearance(plan: MissionPlan, starts: Mapping[int, np.ndarray], limits: MissionLimits,
                             homes: Mapping[int, np.ndarray] | None = None) -> None:
    """Every waypoint leg, from the vehicle's position through its path and back home, keeps clear of
    the mapped obstacles. Heights are not trusted: an obstacle is taken as taller than any flight."""
    obs = limits.obstacles
    if obs is None or plan.kind == "patrol" and not plan.route_ne:
        return
    centres, radii = np.asarray(obs.pos_m)[:, :2], np.asarray(obs.radius_m, dtype=float)
    margins = np.broadcast_to(np.asarray(obs.margin_m, dtype=float), radii.shape)
    need = radii + margins + (limits.obstacle_clearance_m if plan.kind != "patrol" else 0.0)
    polylines = {0: np.asarray(plan.route_ne, dtype=float)} if plan.kind == "patrol" else {
        leg.sysid: np.vstack([starts[leg.sysid], *[np.asarray(x, dtype=float).reshape(-1, 2) for x in (
            leg.transit_in, leg.waypoints_ne, leg.transit_out)], (homes or starts)[leg.sysid]])
        for leg in plan.legs if leg.waypoints_ne}
    for sysid, line in polylines.items():
        for a, b in zip(line[:-1], line[1:], strict=True):
            for k in range(len(centres)):
                d = _segment_distance(centres[k], a, b)
                if d < need[k]:
                    who = "the patrol route" if plan.kind == "patrol" else f"vehicle {sysid}'s flight"
                    raise MissionValidationError(
                        f"{who} passes {d:.1f} m from obstacle {k + 1} (radius {radii[k]:g} m at north "
                        f"{centres[k][0]:.0f} m, east {centres[k][1]:.0f} m); it needs {need[k]:.1f} m: "
                        "move the area or route away from it")


def detour(a: np.ndarray, b: np.ndarray, centres: np.ndarray, need: np.ndarray, depth: int = 4) -> list[np.ndarray]:
    """Points to insert between a and b so that the legs keep `need` from every disc centre.

    The first blocking disc is passed on the side the straight leg already leans to, through the two
    corners of a square around it (a leg between adjacent corners stays outside the disc); the pieces
    are checked again. Good for sparse obstacles (masts, towers), not a maze planner.
    """
    if depth == 0:
        return []
    ab = b - a
    length = float(np.linalg.norm(ab))
    if length < 1e-6:
        return []
    blocked = [k for k in range(len(centres)) if _segment_distance(centres[k], a, b) < need[k]]
    if not blocked:
        return []
    k = min(blocked, key=lambda j: float((centres[j] - a) @ ab))  # the first one along the leg
    u = ab / length
    n = np.array([-u[1], u[0]])
    side = 1.0 if float((a - centres[k]) @ n) >= 0 else -1.0
    r = need[k] * 1.05 + 1.0
    corners = [centres[k] + side * r * n - r * u, centres[k] + side * r * n + r * u]
    points = [*detour(a, corners[0], centres, need, depth - 1), corners[0]]
    points += [*detour(corners[0], corners[1], centres, need, depth - 1), corners[1]]
    return points + detour(corners[1], b, centres, need, depth - 1)


def _add_detours(plan: MissionPlan, starts: Mapping[int, np.ndarray], homes: Mapping[int, np.ndarray],
                 limits: MissionLimits) -> None:
    """Detour waypoints around mapped obstacles: on the transit out, between sampling sites (their
    indices move up), and on the way home. Survey lines are not bent: a line through an obstacle
    is refused by the clearance check instead (a bent lane would leave a gap in the map)."""
    obs = limits.obstacles
    if obs is None or plan.kind == "patrol":
        return
    centres = np.asarray(obs.pos_m)[:, :2]
    radii = np.asarray(obs.radius_m, dtype=float)
    need = 1.02 * (radii + np.broadcast_to(np.asarray(obs.margin_m, dtype=float), radii.shape)
                   + limits.obstacle_clearance_m)
    for leg in plan.legs:
        if not leg.waypoints_ne:
            continue
        wp = [np.asarray(p, dtype=float) for p in leg.waypoints_ne]
        if plan.kind == "water_sampling":
            path, where = [wp[0]], [0]
            for a, b in zip(wp[:-1], wp[1:], strict=True):
                path += detour(a, b, centres, need)
                where.append(len(path))
                path.append(b)
            leg.waypoints_ne = [p.tolist() for p in path]
            leg.sample_at = [where[i] for i in leg.sample_at]
            wp = path
        leg.transit_in = [p.tolist() for p in detour(starts[leg.sysid], wp[0], centres, need)]
        leg.transit_out = [p.tolist() for p in detour(wp[-1], homes[leg.sysid], centres, need)]


def plan_mission(spec: PatrolSpec | DustSpec | WaterSpec, view: FleetView, frame: FleetFrame,
                 limits: MissionLimits = MissionLimits()) -> MissionPlan:
    """Plan a mission; transits from the vehicles to their work and back detour around mapped obstacles,
    and the whole flight is then checked against the map (the work paths themselves are not moved)."""
    plan, starts = _plan(spec, view, frame, limits)
    homes = _homes(plan.sysids, view, frame)
    for leg in plan.legs:
        leg.home_ne = [float(x) for x in homes[leg.sysid]]
    _add_detours(plan, starts, homes, limits)
    check_range(plan, homes, limits.max_range_m)
    check_obstacle_clearance(plan, starts, limits, homes)
    return plan


def check_range(plan: MissionPlan, homes: Mapping[int, np.ndarray], max_range_m: float) -> None:
    """Every point a vehicle flies to (its work, its transits, the patrol route) within max_range_m of
    its home."""
    for leg in plan.legs:
        parts = [leg.transit_in, leg.waypoints_ne, leg.transit_out] + ([plan.route_ne] if plan.route_ne else [])
        pts = np.vstack([np.asarray(p, dtype=float).reshape(-1, 2) for p in parts])
        if not len(pts):
            continue
        far = float(np.max(np.hypot(*(pts - homes[leg.sysid]).T)))
        if far > max_range_m:
            raise MissionValidationError(f"vehicle {leg.sysid} would fly {far:.0f} m from its home, above the "
                                         f"{max_range_m:g} m range limit: move the work closer to the fleet")


def _plan(spec: PatrolSpec | DustSpec | WaterSpec, view: FleetView, frame: FleetFrame,
          limits: MissionLimits) -> tuple[MissionPlan, dict[int, np.ndarray]]:
    _check_common(spec, limits)
    sysids = select_vehicles(spec.vehicles, view, limits)
    origin = (frame.lat_deg, frame.lon_deg, frame.alt_m)
    layers = assign_layers(sysids, spec.altitude_m)
    if max(layers.values()) > limits.max_alt_m:
        raise MissionValidationError(
            f"{len(sysids)} vehicles need transit layers up to {max(layers.values()):g} m, above the "
            f"{limits.max_alt_m:g} m limit: fly lower or with fewer vehicles")
    starts = _starts(sysids, view, frame)
    centre = np.mean(list(starts.values()), axis=0)

    if isinstance(spec, DustSpec):
        area = geo.area_to_local(spec.area, frame)
        _check_area(area, limits)
        paths = planning.coverage_paths(area, len(sysids), spec.spacing_m, start_ne=centre,
                                        strip_gap_m=STRIP_GAP_M)
        legs = _match_paths(sysids, [np.asarray(p) for p in paths], starts)
        return MissionPlan("dust_monitoring", origin,
                           [VehicleLeg(s, p.tolist(), spec.altitude_m, layers[s], spec.speed_mps) for s, p in legs],
                           extra={"area_ne": [list(map(float, c)) for c in area.exterior.coords]}), starts

    if isinstance(spec, WaterSpec):
        lonlat, props = geo.parse_sites(spec.sites)
        sites_ne = geo.lonlat_to_local(frame, lonlat)
        site_ids = _site_ids(props)
        if len(sites_ne) > limits.max_sites:
            raise MissionValidationError(f"{len(sites_ne)} sites, above the limit of {limits.max_sites}")
        if len(sites_ne) < len(sysids):
            raise MissionValidationError(f"{len(sites_ne)} sites for {len(sysids)} vehicles: select fewer vehicles")
        span = geo.diameter_m(sites_ne)
        if span > limits.max_extent_m:
            raise MissionValidationError(f"sites span {span:.0f} m, above the {limits.max_extent_m:g} m limit")
        geo.check_inside_fence(sites_ne, limits.fence_ne, what="sites")
        routes = planning.sampling_routes(sites_ne, len(sysids), start_ne=centre)
        paths = [sites_ne[r] for r in routes]
        legs = []
        for s, path in _match_paths(sysids, paths, starts):
            route = next(r for r, p in zip(routes, paths, strict=True) if p is path)
            legs.append(VehicleLeg(s, path.tolist(), spec.altitude_m, layers[s], spec.speed_mps,
                                   sample_at=list(range(len(route))), site_ids=[int(site_ids[i]) for i in route],
                                   hover_s=spec.hover_s))
        return MissionPlan("water_sampling", origin, legs,
                           extra={"sites": {int(i): [float(x) for x in p] for i, p in zip(site_ids, sites_ne,
                                                                                           strict=True)}}), starts

    # patrol: one reference route for the whole formation
    if spec.area is not None:
        area = geo.area_to_local(spec.area, frame)
        _check_area(area, limits)
        route = planning.patrol_route(area, spec.laps, inset_m=spec.spacing_m * 1.5)
        area_coords = [list(map(float, c)) for c in area.exterior.coords]
    else:
        line = geo.route_to_local(spec.route, frame)
        length = planning.path_length(line)
        if length > limits.max_extent_m * 4:
            raise MissionValidationError(f"route is {length:.0f} m long, above {limits.max_extent_m * 4:g} m")
        geo.check_inside_fence(line, limits.fence_ne, what="route")
        route = planning.patrol_route(line, spec.laps, inset_m=0.0)
        area_coords = []
    route = np.asarray(route, dtype=float)
    legs = [VehicleLeg(s, slot_path.tolist(), spec.altitude_m, layers[s], spec.speed_mps)
            for s, slot_path in zip(sysids, formation_paths(route, spec.formation, len(sysids), spec.spacing_m),
                                    strict=True)]
    return MissionPlan("patrol", origin, legs, route_ne=route.tolist(),
                       extra={"formation": spec.formation, "spacing_m": spec.spacing_m, "laps": spec.laps,
                              "sensor_radius_m": spec.sensor_radius_m, "area_ne": area_coords,
                              "avoidance": spec.avoidance}), starts


def formation_paths(route: np.ndarray, shape: str, n: int, spacing_m: float) -> list[np.ndarray]:
    """Each slot's path along a patrol route (the slot offset turned with each leg's heading).

    What the formation flies is decided by the central consensus loop; these paths are what the
    plan export shows per UAV, and what a UAV would fly on its own if it had to."""
    from gcs.cli import formation_for

    formation = formation_for(shape, n, spacing_m)
    seg = np.diff(route, axis=0)
    headings = np.arctan2(seg[:, 1], seg[:, 0])
    headings = np.append(headings, headings[-1]) if len(headings) else np.zeros(len(route))
    offsets = np.stack([formation.offsets_ned(float(h))[:, :2] for h in headings], axis=1)  # (n, M, 2)
    return [route + offsets[k] for k in range(n)]


def _site_ids(props: list[dict]) -> list[int]:
    """Site ids from the features' 'id' property, else 1..K in document order; must be unique integers."""
    ids = []
    for k, p in enumerate(props):
        raw = p.get("id", k + 1)
        # finite first (JSON parsers accept Infinity and NaN), then within an INTEGER column
        if isinstance(raw, bool) or not isinstance(raw, int | float) or not math.isfinite(raw) or raw != int(raw):
            raise MissionValidationError(f"site {k + 1}: property 'id' must be an integer, got {raw!r}")
        if not 0 <= raw <= MAX_SITE_ID:
            raise MissionValidationError(f"site {k + 1}: property 'id' {int(raw)} is outside 0-{MAX_SITE_ID}")
        ids.append(int(raw))
    if len(set(ids)) != len(ids):
        raise MissionValidationError("sites: two sites share an id")
    return ids


def _match_paths(sysids: list[int], paths: list[np.ndarray], starts: Mapping[int, np.ndarray]):
    """Give each vehicle the path whose start is nearest (greedy on the global nearest pair)."""
    free_v, free_p, out = list(sysids), list(range(len(paths))), []
    while free_v:
        s, k = min(((s, k) for s in free_v for k in free_p),
                   key=lambda sk: float(np.linalg.norm(paths[sk[1]][0] - starts[sk[0]])) if len(paths[sk[1]])
                   else math.inf)
        out.append((s, paths[k]))
        free_v.remove(s)
        free_p.remove(k)
    return sorted(out, key=lambda x: x[0])
