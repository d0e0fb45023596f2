"""The thin async MAVLink layer: one UDP endpoint pair per simulated vehicle.

Like PX4 SITL (ROMFS/px4fmu_common/init.d-posix/px4-rc.mavlink), vehicle k (system id k+1,
component 1) has two links:
  - the offboard/API link (PX4 mode `onboard`), bound to local UDP 14580+k and sending to
    127.0.0.1:api_port(k) (14540+k for the first ten), and
  - the GCS link (mode `normal`), bound to local UDP 18570+k and sending to the GCS port
    (14550), where QGroundControl tells vehicles apart by system id.
Each link streams its mode's default set (streams.py), answers whoever talks to it (PX4
switches its remote to the last sender), has its own sequence numbers per component so a GCS
can count loss per link, and forwards what it receives to the other link unless the message is
for the autopilot alone (PX4's Mavlink::forward_message). The payload component (191, payload.py)
sends from the same sockets. Incoming datagrams are parsed defensively: garbage, unknown
messages and messages for other systems are dropped.
"""

from __future__ import annotations

import logging
import math
import socket
import time
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink

from gcs.signing import SignedMAVLink, sign_frame
from gcs.wire import frame_v2

from . import offboard_input, streams
from . import telemetry as tm
from .commands import CommandTable
from .errors import SimError
from .fleet import Fleet, FleetConfig
from .ftp import FtpServer
from .payload import COMPID as PAYLOAD_COMPID
from .payload import PayloadComponent
from .ports import API_PORT_BASE, GCS_PORT, api_port
from .protocols import MissionService, ParamService
from .signing import VehicleSigning
from .vehicle import Outcome, Vehicle
from .world import World

M = mavlink
log = logging.getLogger("autopilot_sim.mavlink")

STREAMS = streams.STREAMS
_BUILDERS = {mid: name for table in STREAMS.values() for mid, (name, _hz) in table.items()}
_LPN = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED


