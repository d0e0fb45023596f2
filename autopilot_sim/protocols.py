"""The MAVLink mission and parameter services of one vehicle, as PX4 runs them.

Pure state machines: they receive decoded messages and a `now_s` from an injected clock and
return the messages to send, so tests can drive them without sockets. Mission service
timings are PX4 main's (MavlinkMissionManager): the vehicle re-requests an item after 0.25 s
of silence and abandons the transfer once its partner has sent nothing for 5 s.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink

from . import mission as mi
from .params import INT32, SPECS, ParamStore
from .vehicle import Vehicle

M = mavlink
RETRY_S = 0.25  # PX4: MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT
PROTOCOL_TIMEOUT_S = 5.0  # PX4: MAVLINK_MISSION_PROTOCOL_TIMEOUT_DEFAULT, since the partner's last message
MAX_ITEMS = 2000

PARAM_TYPE = {INT32: M.MAV_PARAM_TYPE_INT32, "FLOAT": M.MAV_PARAM_TYPE_REAL32}
UNKNOWN_INT32 = 0x7FFFFFFF  # what a NaN coordinate (a legacy float item's 'unset') downloads as


def encode_param_value(kind: str, value: float) -> float:
    """PX4's bytewise encoding: an INT32's bits travel in the float field unchanged."""
    if kind == INT32:
        return struct.unpack("<f", struct.pack("<i", int(value)))[0]
    return float(value)


def decode_param_value(param_type: int, wire: float, kind: str) -> float:
    if param_type in (M.MAV_PARAM_TYPE_INT32, M.MAV_PARAM_TYPE_UINT32, M.MAV_PARAM_TYPE_INT16,
                      M.MAV_PARAM_TYPE_UINT16, M.MAV_PARAM_TYPE_INT8, M.MAV_PARAM_TYPE_UINT8):
        return float(struct.unpack("<i", struct.pack("<f", wire))[0])
    return float(wire)


def param_value_message(params: ParamStore, name: str) -> M.MAVLink_message:
    spec = SPECS[name]
    return M.MAVLink_param_value_message(
        name.encode(), encode_param_value(spec.kind, params[name]), PARAM_TYPE[spec.kind], len(params),
        params.index_of(name),
    )


def _item_from_message(msg: M.MAVLink_message, mission_type: int) -> mi.MissionItem:
    return mi.MissionItem(
        seq=msg.seq, frame=msg.frame, command=msg.command, current=msg.current, autocontinue=msg.autocontinue,
        param1=msg.param1, param2=msg.param2, param3=msg.param3, param4=msg.param4,
        x=msg.x, y=msg.y, z=msg.z, mission_type=mission_type,
    )


def item_int_message(item: mi.MissionItem, target: tuple[int, int]) -> M.MAVLink_message:
    """Stored items hold degE7 in INT frames and metres in local frames (sent as metres * 1e4)."""
    if item.frame in mi.LOCAL_FRAMES:
        x, y = int(round(float(item.x) * 1e4)), int(round(float(item.y) * 1e4))
    else:
        x, y = (UNKNOWN_INT32 if math.isnan(v) else int(v) for v in (item.x, item.y))
    return M.MAVLink_mission_item_int_message(
        target[0], target[1], item.seq, item.frame, item.command, item.current, item.autocontinue,
        item.param1, item.param2, item.param3, item.param4, x, y, item.z, item.mission_type,
    )


def _deg_e7(deg: float) -> int | float:
    return deg if math.isnan(deg) else int(round(deg * 1e7))


def item_float_message(item: mi.MissionItem, target: tuple[int, int]) -> M.MAVLink_message:
    x, y = item.x, item.y
    if item.frame in mi.GLOBAL_FRAMES:
        x, y = x / 1e7, y / 1e7
    return M.MAVLink_mission_item_message(
        target[0], target[1], item.seq, item.frame, item.command, item.current, item.autocontinue,
        item.param1, item.param2, item.param3, item.param4, float(x), float(y), item.z, item.mission_type,
    )


@dataclass
class _Upload:
    mission_type: int
    count: int
    peer: object
    target: tuple[int, int]
    items: list[mi.MissionItem] = field(default_factory=list)
    last_tx_s: float = 0.0
    last_rx_s: float = 0.0


Reply = tuple[object, M.MAVLink_message]  # (peer to send to, message)


class MissionService:
    """Upload, download, clear and set-current for one vehicle (mission, fence and rally types)."""

    def __init__(self, vehicle: Vehicle):
        self.vehicle = vehicle
        self.upload: _Upload | None = None
        self._last_completed: tuple[int, int, int] | None = None  # (type, count, result) for a lost ACK

    def _stored(self, mission_type: int) -> list[mi.MissionItem]:
        v = self.vehicle
        return {M.MAV_MISSION_TYPE_FENCE: v.fence_items, M.MAV_MISSION_TYPE_RALLY: v.rally_items}.get(
            mission_type, v.mission_items)

    def _request(self, up: _Upload, now_s: float) -> Reply:
        up.last_tx_s = now_s
        return up.peer, M.MAVLink_mission_request_int_message(up.target[0], up.target[1], len(up.items),
                                                               up.mission_type)

    @staticmethod
    def _ack(peer: object, target: tuple[int, int], result: int, mission_type: int) -> Reply:
        return peer, M.MAVLink_mission_ack_message(target[0], target[1], result, mission_type)

    def on_count(self, msg, peer, target, now_s: float) -> list[Reply]:
        mtype = getattr(msg, "mission_type", 0)
        if mtype not in (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY):
            return [self._ack(peer, target, M.MAV_MISSION_UNSUPPORTED, mtype)]
        if msg.count > MAX_ITEMS:
            return [self._ack(peer, target, M.MAV_MISSION_NO_SPACE, mtype)]
        up = self.upload
        if up is not None:
            if not up.items:  # PX4: "looks like our MISSION_REQUEST was lost": ask for item 0 again
                up.last_rx_s = now_s
                return [self._request(up, now_s)]
            # A count in the middle of a transfer (a late copy, or another GCS): PX4 refuses it and keeps
            # the transfer it has.
            self.vehicle._say(M.MAV_SEVERITY_CRITICAL, "WPM: REJ. CMD: Busy")
            return [self._ack(peer, target, M.MAV_MISSION_ERROR, mtype)]
        self._last_completed = None
        if msg.count == 0:
            self.upload = None
            self.vehicle.set_mission([], mtype)
            return [self._ack(peer, target, M.MAV_MISSION_ACCEPTED, mtype)]
        self.upload = _Upload(mtype, msg.count, peer, target, last_rx_s=now_s)
        return [self._request(self.upload, now_s)]

    def on_item(self, msg, peer, target, now_s: float, is_int: bool) -> list[Reply]:
        up = self.upload
        mtype = getattr(msg, "mission_type", 0)
        if up is not None and mtype != up.mission_type:
            return [self._ack(peer, target, M.MAV_MISSION_ERROR, mtype)]  # PX4: "Unexpected mission type"
        if up is None:
            done = self._last_completed
            if done is not None and done[0] == mtype and msg.seq == done[1] - 1:
                # The last item again: our ACK was lost. Acknowledge again, as PX4 does.
                return [self._ack(peer, target, done[2], mtype)]
            # Any other item with no transfer open (a stale copy of an earlier one, say): PX4 says so
            # and answers an error.
            self.vehicle._say(M.MAV_SEVERITY_CRITICAL, "IGN MISSION_ITEM: No transfer")
            return [self._ack(peer, target, M.MAV_MISSION_ERROR, mtype)]
        up.last_rx_s = now_s
        if msg.seq != len(up.items):
            return []  # PX4 takes the item it asked for only; its re-request timer gets the right one
        item = _item_from_message(msg, mtype)
        if is_int and item.frame in mi.LOCAL_FRAMES:
            # MISSION_ITEM_INT carries local x/y as metres * 1e4; keep metres.
            item = mi.MissionItem(item.seq, item.frame, item.command, item.current, item.autocontinue,
                                  item.param1, item.param2, item.param3, item.param4, msg.x / 1e4, msg.y / 1e4,
                                  item.z, mtype)
        if not is_int and item.frame in mi.GLOBAL_FRAMES:
            if math.isinf(msg.x) or math.isinf(msg.y) or math.isnan(msg.x) != math.isnan(msg.y):
                # Not a place and not 'unset': the transfer ends on it, as a refused upload does.
                self.upload = None
                self.vehicle._say(M.MAV_SEVERITY_CRITICAL, "IGN MISSION_ITEM: Invalid item")
                bad = M.MAV_MISSION_INVALID_PARAM6_Y if math.isfinite(msg.x) else M.MAV_MISSION_INVALID_PARAM5_X
                return [self._ack(peer, target, bad, mtype)]
            # Legacy float items: keep degE7 like everything else (NaN, 'hold where it is', as it is).
            item = mi.MissionItem(item.seq, item.frame, item.command, item.current, item.autocontinue,
                                  item.param1, item.param2, item.param3, item.param4, _deg_e7(msg.x),
                                  _deg_e7(msg.y), item.z, mtype)
        up.items.append(item)
        if len(up.items) < up.count:
            return [self._request(up, now_s)]
        self.upload = None
        rejection = mi.check_upload(up.items, mtype)  # PX4's results and texts (mission.py)
        if rejection:
            if rejection.statustext:
                self.vehicle._say(M.MAV_SEVERITY_CRITICAL, rejection.statustext)
            return [self._ack(peer, target, rejection.result, mtype)]
        self.vehicle.set_mission(up.items, mtype)
        self._last_completed = (mtype, up.count, M.MAV_MISSION_ACCEPTED)
        return [self._ack(peer, target, M.MAV_MISSION_ACCEPTED, mtype)]

    def on_request_list(self, msg, peer, target) -> list[Reply]:
        mtype = getattr(msg, "mission_type", 0)
        items = self._stored(mtype)
        return [(peer, M.MAVLink_mission_count_message(target[0], target[1], len(items), mtype))]

    def on_request(self, msg, peer, target, is_int: bool) -> list[Reply]:
        mtype = getattr(msg, "mission_type", 0)
        items = self._stored(mtype)
        if not 0 <= msg.seq < len(items):
            return [self._ack(peer, target, M.MAV_MISSION_INVALID_SEQUENCE, mtype)]
        item = items[msg.seq]
        return [(peer, item_int_message(item, target) if is_int else item_float_message(item, target))]

    def on_clear_all(self, msg, peer, target) -> list[Reply]:
        mtype = getattr(msg, "mission_type", 0)
        if mtype == M.MAV_MISSION_TYPE_ALL:
            for t in (M.MAV_MISSION_TYPE_MISSION, M.MAV_MISSION_TYPE_FENCE, M.MAV_MISSION_TYPE_RALLY):
                self.vehicle.set_mission([], t)
        else:
            self.vehicle.set_mission([], mtype)
        self.upload = None
        return [self._ack(peer, target, M.MAV_MISSION_ACCEPTED, mtype)]

    def poll(self, now_s: float) -> list[Reply]:
        """Re-request on silence; abandon the transfer when the partner has been silent too long."""
        up = self.upload
        if up is None or now_s - up.last_tx_s < RETRY_S:
            return []
        if now_s - up.last_rx_s > PROTOCOL_TIMEOUT_S:
            self.upload = None
            return [self._ack(up.peer, up.target, M.MAV_MISSION_OPERATION_CANCELLED, up.mission_type)]
        return [self._request(up, now_s)]


class ParamService:
    """PARAM_REQUEST_LIST / _READ / PARAM_SET over one vehicle's ParamStore."""

    PER_FRAME = 20  # streamed list entries per frame, so a full list never floods the link

    def __init__(self, vehicle: Vehicle):
        self.vehicle = vehicle
        self.pending: list[tuple[object, str]] = []

    def on_request_list(self, peer) -> None:
        self.pending = [(p, n) for p, n in self.pending if p is not peer]
        self.pending.extend((peer, name) for name in self.vehicle.params.names())

    def on_request_read(self, msg, peer) -> list[Reply]:
        params = self.vehicle.params
        if msg.param_index >= 0:
            names = params.names()
            if msg.param_index >= len(names):
                return []
            name = names[msg.param_index]
        else:
            name = _param_name(msg.param_id)
        if name not in params:
            return []
        return [(peer, param_value_message(params, name))]

    def on_set(self, msg, peer) -> list[Reply]:
        params = self.vehicle.params
        name = _param_name(msg.param_id)
        spec = SPECS.get(name)
        if spec is None:
            self.vehicle._say(M.MAV_SEVERITY_WARNING, f"Unknown parameter {name}")
            return []
        try:
            params.set(name, decode_param_value(msg.param_type, msg.param_value, spec.kind))
        except Exception as exc:  # read-only, NaN or infinite: say why (rate-limited), echo the unchanged value
            self.vehicle.refusals("PARAM_SET", str(exc))
        return [(None, param_value_message(params, name))]  # None: every link, as PX4 broadcasts

    def poll(self) -> list[Reply]:
        out, self.pending = self.pending[: self.PER_FRAME], self.pending[self.PER_FRAME:]
        return [(peer, param_value_message(self.vehicle.params, name)) for peer, name in out]


def _param_name(raw: str | bytes) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0].strip()
