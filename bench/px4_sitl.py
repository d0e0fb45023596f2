"""Real PX4 SITL (SIH quadrotors) for the PX4 test tier and `bench fidelity`: start N instances,
their payload processes, and stop them.

PX4 SITL instance k is system k+1; its GCS link sends from UDP 18570+k to 14550 and its
offboard link from 14580+k to 14540+k (fixed by PX4's startup script), so the tier's tests
run one fleet at a time. SIH reads its spawn point from PX4_HOME_LAT/LON/ALT.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pymap3d

from .waiting import wait_until

REPO = Path(__file__).resolve().parent.parent

GCS_PORT = 14550
READY_TEXT = "Ready for takeoff"
ENABLE_HINT = ("the PX4 SITL tier needs a built PX4: set PX4_SITL_BIN to the px4 binary of px4_sitl_default "
               "(PX4-Autopilot/build/px4_sitl_default/bin/px4) and run `make test-px4`")


def px4_binary() -> Path | None:
    raw = os.environ.get("PX4_SITL_BIN")
    return Path(raw) if raw else None


@dataclass
class Px4Instance:
    index: int
    proc: subprocess.Popen
    log_path: Path
    home: tuple[float, float, float]

    @property
    def sysid(self) -> int:
        return self.index + 1

    @property
    def offboard_port(self) -> int:
        """Where PX4 sends its onboard/offboard link (a payload or MAVSDK listens here)."""
        return 14540 + self.index

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""


@dataclass
class Px4Fleet:
    instances: list[Px4Instance]
    payloads: list[subprocess.Popen] = field(default_factory=list)

    @property
    def sysids(self) -> list[int]:
        return [i.sysid for i in self.instances]

    def logs(self) -> str:
        return "\n".join(f"--- px4 {i.index} ---\n{i.log()[-3000:]}" for i in self.instances)


def homes_along_east(origin: tuple[float, float, float], n: int, spacing_m: float) -> list[tuple[float, float, float]]:
    out = []
    for k in range(n):
        lat, lon, alt = pymap3d.ned2geodetic(0.0, k * spacing_m, 0.0, *origin)
        out.append((float(lat), float(lon), float(origin[2])))
    return out


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


@contextlib.contextmanager
def run_px4_fleet(binary: Path, n: int, workdir: Path, origin: tuple[float, float, float],
                  spacing_m: float = 4.0, world: Path | None = None, timeout_s: float = 90.0) -> Iterator[Px4Fleet]:
    """n SIH instances spaced along east from origin, each ready for takeoff; with world, one payload
    process (`uavcluster payload`) beside each, on the instance's offboard link."""
    etc = Path(os.environ.get("PX4_SITL_ETC", binary.parent.parent / "etc"))
    fleet = Px4Fleet([])
    try:
        for k, home in enumerate(homes_along_east(origin, n, spacing_m)):
            inst_dir = workdir / f"px4-{k}"
            inst_dir.mkdir(parents=True, exist_ok=True)
            env = {key: v for key, v in os.environ.items() if key != "CI"}  # PX4's scripts read CI
            env.update(PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim", PX4_HOME_LAT=f"{home[0]:.8f}",
                       PX4_HOME_LON=f"{home[1]:.8f}", PX4_HOME_ALT=f"{home[2]:.2f}")
            log_path = workdir / f"px4-{k}.log"
            with open(log_path, "w") as log:
                proc = subprocess.Popen([str(binary), "-i", str(k), "-d", "-w", str(inst_dir), str(etc)],
                                        cwd=inst_dir, stdout=log, stderr=subprocess.STDOUT, env=env,
                                        stdin=subprocess.DEVNULL)
            fleet.instances.append(Px4Instance(k, proc, log_path, home))
        for inst in fleet.instances:
            def ready(inst=inst):
                if inst.proc.poll() is not None:
                    raise RuntimeError(f"px4 instance {inst.index} exited:\n{inst.log()[-3000:]}")
                return READY_TEXT in inst.log()
            wait_until(ready, timeout_s, 0.2, f"px4 instance {inst.index} ready")
        if world is not None:
            for inst in fleet.instances:
                log = open(workdir / f"payload-{inst.index}.log", "w")  # noqa: SIM115 - the process owns it
                fleet.payloads.append(subprocess.Popen(
                    [sys.executable, "-m", "api.cli", "payload", "--connect", f"udpin:127.0.0.1:{inst.offboard_port}",
                     "--world", str(world), "--sysid", str(inst.sysid)],
                    cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "MAVLINK20": "1"}))
                log.close()
        yield fleet
    finally:
        for p in fleet.payloads:
            _stop(p)
        for inst in fleet.instances:
            _stop(inst.proc)  # waits for the exit, so the next fleet can bind the same UDP ports


class CuttableRelay:
    """A UDP relay from PX4's GCS port (14550) to the service's port, whose link can be cut.

    Each vehicle address gets its own upstream socket, so the service still sees one address per
    vehicle and its replies find their way back. While cut, datagrams are dropped both ways.
    """

    def __init__(self, listen_port: int, service_port: int):
        self.down = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.down.bind(("127.0.0.1", listen_port))
        self.down.settimeout(0.2)
        self.service_addr = ("127.0.0.1", service_port)
        self.ups: dict[tuple, object] = {}
        self.cut_until = 0.0
        self.dropped = 0
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._downstream, daemon=True)]
        self._threads[0].start()

    def cut(self, seconds: float) -> None:
        self.cut_until = time.monotonic() + seconds

    def _is_cut(self) -> bool:
        if time.monotonic() < self.cut_until:
            self.dropped += 1
            return True
        return False

    def _downstream(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.down.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            up = self.ups.get(addr)
            if up is None:
                up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                up.bind(("127.0.0.1", 0))
                up.settimeout(0.2)
                self.ups[addr] = up
                t = threading.Thread(target=self._upstream, args=(up, addr), daemon=True)
                self._threads.append(t)
                t.start()
            if not self._is_cut():
                up.sendto(data, self.service_addr)

    def _upstream(self, up, vehicle_addr: tuple) -> None:
        while not self._stop.is_set():
            try:
                data, _ = up.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            if not self._is_cut():
                self.down.sendto(data, vehicle_addr)

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=2)
        for s in [self.down, *self.ups.values()]:
            s.close()
