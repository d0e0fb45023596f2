"""The stack and the missions `bench faults` flies: an emulator, a service (killable), optionally
something on the GCS link between them, and three small missions of the demo world (a dust survey,
water sampling, a patrol) with what each run is measured by."""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pymap3d

from autopilot_sim.ports import api_port, free_local_port_plan, free_port_plan

from .api_stack import (
    DEMO_WORLD,
    EmulatorProcess,
    ServiceProcess,
    StackStartError,
    commander_token,
    free_tcp_port,
    free_udp_port,
)
from .bench_api import SURVEY_BOX_NE, DemoWorld

TERMINAL = ("done", "failed", "aborted", "interrupted")
WATER_SITES = (9, 10, 11, 12)
WATER_INDICATORS = ("pH", "DO", "COD", "NH3N", "TP")


@dataclass
class FaultStack:
    """Emulator -> [something on the link] -> service, on free loopback ports, one SQLite file."""

    workdir: Path
    vehicles: int
    speedup: float
    sim: EmulatorProcess
    service: ServiceProcess
    token: str
    world: DemoWorld = field(default_factory=DemoWorld.load)

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.service.url + "/api/v1", timeout=30.0,
                            headers={"Authorization": f"Bearer {self.token}"})

    local_ports: tuple[int, int] = (0, 0)  # the vehicles' own sockets: GCS link base, API link base

    def vehicle_port(self, sysid: int) -> int:
        """Where the vehicle's offboard/API link sends (the port MAVSDK users listen on)."""
        return api_port(sysid - 1, self.sim.api_port_base)

    def vehicle_sockets(self, sysid: int) -> list[int]:
        """The UDP ports the vehicle itself listens on: its GCS link and its API link."""
        return [base + sysid - 1 for base in self.local_ports]

    def restart_service(self, ready_timeout_s: float = 90.0) -> None:
        self.service.start()
        self.service.wait_ready(self.vehicles, ready_timeout_s, {"emulator": self.sim})

    def emulator_crashes(self) -> int:
        return sum(1 for line in self.sim.log().splitlines() if "CRASH" in line)


@contextlib.contextmanager
def fault_stack(workdir: Path, vehicles: int, speedup: float,
                link: Callable[[int], contextlib.AbstractContextManager[int]] | None = None,
                ready_timeout_s: float = 120.0, battery_mah: float = 10000.0) -> Iterator[FaultStack]:
    """`link(service_gcs_port)` (optional) is a context manager yielding the port the emulator should
    send to instead of the service's (a lossy relay)."""
    workdir.mkdir(parents=True, exist_ok=True)
    db_url = f"sqlite:///{workdir / 'uavcluster.db'}"
    token = commander_token(db_url)
    with contextlib.ExitStack() as cleanup:
        base, _ = free_port_plan(vehicles)
        service_gcs = free_udp_port()
        sim_target = cleanup.enter_context(link(service_gcs)) if link is not None else service_gcs
        local = free_local_port_plan(vehicles)
        sim = EmulatorProcess(vehicles, speedup, sim_target, base, workdir / "sim.log", DEMO_WORLD,
                              extra_args=["--local-port-base", f"{local[0]},{local[1]}",
                                          "--param", f"BAT1_CAPACITY={battery_mah:g}"])
        sim.start()
        cleanup.callback(sim.stop)
        service = ServiceProcess(free_tcp_port(), db_url, service_gcs, speedup, workdir / "service.log", vehicles)
        service.start()
        cleanup.callback(service.stop)
        service.wait_ready(vehicles, ready_timeout_s, {"emulator": sim})
        yield FaultStack(workdir, vehicles, speedup, sim, service, token, local_ports=local)


# -- the missions --------------------------------------------------------------------------------------
def mission_body(kind: str, world: DemoWorld, vehicles: int) -> dict:
    if kind == "dust":
        n0, e0, n1, e1 = SURVEY_BOX_NE
        ring = [world.lonlat(n, e) for n, e in ((n0, e0), (n0, e1), (n1, e1), (n1, e0), (n0, e0))]
        return {"type": "dust_monitoring", "name": "faults dust", "vehicles": vehicles, "phase": "before",
                "area": {"type": "Polygon", "coordinates": [ring]}, "altitude_m": 20.0, "speed_mps": 10.0,
                "spacing_m": 20.0}
    if kind == "water":
        sites = {"type": "FeatureCollection", "features": [
            {"type": "Feature", "properties": {"id": s},
             "geometry": {"type": "Point", "coordinates": world.lonlat(*world.sites_ne[s])}} for s in WATER_SITES]}
        return {"type": "water_sampling", "name": "faults water", "vehicles": min(vehicles, len(WATER_SITES)),
                "sites": sites,
                "period": "normal", "watershed": "faults", "altitude_m": 5.0, "speed_mps": 8.0, "hover_s": 2.0}
    if kind == "patrol":
        body = json.loads((DEMO_WORLD.parent.parent.parent / "examples" / "patrol.json").read_text())
        return {**body, "name": "faults patrol", "vehicles": min(vehicles, 3), "laps": 1}
    raise ValueError(f"unknown mission kind {kind!r}")


