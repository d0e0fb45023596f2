"""MAVLink links of the ground station, addressed by the URLs PX4 and MAVSDK users write.

  udpin://0.0.0.0:14550     listen; vehicles are learned from what arrives (QGroundControl's way)
  udpout://127.0.0.1:14580  send to a fixed address from an ephemeral port
  serial:///dev/ttyUSB0:57600

One link can carry many vehicles (told apart by system id); each sender address has its own
parser so interleaved datagrams never mix (at most MAX_SENDER_PARSERS, the least recently heard
dropped first: a fuzzer may send from every port). Sequence numbers per (system, component)
give the packet loss. MAVLink 2 signing can be switched on per link.

The link's handler decides whether a frame is believed (gcs.trust, gcs.state) and returns False
when not: only believed frames count in the loss statistics and make their sender the address
commands for that system go to.

A link is one MAVLink network (gcs.networks): with a `sysid_offset` it maps ids at this boundary,
so everything above it (trust, state, peers, statistics, waiters) sees vehicle ids. A received
frame's source system becomes offset + sysid; a sent frame for vehicle id V goes out with
target_system V - offset. The tlog records the frames as they were on the wire.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import re
import socket
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from .errors import LinkError  # noqa: E402
from .networks import DEFAULT_HEARTBEAT_HZ, network_sysid, vehicle_id  # noqa: E402
from .signing import GCS_MAX_STREAMS, SigningError, new_parser, new_signing, sign_frame  # noqa: E402
from .wire import frame_v2, trim_payload  # noqa: E402

M = mavlink
log = logging.getLogger("gcs.links")
GCS_SYSID = 255
GCS_COMPID = M.MAV_COMP_ID_MISSIONPLANNER
MAX_SENDER_PARSERS = 256
# Datagrams read per wake-up of the event loop. One, as asyncio's datagram transport does: a
# coroutine woken by a frame (an expect()) then runs before the next datagram is read, so a reply
# that follows at once still finds its new waiter. Reading 512 at once can hand such a reply to
# nobody; a fresh-clone run with 512 failed one mission upload with a MAV_MISSION_ERROR not
# explained otherwise, and every earlier passing run read one at a time.
READ_BATCH = 1

_URL = re.compile(r"^(?P<scheme>udpin|udpout|udp|serial)://(?P<rest>.*)$")


@dataclass(frozen=True)
class LinkUrl:
    scheme: str  # udpin, udpout, serial
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 57600

    @classmethod
    def parse(cls, url: str) -> LinkUrl:
        m = _URL.match(url.strip())
        if not m:
            raise LinkError(f"not a MAVLink connection URL: {url!r} (udpin://, udpout://, serial://)")
        scheme, rest = m["scheme"], m["rest"]
        if scheme == "serial":
            device, _, baud = rest.rpartition(":")
            if not device or not baud.isdigit():
                raise LinkError(f"serial URL wants serial:///dev/NAME:BAUD, got {url!r}")
            return cls("serial", device=device, baud=int(baud))
        host, _, port = rest.rpartition(":")
        if not port.isdigit() or not 0 <= int(port) < 65536 or (scheme == "udpout" and int(port) == 0):
            raise LinkError(f"bad port in {url!r}")  # udpin may use 0: any free port
        if scheme == "udp":  # MAVSDK's older spelling of udpin
            scheme = "udpin"
        if scheme == "udpin":
            host = host or "0.0.0.0"
        elif not host:
            raise LinkError(f"udpout needs a host: {url!r}")
        return cls(scheme, host=host, port=int(port))

    def __str__(self) -> str:
        if self.scheme == "serial":
            return f"serial://{self.device}:{self.baud}"
        return f"{self.scheme}://{self.host}:{self.port}"


@dataclass
class SequenceStats:
    """Packet loss of one (system, component) stream from its sequence numbers."""

    received: int = 0
    lost: int = 0
    last_seq: int | None = None

    def update(self, seq: int) -> None:
        if self.last_seq is not None:
            gap = (seq - self.last_seq - 1) % 256
            if gap < 128:  # a large 'gap' is a reordering or a restart, not 128+ lost frames
                self.lost += gap
        self.last_seq = seq
        self.received += 1

    @property
    def loss_fraction(self) -> float:
        total = self.received + self.lost
        return self.lost / total if total else 0.0


Handler = Callable[["MavlinkLink", M.MAVLink_message, tuple], "bool | None"]  # False: not believed


def udp_socket(u: LinkUrl, what: str, receive_buffer: int | None = None) -> socket.socket:
    """A non-blocking UDP socket for a udpin URL (bound to its address) or a udpout one (a spare local
    port); LinkError naming `what` and the URL if it cannot be had."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    if receive_buffer is not None:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, receive_buffer)
    try:
        if u.scheme == "udpin":
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((u.host, u.port))
        else:
            sock.bind(("0.0.0.0", 0))
    except OSError as exc:
        sock.close()
        raise LinkError(f"cannot open {what}{u}: {exc}") from exc
    sock.setblocking(False)
    return sock


