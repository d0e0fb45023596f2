"""A second MAVLink peer of a vehicle, beside the service's own GCS link.

On PX4 SITL it is the onboard payload link of instance k (UDP 14280+k -> 14030+k); on the emulator
the vehicle's offboard/API link (which answers any peer). The tests read back what the service
uploaded (no item may sit at 0,0) and plant a fly-away through it.
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as M  # noqa: E402


class SideLink:
    def __init__(self, port: int, sysid: int, timeout_s: float = 30.0):
        """Listen on 127.0.0.1:port, where the vehicle's link sends, and answer it from there."""
        self.target = sysid
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=200,
                                               source_component=190, dialect="common")
        if self._recv(["HEARTBEAT"], timeout_s, lambda m: m.get_srcComponent() == 1) is None:
            raise TimeoutError(f"no heartbeat from vehicle {sysid} on UDP {port}")

    @classmethod
    def px4(cls, instance_index: int) -> SideLink:
        return cls(14030 + instance_index, instance_index + 1)

    def close(self) -> None:
        self.conn.close()

    def _recv(self, kinds: list[str], timeout_s: float, cond=lambda m: True):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = self.conn.recv_match(type=kinds, blocking=True, timeout=0.2)
            if m is not None and m.get_srcSystem() == self.target and cond(m):
                return m
        return None

    def download_mission(self, retries: int = 5) -> list:
        for _ in range(retries):
            self.conn.mav.mission_request_list_send(self.target, 1, M.MAV_MISSION_TYPE_MISSION)
            count = self._recv(["MISSION_COUNT"], 2.0)
            if count is None:
                continue
            items = []
            for seq in range(count.count):
                for _ in range(retries):
                    self.conn.mav.mission_request_int_send(self.target, 1, seq, M.MAV_MISSION_TYPE_MISSION)
                    item = self._recv(["MISSION_ITEM_INT"], 2.0, lambda m, s=seq: m.seq == s)
                    if item is not None:
                        items.append(item)
                        break
                else:
                    raise TimeoutError(f"item {seq} never came")
            self.conn.mav.mission_ack_send(self.target, 1, M.MAV_MISSION_ACCEPTED, M.MAV_MISSION_TYPE_MISSION)
            return items
        raise TimeoutError("no MISSION_COUNT")

    def upload_waypoints(self, points: list[tuple[float, float, float]]) -> int:
        """A mission of plain waypoints (lat, lon, alt above home); returns the MISSION_ACK type."""
        self.conn.mav.mission_count_send(self.target, 1, len(points), M.MAV_MISSION_TYPE_MISSION)
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            m = self._recv(["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], 2.0)
            if m is None:
                self.conn.mav.mission_count_send(self.target, 1, len(points), M.MAV_MISSION_TYPE_MISSION)
                continue
            if m.get_type() == "MISSION_ACK":
                return m.type
            lat, lon, alt = points[m.seq]
            self.conn.mav.mission_item_int_send(
                self.target, 1, m.seq, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, M.MAV_CMD_NAV_WAYPOINT, int(m.seq == 0), 1,
                0.0, 0.0, 0.0, float("nan"), int(round(lat * 1e7)), int(round(lon * 1e7)), alt,
                M.MAV_MISSION_TYPE_MISSION)
        raise TimeoutError("mission upload did not finish")

    def mode(self, timeout_s: float = 3.0) -> tuple[int, int] | None:
        """(main, sub) PX4 mode from the next heartbeat of the autopilot."""
        hb = self._recv(["HEARTBEAT"], timeout_s, lambda m: m.get_srcComponent() == 1)
        if hb is None:
            return None
        return (hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF

    def offboard_fly_away(self, north_m: float, down_m: float, seconds: float) -> bool:
        """A rogue companion: stream a far position setpoint, switch to OFFBOARD, keep streaming until
        the autopilot leaves OFFBOARD (the fence's Hold) or the time is up. True if it left."""
        mask = 0b110111111000  # position only
        start = time.monotonic()
        switched = False
        while time.monotonic() - start < seconds:
            self.conn.mav.set_position_target_local_ned_send(0, self.target, 1, M.MAV_FRAME_LOCAL_NED, mask,
                                                             north_m, 0.0, down_m, 0, 0, 0, 0, 0, 0, 0, 0)
            if not switched and time.monotonic() - start > 1.0:
                self.conn.mav.command_long_send(self.target, 1, M.MAV_CMD_DO_SET_MODE, 0,
                                                M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0, 0, 0, 0, 0)
                switched = True
            mode = self.mode(0.1)
            if switched and mode is not None and mode[0] != 6 and time.monotonic() - start > 4.0:
                return True
        return False
