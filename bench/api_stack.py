"""A throw-away uav-cluster stack for benchmarks: emulator process + REST service process + SQLite file.

Everything listens on free ports of 127.0.0.1, the database lives in a temporary directory and a
commander token is made for the caller, so a benchmark can run next to `make run` or another
benchmark without either noticing. `local_stack()` stops both processes when its block ends.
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
from dataclasses import dataclass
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


def _tail(path: Path, chars: int = 2000) -> str:
    return path.read_text(errors="replace")[-chars:] if path.exists() else "(no log)"


def _stop(proc: subprocess.Popen, sig: int, timeout_s: float) -> None:
    if proc.poll() is not None:
        return
    proc.send_signal(sig)
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=10)


def _wait_ready(url: str, vehicles: int, procs: dict[str, tuple[subprocess.Popen, Path]], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    last = "no answer"
    while time.monotonic() < deadline:
        for name, (proc, log) in procs.items():
            if proc.poll() is not None:
                raise StackStartError(f"{name} exited with code {proc.returncode}:\n{_tail(log)}")
        try:
            health = httpx.get(f"{url}/healthz", timeout=2.0).json()
            last = f"healthz {health}"
            if health.get("vehicles_ready", 0) >= vehicles:
                return
        except (httpx.HTTPError, ValueError) as exc:
            last = f"{type(exc).__name__}: {exc}"
        time.sleep(0.2)
    raise StackStartError(f"the stack was not ready with {vehicles} vehicles after {timeout_s:.0f} s ({last});"
                          f" service log:\n{_tail(procs['service'][1])}")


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
        env = {**os.environ, "MAVLINK20": "1"}

        base, gcs_port = free_port_plan(vehicles)
        sim_log = workdir / "sim.log"
        sim_cmd = [sys.executable, "-m", "autopilot_sim", "--vehicles", str(vehicles), "--speedup", str(speedup),
                   "--api-port-base", str(base), "--gcs-port", str(gcs_port), "--world", str(world), "--quiet"]
        with open(sim_log, "w") as log:
            sim = subprocess.Popen(sim_cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=env)
        cleanup.callback(_stop, sim, signal.SIGTERM, 10.0)

        port = free_tcp_port()
        service_log = workdir / "service.log"
        service_cmd = [sys.executable, "-m", "api.cli", "serve", "--port", str(port), "--db", db_url,
                       "--connect", f"udpin://127.0.0.1:{gcs_port}", "--time-scale", str(speedup),
                       "--log-level", "warning"]
        with open(service_log, "w") as log:
            service = subprocess.Popen(service_cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env=env)
        # Registered after the emulator's callback, so it runs first: the service stops while its vehicles
        # still answer, as it would in operation.
        cleanup.callback(_stop, service, signal.SIGTERM, 20.0)

        url = f"http://127.0.0.1:{port}"
        _wait_ready(url, vehicles, {"emulator": (sim, sim_log), "service": (service, service_log)}, ready_timeout_s)
        yield LocalStack(url, token, vehicles, speedup, workdir)
