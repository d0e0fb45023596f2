"""What each UAV flies: a leg per vehicle, turned into MAVLink mission items or a QGroundControl plan.

A leg is flown in the fleet frame (north/east metres from the fleet origin). Every vehicle takes
off where it stands and transits on its own altitude layer (so transit legs from the spawn line
to the work area never share an altitude), descends to the work altitude at the start of its
path, works the path, returns on its layer to above its home and lands there.

Every item that flies somewhere carries a real position: PX4 takes latitude/longitude 0,0
literally, so a takeoff "here" is written at the vehicle's own position, never at 0,0.

Water legs stop over each site with a NAV_LOITER_TIME (param1 = hover seconds), which stock
PX4 flies: the autopilot holds the UAV over the site while the sampler, a payload component of
the same system, fills its bottle when the autopilot reports the item reached
(MISSION_ITEM_REACHED) and sends its readings as NAMED_VALUE_FLOAT. No custom MAV_CMD is needed,
so PX4 accepts the mission unchanged.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from gcs.frames import FleetFrame
from gcs.ground_control import MissionItem

M = mavlink
CMD_SAMPLE_SITE = M.MAV_CMD_NAV_LOITER_TIME  # hover over a site while the payload samples
LAYER_M = 4.0  # vertical spacing of transit layers
REL_ALT = M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT


@dataclass
class VehicleLeg:
    sysid: int
    waypoints_ne: list[list[float]]  # (M, 2) fleet frame
    work_alt_m: float  # above home
    transit_alt_m: float
    speed_mps: float
    sample_at: list[int] = field(default_factory=list)  # waypoint indices with a water sample
    site_ids: list[int] = field(default_factory=list)  # parallel to sample_at
    hover_s: float = 0.0
    transit_in: list[list[float]] = field(default_factory=list)  # detour points to the path start (transit alt)
    transit_out: list[list[float]] = field(default_factory=list)  # detour points from the path end towards home
    home_ne: list[float] = field(default_factory=list)  # the vehicle's home (fleet frame) when planned

    def items(self, frame: FleetFrame, first_waypoint: int = 0, start_ne=None) -> list[MissionItem]:
        """Mission items; first_waypoint > 0 resumes a leg at that waypoint."""
        return self.build(frame, first_waypoint, start_ne)[0]

    def build(self, frame: FleetFrame, first_waypoint: int = 0, start_ne=None
              ) -> tuple[list[MissionItem], list[int]]:
        """Mission items, and per item the leg waypoint it works towards (-1: takeoff and transit out;
        len(waypoints): transit home after the work).

        start_ne: where the vehicle is now (fleet frame), where its takeoff item is written; the
        home it was planned from otherwise. A leg with neither is refused: it would take off at 0,0."""
        wp = np.asarray(self.waypoints_ne, dtype=float).reshape(-1, 2)[first_waypoint:]
        lat, lon = self._geodetic(frame, wp)
        sample = dict(zip(self.sample_at, self.site_ids, strict=True))
        start = start_ne if start_ne is not None else (self.home_ne or None)
        if start is None or not np.all(np.isfinite(np.asarray(start, dtype=float)[:2])):
            raise ValueError(f"vehicle {self.sysid}: no position to write the takeoff at (neither where it is "
                             "nor its home is known)")
        t_lat, t_lon = self._geodetic(frame, np.asarray(start, dtype=float)[:2].reshape(1, 2))
        items = [MissionItem(M.MAV_CMD_NAV_TAKEOFF, float(t_lat[0]), float(t_lon[0]), self.transit_alt_m,
                             frame=REL_ALT),
                 MissionItem(M.MAV_CMD_DO_CHANGE_SPEED, param1=1.0, param2=self.speed_mps, param3=-1.0,
                             frame=M.MAV_FRAME_MISSION)]
        index = [-1, -1]

        def transit(points: list[list[float]], mark: int) -> None:
            if points:
                t_lat, t_lon = self._geodetic(frame, np.asarray(points, dtype=float).reshape(-1, 2))
                for a, b in zip(t_lat, t_lon, strict=True):
                    items.append(MissionItem(M.MAV_CMD_NAV_WAYPOINT, a, b, self.transit_alt_m, frame=REL_ALT))
                    index.append(mark)

        if len(wp):
            transit(self.transit_in if first_waypoint == 0 else [], -1)
            items.append(MissionItem(M.MAV_CMD_NAV_WAYPOINT, lat[0], lon[0], self.transit_alt_m, frame=REL_ALT))
            index.append(-1)
        for k in range(len(wp)):
            if k + first_waypoint in sample:
                # PX4 flies to the site, then holds its position there for param1 seconds (converging on
                # the site meanwhile) and reports the item reached when the hover is over.
                items.append(MissionItem(CMD_SAMPLE_SITE, lat[k], lon[k], self.work_alt_m,
                                         param1=max(self.hover_s, 1.0), frame=REL_ALT))
            else:
                items.append(MissionItem(M.MAV_CMD_NAV_WAYPOINT, lat[k], lon[k], self.work_alt_m, frame=REL_ALT))
            index.append(k + first_waypoint)
        done = len(self.waypoints_ne)
        if len(wp) and self.transit_out:
            items.append(MissionItem(M.MAV_CMD_NAV_WAYPOINT, lat[-1], lon[-1], self.transit_alt_m, frame=REL_ALT))
            index.append(done)
            transit(self.transit_out, done)
        if self.home_ne:
            # Home on the vehicle's own layer, then land there: no RTL, so the vehicle's
            # RTL_RETURN_ALT is not needed (nor changed) for a mission that ends as planned.
            h_lat, h_lon = self._geodetic(frame, np.asarray(self.home_ne, dtype=float)[:2].reshape(1, 2))
            items.append(MissionItem(M.MAV_CMD_NAV_WAYPOINT, float(h_lat[0]), float(h_lon[0]), self.transit_alt_m,
                                     frame=REL_ALT))
            items.append(MissionItem(M.MAV_CMD_NAV_LAND, float(h_lat[0]), float(h_lon[0]), 0.0, frame=REL_ALT))
            index += [done, done]
        else:  # a plan stored before homes were recorded
            items.append(MissionItem(M.MAV_CMD_NAV_RETURN_TO_LAUNCH, frame=M.MAV_FRAME_MISSION))
            index.append(done)
        return items, index

    def points_ne(self) -> np.ndarray:
        """Every horizontal point the leg flies over or from (home, transits, work path)."""
        parts = [self.home_ne[:2]] if self.home_ne else []
        parts += list(self.transit_in) + list(self.waypoints_ne) + list(self.transit_out)
        return np.asarray(parts, dtype=float).reshape(-1, 2)

    @staticmethod
    def _geodetic(frame: FleetFrame, wp: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not len(wp):
            return np.empty(0), np.empty(0)
        lat, lon, _ = frame.geodetic(np.column_stack([wp, np.zeros(len(wp))]))
        return np.atleast_1d(lat), np.atleast_1d(lon)


@dataclass
class MissionPlan:
    kind: str
    frame_origin: tuple[float, float, float]  # lat, lon, alt of the fleet frame
    legs: list[VehicleLeg]
    route_ne: list[list[float]] = field(default_factory=list)  # patrol: the reference route
    extra: dict = field(default_factory=dict)

    @property
    def frame(self) -> FleetFrame:
        return FleetFrame(*self.frame_origin)

    @property
    def sysids(self) -> list[int]:
        return [leg.sysid for leg in self.legs]

    def leg(self, sysid: int) -> VehicleLeg:
        return next(leg for leg in self.legs if leg.sysid == sysid)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> MissionPlan:
        return cls(d["kind"], tuple(d["frame_origin"]), [VehicleLeg(**leg) for leg in d["legs"]],
                   d.get("route_ne", []), d.get("extra", {}))


def assign_layers(sysids: list[int], work_alt_m: float) -> dict[int, float]:
    """Transit altitude per vehicle: the work altitude plus one layer per vehicle, lowest sysid lowest."""
    return {s: work_alt_m + LAYER_M * (k + 1) for k, s in enumerate(sorted(sysids))}


# A .plan names the float frames, as QGroundControl writes them; the items sent to PX4 use the
# _INT frames of MISSION_ITEM_INT. Every other frame (MAV_FRAME_MISSION) is written as it is.
_QGC_FRAME = {M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT: M.MAV_FRAME_GLOBAL_RELATIVE_ALT,
              M.MAV_FRAME_GLOBAL_INT: M.MAV_FRAME_GLOBAL}
QGC_ALTITUDE_MODE_RELATIVE = 1  # QGC's AltitudeMode: above home


def mission_fence_ne(plan: MissionPlan, margin_m: float, also_ne=()) -> np.ndarray:
    """The inclusion rectangle (fleet frame, north/east) around every leg and every home of the plan
    and the points also_ne (where the vehicles stand when it is uploaded), margin_m to spare."""
    from gcs.geofence import fence_polygon

    extra = [np.asarray(p, dtype=float)[:2].reshape(1, 2) for p in also_ne]
    return fence_polygon(np.vstack([leg.points_ne() for leg in plan.legs] + extra), margin_m)


def qgc_plan(leg: VehicleLeg, frame: FleetFrame, home: tuple[float, float, float] | None = None,
             fence_ne: np.ndarray | None = None) -> dict:
    """A QGroundControl .plan file (JSON) of one vehicle's leg, PX4 multicopter: its takeoff at the
    vehicle's home, nav items in MAV_FRAME_GLOBAL_RELATIVE_ALT (3), and the mission's fence
    (fence_ne, fleet frame) as an inclusion polygon. ValueError for a leg with no home."""
    if not leg.home_ne:
        raise ValueError(f"vehicle {leg.sysid}: its plan records no home, so its takeoff has no position "
                         "(a plan stored before homes were recorded)")
    items = []
    for k, it in enumerate(leg.items(frame, start_ne=leg.home_ne)):
        lat = None if math.isnan(it.lat_deg) else it.lat_deg
        lon = None if math.isnan(it.lon_deg) else it.lon_deg
        alt = None if math.isnan(it.alt_m) else it.alt_m
        params = [it.param1, it.param2, it.param3, None if math.isnan(it.param4) else it.param4,
                  lat if lat is not None else 0, lon if lon is not None else 0, alt if alt is not None else 0]
        items.append({"type": "SimpleItem", "autoContinue": True, "command": int(it.command), "doJumpId": k + 1,
                      "frame": int(_QGC_FRAME.get(it.frame, it.frame)), "params": params, "Altitude": alt,
                      "AltitudeMode": QGC_ALTITUDE_MODE_RELATIVE, "AMSLAltAboveTerrain": None})
    if home is None:
        h_lat, h_lon, _ = frame.geodetic(np.array([*leg.home_ne[:2], 0.0]))
        home = (float(np.squeeze(h_lat)), float(np.squeeze(h_lon)), frame.alt_m)
    polygons = []
    if fence_ne is not None:
        f_lat, f_lon, _ = frame.geodetic(np.column_stack([fence_ne, np.zeros(len(fence_ne))]))
        polygons.append({"version": 1, "inclusion": True,
                         "polygon": [[float(a), float(b)] for a, b in zip(np.atleast_1d(f_lat), np.atleast_1d(f_lon),
                                                                           strict=True)]})
    return {"fileType": "Plan", "version": 1, "groundStation": "uav-cluster",
            "mission": {"version": 2, "firmwareType": M.MAV_AUTOPILOT_PX4, "vehicleType": M.MAV_TYPE_QUADROTOR,
                        "cruiseSpeed": leg.speed_mps, "hoverSpeed": leg.speed_mps,
                        "plannedHomePosition": list(home), "items": items},
            "geoFence": {"version": 2, "circles": [], "polygons": polygons},
            "rallyPoints": {"version": 2, "points": []}}
