"""The mission progress watchdog: notices a vehicle in AUTO.MISSION that is not doing its mission.

A PX4 mission item with a wrong position is flown without complaint (a takeoff at 0,0 sends the
vehicle off at cruise speed, with the mission stuck on item 0). The service must notice before
the battery or the fence does. For each vehicle the watchdog knows where every item of its
uploaded mission lies and raises an alarm when:
- it fails to close on its current item within a time bound (distance at cruise speed, doubled,
  plus the item's hover and a slack);
- it leaves its planned corridor (farther than corridor_m from the straight line between the
  previous item and the current one);
- it comes near the geofence (or is outside it);
- the autopilot reports a geofence breach.

Pure: times are mission seconds passed in, positions fleet-frame north/east/altitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from gcs.geofence import signed_distance_m

CLIMB_MPS = 1.0  # PX4's takeoff climbs at MPC_TKO_SPEED (1.5 m/s); be generous


@dataclass(frozen=True)
class ItemTarget:
    """Where one mission item sends the vehicle (None for items that fly nowhere)."""

    north_m: float
    east_m: float
    alt_m: float  # above home
    hold_s: float = 0.0


@dataclass(frozen=True)
class WatchdogLimits:
    corridor_m: float = 25.0
    fence_near_m: float = 10.0
    slack_s: float = 30.0
    time_factor: float = 2.0


@dataclass
class _Track:
    targets: list[ItemTarget | None]
    speed_mps: float
    seq: int = -1
    since_s: float = 0.0
    bound_s: float = math.inf
    segment_from: np.ndarray | None = None
    alarmed: bool = False


@dataclass(frozen=True)
class Alarm:
    sysid: int
    kind: str  # "stalled", "corridor", "fence"
    message: str


@dataclass
class ProgressWatchdog:
    fence_ne: np.ndarray | None = None
    limits: WatchdogLimits = field(default_factory=WatchdogLimits)
    _tracks: dict[int, _Track] = field(default_factory=dict)

    def watch(self, sysid: int, targets: list[ItemTarget | None], speed_mps: float,
              start_ne_alt: np.ndarray) -> None:
        """Start watching a vehicle's freshly uploaded mission, from where the vehicle is now."""
        self._tracks[sysid] = _Track(list(targets), max(float(speed_mps), 0.5),
                                     segment_from=np.asarray(start_ne_alt, dtype=float)[:3].copy())

    def forget(self, sysid: int) -> None:
        self._tracks.pop(sysid, None)

    def update(self, sysid: int, t_s: float, seq: int, pos_ne_alt: np.ndarray,
               fence_breach: str | None = None) -> Alarm | None:
        """Feed one observation of a vehicle flying its mission; returns the first alarm (once).
        fence_breach: what the autopilot said about a geofence breach, if it did."""
        tr = self._tracks.get(sysid)
        if tr is None or tr.alarmed:
            return None
        pos = np.asarray(pos_ne_alt, dtype=float)[:3]
        if not np.all(np.isfinite(pos)):
            return None
        alarm = self._check(sysid, tr, t_s, seq, pos, fence_breach)
        if alarm is not None:
            tr.alarmed = True
        return alarm

    def _check(self, sysid: int, tr: _Track, t_s: float, seq: int, pos: np.ndarray,
               fence_breach: str | None) -> Alarm | None:
        lim = self.limits
        if fence_breach:
            return Alarm(sysid, "fence", f"vehicle {sysid}: the autopilot reports a geofence breach "
                                         f"({fence_breach.rstrip('.')}) at north {pos[0]:.0f} m, east {pos[1]:.0f} m, "
                                         f"{pos[2]:.0f} m up")
        if self.fence_ne is not None:
            margin = signed_distance_m(self.fence_ne, pos[:2])
            if margin < lim.fence_near_m:
                where = "outside" if margin < 0 else "within"
                return Alarm(sysid, "fence", f"vehicle {sysid} is {where} {abs(margin):.0f} m of the geofence "
                                             f"(north {pos[0]:.0f} m, east {pos[1]:.0f} m)")
        if seq != tr.seq:
            self._enter_item(tr, seq, t_s, pos)
        target = tr.targets[seq] if 0 <= seq < len(tr.targets) else None
        if target is None:
            return None
        if t_s - tr.since_s > tr.bound_s:
            return Alarm(sysid, "stalled", f"vehicle {sysid} has not reached mission item {seq} in "
                                           f"{t_s - tr.since_s:.0f} s (bound {tr.bound_s:.0f} s)")
        goal = np.array([target.north_m, target.east_m])
        off = _segment_distance(pos[:2], tr.segment_from[:2], goal)
        if off > lim.corridor_m:
            return Alarm(sysid, "corridor", f"vehicle {sysid} is {off:.0f} m off its planned track to mission "
                                            f"item {seq} (corridor {lim.corridor_m:g} m)")
        return None

    def _enter_item(self, tr: _Track, seq: int, t_s: float, pos: np.ndarray) -> None:
        """A new current item: its segment starts at the previous item's target (or here)."""
        previous = next((tr.targets[k] for k in range(min(seq, len(tr.targets)) - 1, -1, -1)
                         if tr.targets[k] is not None), None) if tr.seq >= 0 else None
        if previous is not None:
            tr.segment_from = np.array([previous.north_m, previous.east_m, previous.alt_m])
        tr.seq, tr.since_s = seq, t_s
        target = tr.targets[seq] if 0 <= seq < len(tr.targets) else None
        if target is None:
            tr.bound_s = math.inf
            return
        horizontal = float(np.hypot(target.north_m - pos[0], target.east_m - pos[1]))
        vertical = abs(target.alt_m - pos[2])
        travel = horizontal / tr.speed_mps + vertical / CLIMB_MPS
        tr.bound_s = self.limits.slack_s + self.limits.time_factor * travel + target.hold_s


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    denom = float(ab @ ab)
    t = 0.0 if denom < 1e-12 else float(np.clip((p - a) @ ab / denom, 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))
