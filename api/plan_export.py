"""A mission's plans as QGroundControl .plan files: one vehicle's, or every vehicle's in a zip.

Each file holds the vehicle's mission items (its takeoff at its home, nav items in
MAV_FRAME_GLOBAL_RELATIVE_ALT as QGC writes them) and the mission's geofence, the rectangle the
service uploads around every leg and home (mission.preflight's margin).
"""

from __future__ import annotations

import io
import json
import zipfile

from mission.plan import MissionPlan, mission_fence_ne, qgc_plan
from mission.preflight import FENCE_MARGIN_M

from .errors import Invalid, NotFound, Rejected

PLAN_MEDIA_TYPE = "application/json"  # a .plan is JSON; QGC opens it by its extension


def plan_filename(mission_id: int, sysid: int) -> str:
    return f"mission{mission_id}-vehicle{sysid}.plan"


def vehicle_plan(plan: MissionPlan, mission_id: int, vehicle: int | None) -> bytes:
    """The .plan of one vehicle (Invalid without one, NotFound for a vehicle the mission does not fly)."""
    vehicles = ", ".join(map(str, plan.sysids))
    if vehicle is None:
        raise Invalid(f"name the vehicle: ?vehicle=N (mission {mission_id} flies {vehicles}), "
                      f"or GET /api/v1/missions/{mission_id}/plans.zip for every vehicle's plan")
    if vehicle not in plan.sysids:
        raise NotFound(f"vehicle {vehicle} does not fly mission {mission_id} (its vehicles: {vehicles})")
    return _plan_bytes(plan, vehicle, _fence(plan))


def plans_zip(plan: MissionPlan, mission_id: int) -> bytes:
    """Every vehicle's .plan in one zip, named as the single downloads are."""
    fence = _fence(plan)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for sysid in plan.sysids:
            zf.writestr(plan_filename(mission_id, sysid), _plan_bytes(plan, sysid, fence))
    return out.getvalue()


def _fence(plan: MissionPlan):
    try:
        return mission_fence_ne(plan, FENCE_MARGIN_M)
    except ValueError as exc:  # no finite point in any leg
        raise Rejected(f"the mission's fence cannot be drawn: {exc}") from exc


def _plan_bytes(plan: MissionPlan, sysid: int, fence) -> bytes:
    try:
        body = qgc_plan(plan.leg(sysid), plan.frame, fence_ne=fence)
    except ValueError as exc:  # a plan stored before homes were recorded
        raise Rejected(str(exc)) from exc
    return json.dumps(body, indent=2).encode()
