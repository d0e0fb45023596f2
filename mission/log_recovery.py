"""PM2.5 readings the link lost, taken back from the payload's onboard log after the survey.

Live readings (NAMED_VALUE_FLOAT) carry the payload's time_boot_ms; the log holds every reading
with the same time and the vehicle's local position when it was taken. After the survey the log
of the flight is fetched (gcs.log_download) and every reading the live stream missed, inside the
span of the live readings that counted as survey work, is added with its logged position.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from gcs.errors import GcsError
from gcs.ground_control import GroundControl
from gcs.log_download import READING_RECORD, fetch_log, list_logs

log = logging.getLogger("mission")


@dataclass
class LiveReadings:
    """time_boot_ms -> mission time of each live reading a vehicle's survey kept."""

    times: dict[int, float] = field(default_factory=dict)

    def add(self, boot_ms: int, mission_time_s: float) -> None:
        self.times[int(boot_ms)] = float(mission_time_s)


async def recover_readings(gcs: GroundControl, sysid: int, component: int, live: LiveReadings,
                           origin_ned: np.ndarray, record: Callable[[float, float, np.ndarray], None],
                           timeout_s: float = 60.0) -> int:
    """Fetch the vehicle's last flight log and record(mission_time_s, value, fleet_ned) for every
    reading the live stream lost within its survey span. Returns how many were recovered."""
    if not live.times:
        return 0
    first, last = min(live.times), max(live.times)
    try:
        logs = await list_logs(gcs, sysid, component)
        if not logs:
            return 0
        log_id = max(logs)
        data = await fetch_log(gcs, sysid, component, log_id, logs[log_id], timeout_s)
    except GcsError as exc:
        log.warning("vehicle %d: payload log not fetched (%s); only the live readings are kept", sysid, exc)
        return 0
    t_first = live.times[first]
    recovered = 0
    size = READING_RECORD.size
    for k in range(0, len(data) - size + 1, size):
        boot_ms, value, n, e, d = READING_RECORD.unpack_from(data, k)
        if boot_ms in live.times or not first <= boot_ms <= last:
            continue
        record(t_first + (boot_ms - first) / 1000.0, value, origin_ned + np.array([n, e, d]))
        recovered += 1
    log.info("vehicle %d: %d readings the link lost taken from the payload's log (%d live)", sysid, recovered,
             len(live.times))
    return recovered
