"""The payload's onboard log of its readings, served with MAVLink's log protocol.

A reading sent live (NAMED_VALUE_FLOAT) is lost with its datagram on a lossy link; a real payload
also writes every reading to its own storage, and the ground station fetches the log after the
flight. One log per flight (a new one each time the vehicle leaves the ground, as PX4's logger
starts one per arming), served with the standard LOG_REQUEST_LIST / LOG_ENTRY /
LOG_REQUEST_DATA / LOG_DATA exchange of the payload's own component id.

A record is gcs.log_download.READING_RECORD (the ground station reads what this writes):
time_boot_ms, the reading's name (PM25, or SITE and the five water indicators of a sample, which
share one time), its value, and the vehicle's local north, east, down (metres) when it was taken.
"""

from __future__ import annotations

from collections import deque

from pymavlink.dialects.v20 import common as mavlink

from gcs.log_download import CHUNK, READING_RECORD, pack_reading

M = mavlink
MAX_LOGS = 16  # the oldest flight's log goes when a 17th flight starts
MAX_LOG_BYTES = 1 << 20  # per flight (about 4.8 h at 2 Hz): readings beyond are not logged
PER_POLL = 20  # LOG_DATA messages per poll, so a download never floods the link


class ReadingLog:
    def __init__(self) -> None:
        self.logs: deque[bytearray] = deque(maxlen=MAX_LOGS)
        self.first_id = 0  # id of logs[0]: ids keep counting when old logs are dropped
        self._pending: deque[tuple[object, int, int, int]] = deque()  # (peer, id, offset, end)

    def start_flight(self) -> None:
        if len(self.logs) == MAX_LOGS:
            self.first_id += 1
        self.logs.append(bytearray())

    def record(self, boot_ms: int, name: str, value: float, pos_ned) -> None:
        if not self.logs:
            self.start_flight()
        log = self.logs[-1]
        if len(log) + READING_RECORD.size <= MAX_LOG_BYTES:
            log += pack_reading(boot_ms, name, value, pos_ned)

    def _log(self, log_id: int) -> bytearray | None:
        k = log_id - self.first_id
        return self.logs[k] if 0 <= k < len(self.logs) else None

    def handle(self, msg, peer: object) -> list[tuple[object, M.MAVLink_message]]:
        """Replies to a LOG_* request addressed to the payload (others: [])."""
        kind = msg.get_type()
        last = self.first_id + len(self.logs) - 1
        if kind == "LOG_REQUEST_LIST":
            ids = range(max(int(msg.start), self.first_id), min(int(msg.end), last) + 1)
            return [(peer, M.MAVLink_log_entry_message(i, len(self.logs), max(last, 0), 0, len(self._log(i))))
                    for i in ids]
        if kind == "LOG_REQUEST_DATA":
            log = self._log(int(msg.id))
            if log is None:
                return []
            start = min(int(msg.ofs), len(log))
            end = min(start + int(msg.count), len(log))
            # A new request replaces what is still queued for that peer (PX4's log handler serves one).
            self._pending = deque(p for p in self._pending if p[0] is not peer)
            self._pending.append((peer, int(msg.id), start, max(end, start)))
            return []
        if kind == "LOG_REQUEST_END":
            self._pending = deque(p for p in self._pending if p[0] is not peer)
        return []

    def poll(self) -> list[tuple[object, M.MAVLink_message]]:
        out = []
        while self._pending and len(out) < PER_POLL:
            peer, log_id, offset, end = self._pending.popleft()
            log = self._log(log_id)
            if log is None:
                continue
            data = bytes(log[offset:min(offset + CHUNK, end)])
            out.append((peer, M.MAVLink_log_data_message(log_id, offset, len(data), data.ljust(CHUNK, b"\0"))))
            if offset + CHUNK < end:
                self._pending.appendleft((peer, log_id, offset + CHUNK, end))
        return out