class Endpoint:
    """One UDP socket of one vehicle, with its own parser, streams and sequence numbers.

    It sends to its configured remote and to every peer that sent it a valid MAVLink message
    for this system in the last PEER_TIMEOUT_S (so QGroundControl and MAVProxy can share a link).
    Garbage, or a frame for another system, never makes its sender a peer; at most MAX_PEERS
    besides the configured remote (which is always kept), the longest silent one giving way, so a
    sender spraying from many ports cannot make the vehicle reflect its telemetry to all of them.
    """

    PEER_TIMEOUT_S = 10.0
    MAX_PEERS = 8
    # PX4's MavlinkReceiver tracks at most MAX_REMOTE_COMPONENTS (16) senders per link, first come,
    # never evicted ("Max remote components of 16 used up"); forwarding routes by that table.
    MAX_SEEN = 16

    def __init__(self, name: str, sysid: int, default_remote: tuple[str, int], bind_host: str,
                 clock: Callable[[], float] = time.monotonic, bind_port: int = 0, mode: str = streams.GCS,
                 signing: M.MAVLinkSigning | None = None, avoid_ports: frozenset[int] = frozenset()):
        """bind_port 0: an ephemeral port, never one of avoid_ports (the fleet's destinations: a vehicle
        bound to another's API port would hear, and forward, that vehicle's offboard traffic)."""
        self.name = name
        self.sysid = sysid
        self.mode = mode
        for _attempt in range(32):
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.setblocking(False)
            try:
                self.sock.bind((bind_host, bind_port))
            except OSError as exc:
                self.sock.close()
                raise SimError(f"system {sysid}: cannot bind its {name} link to UDP {bind_host}:{bind_port} ({exc});"
                               " another emulator or PX4 SITL holds it? --local-port-base 0 binds ephemeral ports"
                               ) from exc
            if bind_port or self.sock.getsockname()[1] not in avoid_ports:
                break
            self.sock.close()
        self.default_remote = default_remote
        self.peers: dict[tuple[str, int], float] = {}
        self.seen: set[tuple[int, int]] = set()  # (sysid, compid) heard here, for forwarding
        self._destinations: list[tuple[str, int]] = [default_remote]
        self.clock = clock
        # One signing state for the link's encoders and parser (VehicleSigning.link_signing): what
        # is sent is signed once the vehicle has a key, what arrives unsigned is then dropped.
        self.signing = signing or M.MAVLinkSigning()
        self.encoder = self._new_encoder(1)
        self._encoders = {1: self.encoder}
        self.parser = SignedMAVLink(None, srcSystem=sysid, srcComponent=1)
        self.parser.signing = self.signing
        self.parser.robust_parsing = True
        self._expected_length = self.parser.expected_length
        self.interval_s = {mid: 1.0 / hz for mid, (_n, hz) in STREAMS[mode].items()}
        self.next_due = dict.fromkeys(self.interval_s, 0.0)
        self.ftp: FtpServer | None = None
        self.ftp_target = (0, 0)
        self.sent = 0
        self.received = 0
        self.bad = 0

    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    def set_interval(self, msgid: int, interval_s: float) -> None:
        self.interval_s[msgid] = interval_s
        self.next_due[msgid] = 0.0

    def set_rate(self, msgid: int, hz: float) -> None:
        self.set_interval(msgid, 1.0 / hz if hz > 0 else 0.0)

    def heard_from(self, addr: tuple[str, int]) -> None:
        if addr == self.default_remote:
            return  # a destination anyway
        new = addr not in self.peers
        if new and len(self.peers) >= self.MAX_PEERS:
            del self.peers[min(self.peers, key=self.peers.__getitem__)]
        self.peers[addr] = self.clock()
        if new:
            self._refresh_destinations()

    def note_component(self, sysid: int, compid: int) -> None:
        if len(self.seen) < self.MAX_SEEN:
            self.seen.add((sysid, compid))

    def expire_peers(self) -> None:
        now = self.clock()
        stale = [a for a, t in self.peers.items() if now - t > self.PEER_TIMEOUT_S]
        for a in stale:
            del self.peers[a]
        if stale:
            self._refresh_destinations()

    def _refresh_destinations(self) -> None:
        self._destinations = [self.default_remote] + [a for a in self.peers if a != self.default_remote]

    def _new_encoder(self, comp: int) -> M.MAVLink:
        enc = M.MAVLink(None, srcSystem=self.sysid, srcComponent=comp)
        enc.signing = self.signing
        return enc

    def send(self, msg: M.MAVLink_message, comp: int = 1) -> None:
        enc = self._encoders.get(comp)
        if enc is None:
            enc = self._encoders[comp] = self._new_encoder(comp)
        buf = msg.pack(enc)
        enc.seq = (enc.seq + 1) % 256
        self.send_raw(buf)

    def send_hot(self, payload: bytes, msgid: int) -> None:
        """A pre-packed autopilot payload (streams.HotPayloads), framed without pymavlink."""
        enc = self.encoder
        buf = frame_v2(payload, msgid, streams.HOT[msgid], enc.seq, self.sysid, 1)
        if self.signing.sign_outgoing:
            buf = sign_frame(buf, streams.HOT[msgid], self.signing)
        enc.seq = (enc.seq + 1) % 256
        self.send_raw(buf)

    def send_raw(self, buf: bytes) -> None:
        for dest in self._destinations:
            try:
                self.sock.sendto(buf, dest)
                self.sent += 1
            except OSError:
                pass  # UDP: a full buffer or nobody listening is a lost datagram, not an error

    def was_seen(self, sysid: int, compid: int) -> bool:
        """PX4's MavlinkReceiver::component_was_seen: may a message for (sysid, compid) go here?"""
        if sysid == 0:
            return bool(self.seen)
        return any(s == sysid and (compid == 0 or c == compid) for s, c in self.seen)

    def parse(self, data: bytes) -> list[M.MAVLink_message]:
        """Messages in one datagram. A datagram is parsed on its own: a truncated or garbage
        datagram must not leave half a frame behind to swallow the next good one."""
        p = self.parser
        p.buf = bytearray()
        p.buf_index = 0
        p.expected_length = self._expected_length
        return p.parse_buffer(data) or []

    def close(self) -> None:
        self.sock.close()


