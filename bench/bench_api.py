"""`uavcluster bench api`: reads and mission submissions against the REST service.

Load model: open loop. Read i is due at t0 + i/rps whatever happened to the reads before it, and
its latency is measured from that due time to the end of the response. --clients readers, each
on its own keep-alive connection, take due reads from one queue; when the service cannot keep up
and all readers are busy, due reads wait, and the wait shows up in the latency instead of
silently lowering the offered rate (no coordinated omission). Reads are a fixed mix of GET
/api/v1/vehicles, /vehicles/{id}, /missions, /missions/{id} and /healthz, sent by default with a
minimal keep-alive HTTP/1.1 client (--client lean), or with async httpx (--client httpx); httpx
costs ~1 ms of CPU per request, which on a 2-core machine is a large share of the cores the
service is being measured on.

During the run --submissions small missions are POSTed, spread evenly over the run, each on its
own idle vehicle: water sampling of one demo-world site near home (sites 9-12), then PM2.5
surveys just south of home (north -90..0 m, east 0..60 m, clear of the obstacles at north 150 and
180 m), each a few metres above the previous one so that their transit layers differ. Each one
is polled until the service has set `first_setpoint_ms` (submission to every vehicle accepted
its mission, measured by the service). The missions are left to finish on their own.

Without --url the benchmark starts its own stack (bench.api_stack) and stops it afterwards.
Prints one JSON object last: {requests, errors, rps, p50_ms, p99_ms, submit_to_first_setpoint_ms,
submit_to_first_setpoint_ms_all, submissions, target_rps, seconds, ...}. `errors` counts non-2xx
answers and transport errors of reads, submissions and polls, and submissions that never flew.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import sys
from collections import Counter
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import numpy as np
import pymap3d

from .api_stack import DEMO_WORLD, StackStartError, local_stack

# (kind, weight): what a dashboard polling the fleet and its missions asks for.
READ_MIX = (("vehicles", 0.30), ("vehicle", 0.30), ("missions", 0.15), ("mission", 0.15), ("healthz", 0.10))
WATER_SITES_NEAR_HOME = (9, 10, 11, 12)
SURVEY_BOX_NE = (-90.0, 0.0, 0.0, 60.0)  # north0, east0, north1, east1 in metres from home
POLL_PERIOD_S = 0.1
FLYING_TIMEOUT_S = 60.0  # a submission not flying by then counts as an error
REQUEST_TIMEOUT_S = 10.0
MAX_SUBMISSIONS = 20  # keeps the stacked mission altitudes under the 120 m ceiling
GOALS = {"errors": 0, "p99_ms": 50.0, "submit_to_first_setpoint_ms": 1000.0}


class BenchArgumentError(ValueError):
    """A benchmark option or the stack it points at cannot give a meaningful run."""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--url", default=None, help="a running service, e.g. http://127.0.0.1:8000 (default: start one)")
    p.add_argument("--token", default=os.environ.get("UAVCLUSTER_TOKEN"),
                   help="commander token for --url (default $UAVCLUSTER_TOKEN)")
    p.add_argument("--vehicles", type=int, default=5, help="vehicles of the stack started without --url")
    p.add_argument("--speedup", type=float, default=4.0, help="emulator speed-up of the stack started without --url")
    p.add_argument("--rps", type=float, default=200.0, help="offered read rate, requests per second")
    p.add_argument("--seconds", type=float, default=20.0, help="length of the load")
    p.add_argument("--clients", type=int, default=32, help="concurrent HTTP connections")
    p.add_argument("--submissions", type=int, default=5, help="missions POSTed during the run")
    p.add_argument("--client", choices=("httpx", "lean"), default="lean",
                   help="HTTP client of the reads: httpx (async), or lean (a minimal keep-alive HTTP/1.1 client "
                        "that keeps the client's own CPU off a small machine; submissions always use httpx)")
    p.add_argument("--seed", type=int, default=0, help="seed of the read mix")
    p.add_argument("--json", action="store_true", help="only the JSON line on stdout")


def _check(args: argparse.Namespace) -> None:
    if not args.rps > 0:
        raise BenchArgumentError(f"--rps must be positive, not {args.rps}")
    if not 0 < args.seconds <= 3600:
        raise BenchArgumentError(f"--seconds must be in (0, 3600], not {args.seconds}")
    if args.clients < 1:
        raise BenchArgumentError(f"--clients must be at least 1, not {args.clients}")
    if not 0 <= args.submissions <= MAX_SUBMISSIONS:
        raise BenchArgumentError(f"--submissions must be between 0 and {MAX_SUBMISSIONS}, not {args.submissions}")
    if args.url is None:
        if not 1 <= args.vehicles <= 250:
            raise BenchArgumentError(f"--vehicles must be between 1 and 250, not {args.vehicles}")
        if args.submissions > args.vehicles:
            raise BenchArgumentError(f"--submissions {args.submissions} needs as many vehicles; "
                                     f"--vehicles is {args.vehicles}")
        if not args.speedup > 0:
            raise BenchArgumentError(f"--speedup must be positive, not {args.speedup}")
    elif not args.token:
        raise BenchArgumentError("--url needs --token (or $UAVCLUSTER_TOKEN): a commander's bearer token")


# -- mission bodies ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class DemoWorld:
    home: tuple[float, float, float]  # lat, lon, alt of the fleet frame origin
    sites_ne: dict[int, tuple[float, float]]

    @classmethod
    def load(cls, path: Path = DEMO_WORLD) -> DemoWorld:
        data = json.loads(path.read_text())
        h = data["home"]
        return cls((h["lat_deg"], h["lon_deg"], h["alt_m"]),
                   {int(w["id"]): (float(w["north_m"]), float(w["east_m"])) for w in data["water_sites"]})

    def lonlat(self, north_m: float, east_m: float) -> list[float]:
        lat, lon, _ = pymap3d.ned2geodetic(north_m, east_m, 0.0, *self.home)
        return [round(float(lon), 8), round(float(lat), 8)]


def mission_body(k: int, sysid: int, world: DemoWorld) -> dict:
    """The k-th submission, flown by `sysid`: water sampling at sites 9-12, then PM2.5 surveys south of home.

    Altitudes step by 4 m per submission (the planner's layer spacing), so concurrent single-vehicle
    missions never share a transit layer."""
    if k < len(WATER_SITES_NEAR_HOME):
        site = WATER_SITES_NEAR_HOME[k]
        sites = {"type": "FeatureCollection", "features": [
            {"type": "Feature", "properties": {"id": site},
             "geometry": {"type": "Point", "coordinates": world.lonlat(*world.sites_ne[site])}}]}
        return {"type": "water_sampling", "name": f"bench water site {site}", "vehicles": [sysid], "sites": sites,
                "period": "normal", "watershed": "bench", "altitude_m": 5.0 + 4.0 * k, "speed_mps": 8.0,
                "hover_s": 2.0}
    n0, e0, n1, e1 = SURVEY_BOX_NE
    ring = [world.lonlat(n, e) for n, e in ((n0, e0), (n0, e1), (n1, e1), (n1, e0), (n0, e0))]
    return {"type": "dust_monitoring", "name": f"bench survey {k}", "vehicles": [sysid],
            "area": {"type": "Polygon", "coordinates": [ring]}, "phase": "before",
            "altitude_m": 20.0 + 4.0 * (k - len(WATER_SITES_NEAR_HOME)), "speed_mps": 10.0, "spacing_m": 20.0}


# -- the load ---------------------------------------------------------------------------------------
@dataclass
class Tally:
    read_ms: list[float] = field(default_factory=list)
    read_ms_by_kind: dict[str, list[float]] = field(default_factory=dict)
    reads_done_at: list[float] = field(default_factory=list)
    requests: int = 0
    polls: int = 0
    errors: int = 0
    error_kinds: Counter = field(default_factory=Counter)
    first_setpoint_ms: list[float | None] = field(default_factory=list)
    submit_http_ms: list[float] = field(default_factory=list)  # POST due -> 201 answer, officer's view
    flying_seen_ms: list[float] = field(default_factory=list)  # POST due -> first poll showing it flying

    def error(self, what: str) -> None:
        self.errors += 1
        self.error_kinds[what] += 1


ReadFn = Callable[[str], Awaitable[int]]  # GET path -> HTTP status


class LeanHttpError(Exception):
    """The lean client's connection broke or the answer was not HTTP/1.1 it understands."""


class LeanConnection:
    """One keep-alive HTTP/1.1 connection that only sends GETs with fixed headers (`--client lean`).

    httpx spends about a millisecond of CPU per request; on a small machine where the client shares
    the cores with the service and the emulator, that is load on the system under test. This client
    costs a few tens of microseconds, so what is measured is the service."""

    def __init__(self, url: str, headers: dict[str, str]):
        parts = urlsplit(url)
        if parts.scheme != "http" or not parts.hostname:
            raise BenchArgumentError(f"--client lean speaks plain http:// only, not {url!r}")
        self.host, self.port = parts.hostname, parts.port or 80
        fixed = {"Host": parts.netloc, "Accept": "application/json", **headers}
        self.headers = "".join(f"{k}: {v}\r\n" for k, v in fixed.items())
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def get(self, path: str) -> int:
        try:
            if self.writer is None:
                self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
            self.writer.write(f"GET {path} HTTP/1.1\r\n{self.headers}\r\n".encode())
            head = await self.reader.readuntil(b"\r\n\r\n")
            status_line, *header_lines = head.decode("latin-1").split("\r\n")
            status = int(status_line.split(" ", 2)[1])
            fields = {k.strip().lower(): v.strip().lower() for k, _, v in (h.partition(":") for h in header_lines if h)}
            if fields.get("transfer-encoding") == "chunked":
                while size := int((await self.reader.readuntil(b"\r\n")).split(b";")[0], 16):
                    await self.reader.readexactly(size + 2)
                await self.reader.readuntil(b"\r\n")
            else:
                await self.reader.readexactly(int(fields.get("content-length", "0")))
            if fields.get("connection") == "close":
                self.close()
            return status
        except (OSError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, ValueError, IndexError) as exc:
            self.close()
            raise LeanHttpError(f"{type(exc).__name__}: {exc}") from exc

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
        self.reader = self.writer = None


class Load:
    """One run's bookkeeping: the read mix, the officer's submissions (on its own connection) and the tally."""

    def __init__(self, officer: httpx.AsyncClient, vehicle_ids: list[int], mission_ids: list[int], seed: int):
        self.officer = officer
        self.vehicle_ids = vehicle_ids
        self.mission_ids = mission_ids  # grows as submissions are accepted
        self.rng = random.Random(seed)
        self.tally = Tally()
        self.loop = asyncio.get_running_loop()

    def _read_path(self) -> tuple[str, str]:
        kind = self.rng.choices([k for k, _ in READ_MIX], weights=[w for _, w in READ_MIX])[0]
        if kind == "mission" and not self.mission_ids:
            kind = "missions"  # nothing to fetch yet
        path = {"vehicles": "/api/v1/vehicles", "missions": "/api/v1/missions", "healthz": "/healthz",
                "vehicle": f"/api/v1/vehicles/{self.rng.choice(self.vehicle_ids)}",
                "mission": f"/api/v1/missions/{self.rng.choice(self.mission_ids) if self.mission_ids else 0}"}[kind]
        return kind, path

    async def _get(self, client: httpx.AsyncClient, path: str, what: str) -> httpx.Response | None:
        self.tally.requests += 1
        try:
            r = await client.get(path)
        except httpx.HTTPError as exc:
            self.tally.error(f"{what}: {type(exc).__name__}")
            return None
        if not r.is_success:
            self.tally.error(f"{what}: HTTP {r.status_code}")
        return r

    async def reader(self, get: ReadFn, due_times: asyncio.Queue, progress) -> None:
        """One client: takes the next due read, sends it, and records its latency from the due time.

        A fixed set of readers instead of one task per request: while all of them are busy, due reads
        wait in the queue (and that wait is counted), and httpx's pool never holds a backlog."""
        while (due := await due_times.get()) is not None:
            kind, path = self._read_path()
            self.tally.requests += 1
            try:
                status = await get(path)
                if not 200 <= status < 300:
                    self.tally.error(f"{kind}: HTTP {status}")
            except (httpx.HTTPError, LeanHttpError) as exc:
                self.tally.error(f"{kind}: {type(exc).__name__}")
            now = self.loop.time()
            ms = (now - due) * 1e3
            self.tally.read_ms.append(ms)
            self.tally.read_ms_by_kind.setdefault(kind, []).append(ms)
            self.tally.reads_done_at.append(now)
            progress.update(1)

    async def submit(self, body: dict, at: float) -> None:
        await asyncio.sleep(max(0.0, at - self.loop.time()))
        self.tally.requests += 1
        try:
            r = await self.officer.post("/api/v1/missions", json=body)
        except httpx.HTTPError as exc:
            self.tally.error(f"submit: {type(exc).__name__}")
            self.tally.first_setpoint_ms.append(None)
            return
        self.tally.submit_http_ms.append(round((self.loop.time() - at) * 1e3, 1))
        if r.status_code != 201:
            self.tally.error(f"submit: HTTP {r.status_code} {r.text[:200]}")
            self.tally.first_setpoint_ms.append(None)
            return
        mission_id = int(r.json()["id"])
        self.mission_ids.append(mission_id)
        self.tally.first_setpoint_ms.append(await self._first_setpoint(mission_id, at))

    async def _first_setpoint(self, mission_id: int, submitted_at: float) -> float | None:
        deadline = self.loop.time() + FLYING_TIMEOUT_S
        while self.loop.time() < deadline:
            self.tally.polls += 1
            r = await self._get(self.officer, f"/api/v1/missions/{mission_id}", "poll")
            if r is not None and r.is_success:
                m = r.json()
                if m.get("first_setpoint_ms") is not None:
                    self.tally.flying_seen_ms.append(round((self.loop.time() - submitted_at) * 1e3, 1))
                    return float(m["first_setpoint_ms"])
                if m.get("status") in ("failed", "aborted", "interrupted"):
                    self.tally.error(f"submit: mission {m['status']} before flying: {m.get('message')}")
                    return None
            await asyncio.sleep(POLL_PERIOD_S)
        self.tally.error(f"submit: mission {mission_id} not flying after {FLYING_TIMEOUT_S:.0f} s")
        return None


async def _fleet(client: httpx.AsyncClient) -> tuple[list[int], list[int], list[int]]:
    """(vehicle ids, idle vehicle ids, existing mission ids) of the stack, checking the token on the way."""
    r = await client.get("/api/v1/vehicles")
    if r.status_code in (401, 403):
        raise BenchArgumentError(f"the service refused the token: HTTP {r.status_code} {r.json().get('detail')}")
    r.raise_for_status()
    vehicles = sorted(r.json(), key=lambda v: v["sysid"])
    idle = [v["sysid"] for v in vehicles if v.get("mission_id") is None and not v.get("in_air") and
            not v.get("armed") and v.get("last_heard_age_s", 99.0) < 3.0]
    missions = await client.get("/api/v1/missions", params={"limit": 50})
    missions.raise_for_status()
    return [v["sysid"] for v in vehicles], idle, [m["id"] for m in missions.json()]


async def measure(url: str, token: str, rps: float, seconds: float, clients: int, submissions: int,
                  seed: int = 0, show_progress: bool | None = None, client: str = "httpx") -> dict:
    from tqdm import tqdm

    headers = {"Authorization": f"Bearer {token}"}
    timeout = httpx.Timeout(REQUEST_TIMEOUT_S)
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with (httpx.AsyncClient(base_url=url, headers=headers, limits=limits, timeout=timeout) as readers,
                httpx.AsyncClient(base_url=url, headers=headers, timeout=timeout) as officer):
        try:
            vehicle_ids, idle, mission_ids = await _fleet(officer)
        except httpx.HTTPError as exc:
            raise BenchArgumentError(f"cannot reach the service at {url}: {exc}") from exc
        if not vehicle_ids:
            raise BenchArgumentError(f"the service at {url} knows no vehicle")
        if submissions > len(idle):
            raise BenchArgumentError(f"--submissions {submissions} needs as many idle vehicles on the ground; "
                                     f"the stack has {len(idle)} (idle: {idle or 'none'})")
        lean = [LeanConnection(url, headers) for _ in range(clients)] if client == "lean" else []
        if lean:
            getters: list[ReadFn] = [c.get for c in lean]
        else:
            async def httpx_get(path: str) -> int:
                return (await readers.get(path)).status_code

            getters = [httpx_get] * clients
        # Open every connection before the clock starts: connection set-up is not what is measured.
        await asyncio.gather(*(get("/healthz") for get in getters))

        world = DemoWorld.load()
        load = Load(officer, vehicle_ids, mission_ids, seed)
        loop = asyncio.get_running_loop()
        n_reads = max(1, round(rps * seconds))
        t0 = loop.time() + 0.05
        submitting = [asyncio.create_task(load.submit(mission_body(k, idle[k], world),
                                                      t0 + (k + 0.5) * seconds / submissions))
                      for k in range(submissions)]
        due_times: asyncio.Queue = asyncio.Queue()
        # disable=None: tqdm draws only when stderr is a terminal.
        disable = None if show_progress is None else not show_progress
        try:
            with tqdm(total=n_reads, desc="bench api", unit="req", file=sys.stderr, disable=disable,
                      leave=False) as progress:
                reading = [asyncio.create_task(load.reader(get, due_times, progress)) for get in getters]
                for i in range(n_reads):
                    due = t0 + i / rps
                    delay = due - loop.time()
                    if delay > 0:
                        await asyncio.sleep(delay)
                    due_times.put_nowait(due)
                for _ in reading:
                    due_times.put_nowait(None)
                await asyncio.gather(*reading, *submitting)
        finally:
            for c in lean:
                c.close()
    out = summary(load.tally, t0, rps, seconds, submissions, clients)
    out["client"] = client
    return out


def summary(t: Tally, t0: float, rps: float, seconds: float, submissions: int, clients: int) -> dict:
    ms = np.asarray(t.read_ms)
    measured = [x for x in t.first_setpoint_ms if x is not None]
    elapsed = max(t.reads_done_at) - t0 if t.reads_done_at else float("nan")
    out = {
        "requests": t.requests,
        "errors": t.errors,
        "rps": round(len(t.read_ms) / elapsed, 1),
        "p50_ms": round(float(np.percentile(ms, 50)), 2),
        "p99_ms": round(float(np.percentile(ms, 99)), 2),
        "submit_to_first_setpoint_ms": max(measured) if measured else None,
        "submit_to_first_setpoint_ms_all": t.first_setpoint_ms,
        "submissions": submissions,
        "target_rps": rps,
        "seconds": seconds,
        "reads": len(t.read_ms),
        "polls": t.polls,
        "clients": clients,
        "max_ms": round(float(ms.max()), 2),
        "p99_ms_by_endpoint": {k: round(float(np.percentile(v, 99)), 2) for k, v in sorted(t.read_ms_by_kind.items())},
        "submit_http_ms_all": t.submit_http_ms,
        "submit_to_flying_seen_ms_all": t.flying_seen_ms,
        "error_kinds": dict(t.error_kinds.most_common(5)),
    }
    setpoint = out["submit_to_first_setpoint_ms"]
    out["goals_met"] = {
        "errors": t.errors <= GOALS["errors"],
        "p99_ms": out["p99_ms"] <= GOALS["p99_ms"],
        "submit_to_first_setpoint_ms": (setpoint is not None and setpoint <= GOALS["submit_to_first_setpoint_ms"]
                                        if submissions else None),
    }
    return out


def run(args: argparse.Namespace) -> int:
    try:
        _check(args)
        if args.url is not None:
            url = args.url.rstrip("/").removesuffix("/api/v1")
            result = asyncio.run(measure(url, args.token, args.rps, args.seconds, args.clients, args.submissions,
                                         args.seed, client=args.client))
        else:
            if not args.json:
                print(f"starting a stack: {args.vehicles} vehicles at {args.speedup:g}x ...", file=sys.stderr,
                      flush=True)
            with local_stack(args.vehicles, args.speedup) as stack:
                result = asyncio.run(measure(stack.url, stack.token, args.rps, args.seconds, args.clients,
                                             args.submissions, args.seed, client=args.client))
            result.update(vehicles=args.vehicles, speedup=args.speedup)
    except (BenchArgumentError, StackStartError) as exc:
        print(f"bench api: {exc}", file=sys.stderr)
        return 2
    if not args.json:
        goals = ", ".join(f"{k} {'met' if v else 'MISSED'}" for k, v in result["goals_met"].items() if v is not None)
        print(f"{result['requests']} requests, {result['errors']} errors, {result['rps']} req/s reads, "
              f"p50 {result['p50_ms']} ms, p99 {result['p99_ms']} ms, first setpoint "
              f"{result['submit_to_first_setpoint_ms']} ms ({goals})", file=sys.stderr)
    print(json.dumps(result))
    return 0
