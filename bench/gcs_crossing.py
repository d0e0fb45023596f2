"""The crossing scene of `uavcluster bench gcs --scene crossing`: two formations through each other.

One FormationFlight flies the whole fleet (one safety filter, or one MPC, sees every vehicle). Its
formation is two groups: the first half of the vehicles in a grid north of a crossing point C, the
second half in a grid south of it, SPACING_M between slots, the inner rows INNER_M or more from C
(more for wide groups, see below). The leader stays at C, heading north until t_flip; then it
turns by TURN_RAD (160 degrees). Every slot offset turns with it, so each slot jumps to the far
side of C and the northern group flies south through the southern group while that one flies
north. A step of the heading is the only way FormationPlan can move slots against each other
today (one Formation, one reference, slots rigid about the leader). At 180 degrees every straight
path would run through C itself; at 160 they pass C on a small ring, all the same way round, and
the midpoints of the straight paths are the formation shrunk to cos(80 deg) = 17 % (5 m spacing
becomes under 1 m): the filter or the MPC must act. The turn swings a wide group's
outer slots in towards C, so the gap between the groups grows with their width.

The map: cylinders CYLINDER_NORTH_M north and south of C, each on the straight path of an
inner-row vehicle (shifted by CYLINDER_SHIFT_M so no path meets one dead centre), mirrored
through C onto the path of the other group's mirrored vehicle, at least CYLINDER_GAP_M apart;
the GCS knows them as Obstacles with OBSTACLE_MARGIN_M. An ADS-B intruder (emulator world
`intruders`) bounces east-west along a lane INTRUDER_LANE_M north of C at the cluster's altitude,
one pass per ideal crossing; t_flip is chosen on the loop's first tick, from the emulator's clock
(time_boot_ms), so that the intruder crosses C's lane while the groups pass through each other.
Before t_flip it passes between the holding groups.

The vehicles spawn at their slots (world file `spawn`), so taking off puts them in formation.
World frame: C is the world origin; the fleet frame is at vehicle 1's home, and the offset
between the two is measured from the vehicles' homes.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass

import numpy as np

SPACING_M = 5.0
INNER_M = 14.0  # the groups' inner rows are at least this far from the crossing point
ALT_M = 12.0
SPEED_MPS = 5.0  # the loop's speed limit
VEHICLE_RADIUS_M = 0.5  # FormationPlan's default
TURN_RAD = math.radians(160.0)  # the leader's turn at t_flip (180 would aim every path at C itself)
CYLINDER_NORTH_M = 7.0  # the cylinders stand this far north and south of the crossing point
CYLINDER_RADIUS_M = 1.5
CYLINDER_SHIFT_M = 0.6  # off the path they stand on, so no path hits a cylinder dead centre
CYLINDER_GAP_M = 10.0  # cylinders on one side at least this far apart (corridors between them)
SLOT_CLEARANCE_M = 1.0  # every slot, before and after the turn, this clear of a cylinder's margin
OBSTACLE_MARGIN_M = 1.0
INTRUDER_LANE_M = 2.0  # the intruder's lane runs east-west this far north of the crossing point
INTRUDER_SPEED_MPS = 5.0  # as fast as the UAVs
INTRUDER_RADIUS_M = 1.0  # the emulator's collision radius of the intruder
INTRUDER_AVOID_RADIUS_M = 2.0  # what the GCS keeps the vehicles from (ADS-B is 2 Hz, metres old)
INTRUDER_OVERSHOOT_M = 15.0  # the lane reaches at least this far beyond the cluster's sides
HOLD_MIN_S = 3.0  # the formation holds at least this long before the flip
SETTLE_S = 8.0  # the ideal crossing: the longest straight path at SPEED_MPS, plus this
CROSSING_WINDOW = 2.0  # the crossing phase lasts this many ideal crossings (the filter is slower)


def _crossing_s(farthest_m: float) -> float:
    return 2 * farthest_m / SPEED_MPS + SETTLE_S


def _turn(xy: np.ndarray, angle_rad: float = TURN_RAD) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.asarray(xy, dtype=float) @ np.array([[c, -s], [s, c]]).T


def _group(count: int, cols: int, inner_m: float, sign: float) -> np.ndarray:
    """count slots in rows of cols (last row centred), inner row inner_m from C; sign +1 north."""
    slots = []
    for row in range(math.ceil(count / cols)):
        in_row = min(cols, count - row * cols)
        for c in range(in_row):
            slots.append([sign * (inner_m + row * SPACING_M), (c - (in_row - 1) / 2) * SPACING_M])
    return np.array(slots, dtype=float).reshape(-1, 2)


@dataclass(frozen=True)
class CrossingScene:
    offsets_m: np.ndarray  # (n, 2) slots relative to C at heading north (NED metres)
    cylinders: np.ndarray  # (m, 3) north, east, radius relative to C
    lane_half_m: float  # the intruder's lane runs from east -lane_half_m to +lane_half_m
    inner_m: float  # the groups' inner rows are this far from C

    @classmethod
    def for_fleet(cls, n: int) -> CrossingScene:
        if n < 2:
            raise ValueError("the crossing scene needs at least 2 vehicles")
        north_n = math.ceil(n / 2)
        cols = max(1, min(math.ceil(math.sqrt(2 * north_n)), 16))
        half_width = (cols - 1) / 2 * SPACING_M
        # The turn swings a wide group's outer slots in towards C (north x turns into
        # x cos(turn) - y sin(turn)): the gap grows with the width so every turned slot stays clear
        # of the cylinders' band.
        band = CYLINDER_NORTH_M + CYLINDER_RADIUS_M + CYLINDER_SHIFT_M + OBSTACLE_MARGIN_M + VEHICLE_RADIUS_M
        inner = max(INNER_M, (band + SLOT_CLEARANCE_M + half_width * abs(math.sin(TURN_RAD)))
                    / abs(math.cos(TURN_RAD)))
        inner = math.ceil(inner)
        north = _group(north_n, cols, inner, 1.0)
        south = _group(n - north_n, cols, inner, -1.0)
        offsets = np.vstack([north, south])
        # Each cylinder stands on the straight path of an inner-row vehicle (slot o to its turned
        # slot), where that path is CYLINDER_NORTH_M from C, shifted sideways by
        # CYLINDER_SHIFT_M; its mirror through C stands on the path of the mirrored vehicle of
        # the other group. Inner-row vehicles from east to west, keeping cylinders
        # CYLINDER_GAP_M apart: a narrow group gets one per side.
        cyl: list[np.ndarray] = []
        inner_row = north[north[:, 0] == inner]
        for o in inner_row[np.argsort(-inner_row[:, 1])]:
            end = _turn(o)
            s = (o[0] - CYLINDER_NORTH_M) / (o[0] - end[0])
            along = (end - o) / np.linalg.norm(end - o)
            at = o + s * (end - o) + CYLINDER_SHIFT_M * np.array([-along[1], along[0]])
            if all(np.linalg.norm(at - c) >= CYLINDER_GAP_M for c in cyl):
                cyl.append(at)
        cylinders = np.array([[*(sign * c), CYLINDER_RADIUS_M] for c in cyl for sign in (1.0, -1.0)])
        # The intruder bounces along its lane; one pass takes as long as an ideal crossing, so it
        # crosses the cluster's paths once while the groups pass through each other and is back
        # when they should have settled (and passes between the holding groups before).
        width = float(np.abs(offsets[:, 1]).max())
        farthest = float(np.linalg.norm(offsets, axis=1).max())
        lane_half = max(width + INTRUDER_OVERSHOOT_M, INTRUDER_SPEED_MPS * _crossing_s(farthest) / 2)
        return cls(offsets, cylinders, lane_half, float(inner))

    @property
    def n(self) -> int:
        return self.offsets_m.shape[0]

    @property
    def farthest_m(self) -> float:
        return float(np.linalg.norm(self.offsets_m, axis=1).max())

    @property
    def crossing_s(self) -> float:
        """How long the crossing phase lasts by default: CROSSING_WINDOW ideal crossings."""
        return CROSSING_WINDOW * _crossing_s(self.farthest_m)

    @property
    def intruder_lead_s(self) -> float:
        """From the flip to the intruder's pass: the groups' middle rows reach C about then."""
        depth = float(np.abs(self.offsets_m[:, 0]).max()) - self.inner_m
        return (self.inner_m + depth / 2) / SPEED_MPS + 2.0

    @property
    def intruder_period_s(self) -> float:
        """Between two passes of the intruder across the crossing lane (it bounces: 2 per cycle)."""
        return 2 * self.lane_half_m / INTRUDER_SPEED_MPS

    def world(self) -> dict:
        """The emulator's world file (C at the world origin)."""
        return {
            "spawn": [{"north_m": float(n), "east_m": float(e), "yaw_deg": 0.0} for n, e in self.offsets_m],
            "obstacles": [{"north_m": float(n), "east_m": float(e), "radius_m": float(r), "height_m": 60.0}
                          for n, e, r in self.cylinders],
            "intruders": [{"id": 1, "callsign": "INTR1", "radius_m": INTRUDER_RADIUS_M,
                           "speed_mps": INTRUDER_SPEED_MPS, "loop": False,
                           "waypoints": [[INTRUDER_LANE_M, -self.lane_half_m, ALT_M],
                                         [INTRUDER_LANE_M, self.lane_half_m, ALT_M]]}],
        }

    def intruder_pass_s(self, after_sim_s: float) -> float:
        """The first emulator time at or after after_sim_s at which the intruder is over C's east.

        It starts at the lane's west end at time 0 and bounces (world.Intruder, loop false), so it
        is at east 0 at L / v + k 2L / v."""
        half = self.lane_half_m / INTRUDER_SPEED_MPS
        k = max(0, math.ceil((after_sim_s - half) / self.intruder_period_s))
        return half + k * self.intruder_period_s