class VehicleLink:
    """MAVLink front-end of one vehicle: dispatch table, streams and protocol services, and
    the vehicle's payload component (None when the payload runs as its own process)."""

    def __init__(self, server: SimServer, vehicle: Vehicle, endpoints: list[Endpoint], payload: bool = True,
                 signing: VehicleSigning | None = None):
        self.server = server
        self.vehicle = vehicle
        self.endpoints = endpoints
        self.signing = signing or VehicleSigning(vehicle.sysid)
        self.missions = MissionService(vehicle)
        self.params = ParamService(vehicle)
        self.payload = PayloadComponent(vehicle.sysid, vehicle.fleet.world, vehicle.fleet.rng) if payload else None
        self.reached_repeats: list[tuple[int, int, float]] = []  # (seq, repeats left, next time)

    # -- sending -------------------------------------------------------------------------------
    def broadcast(self, msg: M.MAVLink_message, comp: int = 1) -> None:
        for ep in self.endpoints:
            ep.send(msg, comp)

    def reply(self, peer: Endpoint | None, msg: M.MAVLink_message, comp: int = 1) -> None:
        if peer is None:
            self.broadcast(msg, comp)
        else:
            peer.send(msg, comp)

    def build(self, msgid: int, snap: tm.FrameSnapshot) -> list[M.MAVLink_message]:
        v = self.vehicle
        if msgid == M.MAVLINK_MSG_ID_ADSB_VEHICLE:
            return self.server.adsb_cache(snap)
        if msgid == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return [tm.autopilot_version(v)]
        name = _BUILDERS[msgid]
        fn = getattr(tm, name)
        if name in streams.NO_SNAPSHOT:
            return [fn(v)]
        return [fn(v, snap)]

    def send_priority(self, now_s: float, snap: tm.FrameSnapshot) -> None:
        """LOCAL_POSITION_NED of this vehicle on every link where it is due."""
        index = self.vehicle.index
        for ep in self.endpoints:
            interval = ep.interval_s.get(_LPN, 0.0)
            if interval > 0 and now_s >= ep.next_due[_LPN]:
                ep.next_due[_LPN] = (math.floor(now_s / interval + 1e-9) + 1) * interval
                ep.send_hot(snap.hot.get(_LPN, index), _LPN)

    def send_streams(self, now_s: float, snap: tm.FrameSnapshot) -> None:
        built: dict[int, list[M.MAVLink_message]] = {}
        index = self.vehicle.index
        for ep in self.endpoints:
            due = ep.next_due
            for msgid, interval in ep.interval_s.items():
                if interval <= 0 or now_s < due[msgid]:
                    continue
                # Due times sit on a grid of the interval on the simulation clock, so every vehicle
                # streaming a message at one rate sends it in the same frame: a GCS gets the whole
                # fleet's samples together instead of spread over the period.
                due[msgid] = (math.floor(now_s / interval + 1e-9) + 1) * interval
                if msgid in streams.HOT:
                    ep.send_hot(snap.hot.get(msgid, index), msgid)
                    continue
                msgs = built.get(msgid)
                if msgs is None:
                    msgs = built[msgid] = self.build(msgid, snap)
                for msg in msgs:
                    ep.send(msg)

    def flush_events(self, snap: tm.FrameSnapshot, wall_s: float) -> None:
        v = self.vehicle
        events, v.events = v.events, []
        for ev in events:
            kind = ev[0]
            if kind == "statustext":
                self.broadcast(tm.statustext(ev[1], ev[2]))
            elif kind == "named_value":
                self.broadcast(tm.named_value_float(snap.time_boot_ms, ev[1], ev[2]))
            elif kind == "item_reached":
                self.broadcast(M.MAVLink_mission_item_reached_message(ev[1]))
                self.reached_repeats.append((ev[1], 3, wall_s + 1.0))
                if self.payload is not None:
                    pos = v.fleet.state.pos_ned_m[v.index]
                    for msg in self.payload.on_item_reached(ev[1], snap.time_boot_ms, v.in_air, pos):
                        self.broadcast(msg, PAYLOAD_COMPID)
            elif kind == "mission_current":
                self.broadcast(tm.mission_current(v))
            elif kind == "home":
                self.broadcast(tm.home_position(v, snap))
        if self.reached_repeats:
            keep = []
            for seq, left, when in self.reached_repeats:
                if wall_s >= when:
                    self.broadcast(M.MAVLink_mission_item_reached_message(seq))
                    left -= 1
                    when = wall_s + 1.0
                if left > 0:
                    keep.append((seq, left, when))
            self.reached_repeats = keep

    def poll_payload(self, snap: tm.FrameSnapshot) -> None:
        p = self.payload
        if p is None:
            return
        v = self.vehicle
        for msg in p.poll(v.now_s, snap.time_boot_ms, v.in_air, v.fleet.state.pos_ned_m[v.index]):
            self.broadcast(msg, PAYLOAD_COMPID)
        for peer, msg in p.poll_params():
            self.reply(peer, msg, PAYLOAD_COMPID)

    def poll_services(self, wall_s: float) -> None:
        for ep in self.endpoints:
            ep.expire_peers()
            if ep.ftp is not None:
                for chunk in ep.ftp.poll():
                    ep.send(M.MAVLink_file_transfer_protocol_message(0, *ep.ftp_target, chunk))
        for peer, msg in self.missions.poll(wall_s) + self.params.poll():
            self.reply(peer, msg)

    # -- receiving -----------------------------------------------------------------------------
    def on_datagram(self, ep: Endpoint, data: bytes, addr: tuple[str, int]) -> None:
        try:
            msgs = ep.parse(data)
        except Exception:  # pymavlink raises on some malformed frames even when robust
            ep.bad += 1
            return
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                ep.bad += 1
                continue
            ep.received += 1
            ep.note_component(msg.get_srcSystem(), msg.get_srcComponent())
            if self._for_this_system(msg):
                ep.heard_from(addr)
            self._forward(ep, msg)
            try:
                if self.payload is not None and self.payload.addressed(msg):
                    for peer, reply in self.payload.handle(msg, ep):
                        self.reply(peer, reply, PAYLOAD_COMPID)
                    continue
                handler = getattr(self, "_handle_" + msg.get_type(), None)
                if handler is not None and self._for_us(msg):
                    handler(msg, ep)
            except Exception:
                log.exception("vehicle %d: error handling %s", self.vehicle.sysid, msg.get_type())

    def _forward(self, ep: Endpoint, msg: M.MAVLink_message) -> None:
        """PX4 forwards between its links (-f) what is not for the autopilot alone, to a link
        that has seen the target (heartbeats too: MAV_HB_FORW_EN defaults to 1). SETUP_SIGNING
        carries a key in clear and is never forwarded (MAVLink signing spec; PX4 likewise)."""
        if msg.get_msgId() == M.MAVLINK_MSG_ID_SETUP_SIGNING:
            return
        target_sys = getattr(msg, "target_system", 0)
        target_comp = getattr(msg, "target_component", 0)
        if target_sys == self.vehicle.sysid and target_comp == 1:
            return
        raw = None
        for other in self.endpoints:
            if other is not ep and other.was_seen(target_sys, target_comp):
                raw = raw or bytes(msg.get_msgbuf())
                other.send_raw(raw)

    def _for_this_system(self, msg: M.MAVLink_message) -> bool:
        return getattr(msg, "target_system", 0) in (0, self.vehicle.sysid)

    def _for_us(self, msg: M.MAVLink_message) -> bool:
        if not self._for_this_system(msg):
            return False
        comp = getattr(msg, "target_component", 0)
        return comp in (0, 1, M.MAV_COMP_ID_MISSIONPLANNER)

    @staticmethod
    def _requester(msg: M.MAVLink_message) -> tuple[int, int]:
        return msg.get_srcSystem(), msg.get_srcComponent()

    def _handle_HEARTBEAT(self, msg, ep: Endpoint) -> None:
        if msg.type == M.MAV_TYPE_GCS:
            self.vehicle.note_gcs_heartbeat()

    def _handle_TIMESYNC(self, msg, ep: Endpoint) -> None:
        if msg.tc1 == 0:
            now_ns = int(self.vehicle.now_s * 1e9)
            ep.send(M.MAVLink_timesync_message(now_ns, msg.ts1))

    def _handle_FILE_TRANSFER_PROTOCOL(self, msg, ep: Endpoint) -> None:
        # PX4 answers FTP for its own component id or 0 only (mavlink_ftp.cpp handle_message).
        if msg.target_component not in (0, 1):
            return
        if ep.ftp is None:
            ep.ftp = FtpServer(self.server.ftp_files)
        ep.ftp_target = self._requester(msg)
        for reply in ep.ftp.handle(msg.payload):
            ep.send(M.MAVLink_file_transfer_protocol_message(0, *ep.ftp_target, reply))

    def _handle_SETUP_SIGNING(self, msg, ep: Endpoint) -> None:
        # PX4 applies it when broadcast or addressed to the autopilot itself; it answers nothing.
        if msg.target_component in (0, 1):
            self.signing.setup(msg, armed=self.vehicle.armed)

    # commands
    def _handle_COMMAND_LONG(self, msg, ep: Endpoint) -> None:
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
        self._command(msg, ep, msg.command, p, frame=M.MAV_FRAME_GLOBAL)

    def _handle_COMMAND_INT(self, msg, ep: Endpoint) -> None:
        p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x / 1e7, msg.y / 1e7, msg.z]
        if msg.x == 0 and msg.y == 0:
            p[4] = p[5] = math.nan
        self._command(msg, ep, msg.command, p, frame=msg.frame)

    def _command(self, msg, ep: Endpoint, command: int, p: list[float], frame: int) -> None:
        try:
            outcome = self.server.commands.execute(self, ep, command, p, frame)
        except Exception:
            log.exception("vehicle %d: command %d failed", self.vehicle.sysid, command)
            outcome = Outcome(M.MAV_RESULT_FAILED, "internal error")
        sysid, compid = self._requester(msg)
        ep.send(M.MAVLink_command_ack_message(command, outcome.result, 0, 0, sysid, compid))
        for follow in outcome.follow_up:
            ep.send(follow)
        self.server.flush_one(self)

    # offboard: decoded and checked in offboard_input.py
    def _handle_SET_POSITION_TARGET_LOCAL_NED(self, msg, ep: Endpoint) -> None:
        offboard_input.local_ned(self.vehicle, msg)

    def _handle_SET_POSITION_TARGET_GLOBAL_INT(self, msg, ep: Endpoint) -> None:
        offboard_input.global_int(self.vehicle, msg)

    def _handle_SET_ATTITUDE_TARGET(self, msg, ep: Endpoint) -> None:
        offboard_input.attitude_target(self.vehicle, msg)

    # missions
    def _handle_MISSION_COUNT(self, msg, ep):
        self._replies(self.missions.on_count(msg, ep, self._requester(msg), self.server.clock()))

    def _handle_MISSION_ITEM_INT(self, msg, ep):
        self._replies(self.missions.on_item(msg, ep, self._requester(msg), self.server.clock(), is_int=True))

    def _handle_MISSION_ITEM(self, msg, ep):
        self._replies(self.missions.on_item(msg, ep, self._requester(msg), self.server.clock(), is_int=False))

    def _handle_MISSION_REQUEST_LIST(self, msg, ep):
        self._replies(self.missions.on_request_list(msg, ep, self._requester(msg)))

    def _handle_MISSION_REQUEST_INT(self, msg, ep):
        self._replies(self.missions.on_request(msg, ep, self._requester(msg), is_int=True))

    def _handle_MISSION_REQUEST(self, msg, ep):
        self._replies(self.missions.on_request(msg, ep, self._requester(msg), is_int=False))

    def _handle_MISSION_CLEAR_ALL(self, msg, ep):
        self._replies(self.missions.on_clear_all(msg, ep, self._requester(msg)))

    def _handle_MISSION_SET_CURRENT(self, msg, ep):
        self.vehicle.mission_set_current(msg.seq)
        self.server.flush_one(self)

    # parameters
    def _handle_PARAM_REQUEST_LIST(self, msg, ep):
        self.params.on_request_list(ep)

    def _handle_PARAM_REQUEST_READ(self, msg, ep):
        self._replies(self.params.on_request_read(msg, ep))

    def _handle_PARAM_SET(self, msg, ep):
        self._replies(self.params.on_set(msg, ep))

    def _replies(self, replies) -> None:
        for peer, msg in replies:
            self.reply(peer, msg)


