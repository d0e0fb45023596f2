"""Bad or costly input over real HTTP: a uvicorn service process, an emulator process (3 vehicles at
4x), a SQLite file, a geofence and a range limit given on the command line.

- a body above the limit is a 413 before it is parsed, declared or chunked;
- a 10,000-vertex polygon is a 422 from its length alone;
- /healthz keeps answering while a large plan is computed (planning runs in a worker process);
- a mission, a formation or a goto that leaves the fence or goes past the range limit is a 422;
- a revoked token stops working, and its telemetry socket closes (4401), whether it was revoked
  by the `uavcluster officer revoke` command (another process) or through the API.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
import time

import httpx
import pymap3d
import pytest

from .sitl import REPO
from .stack import officer_token, run_stack, wait_until, world_home

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(600)]
RANGE_M = 1500.0
# (north, east) m: a 1.2 km square round the homes with a 200 m wide corridor 2.3 km to the north,
# so a mission can be inside the fence and still beyond the range limit
FENCE_NE = [(-600, -600), (-600, 600), (600, 600), (600, 100), (2300, 100), (2300, -100), (600, -100), (600, -600)]


def _lonlat(north: float, east: float) -> list[float]:
    lat, lon, _ = pymap3d.ned2geodetic(north, east, 0.0, *world_home())
    return [float(lon), float(lat)]


def _polygon(north0: float, east0: float, north1: float, east1: float) -> dict:
    ring = [_lonlat(n, e) for n, e in ((north0, east0), (north0, east1), (north1, east1), (north1, east0),
                                        (north0, east0))]
    return {"type": "Polygon", "coordinates": [ring]}


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("limits")
    fence = tmp / "fence.geojson"
    fence.write_text(json.dumps({"type": "Polygon", "coordinates": [[_lonlat(*p) for p in FENCE_NE + FENCE_NE[:1]]]}))
    with run_stack(tmp, vehicles=3, speedup=4.0,
                   service_args=["--geofence", str(fence), "--max-range-m", str(RANGE_M)]) as s:
        yield s


def test_a_body_above_the_limit_is_refused_before_it_is_parsed(stack):
    c = stack.client(stack.commander)
    big = b'{"type": "water_sampling", "vehicles": 1, "sites": {"type": "MultiPoint", "coordinates": [' + \
        b",".join(b"[120.155, 30.274]" for _ in range(120_000)) + b"]}}"
    assert len(big) > 2 * 1024 * 1024
    r = c.post("/missions", content=big, headers={"Content-Type": "application/json"})
    assert r.status_code == 413, r.text
    assert "above the limit of 1048576 bytes" in r.json()["detail"]

    def chunks():  # no Content-Length: the limit counts what arrives
        for k in range(0, len(big), 65536):
            yield big[k:k + 65536]

    r = c.post("/missions", content=chunks(), headers={"Content-Type": "application/json"})
    assert r.status_code == 413, r.text
    assert "above the limit" in r.json()["detail"]
    assert c.get("/missions").json() == []
    assert httpx.get(stack.service.url + "/healthz", timeout=30.0).status_code == 200


def test_a_10000_vertex_polygon_is_refused_by_its_length(stack):
    c = stack.client(stack.commander)
    t = [2 * math.pi * k / 10_000 for k in range(10_000)]
    ring = [_lonlat(200 * math.cos(a), 200 * math.sin(a)) for a in t]
    area = {"type": "Polygon", "coordinates": [ring + ring[:1]]}
    r = c.post("/missions", json={"type": "dust_monitoring", "vehicles": 1, "area": area})
    assert r.status_code == 422, r.text
    assert "10001 vertices, above the limit of 1000" in r.json()["detail"]


def test_healthz_answers_while_a_large_plan_is_computed(stack):
    """A ~1 km^2 survey at 5 m spacing (about 200 survey lines for 3 UAVs) takes seconds to plan; it is
    refused at the end (its lines cross a mapped obstacle), so nothing flies. While it is planned,
    /healthz must keep answering: on the event loop the plan would hold every answer back."""
    c = stack.client(stack.commander)
    body = {"type": "dust_monitoring", "vehicles": 3, "area": _polygon(-495, -495, 495, 495), "spacing_m": 5}
    done: dict = {}

    def submit():
        done["response"] = c.post("/missions", json=body, timeout=300.0)

    worker = threading.Thread(target=submit)
    worker.start()
    answered_meanwhile = 0
    with httpx.Client(base_url=stack.service.url, timeout=60.0) as probe:
        while worker.is_alive():
            r = probe.get("/healthz")
            if worker.is_alive():  # answered while the plan was still being computed
                assert r.status_code == 200
                answered_meanwhile += 1
    worker.join()
    r = done["response"]
    assert r.status_code == 422 and "obstacle" in r.json()["detail"], r.text
    assert answered_meanwhile >= 5, f"/healthz answered only {answered_meanwhile} times during the plan"
    print(f"/healthz answered {answered_meanwhile} times while the plan was computed")


def test_missions_beyond_the_range_limit_or_the_fence_are_refused(stack):
    c = stack.client(stack.commander)
    r = c.post("/missions", json={"type": "dust_monitoring", "vehicles": 1, "area": _polygon(2000, -50, 2100, 50)})
    assert r.status_code == 422, r.text
    assert "range limit" in r.json()["detail"] and "1500 m" in r.json()["detail"]
    r = c.post("/missions", json={"type": "dust_monitoring", "vehicles": 1, "area": _polygon(500, 200, 700, 400)})
    assert r.status_code == 422 and "geofence" in r.json()["detail"], r.text
    assert c.get("/missions").json() == []


def test_formation_and_goto_are_held_to_the_fence_and_the_range_limit(stack):
    c = stack.client(stack.commander)
    r = c.post("/fleet/commands", json={"action": "takeoff", "vehicles": [1, 2], "altitude_m": 8})
    assert all(o["ok"] for o in r.json()["outcomes"].values()), r.text
    wait_until(lambda: all(c.get(f"/vehicles/{s}").json()["relative_alt_m"] > 6 for s in (1, 2)), 60, 0.2,
               "takeoff")
    try:
        # east at 12 m/s for 60 s: 720 m, the fence is 600 m east
        r = c.post("/fleet/commands", json={"action": "formation", "vehicles": [1, 2], "heading_deg": 90,
                                            "speed_mps": 12, "duration_s": 60, "shape": "line"})
        assert r.status_code == 422 and "formation path leaves the geofence" in r.json()["detail"], r.text
        lon, lat = _lonlat(0, 900)
        r = c.post("/fleet/commands", json={"action": "goto", "vehicles": [1, 2], "latitude_deg": lat,
                                            "longitude_deg": lon})
        assert r.status_code == 422 and "goto path leaves the geofence" in r.json()["detail"], r.text
        lon, lat = _lonlat(2000, 0)  # inside the fence's corridor, beyond the range limit
        r = c.post("/fleet/commands", json={"action": "goto", "vehicles": [1, 2], "latitude_deg": lat,
                                            "longitude_deg": lon})
        assert r.status_code == 422 and "range limit" in r.json()["detail"], r.text
        lon, lat = _lonlat(15, 15)
        r = c.post("/fleet/commands", json={"action": "goto", "vehicles": [1, 2], "latitude_deg": lat,
                                            "longitude_deg": lon, "altitude_m": 10})
        assert r.status_code == 200 and all(o["ok"] for o in r.json()["outcomes"].values()), r.text
        audit = c.get("/audit").json()
        assert sum(a["action"] in ("fleet.formation", "fleet.goto") and a["outcome"].startswith("refused")
                   for a in audit) == 3
    finally:
        c.post("/fleet/commands", json={"action": "land", "vehicles": [1, 2]})
        stack.wait_idle(c)


def _revoke_by_command(name: str, db_url: str) -> None:
    subprocess.run([sys.executable, "-m", "api.cli", "officer", "revoke", name, "--db", db_url],
                   cwd=REPO, capture_output=True, text=True, timeout=60, check=True)


def _closed_code(ws, timeout_s: float) -> int | None:
    from websockets.exceptions import ConnectionClosed

    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            ws.recv(timeout=max(0.05, deadline - time.monotonic()))
    except ConnectionClosed as exc:
        return exc.rcvd.code if exc.rcvd is not None else None
    except TimeoutError:
        return None
    return None


@pytest.mark.parametrize("how", ["command", "api"])
def test_a_revoked_token_stops_working_and_its_socket_closes(stack, how):
    from websockets.sync.client import connect

    name = f"carol-{how}"
    token = officer_token(stack.service.db_url, name, "observer")
    own = stack.client(token)
    assert own.get("/vehicles").status_code == 200
    ws_url = stack.service.url.replace("http", "ws") + f"/api/v1/telemetry?token={token}&rate_hz=0.2"
    with connect(ws_url) as ws:
        json.loads(ws.recv(timeout=30))
        if how == "command":
            _revoke_by_command(name, stack.service.db_url)
            t0 = time.monotonic()  # the revocation is in the database from here on
        else:
            t0 = time.monotonic()
            r = stack.client(stack.commander).post(f"/officers/{name}/revoke")
            assert r.status_code == 200, r.text
            # revoked in this process: the very next request is refused
            assert own.get("/vehicles").status_code == 401
        wait_until(lambda: own.get("/vehicles").status_code == 401, 10.0, 0.05, "the revoked token refused")
        refused_after = time.monotonic() - t0
        # at 0.2 Hz the next frame is 5 s away: the socket must close on its own token check, not then
        assert _closed_code(ws, 4.5) == 4401
        closed_after = time.monotonic() - t0
    print(f"{how}: token refused {refused_after:.2f} s, socket closed {closed_after:.2f} s after the revocation")
