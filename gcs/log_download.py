"""MAVLink's log protocol from the ground station's side: list a component's logs, fetch one.

LOG_REQUEST_LIST is answered with one LOG_ENTRY per log; LOG_REQUEST_DATA(id, ofs, count) with
LOG_DATA chunks of up to 90 bytes. A new LOG_REQUEST_DATA replaces the one being served (PX4's
MavlinkLogHandler serves one at a time), so what a lossy link lost is asked for again as one span,
from the first missing chunk to the last, until every chunk is in.
"""

from __future__ import annotations

import asyncio
import struct
from dataclasses import dataclass
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as mavlink

from .errors import GcsError

if TYPE_CHECKING:
    from .ground_control import GroundControl

M = mavlink
CHUNK = 90
# One reading in the payload's log (autopilot_sim.payload_log writes it): time_boot_ms, the reading's
# name as NAMED_VALUE_FLOAT carries it (10 bytes, NUL-padded), its value, and the vehicle's local north,
# east, down in metres when it was taken.
READING_RECORD = struct.Struct("<I10sffff")
QUIET_S = 0.5  # a request's stream is over once it is silent this long


@dataclass(frozen=True)
class LoggedReading:
    boot_ms: int
    name: str
    value: float
    ned: tuple[float, float, float]


def pack_reading(boot_ms: int, name: str, value: float, ned) -> bytes:
    return READING_RECORD.pack(int(boot_ms) & 0xFFFFFFFF, name.encode()[:10], float(value),
                               *(float(x) for x in ned[:3]))


def unpack_readings(data: bytes) -> list[LoggedReading]:
    """Every whole record of a log, in the order they were written (a torn last record is left out)."""
    out = []
    for k in range(0, len(data) - READING_RECORD.size + 1, READING_RECORD.size):
        boot_ms, name, value, n, e, d = READING_RECORD.unpack_from(data, k)
        out.append(LoggedReading(boot_ms, name.split(b"\0", 1)[0].decode("ascii", "replace"), value, (n, e, d)))
    return out


async def list_logs(gcs: GroundControl, sysid: int, component: int, timeout_s: float = 10.0) -> dict[int, int]:
    """log id -> size in bytes, of every log the component lists."""
    entries: dict[int, int] = {}
    expected = [None]
    heard = asyncio.Event()

    def on(src: int, msg) -> None:
        if src == sysid and msg.get_type() == "LOG_ENTRY" and msg.get_srcComponent() == component:
            expected[0] = int(msg.num_logs)
            if msg.num_logs:
                entries[int(msg.id)] = int(msg.size)
            heard.set()

    unsubscribe = gcs.subscribe(on, all_components=True)
    deadline = gcs.now() + timeout_s
    try:
        while gcs.now() < deadline:
            if expected[0] is not None and len(entries) >= expected[0]:
                return entries
            heard.clear()
            gcs.send(sysid, M.MAVLink_log_request_list_message(sysid, component, 0, 0xFFFF))
            try:
                await asyncio.wait_for(heard.wait(), gcs.command_timeout_s)
                await asyncio.sleep(QUIET_S)  # the rest of the entries
            except TimeoutError:
                continue
    finally:
        unsubscribe()
    raise GcsError(f"vehicle {sysid}: component {component} listed {len(entries)} of "
                   f"{expected[0] if expected[0] is not None else '?'} logs in {timeout_s:g} s")


async def fetch_log(gcs: GroundControl, sysid: int, component: int, log_id: int, size: int,
                    timeout_s: float = 60.0) -> bytes:
    """The whole log; GcsError if it did not all come within timeout_s."""
    chunks: dict[int, bytes] = {}
    offsets = range(0, size, CHUNK)
    heard = asyncio.Event()

    def on(src: int, msg) -> None:
        if (src == sysid and msg.get_type() == "LOG_DATA" and msg.get_srcComponent() == component
                and msg.id == log_id and msg.ofs % CHUNK == 0 and msg.ofs < size):
            chunks[int(msg.ofs)] = bytes(msg.data[:msg.count])
            heard.set()

    unsubscribe = gcs.subscribe(on, all_components=True)
    deadline = gcs.now() + timeout_s
    try:
        while gcs.now() < deadline:
            missing = [o for o in offsets if o not in chunks]
            if not missing:
                return b"".join(chunks[o] for o in offsets)[:size]
            span = missing[-1] + CHUNK - missing[0]
            heard.clear()
            gcs.send(sysid, M.MAVLink_log_request_data_message(sysid, component, log_id, missing[0], span))
            try:
                await asyncio.wait_for(heard.wait(), gcs.command_timeout_s)
            except TimeoutError:
                continue
            while True:  # until the stream goes quiet
                heard.clear()
                try:
                    await asyncio.wait_for(heard.wait(), QUIET_S)
                except TimeoutError:
                    break
    finally:
        unsubscribe()
        gcs.send(sysid, M.MAVLink_log_request_end_message(sysid, component))
    raise GcsError(f"vehicle {sysid}: log {log_id} of component {component}: {len(chunks)} of "
                   f"{len(offsets)} chunks in {timeout_s:g} s")
