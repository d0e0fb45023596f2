"""MAVLink FTP (FILE_TRANSFER_PROTOCOL) as PX4's server answers it, over a read-only file system.

QGroundControl and MAVProxy open an FTP session at connection (component metadata, logs,
parameter caches); a vehicle that ignores FTP leaves them waiting for a timeout per request.
This server follows src/modules/mavlink/mavlink_ftp.cpp: the payload header layout
(mavlink_ftp.h PayloadHeader), one read session (session id 0), the reply carrying
seq_number + 1 with opcode ACK (128) or NAK (129) and the request's opcode in req_opcode, a NAK
carrying its error code in data[0] (size 1, or 2 with errno for kErrFailErrno), a lost ACK
answered again when a request is repeated (same seq_number), and a burst read that streams
chunks until a NAK kErrEOF. The file system is a dict path -> bytes (read only: every writing
opcode is refused with kErrFailFileProtected). PX4 main has no "@PARAM" virtual file (that is
ArduPilot's), so parameters stay on the parameter protocol, as with PX4.
"""

from __future__ import annotations

import struct
import zlib

# Opcodes (mavlink_ftp.h enum Opcode)
NONE, TERMINATE, RESET, LIST, OPEN_RO, READ, CREATE, WRITE, REMOVE_FILE, MKDIR, RMDIR, OPEN_WO, TRUNCATE, \
    RENAME, CRC32, BURST = range(16)
ACK, NAK = 128, 129
# Error codes (mavlink_ftp.h enum ErrorCode)
ERR_NONE, ERR_FAIL, ERR_ERRNO, ERR_DATA_SIZE, ERR_SESSION, ERR_NO_SESSIONS, ERR_EOF, ERR_UNKNOWN, ERR_EXISTS, \
    ERR_PROTECTED, ERR_NOT_FOUND = range(11)

HEADER = struct.Struct("<HBBBBBBI")  # seq, session, opcode, size, req_opcode, burst_complete, padding, offset
PAYLOAD_LEN = 251  # FILE_TRANSFER_PROTOCOL.payload
MAX_DATA = PAYLOAD_LEN - HEADER.size  # 239, kMaxDataLength
BURST_CHUNK_BYTES = 35000  # PX4 ends a burst after ~35 kB (burst_complete = 1); the client asks again
WRITING = frozenset({CREATE, WRITE, REMOVE_FILE, MKDIR, RMDIR, OPEN_WO, TRUNCATE, RENAME})


