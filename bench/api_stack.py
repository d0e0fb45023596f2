"""A throw-away uav-cluster stack for benchmarks: emulator process + REST service process + SQLite file.

Everything listens on free ports of 127.0.0.1, the database lives in a temporary directory and a
commander token is made for the caller, so a benchmark can run next to `make run` or another
benchmark without either noticing. `local_stack()` stops both processes when its block ends.

The two processes are objects of their own (EmulatorProcess, ServiceProcess) so that a benchmark
can also put something between them (a lossy relay on the GCS link) or kill and restart the
service mid-mission (bench faults).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from autopilot_sim.ports import free_port_plan

REPO = Path(__file__).resolve().parent.parent
DEMO_WORLD = REPO / "autopilot_sim" / "worlds" / "demo.json"


class StackStartError(RuntimeError):
    """The emulator or the service did not come up; the message carries the end of its log."""


@dataclass(frozen=True)
class LocalStack:
    url: str  # service base URL, e.g. http://127.0.0.1:PORT (the API is under /api/v1)
    token: str  # a commander's bearer token
    vehicles: int
    speedup: float
    workdir: Path  # logs and the SQLite file


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def commander_token(db_url: str, name: str = "bench") -> str:
    """Create (or renew) a commander in the service's database and return its token."""
    from api.auth import add_officer
    from api.db import make_engine, session_factory

    engine = make_engine(db_url)
    try:
        with session_factory(engine)() as s:
            return add_officer(s, name, "commander")
    finally:
        engine.dispose()


def tail(path: Path, chars: int = 2000) -> str:
    return path.read_text(errors="replace")[-chars:] if path.exists() else "(no log)"


def stop_process(proc: subprocess.Popen, sig: int, timeout_s: float) -> None:
    if proc.poll() is not None:
        return
    proc.send_signal(sig)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


def _env() -> dict[str, str]:
    return {**os.environ, "MAVLINK20": "1"}


@dataclass
class EmulatorProcess:
    """`python -m autopilot_sim`: `vehicles` quadrotors whose GCS links send to UDP `gcs_port`."""

    vehicles: int
    speedup: float
    gcs_port: int
    api_port_base: int
    log_path: Path
    world: Path = DEMO_WORLD
    extra_args: list[str] = field(default_factory=list)
    proc: subprocess.Popen | None = None

    def start(self) -> None:
        cmd = [sys.executable, "-m", "autopilot_sim", "--vehicles", str(self.vehicles), "--speedup",
               str(self.speedup), "--api-port-base", str(self.api_port_base), "--gcs-port", str(self.gcs_port),
               "--world", str(self.world), "--quiet", *self.extra_args]
        with open(self.log_path, "a") as log:
            self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=_env())

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def log(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def stop(self) -> None:
        if self.proc is not None:
            stop_process(self.proc, signal.SIGTERM, 10.0)


@dataclass
class ServiceProcess:
    """`uavcluster serve` listening for its vehicles on UDP `gcs_port`; restartable on the same database."""

    port: int
    db_url: str
    gcs_port: int
    time_scale: float
    log_path: Path
    vehicles: int | None = None  # admit exactly system ids 1..vehicles (--allow-vehicles), as `up` does
    extra_args: list[str] = field(default_factory=list)
    proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self) -> None:
        cmd = [sys.executable, "-m", "api.cli", "serve", "--port", str(self.port), "--db", self.db_url,
               "--connect", f"udpin://127.0.0.1:{self.gcs_port}", "--time-scale", str(self.time_scale),
               "--log-level", "warning", *self.extra_args]
        if self.vehicles is not None:
            cmd += ["--allow-vehicles", f"1-{self.vehicles}"]
        with open(self.log_path, "a") as log:
            self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=_env())

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.proc is not None:
            stop_process(self.proc, sig, 20.0)
            self.proc = None

    def kill(self) -> None:
        """SIGKILL: no shutdown handler runs, as in a power cut or an OOM kill."""
        if self.proc is not None:
            self.proc.kill()
            self.proc.wait(timeout=10)
            self.proc = None

    def wait_ready(self, vehicles: int, timeout_s: float, others: dict[str, EmulatorProcess] | None = None) -> None:
        deadline = time.monotonic() + timeout_s
        last = "no answer"
        while time.monotonic() < deadline:
            if not self.alive():
                raise StackStartError(f"the service exited:\n{tail(self.log_path)}")
            for name, other in (others or {}).items():
                if not other.alive():
                    raise StackStartError(f"{name} exited:\n{tail(other.log_path)}")
            try:
                health = httpx.get(f"{self.url}/healthz", timeout=2.0).json()
                last = f"healthz {health}"
                if health.get("vehicles_ready", 0) >= vehicles:
                    return
            except (httpx.HTTPError, ValueError) as exc:
                last = f"{type(exc).__name__}: {exc}"
            time.sleep(0.2)
        raise StackStartError(f"the stack was not ready with {vehicles} vehicles after {timeout_s:.0f} s ({last});"
                              f" service log:\n{tail(self.log_path)}")


@contextlib.contextmanager
def local_stack(vehicles: int = 5, speedup: float = 4.0, world: Path = DEMO_WORLD, workdir: Path | None = None,
                ready_timeout_s: float = 90.0) -> Iterator[LocalStack]:
    """Start an emulator with `vehicles` quadrotors at `speedup` and a service for it; yield when every
    vehicle is ready (healthy, home known); stop both afterwards."""
    with contextlib.ExitStack() as cleanup:
        if workdir is None:
            workdir = Path(cleanup.enter_context(tempfile.TemporaryDirectory(prefix="uavc-bench-")))
        db_url = f"sqlite:///{workdir / 'uavcluster.db'}"
        token = commander_token(db_url)
        base, gcs_port = free_port_plan(vehicles)
        sim = EmulatorProcess(vehicles, speedup, gcs_port, base, workdir / "sim.log", world)
        sim.start()
        cleanup.callback(sim.stop)
        service = ServiceProcess(free_tcp_port(), db_url, gcs_port, speedup, workdir / "service.log", vehicles)
        service.start()
        # Registered after the emulator's callback, so it runs first: the service stops while its vehicles
        # still answer, as it would in operation.
        cleanup.callback(service.stop)
        service.wait_ready(vehicles, ready_timeout_s, {"emulator": sim})
        yield LocalStack(service.url, token, vehicles, speedup, workdir)