class CrossingReference:
    """The leader of the crossing: at C, heading north until t_flip, then south.

    t_flip is fixed on the first call (the loop's first tick): the emulator's clock is read from
    the latest LOCAL_POSITION_NED of `clock_sysid` and the intruder's pass is looked up in the
    world the emulator flies, so the intruder meets the groups as they cross."""

    def __init__(self, scene: CrossingScene, centre_m: np.ndarray, gcs, clock_sysid: int,
                 crossing_s: float | None = None):
        self.scene = scene
        self.centre = np.array([centre_m[0], centre_m[1], -ALT_M], dtype=float)
        self.gcs = gcs
        self.clock_sysid = clock_sysid
        self.crossing_s = scene.crossing_s if crossing_s is None else crossing_s
        self.t_flip_s: float | None = None
        self.t_end_s: float | None = None
        self.intruder_pass_s: float | None = None  # reference time of the intruder's pass
        self.t_anchor_s = 0.0
        self.anchored = asyncio.Event()
        self._zero = np.zeros(3)

    def _anchor(self, t_s: float) -> None:
        v = self.gcs.vehicle(self.clock_sysid)
        sim_now = v.local_time_boot_ms / 1000.0 + (self.gcs.now() - v.local_time_s)
        sim_at_zero = sim_now - t_s  # emulator time at reference time 0
        self.t_anchor_s = t_s
        lead = self.scene.intruder_lead_s
        pass_sim = self.scene.intruder_pass_s(sim_at_zero + HOLD_MIN_S + lead)
        self.intruder_pass_s = pass_sim - sim_at_zero
        self.t_flip_s = self.intruder_pass_s - lead
        self.t_end_s = self.t_flip_s + self.crossing_s
        self.anchored.set()

    def __call__(self, t_s: float):
        from gcs.control.consensus import Leader

        if self.t_flip_s is None:
            self._anchor(t_s)
        heading = 0.0 if t_s < self.t_flip_s else TURN_RAD
        return Leader(self.centre, self._zero, heading)

    @property
    def longest_s(self) -> float:
        """An upper bound of the flight's duration, for FormationFlight.run."""
        return HOLD_MIN_S + self.scene.intruder_period_s + self.scene.intruder_lead_s + self.crossing_s + 5.0