class SimServer:
    """Sockets for every vehicle of a fleet, driven by the runner once per frame.

    local_port_base = (gcs, api): vehicle k binds its GCS link to gcs+k and its offboard link
    to api+k (PX4 SITL: 18570, 14580; ports.PX4_LOCAL_PORT_BASE); 0 binds ephemeral ports. A
    local port that is also a destination of the plan (above 30 vehicles the API ports
    14550+k reach 14580) is bound ephemeral instead, and no ephemeral port is one of the plan's
    destinations (API ports in the kernel's ephemeral range are common in tests and benchmarks), so
    no vehicle hears another's telemetry.
    payload=False leaves the payload component to a separate `uavcluster payload` process.
    """

    def __init__(
        self,
        fleet: Fleet,
        gcs_host: str = "127.0.0.1",
        gcs_port: int = GCS_PORT,
        api_host: str = "127.0.0.1",
        api_port_base: int = API_PORT_BASE,
        bind_host: str = "127.0.0.1",
        clock: Callable[[], float] | None = None,
        local_port_base: tuple[int, int] = (0, 0),
        payload: bool = True,
        ftp_files: dict[str, bytes] | None = None,
        signing_key: bytes | None = None,
        signing_dir: str | None = None,
    ):
        self.fleet = fleet
        self.clock = clock or time.monotonic
        self.commands = CommandTable()
        self.links: list[VehicleLink] = []
        self.ftp_files = dict(ftp_files or {})
        self._snap: tm.FrameSnapshot | None = None
        self._snap_time = -1.0
        self._adsb: tuple[float, list] = (-1.0, [])
        ports = [api_port(k, api_port_base) for k in range(fleet.count)]
        if gcs_port in ports:
            raise SimError(f"GCS port {gcs_port} collides with a vehicle API port")
        remotes = set(ports) | {gcs_port}
        gcs_local, api_local = local_port_base

        def local(base: int, k: int) -> int:
            return base + k if base and base + k not in remotes else 0

        try:
            for k, v in enumerate(fleet.vehicles):
                # PX4's link ids are its MAVLink instances in px4-rc.mavlink's order: 0 GCS, 1 offboard.
                signing = VehicleSigning(v.sysid, signing_key, signing_dir)
                eps = [
                    Endpoint("api", v.sysid, (api_host, ports[k]), bind_host, self.clock, local(api_local, k),
                             streams.ONBOARD, signing.link_signing(1), frozenset(remotes)),
                    Endpoint("gcs", v.sysid, (gcs_host, gcs_port), bind_host, self.clock, local(gcs_local, k),
                             streams.GCS, signing.link_signing(0), frozenset(remotes)),
                ]
                self.links.append(VehicleLink(self, v, eps, payload=payload, signing=signing))
        except SimError:
            self.close()
            raise
        self._by_fd = {ep.sock.fileno(): (link, ep) for link in self.links for ep in link.endpoints}

    @classmethod
    def with_world(cls, fleet_kwargs: dict, world: World | None = None, **kwargs) -> SimServer:
        return cls(Fleet(FleetConfig(**fleet_kwargs), world), **kwargs)

    def sockets(self) -> list[socket.socket]:
        return [ep.sock for link in self.links for ep in link.endpoints]

    def snapshot(self) -> tm.FrameSnapshot:
        if self._snap is None or self._snap_time != self.fleet.time_s:
            self._snap = tm.FrameSnapshot.take(self.fleet)
            self._snap_time = self.fleet.time_s
        return self._snap

    def adsb_cache(self, snap: tm.FrameSnapshot) -> list:
        if self._adsb[0] != self.fleet.time_s:
            self._adsb = (self.fleet.time_s, tm.adsb_vehicles(self.fleet))
        return self._adsb[1]

    def on_readable(self, fd: int) -> None:
        link, ep = self._by_fd[fd]
        for _ in range(64):  # bounded, so one noisy peer cannot starve the physics
            try:
                data, addr = ep.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # e.g. ICMP port unreachable surfaced on a socket: nothing to read
            link.on_datagram(ep, data, addr)

    def flush_one(self, link: VehicleLink) -> None:
        link.flush_events(self.snapshot(), self.clock())

    def after_frame(self) -> None:
        """Send what is due after a frame of physics: events, streams, protocol retries."""
        snap = self.snapshot()
        now_s = self.fleet.time_s
        wall = self.clock()
        # Positions of the whole fleet first, in one tight burst: that is what a GCS control
        # loop waits for; the rest of the telemetry follows.
        for link in self.links:
            try:
                link.send_priority(now_s, snap)
            except Exception:
                log.exception("vehicle %d: telemetry failed", link.vehicle.sysid)
        for link in self.links:
            try:
                link.flush_events(snap, wall)
                link.send_streams(now_s, snap)
                link.poll_payload(snap)
                link.poll_services(wall)
            except Exception:  # one vehicle's fault must not silence the fleet
                log.exception("vehicle %d: telemetry failed", link.vehicle.sysid)

    def close(self) -> None:
        for link in self.links:
            for ep in link.endpoints:
                ep.close()
