"""Readings the link lost, taken back from the payload's onboard log after the flight.

Live readings (NAMED_VALUE_FLOAT) carry the payload's time_boot_ms; the log holds every reading
with the same time, its name and the vehicle's local position when it was taken. After the
mission the log of the vehicle's flight is fetched (gcs.log_download) and:

  - PM2.5: every reading the live stream missed, inside the span of the live readings that
    counted as survey work or logged on the work path (at work altitude), is added with its
    logged position;
  - water: every site of the vehicle's leg that has no complete live sample is taken from the
    log (SITE and the five indicators share one time_boot_ms), nearest the site if the payload
    sampled it twice.

Choosing what to add (`missing_pm25`, `work_path_test`, `missing_water_samples`) is pure; only `fetch_flight_log`
talks to the vehicle.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Collection, Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from gcs.errors import GcsError
from gcs.ground_control import GroundControl
from gcs.log_download import LoggedReading, fetch_log, list_logs, unpack_readings

from .water_eval import INDICATORS

log = logging.getLogger("mission")


@dataclass
class LiveReadings:
    """time_boot_ms -> mission time of each live reading a vehicle's survey kept."""

    times: dict[int, float] = field(default_factory=dict)

    def add(self, boot_ms: int, mission_time_s: float) -> None:
        self.times[int(boot_ms)] = float(mission_time_s)

    def mission_time(self, boot_ms: int) -> float | None:
        """The mission time of a payload time, from the nearest live reading (None without any)."""
        if not self.times:
            return None
        nearest = min(self.times, key=lambda b: abs(b - boot_ms))
        return self.times[nearest] + (boot_ms - nearest) / 1000.0


@dataclass(frozen=True)
class LoggedSample:
    """One water sample from the log: its site, the five indicators, where it was taken (local NED)."""

    site: int
    boot_ms: int
    values: dict[str, float]
    ned: tuple[float, float, float]


async def fetch_flight_log(gcs: GroundControl, sysid: int, component: int, timeout_s: float = 60.0,
                           heard: Collection[int] = ()) -> list[LoggedReading]:
    """Every reading of the component's latest log that holds one of the live readings' times (heard;
    the latest log when none is given): a bounce on landing starts a log of its own after the flight.
    [] when there is none or the link gave up: the live readings then stand alone, as the log says."""
    try:
        logs = await list_logs(gcs, sysid, component)
        for log_id in sorted(logs, reverse=True)[:4]:
            readings = unpack_readings(await fetch_log(gcs, sysid, component, log_id, logs[log_id], timeout_s))
            if not heard or any(r.boot_ms in heard for r in readings):
                return readings
    except GcsError as exc:
        log.warning("vehicle %d: payload log not fetched (%s); only the live readings are kept", sysid, exc)
        return []
    log.warning("vehicle %d: no payload log holds the readings heard live; only those are kept", sysid)
    return []


def missing_pm25(readings: Iterable[LoggedReading], live: LiveReadings,
                 on_work_path: Callable[[tuple[float, float, float]], bool] | None = None
                 ) -> list[tuple[float, LoggedReading]]:
    """(mission time, reading) of each logged PM2.5 reading the live stream lost: within the span of
    the live readings, and (on_work_path, given the logged local NED) the unbroken run of readings on
    the work path just before and just after it, whose live copies the link may have lost too. Only an
    unbroken run: a vehicle whose home is beside the path passes the work altitude there again when it
    lands, which is not survey work."""
    pm25 = [r for r in readings if r.name == "PM25"]
    if not live.times or not pm25:
        return []
    first, last = min(live.times), max(live.times)
    t_first = live.times[first]
    inside = [k for k, r in enumerate(pm25) if first <= r.boot_ms <= last]
    if not inside:
        return []
    lo, hi = inside[0], inside[-1]
    if on_work_path is not None:
        while lo > 0 and on_work_path(pm25[lo - 1].ned):
            lo -= 1
        while hi < len(pm25) - 1 and on_work_path(pm25[hi + 1].ned):
            hi += 1
    return [(t_first + (r.boot_ms - first) / 1000.0, r) for r in pm25[lo:hi + 1] if r.boot_ms not in live.times]


def work_path_test(path_ne, work_alt_m: float, origin_ne: tuple[float, float], horizontal_m: float = 5.0,
                   vertical_m: float = 1.5) -> Callable[[tuple[float, float, float]], bool]:
    """Whether a local NED position (the vehicle's origin at origin_ne in the fleet frame, altitude
    above it) lies on the work path: within horizontal_m of the polyline path_ne (fleet frame) and
    vertical_m of the work altitude."""
    pts = np.asarray(path_ne, dtype=float).reshape(-1, 2)
    a, b = (pts[:-1], pts[1:]) if len(pts) > 1 else (pts, pts)
    ab = b - a
    length2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12)

    def on(ned: tuple[float, float, float]) -> bool:
        if not len(pts) or abs(-ned[2] - work_alt_m) > vertical_m:
            return False
        p = np.array([origin_ne[0] + ned[0], origin_ne[1] + ned[1]])
        t = np.clip(np.einsum("ij,ij->i", p - a, ab) / length2, 0.0, 1.0)
        return float(np.min(np.linalg.norm(a + t[:, None] * ab - p, axis=1))) <= horizontal_m

    return on


def logged_water_samples(readings: Iterable[LoggedReading]) -> list[LoggedSample]:
    """Complete samples of the log: a SITE followed by every indicator at the same time."""
    out: list[LoggedSample] = []
    current: tuple[LoggedReading, dict[str, float]] | None = None
    for r in readings:
        if r.name == "SITE":
            current = (r, {})
        elif current is not None and r.name in INDICATORS and r.boot_ms == current[0].boot_ms:
            current[1][r.name] = r.value
            if len(current[1]) == len(INDICATORS):
                site = current[0]
                if math.isfinite(site.value):
                    out.append(LoggedSample(int(round(site.value)), site.boot_ms, dict(current[1]), site.ned))
                current = None
    return out


def missing_water_samples(readings: Iterable[LoggedReading], leg_sites: Collection[int],
                          sampled: Collection[int], site_ne: Mapping[int, tuple[float, float]],
                          origin_ne: tuple[float, float]) -> list[LoggedSample]:
    """The logged sample of each site of the leg that has none stored yet (`sampled`). A site the
    payload sampled twice (a transit point low over it, then the hover) keeps the sample taken
    nearest the site; site_ne is each site in the fleet frame, origin_ne the vehicle's local origin
    there."""
    best: dict[int, tuple[float, LoggedSample]] = {}
    for s in logged_water_samples(readings):
        if s.site not in leg_sites or s.site in sampled:
            continue
        where = site_ne.get(s.site)
        miss = 0.0 if where is None else math.hypot(origin_ne[0] + s.ned[0] - where[0],
                                                    origin_ne[1] + s.ned[1] - where[1])
        if s.site not in best or miss < best[s.site][0]:
            best[s.site] = (miss, s)
    return [sample for _miss, sample in sorted(best.values(), key=lambda b: b[1].boot_ms)]
