"""MAV_CMD handlers of the autopilot (component 1): each returns an Outcome; anything not
listed is MAV_RESULT_UNSUPPORTED. Stream-interval commands act on the link they arrive on, as
PX4's per-instance streams do. Parameters that are not numbers, and positions that are not
places, are refused before a handler runs (input_checks.py)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from . import input_checks as checks
from . import streams
from . import telemetry as tm
from .modes import FlightMode, from_px4
from .vehicle import ACCEPTED, DENIED, Outcome, Vehicle

if TYPE_CHECKING:
    from .mavlink_server import Endpoint, VehicleLink

M = mavlink
FORCE_ARM_MAGIC = 21196
ON_REQUEST_ONLY = {M.MAVLINK_MSG_ID_AUTOPILOT_VERSION}


class CommandTable:
    """MAV_CMD handlers: each returns an Outcome; anything not listed is UNSUPPORTED."""

    def execute(self, link: VehicleLink, ep: Endpoint, command: int, p: list[float], frame: int) -> Outcome:
        handler = getattr(self, f"cmd_{command}", None)
        if handler is None:
            return Outcome(M.MAV_RESULT_UNSUPPORTED)
        problem = checks.command_problem(command, p)
        if problem:
            return self._refuse(link, command, problem)
        return handler(link, ep, p, frame)

    @staticmethod
    def _refuse(link: VehicleLink, command: int, text: str, result: int = DENIED) -> Outcome:
        """Bad input: the answer, and a STATUSTEXT that a flood of such commands cannot multiply."""
        link.vehicle.refusals(checks.command_name(command), text)
        return Outcome(result, text)

    @staticmethod
    def _alt_amsl(v: Vehicle, alt: float, frame: int) -> float:
        if math.isnan(alt):
            return alt
        if frame in (M.MAV_FRAME_GLOBAL_RELATIVE_ALT, M.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT):
            return alt + v.home_alt_amsl_m
        return alt

    def cmd_400(self, link, ep, p, frame):  # COMPONENT_ARM_DISARM
        action = math.floor(p[0] + 0.5)  # Commander.cpp: lroundf(param1) must be an arming action
        if action not in (0, 1):
            return self._refuse(link, 400, f"Unsupported ARM_DISARM param: {p[0]:.3f}")
        force = int(round(p[1])) == FORCE_ARM_MAGIC if not math.isnan(p[1]) else False
        if action == 1:
            return link.vehicle.arm(force=force)
        return link.vehicle.disarm(force=force)

    def cmd_22(self, link, ep, p, frame):  # NAV_TAKEOFF
        alt = self._alt_amsl(link.vehicle, p[6], frame)
        problem = checks.position_problem(math.nan, math.nan, alt)
        if problem:
            return self._refuse(link, 22, f"Takeoff denied: {problem}")
        return link.vehicle.takeoff(alt)

    def cmd_21(self, link, ep, p, frame):  # NAV_LAND
        return link.vehicle.land()

    def cmd_20(self, link, ep, p, frame):  # NAV_RETURN_TO_LAUNCH
        return link.vehicle.rtl()

    def cmd_17(self, link, ep, p, frame):  # NAV_LOITER_UNLIM
        return link.vehicle.hold()

    def cmd_176(self, link, ep, p, frame):  # DO_SET_MODE
        if not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Outcome(M.MAV_RESULT_UNSUPPORTED, "only PX4 custom modes")
        mode = from_px4(int(p[1]), int(p[2]) if not math.isnan(p[2]) else 0)
        if mode is None:
            return Outcome(M.MAV_RESULT_DENIED, "unknown mode")
        return link.vehicle.set_mode(mode)

    def cmd_192(self, link, ep, p, frame):  # DO_REPOSITION
        v = link.vehicle
        alt = self._alt_amsl(v, p[6], frame)
        problem = checks.position_problem(p[4], p[5], alt)
        if problem:
            return self._refuse(link, 192, f"Reposition denied: {problem}")
        return v.reposition(p[4], p[5], alt, p[0] if not math.isnan(p[0]) else -1)

    def cmd_178(self, link, ep, p, frame):  # DO_CHANGE_SPEED
        problem = checks.speed_problem(p[1])
        if problem:
            return self._refuse(link, 178, f"Change speed denied: {problem}")
        return link.vehicle.change_speed(p[1])

    def cmd_179(self, link, ep, p, frame):  # DO_SET_HOME
        v = link.vehicle
        use_current = p[0] == 1
        alt = self._alt_amsl(v, p[6], frame)
        if not use_current:
            # Commander.cpp: a non-finite position is DENIED (NaN: Vehicle.set_home). PX4 takes any
            # finite one; a latitude past the pole or a home 1,000 km up is refused here too.
            problem = checks.position_problem(p[4], p[5], alt)
            if problem:
                return self._refuse(link, 179, f"Set home denied: {problem}")
        return v.set_home(use_current, p[4], p[5], alt)

    def cmd_185(self, link, ep, p, frame):  # DO_FLIGHTTERMINATION
        if p[0] > 0.5:
            return link.vehicle.disarm(force=True, reason="Flight termination")
        return Outcome(ACCEPTED)

    def cmd_300(self, link, ep, p, frame):  # MISSION_START
        v = link.vehicle
        if not math.isnan(p[0]) and p[0] > 0:
            out = v.mission_set_current(int(p[0]))
            if not out.ok:
                return out
        return v.set_mode(FlightMode.MISSION)

    def cmd_224(self, link, ep, p, frame):  # DO_SET_MISSION_CURRENT
        return link.vehicle.mission_set_current(int(p[0]))

    def cmd_511(self, link, ep, p, frame):  # SET_MESSAGE_INTERVAL, on this link
        msgid, interval_us = int(p[0]), p[1]
        if msgid == M.MAVLINK_MSG_ID_HEARTBEAT:
            # mavlink_receiver.cpp set_message_interval: PX4 never lets a link change its heartbeat.
            return Outcome(M.MAV_RESULT_FAILED, "the heartbeat rate is fixed")
        if msgid not in streams.ALL_STREAMED:
            return Outcome(M.MAV_RESULT_UNSUPPORTED, f"no stream for message {msgid}")
        if interval_us == 0:
            ep.set_rate(msgid, streams.STREAMS[ep.mode].get(msgid, ("", 0.0))[1])  # the mode's default
        elif interval_us < 0:
            ep.set_rate(msgid, 0.0)
        else:
            ep.set_interval(msgid, max(interval_us / 1e6, link.server.fleet.frame_dt_s))
        return Outcome(ACCEPTED)

    def cmd_510(self, link, ep, p, frame):  # GET_MESSAGE_INTERVAL, of this link
        msgid = int(p[0])
        interval = ep.interval_s.get(msgid)
        if interval is None and msgid in streams.ALL_STREAMED:
            interval = 0.0  # streamable, off on this link by default
        us = 0 if interval is None else (-1 if interval <= 0 else int(interval * 1e6))
        return Outcome(ACCEPTED, follow_up=(M.MAVLink_message_interval_message(msgid, us),))

    def cmd_512(self, link, ep, p, frame):  # REQUEST_MESSAGE
        msgid = int(p[0])
        if msgid not in streams.ALL_STREAMED and msgid not in ON_REQUEST_ONLY:
            return Outcome(M.MAV_RESULT_UNSUPPORTED, f"cannot send message {msgid}")
        return Outcome(ACCEPTED, follow_up=tuple(link.build(msgid, link.server.snapshot())))

    def cmd_520(self, link, ep, p, frame):  # REQUEST_AUTOPILOT_CAPABILITIES
        return Outcome(ACCEPTED, follow_up=(tm.autopilot_version(link.vehicle),))