class FtpServer:
    """One vehicle's FTP server. `handle` takes the 251-byte payload of a request and returns
    reply payloads; `poll` returns the next burst chunks (a few per call, like PX4's stream)."""

    BURST_PER_POLL = 8

    def __init__(self, files: dict[str, bytes] | None = None):
        self.files = {self._norm(p): bytes(b) for p, b in (files or {}).items()}
        self.session: str | None = None  # path of the open read session
        self._last_reply: tuple[int, bytes] | None = None  # (request seq, reply) of a small reply
        self._burst: tuple[int, int, int] | None = None  # (next seq, offset, bytes sent this burst)

    @staticmethod
    def _norm(path: str) -> str:
        return "/" + "/".join(p for p in path.split("/") if p and p != ".")

    def _dirs(self) -> set[str]:
        dirs = {"/"}
        for path in self.files:
            parts = path.strip("/").split("/")[:-1]
            for k in range(1, len(parts) + 1):
                dirs.add("/" + "/".join(parts[:k]))
        return dirs

    # -- requests ----------------------------------------------------------------------------
    def handle(self, payload: bytes | list[int]) -> list[bytes]:
        raw = bytes(payload)[:PAYLOAD_LEN].ljust(PAYLOAD_LEN, b"\0")
        seq, session, opcode, size, _req, _bc, _pad, offset = HEADER.unpack_from(raw)
        if self._last_reply is not None and self._last_reply[0] == seq:
            return [self._last_reply[1]]  # our reply was lost and the request came again
        data = raw[HEADER.size:HEADER.size + min(size, MAX_DATA)]
        if size > MAX_DATA:
            return [self._reply(seq, session, opcode, NAK, bytes((ERR_DATA_SIZE,)), offset)]
        try:
            result = self._work(opcode, session, offset, data, size)
        except Exception:  # a malformed request never takes the server down
            result = (NAK, bytes((ERR_FAIL,)), offset)
        if result is None:  # burst started: chunks follow, numbered from the request's seq + 1
            self._burst = ((seq + 1) & 0xFFFF, offset, 0)
            self._last_reply = None
            return self.poll()
        kind, body, out_offset = result
        return [self._reply(seq, 0 if opcode == OPEN_RO else session, opcode, kind, body, out_offset)]

    def _reply(self, seq: int, session: int, opcode: int, kind: int, body: bytes, offset: int,
               burst_complete: int = 0) -> bytes:
        reply = HEADER.pack((seq + 1) & 0xFFFF, session & 0xFF, kind, len(body), opcode, burst_complete, 0,
                            offset & 0xFFFFFFFF) + body
        reply = reply.ljust(PAYLOAD_LEN, b"\0")
        if len(body) <= 4 and not (kind == NAK and body[:1] == bytes((ERR_NO_SESSIONS,))):
            self._last_reply = (seq, reply)  # PX4 keeps small (n)acks only
        else:
            self._last_reply = None
        return reply

    def _path(self, data: bytes) -> str:
        return self._norm(data.split(b"\0", 1)[0].decode("utf-8", errors="replace"))

    def _work(self, opcode: int, session: int, offset: int, data: bytes, size: int):
        if opcode == NONE:
            return ACK, b"", offset
        if opcode == TERMINATE:
            if session != 0 or self.session is None:
                return NAK, bytes((ERR_SESSION,)), offset
            self.session, self._burst = None, None
            return ACK, b"", offset
        if opcode == RESET:
            self.session, self._burst = None, None
            return ACK, b"", offset
        if opcode == LIST:
            return self._list(self._path(data), offset)
        if opcode == OPEN_RO:
            if self.session is not None:
                return NAK, bytes((ERR_NO_SESSIONS,)), offset
            path = self._path(data)
            if path not in self.files:
                return NAK, bytes((ERR_NOT_FOUND,)), offset
            self.session = path
            return ACK, struct.pack("<I", len(self.files[path])), offset
        if opcode == READ:
            if session != 0 or self.session is None:
                return NAK, bytes((ERR_SESSION,)), offset
            content = self.files[self.session]
            if offset >= len(content):
                return NAK, bytes((ERR_EOF,)), offset
            return ACK, content[offset:offset + size], offset
        if opcode == BURST:
            if session != 0 or self.session is None:
                return NAK, bytes((ERR_SESSION,)), offset
            return None
        if opcode == CRC32:
            path = self._path(data)
            if path not in self.files:
                return NAK, bytes((ERR_NOT_FOUND,)), offset
            return ACK, struct.pack("<I", zlib.crc32(self.files[path]) & 0xFFFFFFFF), offset
        if opcode in WRITING:
            return NAK, bytes((ERR_PROTECTED,)), offset
        return NAK, bytes((ERR_UNKNOWN,)), offset

    def _list(self, path: str, offset: int):
        dirs = self._dirs()
        if path not in dirs:
            return NAK, bytes((ERR_NOT_FOUND,)), offset
        prefix = path.rstrip("/") + "/"
        entries = []
        for d in sorted(dirs):
            if d != path and d.startswith(prefix) and "/" not in d[len(prefix):]:
                entries.append(b"D" + d[len(prefix):].encode())
        for f in sorted(self.files):
            if f.startswith(prefix) and "/" not in f[len(prefix):]:
                entries.append(b"F" + f"{f[len(prefix):]}\t{len(self.files[f])}".encode())
        body = b""
        for entry in entries[offset:]:
            if len(body) + len(entry) + 1 > MAX_DATA:
                break
            body += entry + b"\0"
        if not body:
            return NAK, bytes((ERR_EOF,)), offset
        return ACK, body, offset

    # -- burst stream ------------------------------------------------------------------------
    def poll(self) -> list[bytes]:
        if self._burst is None or self.session is None:
            return []
        seq, offset, sent = self._burst
        content = self.files[self.session]
        out = []
        for _ in range(self.BURST_PER_POLL):
            if offset >= len(content):
                out.append(self._chunk(seq, offset, NAK, bytes((ERR_EOF,))))
                self._burst = None
                return out
            chunk = content[offset:offset + MAX_DATA]
            offset += len(chunk)
            sent += len(chunk)
            complete = 1 if sent > BURST_CHUNK_BYTES else 0
            out.append(self._chunk(seq, offset - len(chunk), ACK, chunk, complete))
            seq = (seq + 1) & 0xFFFF
            if complete:
                self._burst = None
                return out
        self._burst = (seq, offset, sent)
        return out

    @staticmethod
    def _chunk(seq: int, offset: int, kind: int, body: bytes, complete: int = 0) -> bytes:
        return (HEADER.pack(seq, 0, kind, len(body), BURST, complete, 0, offset) + body).ljust(PAYLOAD_LEN, b"\0")