@dataclass
class MavlinkLink:
    """A datagram (or serial) MAVLink endpoint shared by every vehicle heard on it."""

    url: LinkUrl
    on_message: Handler
    name: str = ""
    signing_key: bytes | None = None
    link_id: int = 0
    sysid_offset: int = 0  # vehicle id = sysid_offset + system id on this link (gcs.networks)
    heartbeat_hz: float = DEFAULT_HEARTBEAT_HZ
    peers: dict[int, tuple] = field(default_factory=dict)  # vehicle id -> address it was last heard from
    stats: dict[tuple[int, int], SequenceStats] = field(default_factory=dict)
    bad_frames: int = 0
    bytes_in: int = 0
    tlog: object | None = None  # a TlogWriter
    stream_rates: dict[str, float] = field(default_factory=dict)  # wanted Hz per message (gcs.stream_watch)
    # Called with every believed frame's wire bytes (gcs.forwarding relays them to QGroundControl).
    frame_listeners: list[Callable[[bytes], None]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.name = self.name or str(self.url)
        self._encoder = M.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self._parsers: OrderedDict[tuple, M.MAVLink] = OrderedDict()  # least recently heard first
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self.send_dropped = 0  # datagrams the socket's full send buffer refused
        self._serial = None
        self._serial_task: asyncio.Task | None = None
        # One signing state for the whole link, as the C library keeps one per channel: every
        # sender's parser shares its replay table and its wall-clock timestamp, so a signed frame
        # replayed from a new port, or an old one (a new stream more than a minute behind), is refused.
        try:
            self.signing = new_signing(self.signing_key, self.link_id, max_streams=GCS_MAX_STREAMS)
        except SigningError as exc:
            raise LinkError(str(exc)) from exc
        self._encoder.signing = self.signing

    # -- opening -------------------------------------------------------------------------------
    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        u = self.url
        if u.scheme == "serial":
            await self._open_serial()
            return
        self._sock = udp_socket(u, "", receive_buffer=1 << 22)
        self._loop = loop
        loop.add_reader(self._sock.fileno(), self._drain_socket)
        if u.scheme == "udpout":
            self.peers[0] = (u.host, u.port)  # every system lives behind the fixed remote

    async def _open_serial(self) -> None:
        try:
            import serial  # pyserial, installed with pymavlink's serial support
        except ImportError as exc:
            raise LinkError("serial links need pyserial (pip install pyserial)") from exc
        try:
            self._serial = serial.Serial(self.url.device, self.url.baud, timeout=0)
        except (OSError, serial.SerialException) as exc:
            raise LinkError(f"cannot open {self.url}: {exc}") from exc
        self.peers[0] = ("serial",)
        self._serial_task = asyncio.create_task(self._serial_reader())

    async def _serial_reader(self) -> None:
        while self._serial is not None:
            data = await asyncio.to_thread(self._serial.read, 4096)
            if data:
                self.datagram(data, ("serial",))
            else:
                await asyncio.sleep(0.005)

    def close(self) -> None:
        if self._sock is not None:
            if self._loop is not None and not self._loop.is_closed():
                self._loop.remove_reader(self._sock.fileno())
            self._sock.close()
            self._sock = None
        if self._serial_task is not None:
            self._serial_task.cancel()
        if self._serial is not None:
            with contextlib.suppress(Exception):
                self._serial.close()
            self._serial = None

    @property
    def local_port(self) -> int | None:
        if self._sock is None:
            return None
        return self._sock.getsockname()[1]

    # -- traffic -------------------------------------------------------------------------------
    def _drain_socket(self) -> None:
        """Read up to READ_BATCH datagrams the socket holds."""
        sock = self._sock
        for _ in range(READ_BATCH):
            if sock is None:
                return
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # an ICMP error of an earlier send (port unreachable): not ours to read
                log.debug("%s: %s", self.name, exc)
                continue
            self.datagram(data, addr)
            sock = self._sock  # a handler may have closed the link

    def datagram(self, data: bytes, addr: tuple) -> None:
        self.bytes_in += len(data)
        parser = self._parsers.get(addr)
        if parser is not None:
            self._parsers.move_to_end(addr)
        else:
            while len(self._parsers) >= MAX_SENDER_PARSERS:
                self._parsers.popitem(last=False)
            parser = new_parser(GCS_SYSID, GCS_COMPID, self.signing)
            self._parsers[addr] = parser
        frames = split_frames(data) if self.url.scheme != "serial" and not parser.buf_len() else None
        if frames is not None:  # the usual datagram: whole frames, decoded without the byte-wise parser
            msgs = []
            for frame in frames:
                if frame[0] == M.PROTOCOL_MARKER_V2 and frame[2] & ~M.MAVLINK_IFLAG_SIGNED:
                    self.bad_frames += 1  # incompatibility flags this parser does not know
                    continue
                try:
                    msgs.append(parser.decode(bytearray(frame)))
                except Exception:  # a CRC, signature or length the parser refuses
                    self.bad_frames += 1
        else:
            try:
                msgs = parser.parse_buffer(data) or []
            except Exception:
                self.bad_frames += 1
                return
            if self.url.scheme != "serial" and parser.buf_len():
                # A datagram carries whole frames: a truncated one must not swallow the sender's next.
                discard_partial_frame(parser)
                self.bad_frames += 1
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.bad_frames += 1
                continue
            if self.signing_key is not None and not msg.get_signed():
                self.bad_frames += 1  # unsigned traffic on a signed link is refused
                continue
            if self.tlog is not None:
                self.tlog.write(msg.get_msgbuf())
            if self.sysid_offset:  # from here on the frame names its vehicle by its service-wide id
                msg._header.srcSystem = vehicle_id(self.sysid_offset, msg._header.srcSystem)
            try:
                believed = self.on_message(self, msg, addr) is not False
            except Exception:
                log.exception("handler failed on %s", msg.get_type())
                continue
            if believed:
                sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
                self.stats.setdefault((sysid, compid), SequenceStats()).update(msg.get_seq())
                if self.url.scheme == "udpin":
                    self.peers[sysid] = addr
                for listener in self.frame_listeners:  # the bytes as received, before the id mapping above
                    listener(msg.get_msgbuf())

    def _address_for(self, sysid: int) -> tuple | None:
        return self.peers.get(sysid) or self.peers.get(0)

    def send(self, sysid: int, msg: M.MAVLink_message) -> bool:
        """Send to the address vehicle `sysid` was heard from (0: every known peer). A target_system
        naming that vehicle goes out as its system id on this network."""
        target = getattr(msg, "target_system", None)
        if sysid != 0 and target == sysid and self.sysid_offset:
            msg.target_system = self.wire_sysid(sysid)
            try:
                buf = msg.pack(self._encoder)
            finally:
                msg.target_system = target  # the caller may resend the same message
        else:
            buf = msg.pack(self._encoder)
        self._encoder.seq = (self._encoder.seq + 1) % 256
        return self.send_raw(sysid, buf)

    def send_payload(self, sysid: int, msgid: int, crc_extra: int, payload: bytes) -> bool:
        """Send a payload packed elsewhere (gcs.wire: the offboard setpoints) in a frame of this link's
        sequence and signing, to the address vehicle `sysid` was heard from. Its target_system must
        already be the vehicle's own system id on this network."""
        frame = frame_v2(trim_payload(payload), msgid, crc_extra, self._encoder.seq, GCS_SYSID, GCS_COMPID)
        if self.signing.sign_outgoing:
            frame = sign_frame(frame, crc_extra, self.signing)
        self._encoder.seq = (self._encoder.seq + 1) % 256
        return self.send_raw(sysid, frame)

    def wire_sysid(self, vehicle: int) -> int:
        """The system id vehicle id `vehicle` has on this network (LinkError if none)."""
        wire = network_sysid(self.sysid_offset, vehicle)
        if wire is None:
            raise LinkError(f"vehicle {vehicle} is not on network {self.name} (sysid_offset {self.sysid_offset})")
        return wire

    def send_raw(self, sysid: int, frame: bytes) -> bool:
        """Send a frame packed elsewhere (a forwarded GCS's), byte for byte, to the address vehicle
        `sysid` was heard from (0: every known peer)."""
        if self.tlog is not None:
            self.tlog.write(frame)
        targets = set(self.peers.values()) if sysid == 0 else {self._address_for(sysid)}
        sent = False
        for addr in targets:
            if addr is None:
                continue
            if self._serial is not None:
                self._serial.write(frame)
                sent = True
            elif self._sock is not None:
                try:
                    self._sock.sendto(frame, addr)
                    sent = True
                except (BlockingIOError, InterruptedError):
                    self.send_dropped += 1  # UDP: a full send buffer loses the datagram; requests retry
                except OSError as exc:
                    log.debug("%s: send to %s: %s", self.name, addr, exc)
        return sent

    def knows(self, sysid: int) -> bool:
        return sysid in self.peers or 0 in self.peers


def split_frames(data: bytes) -> list[bytes] | None:
    """The MAVLink frames a datagram consists of, cut by their length bytes; None unless it is exactly
    whole frames (then the byte-wise parser sorts out what it holds)."""
    frames = []
    i, n = 0, len(data)
    while i < n:
        if data[i] == M.PROTOCOL_MARKER_V2 and i + 3 <= n:
            size = M.HEADER_LEN_V2 + 2 + data[i + 1] + (M.MAVLINK_SIGNATURE_BLOCK_LEN if data[i + 2] & 1 else 0)
        elif data[i] == M.PROTOCOL_MARKER_V1 and i + 2 <= n:
            size = M.HEADER_LEN_V1 + 2 + data[i + 1]
        else:
            return None
        if i + size > n:
            return None
        frames.append(data[i:i + size])
        i += size
    return frames


def discard_partial_frame(parser: M.MAVLink) -> None:
    """Forget the bytes pymavlink keeps for a frame still incomplete (its parser's own reset)."""
    parser.buf = bytearray()
    parser.buf_index = 0
    parser.expected_length = M.HEADER_LEN_V1 + 2
    parser.have_prefix_error = False
