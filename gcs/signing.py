"""MAVLink 2 message signing: the key store, timestamps, and a parser that checks signatures the
way the MAVLink C library does (mavlink_signature_check), which PX4, QGroundControl and MAVSDK use.

Spec: https://mavlink.io/en/guide/message_signing.html. A signature is the first 6 bytes of
SHA-256(key + frame + link id + 48-bit timestamp); the timestamp counts 10 µs since 2015-01-01
and must increase per (link id, system, component) stream. A stream not seen before is accepted
if its timestamp is at most one minute behind the receiver's own.

pymavlink's own check records a stream's timestamp *before* it compares the signature, so one
forged frame with a far-future timestamp would lock the real sender out; it also keeps no bound
on the number of streams. SignedMAVLink checks the signature first and keeps a bounded number
of streams: MAX_STREAMS on a vehicle, like the C library (MAVLINK_MAX_SIGNING_STREAMS), and
GCS_MAX_STREAMS on a ground-station link, which hears a stream per vehicle component (16 would
shut out the ninth vehicle with a payload). Only frames signed with the key make a stream.

The key file holds the key as 64 hex digits (what `uavcluster serve --signing-key-file` creates,
mode 0600); 32 raw bytes and PX4's 40-byte record (key, then the little-endian timestamp:
/mavlink/mavlink-signing-key.bin on PX4's SD card) are read too.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import struct
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from fastcrc import crc16  # noqa: E402
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

M = mavlink
KEY_LEN = 32
EPOCH_2015_S = 1420070400
UNITS_PER_S = 100_000  # the signing timestamp's 10 µs units
NEW_STREAM_WINDOW = 60 * UNITS_PER_S
MAX_STREAMS = 16  # MAVLINK_MAX_SIGNING_STREAMS of the C library
GCS_MAX_STREAMS = 4 * 256
SIGNATURE_LEN = 13  # link id, 6-byte timestamp, 6-byte signature
_CRC = struct.Struct("<H")
_SIGNATURE_HEAD = struct.Struct("<BIH")  # link id, the 48-bit timestamp's low and high parts


class SigningError(ValueError):
    """A key that cannot be read or used."""


def timestamp_now(wall_s: float | None = None) -> int:
    """The signing timestamp of a wall-clock time (now by default): it keeps increasing across
    restarts as long as the clock does, which is how QGroundControl seeds its own."""
    wall = time.time() if wall_s is None else wall_s
    return max(0, int((wall - EPOCH_2015_S) * UNITS_PER_S))


def parse_key(text: str) -> bytes:
    """A key given on a command line: 64 hex digits, or the path of a key file."""
    candidate = text.strip()
    if len(candidate) == 2 * KEY_LEN and all(c in "0123456789abcdefABCDEF" for c in candidate):
        return bytes.fromhex(candidate)
    path = Path(text).expanduser()
    if not path.exists():
        raise SigningError(f"signing key: {text!r} is neither 64 hex digits nor an existing key file")
    return read_key_file(path)


def read_key_file(path: str | Path) -> bytes:
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise SigningError(f"cannot read signing key file {path}: {exc.strerror}") from exc
    if len(data) in (KEY_LEN, KEY_LEN + 8):  # raw key, or PX4's record (key + timestamp)
        key = data[:KEY_LEN]
    else:
        text = data.decode("ascii", "replace").strip()
        try:
            key = bytes.fromhex(text)
        except ValueError:
            key = b""
        if len(key) != KEY_LEN:
            raise SigningError(f"signing key file {path}: expected 64 hex digits, 32 raw bytes or PX4's"
                               f" 40-byte record, found {len(data)} bytes")
    if key == bytes(KEY_LEN):
        raise SigningError(f"signing key file {path}: an all-zero key means 'signing off' in MAVLink")
    return key


def load_or_create_key_file(path: str | Path) -> bytes:
    """The service's key: read from `path`, or a new random key written there with mode 0600.
    A key file others may read is refused: whoever reads it can fly the fleet."""
    path = Path(path).expanduser()
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        mode = stat.S_IMODE(path.stat().st_mode)
        if mode & 0o077:
            raise SigningError(f"signing key file {path} is readable by others (mode {mode:04o}):"
                               f" chmod 600 {path}") from None
        return read_key_file(path)
    except OSError as exc:
        raise SigningError(f"cannot create signing key file {path}: {exc.strerror}") from exc
    key = secrets.token_bytes(KEY_LEN)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    return key


class ClockSigning(M.MAVLinkSigning):
    """pymavlink's signing state with a wall clock under its timestamp: each frame is stamped
    with the later of now and the last stamp + 1. The C library's counter instead runs ahead of
    real time by one unit per frame (5 ms a second at 500 frames/s); a restarted sender seeding
    from wall time would then be refused as a replay until the clock caught up."""

    def __init__(self) -> None:
        self._floor = 0
        self.max_streams = MAX_STREAMS
        super().__init__()

    @property
    def timestamp(self) -> int:
        return max(self._floor, timestamp_now())

    @timestamp.setter
    def timestamp(self, value: int) -> None:
        self._floor = value


def new_signing(key: bytes | None, link_id: int, timestamp: int = 0, max_streams: int = MAX_STREAMS
                ) -> ClockSigning:
    """One link's signing state, shared by its encoders and parsers (the C library keeps one per
    channel): outgoing frames are signed when a key is set; stamps never go below `timestamp`."""
    s = ClockSigning()
    s.link_id = link_id & 0xFF
    s.timestamp = timestamp
    s.max_streams = max_streams
    set_key(s, key)
    return s


def set_key(s: M.MAVLinkSigning, key: bytes | None) -> None:
    if key is not None and len(key) != KEY_LEN:
        raise SigningError(f"a MAVLink 2 signing key has {KEY_LEN} bytes, not {len(key)}")
    s.secret_key = key
    s.sign_outgoing = key is not None


class SignedMAVLink(M.MAVLink):
    """A pymavlink parser/encoder whose signature check follows the MAVLink C library."""

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        s = self.signing
        if s.secret_key is None or len(msgbuf) < SIGNATURE_LEN:
            return False
        expected = hashlib.sha256(s.secret_key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            return False
        link_id = msgbuf[-13]
        tlow, thigh = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
        stamp = tlow + (thigh << 32)
        stream = (link_id, srcSystem, srcComponent)
        last = s.stream_timestamps.get(stream)
        if last is None:
            full = len(s.stream_timestamps) >= getattr(s, "max_streams", MAX_STREAMS)
            if full or stamp + NEW_STREAM_WINDOW < s.timestamp:
                return False
        elif stamp <= last:
            return False  # a replay, or a frame older than one already accepted
        s.stream_timestamps[stream] = stamp
        # The C library also moves its own timestamp up to the peer's, for systems without a
        # clock; ours is a wall clock, and following a peer would carry its drift into our frames.
        return True


def new_parser(src_system: int, src_component: int, signing: M.MAVLinkSigning) -> SignedMAVLink:
    p = SignedMAVLink(None, srcSystem=src_system, srcComponent=src_component)
    p.robust_parsing = True
    p.signing = signing
    return p


def sign_frame(frame: bytes, crc_extra: int, signing: M.MAVLinkSigning) -> bytes:
    """An unsigned MAVLink 2 frame, signed: the signed flag joins the header, so the CRC is
    computed again, then link id, timestamp and signature follow (as pymavlink's pack does)."""
    body = bytearray(frame[:-2])
    body[2] |= M.MAVLINK_IFLAG_SIGNED
    body += _CRC.pack(crc16.mcrf4xx(bytes(body[1:]) + bytes((crc_extra,)), 0xFFFF))
    stamp = signing.timestamp
    body += _SIGNATURE_HEAD.pack(signing.link_id, stamp & 0xFFFFFFFF, stamp >> 32)
    body += hashlib.sha256(signing.secret_key + body).digest()[:6]
    signing.timestamp = stamp + 1
    return bytes(body)


def setup_signing_message(target_system: int, target_component: int, key: bytes,
                          timestamp: int | None = None) -> M.MAVLink_setup_signing_message:
    """SETUP_SIGNING carries the key in clear: send it only over a link you trust."""
    if len(key) != KEY_LEN:
        raise SigningError(f"a MAVLink 2 signing key has {KEY_LEN} bytes, not {len(key)}")
    stamp = timestamp_now() if timestamp is None else timestamp
    return M.MAVLink_setup_signing_message(target_system, target_component, list(key), stamp)
