"""The `signing` figure of `bench faults`: how many unsigned, forged (wrong key) and replayed
commands a running, disarmed vehicle obeys. With signing on every count should be 0.

Each attempt is an ARM (COMPONENT_ARM_DISARM 1) followed by a correctly signed marker command
that the vehicle answers UNSUPPORTED. The vehicle handles its datagrams in order, so every
answer to the attempt comes before the marker's; the attempt counts as obeyed if it was
acknowledged ACCEPTED or a heartbeat after the marker shows the vehicle armed. An obeyed attempt
is undone with a signed disarm. The replay re-sends, from a new UDP port, the exact bytes of a
signed ARM the vehicle accepted before (and that was then undone).

    from bench.signing_probe import measure_signing
    measure_signing(listen_port=14540, key=KEY)   # the vehicle's offboard (API) port
"""

from __future__ import annotations

import os
import socket
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from gcs.signing import KEY_LEN, SignedMAVLink, new_parser, new_signing  # noqa: E402

M = mavlink
ARM = M.MAV_CMD_COMPONENT_ARM_DISARM
MARKER = M.MAV_CMD_USER_1  # unsupported by PX4: answered at once, changes nothing
ARMED_FLAG = M.MAV_MODE_FLAG_SAFETY_ARMED


class ProbeClient:
    """A ground station on one UDP port that can send a vehicle unsigned, signed, forged or raw
    frames, and reads the vehicle's answers (checking their signatures with the key)."""

    def __init__(self, listen_port: int, key: bytes, sysid: int = 1, host: str = "127.0.0.1",
                 src_system: int = 245, src_component: int = M.MAV_COMP_ID_MISSIONPLANNER):
        self.sysid = sysid
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((host, listen_port))
        self.vehicle_addr: tuple[str, int] | None = None
        self.signed = SignedMAVLink(None, src_system, src_component)
        self.signed.signing = new_signing(key, link_id=7)
        self.unsigned = M.MAVLink(None, src_system, src_component)
        self.forger = SignedMAVLink(None, src_system, src_component)
        self.forger.signing = new_signing(bytes(b ^ 0x5A for b in key), link_id=7)
        self.parser = new_parser(src_system, src_component, new_signing(key, link_id=0))
        self.parser.signing.allow_unsigned_callback = lambda _mav, _msgid: True  # counted, not dropped
        self.unsigned_frames_seen = 0

    def close(self) -> None:
        self.sock.close()

    def pack(self, msg: M.MAVLink_message, how: str = "signed") -> bytes:
        enc = {"signed": self.signed, "unsigned": self.unsigned, "forged": self.forger}[how]
        buf = msg.pack(enc)
        enc.seq = (enc.seq + 1) % 256
        return buf

    def command_frame(self, command: int, *params: float, how: str = "signed") -> bytes:
        p = list(params) + [0.0] * (7 - len(params))
        return self.pack(M.MAVLink_command_long_message(self.sysid, 1, command, 0, *p), how)

    def send(self, buf: bytes, sock: socket.socket | None = None) -> None:
        (sock or self.sock).sendto(buf, self.vehicle_addr)

    def messages(self, until, timeout_s: float) -> list[M.MAVLink_message]:
        """Messages from the vehicle's autopilot, up to the first for which until(msg) holds;
        TimeoutError if it does not come within timeout_s."""
        got = []
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.sock.settimeout(max(0.01, deadline - time.monotonic()))
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            for msg in self.parser.parse_buffer(data) or []:
                if msg.get_type() == "BAD_DATA" or msg.get_srcSystem() != self.sysid or msg.get_srcComponent() != 1:
                    continue
                if not msg.get_signed():
                    self.unsigned_frames_seen += 1
                self.vehicle_addr = self.vehicle_addr or addr
                got.append(msg)
                if until(msg):
                    return got
        raise TimeoutError(f"vehicle {self.sysid}: no expected answer within {timeout_s} s")

    def wait_heartbeat(self, timeout_s: float = 15.0) -> M.MAVLink_message:
        return self.messages(lambda m: m.get_type() == "HEARTBEAT", timeout_s)[-1]

    def armed(self, timeout_s: float = 10.0) -> bool:
        return bool(self.wait_heartbeat(timeout_s).base_mode & ARMED_FLAG)

    def attempt(self, buf: bytes, command: int, from_sock: socket.socket | None = None,
                timeout_s: float = 10.0) -> tuple[int | None, bool]:
        """Send buf, then a signed marker: (the result acknowledged for `command` before the
        marker's answer or None, whether a heartbeat after it shows the vehicle armed)."""
        self.send(buf, from_sock)
        self.send(self.command_frame(MARKER))
        msgs = self.messages(lambda m: m.get_type() == "COMMAND_ACK" and m.command == MARKER, timeout_s)
        acks = [m.result for m in msgs if m.get_type() == "COMMAND_ACK" and m.command == command]
        return (acks[-1] if acks else None), self.armed(timeout_s)

    def signed_command(self, command: int, *params: float, timeout_s: float = 10.0) -> int:
        self.send(self.command_frame(command, *params))
        msgs = self.messages(lambda m: m.get_type() == "COMMAND_ACK" and m.command == command, timeout_s)
        return msgs[-1].result


def _obeyed(result: int | None, armed: bool) -> bool:
    return result == M.MAV_RESULT_ACCEPTED or armed


def measure_signing(listen_port: int, key: bytes, sysid: int = 1, attempts: int = 3,
                    timeout_s: float = 10.0) -> dict:
    """Unsigned, forged and replayed ARMs obeyed by a disarmed vehicle whose frames reach
    listen_port (its offboard or GCS link's remote port), `attempts` of each; a signed ARM
    as the control that the probe can see an obeyed command at all."""
    if len(key) != KEY_LEN:
        raise ValueError(f"a signing key has {KEY_LEN} bytes")
    client = ProbeClient(listen_port, key, sysid)
    replay_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    replay_sock.bind(("127.0.0.1", 0))
    counts = {"unsigned": 0, "forged": 0, "replayed": 0}
    try:
        if client.armed(timeout_s):
            raise RuntimeError(f"vehicle {sysid} is armed: the probe arms a vehicle, run it on a disarmed one")
        captured = client.command_frame(ARM, 1)
        control_result, control_armed = client.attempt(captured, ARM, timeout_s=timeout_s)
        signed_ok = _obeyed(control_result, control_armed)
        if control_armed:
            client.signed_command(ARM, 0, timeout_s=timeout_s)
        for _ in range(attempts):
            for kind in ("unsigned", "forged", "replayed"):
                if kind == "replayed":
                    buf, sock = captured, replay_sock
                else:
                    buf, sock = client.command_frame(ARM, 1, how=kind), None
                result, armed = client.attempt(buf, ARM, from_sock=sock, timeout_s=timeout_s)
                if _obeyed(result, armed):
                    counts[kind] += 1
                    if armed:
                        client.signed_command(ARM, 0, timeout_s=timeout_s)
        return {"attempts_each": attempts, "signed_control_accepted": signed_ok,
                "unsigned_accepted": counts["unsigned"], "forged_accepted": counts["forged"],
                "replayed_accepted": counts["replayed"],
                "unsigned_frames_from_vehicle": client.unsigned_frames_seen}
    finally:
        replay_sock.close()
        client.close()
