"""Pre-arm checks: why the commander refuses to arm, with PX4's texts and result.

PX4 runs its health and arming checks on every arming request that comes over MAVLink, the
force flag (param2 = 21196) notwithstanding (Commander.cpp: `arm(reason, from_external ||
!forced)`). A failing check of the health framework (HealthAndArmingChecks/) prints its own
line, if it has one, and then "Arming denied: Resolve system health failures first"; the
command is acked TEMPORARILY_REJECTED. Modes PX4 will not arm in (mode_requirements.cpp,
mode_req_prevent_arming: Return, Land, Descend, Termination, ...) fail silently on the
STATUSTEXT side (an event only), so only the summary line is sent.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from .modes import FlightMode

if TYPE_CHECKING:
    from .vehicle import Vehicle

RESOLVE = "Arming denied: Resolve system health failures first"
PREVENT_ARMING_MODES = frozenset({FlightMode.RTL, FlightMode.LAND})


def arming_failure(v: Vehicle) -> tuple[list[str], str] | None:
    """None if the vehicle may arm, else (lines said before, the denial's reason)."""
    if v.crashed:
        return [], "Arming denied: vehicle crashed"
    if v.battery_warning >= 2 or v.fleet.battery_remaining[v.index] <= v.params["BAT_CRIT_THR"]:
        return [], "Arming denied: battery critically low"
    if not v.landed:
        return [], "Arming denied: not landed"
    said: list[str] = []
    health_failed = False
    if v.mode in PREVENT_ARMING_MODES:
        health_failed = True  # "Mode not suitable for arming" is an event, not a STATUSTEXT
    breach = v.fence.breach_now()
    if breach is not None:
        said.extend(breach.messages())
        health_failed = True
    if v.mode == FlightMode.MISSION and not (v.mission_items and v.mission.valid):
        health_failed = True  # "No valid mission available": an event only
    if v.mode == FlightMode.OFFBOARD and not v._offboard_fresh():
        return said, "Arming denied: no offboard signal"
    if health_failed:
        return said, RESOLVE
    return None
