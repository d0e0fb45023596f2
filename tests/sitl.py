"""Helpers for tests that start real emulator processes and talk to them over UDP loopback."""

from __future__ import annotations

import contextlib
import functools
import math
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from autopilot_sim.ports import api_port, free_port_plan  # noqa: E402
from bench.waiting import wait_until  # noqa: E402,F401 - the tests' one polling helper

REPO = Path(__file__).resolve().parent.parent


@dataclass
class SimProcess:
    proc: subprocess.Popen
    vehicles: int
    api_port_base: int
    gcs_port: int
    log_path: Path

    def api_port(self, k: int) -> int:
        return api_port(k, self.api_port_base)

    def log(self) -> str:
        return self.log_path.read_text() if self.log_path.exists() else ""


@functools.cache
def _flight_kernel_cached() -> None:
    """Compile the emulator's flight kernel into numba's cache here, once per session, if it is
    missing or stale (a fresh clone without `make`, a changed kernel): an emulator process then
    loads it in about a second instead of compiling it inside a test's heartbeat timeout."""
    from autopilot_sim.compiled_plant import warm_up

    warm_up()


@contextlib.contextmanager
def run_sim(tmp_path: Path, vehicles: int = 1, speedup: float = 1.0, extra: list[str] | None = None,
            gcs_port: int | None = None) -> Iterator[SimProcess]:
    """An emulator process; gcs_port overrides where its GCS link sends (e.g. a relay)."""
    _flight_kernel_cached()
    base, gcs = free_port_plan(vehicles)
    gcs = gcs_port or gcs
    log_path = tmp_path / f"sim-{base}.log"
    cmd = [sys.executable, "-m", "autopilot_sim", "--vehicles", str(vehicles), "--speedup", str(speedup),
           "--api-port-base", str(base), "--gcs-port", str(gcs), *(extra or [])]
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    sim = SimProcess(proc, vehicles, base, gcs, log_path)
    try:
        yield sim
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


class Gcs:
    """A minimal pymavlink ground station on the emulator's GCS port, for protocol tests."""

    def __init__(self, port: int, sysid: int = 255, compid: int = 190):
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=sysid,
                                               source_component=compid, dialect="common")
        self.mav = self.conn.mav

    def close(self) -> None:
        self.conn.close()

    def recv(self, types, timeout_s: float = 5.0, sysid: int | None = 1, cond=None, compid: int | None = 1):
        """The next message of `types` from `sysid`'s component `compid` (the autopilot unless
        told; 191 is the payload, None any) matching `cond`, or None at the deadline."""
        types = [types] if isinstance(types, str) else list(types)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            msg = self.conn.recv_match(type=types, blocking=True, timeout=max(0.0, deadline - time.monotonic()))
            if msg is None:
                continue
            if sysid is not None and msg.get_srcSystem() != sysid:
                continue
            if compid is not None and msg.get_srcComponent() != compid:
                continue
            if cond is None or cond(msg):
                return msg
        return None

    def wait_heartbeat(self, sysid: int = 1, timeout_s: float = 15.0):
        hb = self.recv("HEARTBEAT", timeout_s, sysid)
        if hb is None:
            raise TimeoutError(f"no heartbeat from system {sysid}")
        return hb

    # Answers that should come in milliseconds get 10 s: a loaded CI machine can stall a process
    # for a second or more, and a longer wait costs nothing when the answer comes.
    def command(self, sysid: int, command: int, *params: float, timeout_s: float = 10.0):
        p = list(params) + [0.0] * (7 - len(params))
        self.mav.command_long_send(sysid, 1, command, 0, *p)
        return self.recv("COMMAND_ACK", timeout_s, sysid, cond=lambda m: m.command == command)

    def set_param(self, sysid: int, name: str, value: float, int32: bool = False):
        import struct

        from pymavlink.dialects.v20 import common as m

        wire = struct.unpack("<f", struct.pack("<i", int(value)))[0] if int32 else float(value)
        ptype = m.MAV_PARAM_TYPE_INT32 if int32 else m.MAV_PARAM_TYPE_REAL32
        self.mav.param_set_send(sysid, 1, name.encode(), wire, ptype)
        return self.recv("PARAM_VALUE", 10.0, sysid, cond=lambda msg: msg.param_id == name)

    def set_mode(self, sysid: int, main: int, sub: int = 0):
        return self.command(sysid, 176, 1, main, sub)

    def mode(self, sysid: int = 1, timeout_s: float = 10.0) -> tuple[int, int] | None:
        hb = self.recv("HEARTBEAT", timeout_s, sysid)
        return None if hb is None else ((hb.custom_mode >> 16) & 0xFF, (hb.custom_mode >> 24) & 0xFF)

    def arm_and_takeoff(self, sysid: int, alt_m: float, timeout_s: float = 60.0) -> None:
        from pymavlink.dialects.v20 import common as m

        self.set_param(sysid, "MIS_TAKEOFF_ALT", alt_m)
        assert self.command(sysid, 400, 1).result == m.MAV_RESULT_ACCEPTED
        assert self.command(sysid, 22, *([math.nan] * 7)).result == m.MAV_RESULT_ACCEPTED
        pos = self.recv("GLOBAL_POSITION_INT", timeout_s, sysid, cond=lambda g: g.relative_alt > (alt_m - 0.8) * 1000)
        assert pos is not None, "takeoff did not reach altitude"