def fleet_ned(world: DemoWorld, v: dict) -> np.ndarray | None:
    if not all(isinstance(v.get(k), (int, float)) and math.isfinite(v[k]) for k in ("lat_deg", "lon_deg", "alt_m")):
        return None
    n, e, d = pymap3d.geodetic2ned(v["lat_deg"], v["lon_deg"], v["alt_m"], *world.home)
    return np.array([n, e, d])


def min_separation(world: DemoWorld, vehicles: list[dict]) -> float:
    pts = [p for v in vehicles if v.get("in_air") and (p := fleet_ned(world, v)) is not None]
    if len(pts) < 2:
        return math.inf
    a = np.array(pts)
    d = np.linalg.norm(a[:, None] - a[None], axis=2)
    d[np.diag_indices(len(pts))] = np.inf
    return float(d.min())


@dataclass
class MissionRun:
    mission_id: int | None
    status: str
    message: str = ""
    samples: int = 0
    first_setpoint_ms: float | None = None
    min_separation_m: float = math.inf
    wall_s: float = 0.0

    def to_json(self) -> dict:
        return {"status": self.status, "samples": self.samples,
                "first_setpoint_s": None if self.first_setpoint_ms is None else round(self.first_setpoint_ms / 1e3, 3),
                "min_separation_m": None if math.isinf(self.min_separation_m) else round(self.min_separation_m, 2),
                "wall_s": round(self.wall_s, 1), **({"message": self.message} if self.message else {})}


def watch_mission(stack: FaultStack, c: httpx.Client, mission_id: int, timeout_s: float, run: MissionRun,
                  stop_when: Callable[[dict], bool] | None = None) -> dict:
    """Poll the mission (and the fleet, for the separation) until it ends, `stop_when` says so, or the
    deadline; return its last JSON."""
    deadline = time.monotonic() + timeout_s
    m: dict = {}
    while time.monotonic() < deadline:
        try:
            m = c.get(f"/missions/{mission_id}").json()
            run.min_separation_m = min(run.min_separation_m, min_separation(stack.world, c.get("/vehicles").json()))
        except (httpx.HTTPError, ValueError):
            time.sleep(0.5)  # the service is restarting, or busy
            continue
        if m.get("status") in TERMINAL or (stop_when is not None and stop_when(m)):
            return m
        time.sleep(0.2)
    return m


def wait_idle(c: httpx.Client, timeout_s: float = 180.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            vs = c.get("/vehicles").json()
            if all(not v["in_air"] and not v["armed"] and v["mission_id"] is None for v in vs):
                return True
        except (httpx.HTTPError, ValueError, KeyError):
            pass
        time.sleep(0.5)
    return False


def fly(stack: FaultStack, kind: str, timeout_s: float = 600.0) -> MissionRun:
    """Submit one mission, follow it to its end, wait until the fleet is landed and idle again."""
    t0 = time.monotonic()
    with stack.client() as c:
        r = c.post("/missions", json=mission_body(kind, stack.world, stack.vehicles))
        if r.status_code != 201:
            return MissionRun(None, "refused", message=f"{r.status_code} {r.text[:300]}")
        mid = r.json()["id"]
        run = MissionRun(mid, "?")
        m = watch_mission(stack, c, mid, timeout_s, run)
        run.status, run.message = m.get("status", "unknown"), m.get("message", "")
        run.samples, run.first_setpoint_ms = int(m.get("samples", 0)), m.get("first_setpoint_ms")
        run.wall_s = time.monotonic() - t0
        wait_idle(c)
    return run


__all__ = ["FaultStack", "MissionRun", "StackStartError", "fault_stack", "fly", "mission_body", "wait_idle",
           "watch_mission", "min_separation", "WATER_SITES", "WATER_INDICATORS"]
