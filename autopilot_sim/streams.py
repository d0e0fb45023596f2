"""Default telemetry streams per link mode, as PX4 SITL configures its two links, and a fast
encoder for the high-rate ones.

PX4 starts SITL's GCS link in mode `normal` and its offboard/API link in mode `onboard`
(ROMFS/px4fmu_common/init.d-posix/px4-rc.mavlink), each with the mode's default set
(src/modules/mavlink/mavlink_main.cpp, Mavlink::configure_streams_to_default), and then raises
ATTITUDE, LOCAL_POSITION_NED and GLOBAL_POSITION_INT to 50 Hz on the GCS link (the
`mavlink stream -r 50 ...` lines of px4-rc.mavlink). HEARTBEAT is 1 Hz on every link
(Mavlink::task_main). "Unlimited" streams send each new sample: GPS_RAW_INT at the simulated
receiver's 8 Hz (simulation/sensor_gps_sim/SensorGpsSim.cpp, 125 ms), ADSB_VEHICLE at the
emulated transponder's 2 Hz. A stream faster than the emulator's frame rate (50 Hz) sends once
per frame: the state does not change in between.

With up to 250 vehicles and about 300 messages per vehicle per second, pymavlink's message
objects cost too much for the three 50 Hz streams; `HotPayloads` packs their payloads for the
whole fleet at once with numpy and `gcs.wire.frame_v2` wraps one in a MAVLink 2 frame (what
pymavlink's pack would produce, byte for byte: tests/test_sim_protocol_px4.py checks).
"""

from __future__ import annotations

import numpy as np
from pymavlink.dialects.v20 import common as mavlink

from gcs.wire import trim_payload

M = mavlink
GCS = "normal"
ONBOARD = "onboard"

# msgid -> (telemetry builder name, rate Hz) per PX4 link mode (only the messages emulated).
STREAMS: dict[str, dict[int, tuple[str, float]]] = {
    GCS: {
        M.MAVLINK_MSG_ID_HEARTBEAT: ("heartbeat", 1.0),
        M.MAVLINK_MSG_ID_SYS_STATUS: ("sys_status", 1.0),
        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: ("extended_sys_state", 1.0),
        M.MAVLINK_MSG_ID_ATTITUDE: ("attitude", 50.0),  # px4-rc.mavlink (normal mode: 15)
        M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: ("local_position_ned", 50.0),  # px4-rc.mavlink (normal: 1)
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: ("global_position_int", 50.0),  # px4-rc.mavlink (normal: 5)
        M.MAVLINK_MSG_ID_GPS_RAW_INT: ("gps_raw_int", 5.0),
        M.MAVLINK_MSG_ID_VFR_HUD: ("vfr_hud", 4.0),
        M.MAVLINK_MSG_ID_BATTERY_STATUS: ("battery_status", 0.5),
        M.MAVLINK_MSG_ID_HOME_POSITION: ("home_position", 0.5),
        M.MAVLINK_MSG_ID_MISSION_CURRENT: ("mission_current", 1.0),
        M.MAVLINK_MSG_ID_ADSB_VEHICLE: ("adsb_vehicle", 2.0),
    },
    ONBOARD: {
        M.MAVLINK_MSG_ID_HEARTBEAT: ("heartbeat", 1.0),
        M.MAVLINK_MSG_ID_TIMESYNC: ("timesync_request", 10.0),
        M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: ("local_position_ned", 30.0),
        M.MAVLINK_MSG_ID_ATTITUDE: ("attitude", 100.0),
        M.MAVLINK_MSG_ID_SYS_STATUS: ("sys_status", 5.0),
        M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: ("extended_sys_state", 5.0),
        M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: ("global_position_int", 50.0),
        M.MAVLINK_MSG_ID_GPS_RAW_INT: ("gps_raw_int", 8.0),  # unlimited: every GPS sample
        M.MAVLINK_MSG_ID_VFR_HUD: ("vfr_hud", 10.0),
        M.MAVLINK_MSG_ID_BATTERY_STATUS: ("battery_status", 0.5),
        M.MAVLINK_MSG_ID_HOME_POSITION: ("home_position", 0.5),
        M.MAVLINK_MSG_ID_MISSION_CURRENT: ("mission_current", 1.0),
        M.MAVLINK_MSG_ID_ADSB_VEHICLE: ("adsb_vehicle", 2.0),
        M.MAVLINK_MSG_ID_SYSTEM_TIME: ("system_time", 1.0),
    },
}
ALL_STREAMED = frozenset(mid for table in STREAMS.values() for mid in table)
# Built from the vehicle alone (no frame snapshot).
NO_SNAPSHOT = frozenset({"heartbeat", "extended_sys_state", "mission_current"})



def _trimmed(rows: np.ndarray) -> list[bytes]:
    """Per-row payload bytes with MAVLink 2's trailing-zero truncation (one byte at least)."""
    raw, size = rows.tobytes(), rows.dtype.itemsize
    return [trim_payload(raw[k:k + size]) for k in range(0, len(raw), size)]


_LPN = np.dtype([("t", "<u4"), ("p", "<f4", 3), ("v", "<f4", 3)])
_ATT = np.dtype([("t", "<u4"), ("e", "<f4", 3), ("r", "<f4", 3)])
_GPI = np.dtype([("t", "<u4"), ("lat", "<i4"), ("lon", "<i4"), ("alt", "<i4"), ("rel", "<i4"),
                 ("v", "<i2", 3), ("hdg", "<u2")])

HOT = {
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: M.MAVLink_local_position_ned_message.crc_extra,
    M.MAVLINK_MSG_ID_ATTITUDE: M.MAVLink_attitude_message.crc_extra,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: M.MAVLink_global_position_int_message.crc_extra,
}


class HotPayloads:
    """The fleet's LOCAL_POSITION_NED, ATTITUDE and GLOBAL_POSITION_INT payloads of one frame,
    packed once, with the same rounding as telemetry.py's builders."""

    def __init__(self, snap) -> None:
        self._snap = snap
        self._cache: dict[int, list[bytes]] = {}

    def get(self, msgid: int, index: int) -> bytes:
        rows = self._cache.get(msgid)
        if rows is None:
            rows = self._cache[msgid] = _trimmed(self._pack(msgid))
        return rows[index]

    def _pack(self, msgid: int) -> np.ndarray:
        s = self._snap
        n = s.pos_local.shape[0]
        if msgid == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            a = np.zeros(n, _LPN)
            a["p"], a["v"] = s.pos_local, s.vel
        elif msgid == M.MAVLINK_MSG_ID_ATTITUDE:
            a = np.zeros(n, _ATT)
            a["e"], a["r"] = s.euler, s.rates
        else:
            a = np.zeros(n, _GPI)
            a["lat"], a["lon"], a["alt"] = s.lat_e7, s.lon_e7, s.alt_amsl_mm
            a["rel"] = s.alt_amsl_mm - s.home_alt_mm
            a["v"] = np.trunc(s.vel * 100).astype(np.int64)
            a["hdg"] = np.round(np.degrees(s.euler[:, 2]) % 360.0 * 100).astype(np.int64) % 36000
        a["t"] = s.time_boot_ms
        return a
