"""A second MAVLink peer of a PX4 SITL instance, on its onboard payload link (UDP 14280+k -> 14030+k).

The tests read back what the service uploaded (no item may sit at 0,0) and plant a fly-away
through it, while the service keeps its own GCS link.
"""

from __future__ import annotations

import os
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as M  # noqa: E402


class SideLink:
    def __init__(self, instance_index: int, sysid: int, timeout_s: float = 30.0):
        self.target = sysid
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{14030 + instance_index}", source_system=200,
                                               source_component=190, dialect="common")
        if self.conn.wait_heartbeat(timeout=timeout_s) is None:
            raise TimeoutError(f"no heartbeat from PX4 instance {instance_index} on its payload link")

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
