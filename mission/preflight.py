"""What a mission sets on its vehicles before they fly, and puts back after they land.

- A geofence on every vehicle (an inclusion polygon around everything the mission flies over,
  FENCE_MARGIN_M wide, and GF_MAX_VER_DIST as the altitude ceiling above every planned layer and
  every cluster-RTL layer): the autopilot stops a fly-away itself, with or without the link.
- RTL layers (RTL_RETURN_ALT, RTL_DESCEND_ALT) so an unplanned return keeps the vehicles on
  separate altitudes.
- The payload component's settings (PM2.5 phase, water period), only where the payload
  component exists and lists them.

Every parameter is written only if the component lists it, and journaled: `restore` writes the
values found before the mission back once the vehicle has landed and disarmed, and clears the
fence, so the autopilot's configuration is left as its owner set it.
"""

from __future__ import annotations

import asyncio
import logging

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from gcs.errors import GcsError
from gcs.frames import FleetFrame
from gcs.ground_control import GroundControl, rtl_layer_m
from gcs.upload_checks import distance_m

from .plan import MissionPlan, VehicleLeg, mission_fence_ne

M = mavlink
log = logging.getLogger("mission")
PAYLOAD = M.MAV_COMP_ID_ONBOARD_COMPUTER  # the payload computer beside the autopilot
FENCE_MARGIN_M = 30.0
CEILING_MARGIN_M = 15.0
# Mission field -> (payload parameter, value). The payload's own settings, not the autopilot's.
PAYLOAD_PARAMS = {
    ("phase", "before"): ("PLD_PM25_PHASE", 0), ("phase", "after"): ("PLD_PM25_PHASE", 1),
    ("period", "flood"): ("PLD_WATER_PERIOD", 0), ("period", "normal"): ("PLD_WATER_PERIOD", 1),
    ("period", "dry"): ("PLD_WATER_PERIOD", 2),
}


class VehicleSetup:
    def __init__(self, gcs: GroundControl, plan: MissionPlan, frame: FleetFrame, return_floor_m: float = 0.0):
        self.gcs, self.plan, self.frame = gcs, plan, frame
        self.return_floor_m = return_floor_m  # an unplanned cluster RTL climbs at least this high
        self.fence_ne: np.ndarray | None = None
        self.owner_fences: dict[int, list] = {}  # the fence each vehicle had before ours, put back after

    def ceiling_m(self) -> float:
        """Above the highest transit layer and above every layer an unplanned cluster RTL may climb to
        (gcs.cluster_rtl starts from the higher of the two), with a margin: the fence must stop a
        fly-away, never the way home."""
        top = max(leg.transit_alt_m for leg in self.plan.legs)
        return rtl_layer_m(len(self.plan.legs) - 1, max(top, self.return_floor_m)) + CEILING_MARGIN_M

    def build_fence(self, current_ne: dict[int, np.ndarray]) -> np.ndarray:
        """The fence polygon (fleet frame) around every leg, every home and where each vehicle is now."""
        self.fence_ne = mission_fence_ne(self.plan, FENCE_MARGIN_M, current_ne.values())
        return self.fence_ne

    def extent_m(self, sysid: int) -> float:
        """How far from this vehicle's home any item may lie: the fence's farthest corner."""
        v = self.gcs.vehicle(sysid)
        lat, lon = self._fence_lat_lon()
        return max(distance_m(v.home_lat_deg, v.home_lon_deg, a, b) for a, b in zip(lat, lon, strict=True)) + 1.0

    def _fence_lat_lon(self) -> tuple[np.ndarray, np.ndarray]:
        assert self.fence_ne is not None, "build_fence first"
        lat, lon, _ = self.frame.geodetic(np.column_stack([self.fence_ne, np.zeros(len(self.fence_ne))]))
        return np.atleast_1d(lat), np.atleast_1d(lon)

    async def prepare(self, legs: list[VehicleLeg], settings: dict[str, str | None]) -> None:
        """Fence, ceiling, RTL layers and payload settings on every vehicle, concurrently."""
        await _all([self.prepare_vehicle(leg, settings) for leg in legs])

    async def prepare_vehicle(self, leg: VehicleLeg, settings: dict[str, str | None]) -> None:
        """Fence, ceiling, RTL layers and payload settings on one vehicle. The mission protocol is one
        transfer at a time, the parameter protocol is not: the parameters go beside the fence
        transfers, each its own exchange, so on a lossy link the slowest chain sets the time, not the
        sum of every round trip."""
        s = leg.sysid
        await _all([self._fence(s), self._set_if_listed(s, "GF_MAX_VER_DIST", float(self.ceiling_m())),
                    self._set_if_listed(s, "RTL_RETURN_ALT", float(leg.transit_alt_m)),
                    self._set_if_listed(s, "RTL_DESCEND_ALT", float(leg.transit_alt_m)),
                    self._configure_payload(s, settings)])

    async def _fence(self, s: int) -> None:
        lat, lon = self._fence_lat_lon()
        vertices = [(float(a), float(b)) for a, b in zip(lat, lon, strict=True)]
        if s not in self.owner_fences:
            self.owner_fences[s] = await self.gcs.download_mission(s, M.MAV_MISSION_TYPE_FENCE)
        v = self.gcs.vehicle(s)
        # MISSION_CURRENT's total is UINT16_MAX when no mission is stored (a refused one still counts).
        stores_none = v.mission_state == M.MISSION_STATE_NO_MISSION and v.mission_total in (0, 0xFFFF)
        if not v.in_air and not stores_none:
            # PX4 re-checks the stored mission against every new fence: a last mission outside this
            # mission's fence would be reported as a violation. On the ground it is of no use. (A
            # vehicle that reports no mission has none to clear: one transfer fewer on a slow link.)
            await self.gcs.clear_mission(s)
        await self.gcs.upload_fence(s, vertices, max_distance_m=self.extent_m(s))
        log.info("vehicle %d: mission fence of %d vertices uploaded (the vehicle had %d fence items)", s,
                 len(vertices), len(self.owner_fences[s]))

    async def _set_if_listed(self, sysid: int, name: str, value: float | int, component: int = 1) -> bool:
        if not await self.gcs.params.has(sysid, name, component):
            log.info("vehicle %d component %d has no %s: left alone", sysid, component, name)
            return False
        await self.gcs.set_param(sysid, name, value, component=component, remember=True)
        return True

    async def _configure_payload(self, sysid: int, settings: dict[str, str | None]) -> None:
        wanted = [PAYLOAD_PARAMS[(k, v)] for k, v in settings.items() if (k, v) in PAYLOAD_PARAMS]
        if not wanted:
            return
        v = self.gcs.vehicle(sysid)
        if not v.has_component(PAYLOAD, self.gcs.now()):
            log.warning("vehicle %d: no payload component heard; its sensor settings are left as they are", sysid)
            return
        await _all([self._set_if_listed(sysid, name, value, component=PAYLOAD) for name, value in wanted])

    async def restore(self, sysids: list[int], timeout_s: float) -> dict[int, str]:
        return await restore_vehicles(self.gcs, sysids, timeout_s, self.owner_fences)


