"""The whole stack for end-to-end tests: an emulator process, a real uvicorn service process and a
real SQLite file, on free ports; tokens made with the `uavcluster officer` command."""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import pymap3d

from .sitl import REPO, SimProcess, run_sim, wait_until

WORLD = REPO / "autopilot_sim" / "worlds" / "demo.json"


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def officer_token(db_url: str, name: str, role: str) -> str:
    out = subprocess.run([sys.executable, "-m", "api.cli", "officer", "add", name, "--role", role, "--db", db_url],
                         cwd=REPO, capture_output=True, text=True, timeout=60, check=True)
    return out.stdout.strip().splitlines()[-1]


@dataclass
class Service:
    port: int
    db_url: str
    gcs_port: int
    time_scale: float
    log_path: Path
    extra_args: list[str] = field(default_factory=list)  # more `uavcluster serve` options
    proc: subprocess.Popen | None = None
    logs: list[str] = field(default_factory=list)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, vehicles: int, timeout_s: float = 60.0) -> None:
        from api.serve import world_obstacle_map

        obstacle_map = self.log_path.with_name("obstacles.geojson")
        obstacle_map.write_text(json.dumps(world_obstacle_map(str(WORLD))))
        cmd = [sys.executable, "-m", "api.cli", "serve", "--port", str(self.port), "--db", self.db_url,
               "--connect", f"udpin://127.0.0.1:{self.gcs_port}", "--time-scale", str(self.time_scale),
               "--map", str(obstacle_map), "--log-level", "info", *self.extra_args]
        log = open(self.log_path, "a")  # noqa: SIM115 - the process owns it until stop()
        self.proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                                     env={**os.environ, "MAVLINK20": "1"})
        log.close()

        def ready():
            if self.proc.poll() is not None:
                raise RuntimeError(f"service exited: {self.log_path.read_text()[-3000:]}")
            try:
                h = httpx.get(f"{self.url}/healthz", timeout=2.0).json()
            except httpx.HTTPError:
                return False
            return h["vehicles_ready"] >= vehicles

        wait_until(ready, timeout_s, 0.2, "service with all vehicles")

    def stop(self, sig: int = signal.SIGTERM) -> None:
        if self.proc is None:
            return
        self.proc.send_signal(sig)
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)
        self.proc = None


@dataclass
class Stack:
    sim: SimProcess
    service: Service
    commander: str
    observer: str
    home: tuple[float, float, float]
    relay: object | None = None  # the link_relay run_stack put between emulator and service

    def client(self, token: str | None = None) -> httpx.Client:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.service.url + "/api/v1", headers=headers, timeout=30.0)

    def lonlat(self, north_m: float, east_m: float) -> list[float]:
        lat, lon, _ = pymap3d.ned2geodetic(north_m, east_m, 0.0, *self.home)
        return [float(lon), float(lat)]

    def polygon(self, north0: float, east0: float, north1: float, east1: float) -> dict:
        ring = [self.lonlat(n, e) for n, e in ((north0, east0), (north0, east1), (north1, east1), (north1, east0),
                                                (north0, east0))]
        return {"type": "Polygon", "coordinates": [ring]}

    def wait_mission(self, client: httpx.Client, mission_id: int, statuses: tuple[str, ...],
                     timeout_s: float) -> dict:
        seen = []

        def reached():
            m = client.get(f"/missions/{mission_id}").json()
            seen.append((m["status"], m["progress"]))
            return m if m["status"] in statuses else None

        try:
            return wait_until(reached, timeout_s, 0.25, f"mission {mission_id} in {statuses}")
        except TimeoutError as exc:
            raise TimeoutError(f"{exc}; last states {seen[-5:]}; log: {self.service.log_path.read_text()[-2000:]}"
                               ) from None

    def wait_idle(self, client: httpx.Client, timeout_s: float = 90.0) -> None:
        """Every vehicle landed and free (the previous mission's RTL finished)."""
        def idle():
            vs = client.get("/vehicles").json()
            return all(not v["in_air"] and not v["armed"] and v["mission_id"] is None for v in vs)
        wait_until(idle, timeout_s, 0.25, "vehicles landed and idle")


def world_home() -> tuple[float, float, float]:
    h = json.loads(WORLD.read_text())["home"]
    return h["lat_deg"], h["lon_deg"], h["alt_m"]


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def run_stack(tmp_path: Path, vehicles: int = 3, speedup: float = 4.0, db_url: str | None = None,
              link_relay: Callable[[int], contextlib.AbstractContextManager] | None = None,
              service_args: list[str] | None = None, ready_timeout_s: float | None = None) -> Iterator[Stack]:
    """link_relay(service_gcs_port): a context manager whose value has `.port`, where the emulator's
    GCS links send instead of the service (e.g. bench.lossy_relay.LossyRelay). service_args: more
    `uavcluster serve` options (a geofence, a range limit). ready_timeout_s: how long the service may
    take to listen with every vehicle ready (default 60 s, 180 s behind a relay)."""
    db_url = db_url or f"sqlite:///{tmp_path / 'uavcluster.db'}"
    commander = officer_token(db_url, "alice", "commander")
    observer = officer_token(db_url, "bob", "observer")
    # The service's formation loop streams offboard setpoints on wall time; PX4's default 1 s loss
    # timeout is 1/speedup s of wall, so a CI stall of the service that short failed the mission.
    # One wall second at any speedup (never less than the default).
    loss_timeout_s = max(1.0, speedup)
    extra = ["--world", str(WORLD), "--param", f"COM_OF_LOSS_T={loss_timeout_s:g}"]
    with contextlib.ExitStack() as running:
        relay = service_gcs_port = None
        if link_relay is not None:
            service_gcs_port = free_udp_port()
            relay = running.enter_context(link_relay(service_gcs_port))
        sim = running.enter_context(run_sim(tmp_path, vehicles, speedup, extra=extra,
                                            gcs_port=None if relay is None else relay.port))
        service = Service(free_tcp_port(), db_url, service_gcs_port or sim.gcs_port, speedup,
                          tmp_path / "service.log", list(service_args or []))
        try:
            service.start(vehicles, timeout_s=ready_timeout_s or (60.0 if relay is None else 180.0))
            yield Stack(sim, service, commander, observer, world_home(), relay)
        finally:
            service.stop()


def png_ok(data: bytes) -> bool:
    return data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000


def geojson_ok(doc: dict) -> bool:
    if doc.get("type") != "FeatureCollection" or not doc.get("features"):
        return False
    for f in doc["features"]:
        g = f["geometry"]
        coords = g["coordinates"]
        if g["type"] == "Point":
            flat = [coords]
        elif g["type"] == "LineString":
            flat = coords
        elif g["type"] == "Polygon":
            flat = [p for ring in coords for p in ring]
        else:
            return False
        if not all(-180 <= lon <= 180 and -90 <= lat <= 90 and math.isfinite(lon) for lon, lat, *_ in flat):
            return False
        if g["type"] == "Polygon" and any(ring[0] != ring[-1] for ring in coords):
            return False
    return True

