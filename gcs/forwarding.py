"""MAVLink forwarding, as MAVProxy's --out and mavlink-router do: QGroundControl or MAVProxy watch
(and, unless read-only, command) the vehicles while the service holds their link.

    udpout://HOST:PORT[,network=NAME][,readonly]     send to a fixed GCS address from an ephemeral port
    udpin://0.0.0.0:PORT[,network=NAME][,readonly]   listen; send to every address that has sent here

Every frame the network's links believe (gcs.trust) goes out to the endpoint verbatim (the
wire bytes: signatures and sequence numbers as the vehicle sent them, system ids the vehicles' own
on that network). Every frame received on the endpoint goes to the vehicle its target_system names
(no target, or 0: every vehicle of the network), verbatim, through the link socket the service
uses, so the vehicle's replies reach the service and are forwarded like the rest of its traffic.

A forward belongs to one network (gcs.networks) because the system ids a GCS on it sees repeat
across networks. Frames that command a vehicle (COMMANDS, and COMMAND_LONG/INT other than the
read requests in READ_COMMANDS) are reported to `on_command` (the service's audit log) with
their source; a read-only forward (`readonly`, or the service's --forward-readonly) drops
them. Malformed datagrams are dropped and counted.
"""

from __future__ import annotations

import asyncio
import logging
import os
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from .errors import LinkError  # noqa: E402
from .links import MAX_SENDER_PARSERS, LinkUrl, MavlinkLink, discard_partial_frame, udp_socket  # noqa: E402
from .networks import vehicle_id  # noqa: E402

M = mavlink
log = logging.getLogger("gcs.forwarding")
MAX_FORWARD_PEERS = 16  # a udpin forward sends to at most this many GCS addresses, the most recently heard
# Frames that change a vehicle's state: audited, and dropped by a read-only forward.
COMMANDS = frozenset({
    "COMMAND_LONG", "COMMAND_INT", "SET_MODE", "PARAM_SET", "PARAM_EXT_SET", "MISSION_COUNT", "MISSION_ITEM",
    "MISSION_ITEM_INT", "MISSION_CLEAR_ALL", "MISSION_SET_CURRENT", "MISSION_WRITE_PARTIAL_LIST",
    "SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET",
    "SET_ACTUATOR_CONTROL_TARGET", "MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE", "SET_HOME_POSITION",
    "SET_GPS_GLOBAL_ORIGIN", "LOG_ERASE", "SETUP_SIGNING",
})
# MAVLink FTP opcodes that change the vehicle's files (CreateFile, WriteFile, RemoveFile, CreateDirectory,
# RemoveDirectory, OpenFileWO, TruncateFile, Rename); the rest read (QGroundControl's parameter and
# metadata downloads) and pass a read-only forward. The opcode is payload byte 3 (after seq, session).
FTP_WRITE_OPCODES = frozenset({6, 7, 8, 9, 10, 11, 12, 13})
# COMMAND_LONG/INT commands that only ask for something: they pass a read-only forward unaudited.
READ_COMMANDS = frozenset({
    M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_REQUEST_PROTOCOL_VERSION, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    M.MAV_CMD_REQUEST_CAMERA_INFORMATION, M.MAV_CMD_REQUEST_CAMERA_SETTINGS,
    M.MAV_CMD_REQUEST_STORAGE_INFORMATION, M.MAV_CMD_REQUEST_FLIGHT_INFORMATION, M.MAV_CMD_GET_HOME_POSITION,
})
# Setpoint streams come at 10-50 Hz: audited at most once per this many seconds per source and type.
STREAM_TYPES = frozenset({"SET_POSITION_TARGET_LOCAL_NED", "SET_POSITION_TARGET_GLOBAL_INT", "SET_ATTITUDE_TARGET",
                          "SET_ACTUATOR_CONTROL_TARGET", "MANUAL_CONTROL", "RC_CHANNELS_OVERRIDE",
                          "FILE_TRANSFER_PROTOCOL"})
STREAM_AUDIT_S = 1.0