async def fly_crossing(gcs, ids: list[int], scene: CrossingScene, rate_hz: float, avoidance: str,
                       crossing_s: float | None) -> dict:
    """Take the fleet off at its slots, fly the crossing, and return the loop's figures."""
    from gcs.cli import _takeoff
    from gcs.control.barrier import Obstacles
    from gcs.control.consensus import Limits
    from gcs.control.formation import Formation
    from gcs.formation_flight import FormationFlight, FormationPlan
    from gcs.frames import FleetFrame

    ids = sorted(ids)  # sysid 1 + k spawned at slot k
    await _takeoff(gcs, ids, ALT_M, 1.0)
    frame = FleetFrame.at_home_of(gcs.vehicle(ids[0]))
    homes = np.array([frame.ned(v.home_lat_deg, v.home_lon_deg, v.home_alt_m)[:2]
                      for v in (gcs.vehicle(s) for s in ids)])
    shift = (homes - scene.offsets_m).mean(axis=0)  # world (C-centred) -> fleet frame
    obstacles = Obstacles(scene.cylinders[:, :2] + shift, scene.cylinders[:, 2], margin_m=OBSTACLE_MARGIN_M)
    reference = CrossingReference(scene, shift, gcs, ids[0], crossing_s)
    formation = Formation.custom(np.column_stack([scene.offsets_m, np.zeros(scene.n)]), "crossing")
    plan = FormationPlan(formation, reference, limits=Limits(along_track_min_mps=None, speed_max_mps=SPEED_MPS),
                         rate_hz=rate_hz, obstacles=obstacles, intruder_radius_m=INTRUDER_AVOID_RADIUS_M,
                         avoidance=avoidance)
    flight = FormationFlight(gcs, ids, plan, frame)

    async def stop_at_the_end() -> None:
        await reference.anchored.wait()  # on the first tick, at reference time t_anchor_s
        await asyncio.sleep(max(reference.t_end_s - reference.t_anchor_s, 0.0))
        flight.stop()

    stopper = asyncio.create_task(stop_at_the_end())
    try:
        stats = await flight.run(reference.longest_s)
    finally:
        stopper.cancel()
    left_offboard = [s for s in ids if gcs.vehicle(s).mode != "OFFBOARD"]  # a failsafe took them
    # The controller keeps the vehicles still in the formation (a silent one is dropped).
    flying = np.array([s not in stats.dropped for s in ids])
    pos, _, _ = flight.measured()
    slots = flight.controller.slots(reference(reference.t_end_s))
    err = np.linalg.norm(pos[flying, :2] - slots[:, :2], axis=1)
    await flight.disengage()
    summary = stats.summary()
    return {"vehicles": len(ids), "scene": "crossing", **summary,
            "final_formation_error_m": round(float(err.max()), 3) if len(err) else None,
            "crossed_fraction": round(float((err < 3.0).sum()) / len(ids), 3),  # a dropped vehicle has not
            "flip_s": round(reference.t_flip_s, 2), "intruder_pass_s": round(reference.intruder_pass_s, 2),
            "intruder_tracked": bool(gcs.state.adsb), "cylinders": len(scene.cylinders),
            "left_offboard": left_offboard}
