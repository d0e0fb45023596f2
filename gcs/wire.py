"""MAVLink 2 frames built from packed payloads, without pymavlink's message objects: for the few
messages sent hundreds of times a second (the emulator's position and attitude streams, the
ground station's offboard setpoints), where building and packing an object per message costs more
than everything else the sender does. The bytes are what pymavlink's pack produces
(tests/test_sim_protocol_px4.py and tests/test_gcs_links.py check)."""

from __future__ import annotations

import struct

from fastcrc import crc16

_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
_crc = crc16.mcrf4xx


def trim_payload(payload: bytes) -> bytes:
    """MAVLink 2's trailing-zero truncation of a payload (one byte is always kept)."""
    trimmed = payload.rstrip(b"\0")
    return trimmed if trimmed else payload[:1]


def frame_v2(payload: bytes, msgid: int, crc_extra: int, seq: int, sysid: int, compid: int) -> bytes:
    """An unsigned MAVLink 2 frame; `payload` must already have its trailing zeros trimmed."""
    head = _HEADER.pack(253, len(payload), 0, 0, seq, sysid, compid, msgid & 0xFFFF, msgid >> 16)
    body = head[1:] + payload
    return head[:1] + body + _CRC.pack(_crc(body + bytes((crc_extra,)), 0xFFFF))