# on_command(source, vehicle id or 0 for the whole network, message, dropped, repeats since last report)
CommandHook = Callable[[str, int, M.MAVLink_message, bool, int], None]


def is_command(msg: M.MAVLink_message) -> bool:
    kind = msg.get_type()
    if kind in ("COMMAND_LONG", "COMMAND_INT"):
        return msg.command not in READ_COMMANDS
    if kind == "FILE_TRANSFER_PROTOCOL":
        return msg.payload[3] in FTP_WRITE_OPCODES
    return kind in COMMANDS


@dataclass(frozen=True)
class ForwardSpec:
    """One --forward endpoint: its URL, the network it belongs to (None: the first), read-only or not."""

    url: LinkUrl
    network: str | None = None
    readonly: bool = False

    @classmethod
    def parse(cls, text: str) -> ForwardSpec:
        """From udpin://HOST:PORT or udpout://HOST:PORT, then optionally ,network=NAME and ,readonly (LinkError)."""
        url, *parts = text.strip().split(",")
        network, readonly = None, False
        for part in parts:
            key, eq, value = (p.strip() for p in part.partition("="))
            if key == "readonly" and not eq and not readonly:
                readonly = True
            elif key == "network" and value and network is None:
                network = value
            else:
                raise LinkError(f"--forward wants URL[,network=NAME][,readonly], got {text!r}")
        parsed = LinkUrl.parse(url)
        if parsed.scheme not in ("udpin", "udpout"):
            raise LinkError(f"--forward takes udpin:// or udpout:// URLs, not {url!r}")
        return cls(parsed, network, readonly)

    def __str__(self) -> str:
        return str(self.url) + (f",network={self.network}" if self.network else "") + (",readonly" * self.readonly)


@dataclass
class ForwardStats:
    frames_out: int = 0  # vehicle frames sent to the endpoint's peers (one per frame, not per peer)
    frames_in: int = 0  # frames from the endpoint passed to vehicles
    malformed: int = 0  # datagrams (or parts of them) that were no MAVLink frame
    readonly_dropped: int = 0  # commands a read-only forward did not pass on
    unroutable: int = 0  # frames for a system id no link of the network has heard