async def _all(steps) -> None:
    """Every step run to its end at once (none is left half-done in the background); the first
    failure is raised after all have finished."""
    results = await asyncio.gather(*steps, return_exceptions=True)
    bad = [r for r in results if isinstance(r, BaseException)]
    if bad:
        raise bad[0]


async def restore_vehicles(gcs: GroundControl, sysids: list[int], timeout_s: float,
                           owner_fences: dict[int, list] | None = None) -> dict[int, str]:
    """Once each vehicle is on the ground and disarmed (or the wait runs out): put its own fence back
    (owner_fences; none known: clear the mission's) and every parameter journaled for it. Returns
    sysid -> what could not be restored."""
    problems: dict[int, str] = {}

    async def one(s: int) -> None:
        deadline = gcs.now() + timeout_s
        while gcs.now() < deadline:
            v = gcs.state.vehicle(s)
            if v is not None and not v.armed and not v.in_air:
                break
            await asyncio.sleep(0.5)
        else:
            problems[s] = f"still flying or silent after {timeout_s:.0f} s: fence and parameters left in place"
            return
        failed = {}
        try:
            # The mission flown is of no use on the ground, and a vehicle with none starts the next one
            # a transfer sooner (nothing to clear before its fence).
            await gcs.clear_mission(s)
        except GcsError as exc:
            failed["mission"] = f"flown mission not cleared: {exc}"
        try:
            own = (owner_fences or {}).get(s)
            if own:
                await gcs.upload_mission(s, own, M.MAV_MISSION_TYPE_FENCE)
            else:
                await gcs.clear_mission(s, M.MAV_MISSION_TYPE_FENCE)
            log.info("vehicle %d: its own fence put back (%d items)", s, len(own or []))
        except GcsError as exc:
            failed["fence"] = f"fence not put back: {exc}"
        for component in (1, PAYLOAD):
            failed.update(await gcs.restore_params(s, component))
        if failed:
            problems[s] = "; ".join(failed.values())

    await asyncio.gather(*(one(s) for s in sysids))
    for s, why in problems.items():
        log.warning("vehicle %d: %s", s, why)
    return problems