@dataclass
class Forwarder:
    """One forward endpoint bridged to the links of one network (all with that network's offset)."""

    spec: ForwardSpec
    links: list[MavlinkLink]
    readonly: bool = False
    on_command: CommandHook | None = None
    stats: ForwardStats = field(default_factory=ForwardStats)

    def __post_init__(self) -> None:
        if not self.links:
            raise LinkError(f"forward {self.spec}: no link to forward")
        self._transport: asyncio.DatagramTransport | None = None
        self._peers: OrderedDict[tuple, None] = OrderedDict()  # least recently heard first
        self._parsers: OrderedDict[tuple, M.MAVLink] = OrderedDict()
        self._last_audit: dict[tuple[tuple, str], tuple[float, int]] = {}  # (addr, type) -> (time, repeats)

    @property
    def name(self) -> str:
        return str(self.spec.url)

    async def open(self) -> None:
        u = self.spec.url
        sock = udp_socket(u, "forward ")
        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(lambda: _Protocol(self), sock=sock)
        if u.scheme == "udpout":
            self._peers[(u.host, u.port)] = None
        for link in self.links:
            link.frame_listeners.append(self.vehicle_frame)

    def close(self) -> None:
        for link in self.links:
            if self.vehicle_frame in link.frame_listeners:
                link.frame_listeners.remove(self.vehicle_frame)
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    @property
    def local_port(self) -> int | None:
        return None if self._transport is None else self._transport.get_extra_info("sockname")[1]

    # -- vehicles -> forwarded GCS ---------------------------------------------------------------
    def vehicle_frame(self, frame: bytes) -> None:
        if self._transport is None or not self._peers:
            return
        for addr in self._peers:
            self._transport.sendto(frame, addr)
        self.stats.frames_out += 1

    # -- forwarded GCS -> vehicles ---------------------------------------------------------------
    def datagram(self, data: bytes, addr: tuple) -> None:
        parser = self._parser(addr)
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:
            self.stats.malformed += 1
            return
        if parser.buf_len():  # a datagram carries whole frames
            discard_partial_frame(parser)
            self.stats.malformed += 1
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.stats.malformed += 1
                continue
            if self.spec.url.scheme == "udpin":  # a GCS that speaks MAVLink here is sent the vehicles' traffic
                self._peers[addr] = None
                self._peers.move_to_end(addr)
                while len(self._peers) > MAX_FORWARD_PEERS:
                    self._peers.popitem(last=False)
            try:
                self._to_vehicles(msg, addr)
            except Exception:  # a hook or a send failing must not end the endpoint's protocol
                log.exception("forward %s: %s from %s not passed on", self.name, msg.get_type(), addr)

    def _parser(self, addr: tuple) -> M.MAVLink:
        parser = self._parsers.get(addr)
        if parser is not None:
            self._parsers.move_to_end(addr)
            return parser
        while len(self._parsers) >= MAX_SENDER_PARSERS:
            self._parsers.popitem(last=False)
        parser = M.MAVLink(None)
        parser.robust_parsing = True  # a bad CRC is a BAD_DATA message, not an exception
        self._parsers[addr] = parser
        return parser

    def _to_vehicles(self, msg: M.MAVLink_message, addr: tuple) -> None:
        target = getattr(msg, "target_system", 0) or 0
        offset = self.links[0].sysid_offset
        vehicle = vehicle_id(offset, target) if target else 0
        if is_command(msg):
            dropped = self.readonly
            self._audit(addr, vehicle, msg, dropped)
            if dropped:
                self.stats.readonly_dropped += 1
                return
        frame = msg.get_msgbuf()
        links: Iterable[MavlinkLink] = self.links if not vehicle else [
            lk for lk in self.links if vehicle in lk.peers] or [lk for lk in self.links if lk.knows(vehicle)][:1]
        sent = False
        for link in links:
            sent = link.send_raw(vehicle, frame) or sent
        if sent:
            self.stats.frames_in += 1
        else:
            self.stats.unroutable += 1

    def _audit(self, addr: tuple, vehicle: int, msg: M.MAVLink_message, dropped: bool) -> None:
        if self.on_command is None:
            return
        kind = msg.get_type()
        repeats = 1
        if kind in STREAM_TYPES:
            now = time.monotonic()
            last, waiting = self._last_audit.get((addr, kind), (-STREAM_AUDIT_S, 0))
            if now - last < STREAM_AUDIT_S:
                self._last_audit[(addr, kind)] = (last, waiting + 1)
                return
            repeats = waiting + 1
            if len(self._last_audit) > 4 * MAX_SENDER_PARSERS:
                self._last_audit.clear()
            self._last_audit[(addr, kind)] = (now, 0)
        self.on_command(f"forward {self.name} {addr[0]}:{addr[1]}", vehicle, msg, dropped, repeats)


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, forwarder: Forwarder):
        self.forwarder = forwarder

    def datagram_received(self, data: bytes, addr: tuple) -> None:
        self.forwarder.datagram(data, addr)

    def error_received(self, exc: Exception) -> None:  # ICMP unreachable: the GCS is not running yet
        log.debug("forward %s: %s", self.forwarder.name, exc)


def network_links(links: list[MavlinkLink], network: str | None, named_networks: list[str]) -> list[MavlinkLink]:
    """The links a forward to `network` bridges. With named networks (--network) it is that network's
    one link (None: the first network); without, every link is one network (offset 0) and all count."""
    if not named_networks:
        if network is None:
            return list(links)
        chosen = [lk for lk in links if lk.name == network]
        if not chosen:
            raise LinkError(f"--forward network={network}: no such link (known: {', '.join(lk.name for lk in links)})")
        return chosen
    name = network or named_networks[0]
    chosen = [lk for lk in links if lk.name == name]
    if not chosen:
        raise LinkError(f"--forward network={name}: no such network (known: {', '.join(named_networks)})")
    return chosen
