"""The officer's web console in a real browser (headless Debian Chromium driven by Playwright)
against a real stack: an emulator process, a uvicorn service process, a SQLite file.

One stack and one browser serve the module (3 simulated quadrotors at 4x); tests run in file order
and each leaves the fleet landed and idle. Without chromium or playwright the module skips and says
how to enable it (bench/browser.py). UAVC_CONSOLE_SCREENSHOTS=DIR saves the screenshots the README
shows (docs/console-*.png) while the tests run.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import httpx
import pymap3d
import pytest

from bench import browser

from .stack import officer_token, run_stack, wait_until, world_home

pytestmark = [pytest.mark.sitl, pytest.mark.timeout(400)]
if browser.missing():
    pytest.skip(browser.missing(), allow_module_level=True)

SCREENSHOTS = os.environ.get("UAVC_CONSOLE_SCREENSHOTS")
# `serve --tiles`: a path on the service itself, so the test needs no tile server and the page still
# makes no request outside the service's origin
TILES = "/static/vendor/leaflet/images/layers.png?z={z}&x={x}&y={y}"


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("console")
    lat, lon, _ = world_home()
    fence = workdir / "fence.geojson"  # 1.2 km square around home: the console draws it
    ring = [[lon + dx / (111320 * math.cos(math.radians(lat))), lat + dy / 111320]
            for dx, dy in ((-600, -600), (600, -600), (600, 600), (-600, 600), (-600, -600))]
    fence.write_text(json.dumps({"type": "Polygon", "coordinates": [ring]}))
    with run_stack(workdir, vehicles=3, speedup=4.0,
                   service_args=["--tiles", TILES, "--geofence", str(fence)],
                   # the service itself took 65-80 s to listen on this 2-core host under other sessions' load
                   ready_timeout_s=150.0) as s:
        yield s


@pytest.fixture(scope="module")
def context():
    with browser.chromium() as ctx:
        yield ctx


@pytest.fixture
def page(context, stack):
    """A fresh tab; every request it makes and every script error it raises are recorded."""
    tab = context.new_page()
    tab.requests, tab.errors = [], []
    tab.on("request", lambda r: tab.requests.append(r.url))
    tab.on("pageerror", lambda e: tab.errors.append(str(e)))
    yield tab
    errors = tab.errors
    tab.close()
    assert not errors, errors


def _login(page, stack, token: str) -> None:
    page.goto(stack.service.url + "/")
    page.fill("#login-token", token)
    page.click("#login-submit")
    page.wait_for_function("window.uavcConsole.ready && window.uavcConsole.stats.framesDrawn >= 2", timeout=20000)


def _shot(page, name: str) -> None:
    if SCREENSHOTS:  # without the test's stand-in tiles: the README shows the offline base map
        Path(SCREENSHOTS).mkdir(parents=True, exist_ok=True)
        page.evaluate("() => document.querySelector('.leaflet-tile-pane').style.visibility = 'hidden'")
        page.screenshot(path=str(Path(SCREENSHOTS) / f"console-{name}.png"))
        page.evaluate("() => document.querySelector('.leaflet-tile-pane').style.visibility = ''")


def _click_map(page, lonlat: list[float]) -> None:
    """A real mouse click where the map shows this lon/lat."""
    x, y = page.evaluate("([lat, lon]) => { const p = window.uavcConsole.view.map.latLngToContainerPoint([lat, lon]);"
                         " return [p.x, p.y]; }", [lonlat[1], lonlat[0]])
    box = page.locator("#map").bounding_box()
    assert 0 < x < box["width"] and 0 < y < box["height"], (x, y, box)
    page.mouse.click(box["x"] + x, box["y"] + y)


def _marker_positions(page) -> dict[int, list[float]]:
    return {int(k): v for k, v in page.evaluate(
        "() => Object.fromEntries([...window.uavcConsole.fleet.vehicles].map("
        "([id, e]) => [id, [e.marker.getLatLng().lat, e.marker.getLatLng().lng]]))").items()}


def test_console_is_served_from_the_service_with_no_outside_request(stack, page):
    assert httpx.get(stack.service.url + "/ui", follow_redirects=False, timeout=30).headers["location"] == "/"
    lib = httpx.get(stack.service.url + "/static/vendor/leaflet/leaflet.js", timeout=30)
    assert lib.status_code == 200 and "Leaflet" in lib.text[:400]
    page.goto(stack.service.url + "/")
    page.fill("#login-token", "uavc_not-a-token")
    page.click("#login-submit")
    page.wait_for_function("document.querySelector('#login-error').textContent.length > 0")
    assert "refused" in page.inner_text("#login-error")
    _login(page, stack, stack.commander)
    assert page.inner_text("#officer") == "alice (commander)"
    assert page.locator(".vrow").count() == 3
    # the base map comes from the service: the demo world's obstacles (Leaflet circles) and the geofence
    known = page.evaluate("() => window.uavcConsole.view.layers.known.getLayers().map(l => l.getLayers().length)")
    assert len(known) == 2 and known[0] >= 1 and known[1] == 1, known
    # and `serve --tiles` adds its XYZ layer
    page.wait_for_function("performance.getEntriesByType('resource').some(e => e.name.includes('layers.png?z='))")
    outside = [u for u in page.requests if not u.startswith((stack.service.url, "data:", "blob:"))]
    assert not outside, outside
    _shot(page, "fleet")


def test_observer_sees_everything_and_commands_nothing(stack, page):
    _login(page, stack, stack.observer)
    assert page.inner_text("#officer") == "bob (observer)"
    assert page.locator(".vrow").count() == 3
    for selector in ("#rtl-all", "#mission-form", "[data-tab=audit]"):
        assert not page.locator(selector).is_visible(), selector
    assert page.locator(".vrow input[type=checkbox]").first.is_disabled()
    # the page hides the commands; the API refuses them all the same
    status = page.evaluate("""async () => (await fetch('/api/v1/fleet/commands', {method: 'POST',
        headers: {'Authorization': 'Bearer ' + sessionStorage.getItem('uavc.token'),
                  'Content-Type': 'application/json'},
        body: JSON.stringify({action: 'rtl', vehicles: [1]})})).status""")
    assert status == 403


def test_an_alert_appears_as_a_toast_and_in_the_log(stack, page):
    from pymavlink import mavutil

    _login(page, stack, stack.observer)
    # a system outside the allow-list (1-5) speaking on the GCS port: the service drops it and alerts
    rogue = mavutil.mavlink_connection(f"udpout:127.0.0.1:{stack.service.gcs_port}", source_system=42)
    try:
        for _ in range(3):
            rogue.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_QUADROTOR, mavutil.mavlink.MAV_AUTOPILOT_PX4, 0, 0, 0)
        page.wait_for_selector(".toast", timeout=15000)
    finally:
        rogue.close()
    toast = page.inner_text(".toast")
    assert toast.startswith("mavlink_not_allowed (vehicle 42): system 42 sent HEARTBEAT"), toast
    page.click("[data-tab=alerts]")
    assert "system 42" in page.inner_text("#alert-log li")
    assert page.inner_text("#alert-count") == "(1)"


def test_a_token_revoked_while_the_console_is_open_logs_it_out(stack, page):
    token = officer_token(stack.service.db_url, "carol", "observer")
    _login(page, stack, token)
    r = stack.client(stack.commander).post("/officers/carol/revoke")
    assert r.status_code == 200, r.text
    page.wait_for_selector("#login-form", state="visible", timeout=15000)
    assert "token refused" in page.inner_text("#login-error"), page.inner_text("#login-error")
    assert page.evaluate("() => sessionStorage.getItem('uavc.token')") is None


def test_dust_survey_drawn_on_the_map_flies_and_shows_its_heat_map(stack, page):
    _login(page, stack, stack.commander)
    page.click("[data-tab=missions]")
    page.select_option("#m-type", "dust_monitoring")
    area = [stack.lonlat(n, e) for n, e in ((-60, 0), (-60, 60), (0, 60), (0, 0))]  # clear of the obstacles
    page.evaluate("([lat, lon]) => window.uavcConsole.view.map.setView([lat, lon], 18)",
                  [stack.lonlat(-30, 30)[1], stack.lonlat(-30, 30)[0]])
    page.click("#draw-area")
    for corner in area:
        _click_map(page, corner)
    page.click("#draw-finish")
    assert page.inner_text("#draw-state") == "4 area vertices"
    page.fill("#m-vehicles", "2")
    page.fill("#m-altitude", "500")
    page.fill("#m-speed", "10")
    page.fill("#m-spacing", "20")
    page.click("#m-submit")  # the API's 422 reason appears next to the form
    page.wait_for_function("document.querySelector('#mission-error').textContent.includes('altitude_m 500')")
    page.fill("#m-altitude", "20")
    page.click("#m-submit")
    page.wait_for_selector(".mission[data-mission]")
    mission_id = int(page.get_attribute(".mission[data-mission]", "data-mission"))
    assert page.inner_text("#mission-error") == ""
    c = stack.client(stack.commander)
    spec = c.get(f"/missions/{mission_id}").json()["spec"]
    assert spec["area"]["coordinates"][0][0] == spec["area"]["coordinates"][0][-1]
    for drawn, wanted in zip(spec["area"]["coordinates"][0], area, strict=False):  # the clicks, to a pixel
        n, e, _ = pymap3d.geodetic2ned(drawn[1], drawn[0], stack.home[2], wanted[1], wanted[0], stack.home[2])
        assert math.hypot(n, e) < 1.0, (drawn, wanted)
    start = _marker_positions(page)
    page.wait_for_function(f"document.querySelector('.mission[data-mission=\"{mission_id}\"]')"
                           "?.dataset.status === 'flying'", timeout=60000)

    def moved() -> bool:
        now = _marker_positions(page)
        return any(math.hypot(*pymap3d.geodetic2ned(now[s][0], now[s][1], 0, *start[s], 0)[:2]) > 10 for s in start)
    wait_until(moved, 60, 0.25, "a vehicle's marker moving on the map")
    _shot(page, "survey")
    page.wait_for_selector(f".results[data-result=\"{mission_id}\"] .heatmap-summary", state="attached", timeout=150000)
    summary = page.inner_text(".heatmap-summary")
    assert summary.startswith("PM2.5 before:") and "cells" in summary, summary
    cells = page.evaluate("() => window.uavcConsole.view.layers.results.getLayers()[0].getLayers().length")
    assert cells == len([f for f in c.get(f"/missions/{mission_id}/result.geojson").json()["features"]
                         if f["properties"]["kind"] == "cell"]) > 10
    page.click("[data-tab=results]")
    _shot(page, "heatmap")
    stack.wait_idle(c, 120)


def test_water_sites_from_a_csv_then_aborted_from_the_list(stack, page, tmp_path):
    sites = [(1, -20.0, 10.0), (2, -30.0, 25.0)]
    csv = tmp_path / "sites.csv"
    csv.write_text("id,lat,lon\n" + "".join(f"{i},{stack.lonlat(n, e)[1]},{stack.lonlat(n, e)[0]}\n"
                                            for i, n, e in sites))
    _login(page, stack, stack.commander)
    page.click("[data-tab=missions]")
    page.select_option("#m-type", "water_sampling")
    assert page.input_value("#m-altitude") == "5"
    page.set_input_files("#m-sites-csv", str(csv))
    page.wait_for_function("document.querySelector('#draw-state').textContent === '2 sites from the CSV'")
    page.fill("#m-vehicles", "1")
    page.click("#m-submit")
    page.wait_for_selector(".mission[data-mission] .abort")
    mission_id = int(page.get_attribute(".mission[data-mission]", "data-mission"))
    c = stack.client(stack.commander)
    spec = c.get(f"/missions/{mission_id}").json()["spec"]
    assert [f["properties"]["id"] for f in spec["sites"]["features"]] == [1, 2]
    assert spec["type"] == "water_sampling" and spec["altitude_m"] == 5
    page.click(f".mission[data-mission=\"{mission_id}\"] .abort")
    assert page.inner_text("#confirm-text") == f"abort mission {mission_id}?"
    page.click("#confirm-yes")
    page.wait_for_selector(f".mission[data-mission=\"{mission_id}\"][data-status=aborted]")
    assert c.get(f"/missions/{mission_id}").json()["status"] == "aborted"
    stack.wait_idle(c, 120)


def test_rtl_all_from_the_console_brings_every_vehicle_home(stack, page):
    c = stack.client(stack.commander)
    r = c.post("/fleet/commands", json={"action": "takeoff", "vehicles": [1, 2, 3], "altitude_m": 12})
    assert r.status_code == 200 and all(o["ok"] for o in r.json()["outcomes"].values()), r.text
    wait_until(lambda: all(v["in_air"] and (v["relative_alt_m"] or 0) > 9 for v in c.get("/vehicles").json()),
               60, 0.25, "the fleet in the air")
    # away from home first, so coming home is something the RTL did
    lon, lat = stack.lonlat(-40, 40)
    r = c.post("/fleet/commands", json={"action": "goto", "vehicles": [1, 2, 3], "latitude_deg": lat,
                                        "longitude_deg": lon, "altitude_m": 12, "speed_mps": 6})
    assert r.status_code == 200 and all(o["ok"] for o in r.json()["outcomes"].values()), r.text

    def away() -> bool:
        vs = c.get("/vehicles").json()
        return all(v["in_air"] and math.hypot(*v["position_ned_m"][:2]) > 20 for v in vs)
    wait_until(away, 90, 0.25, "the fleet 20 m from home")
    _login(page, stack, stack.commander)
    page.click("#rtl-all")
    assert "RETURN TO LAUNCH for ALL 3 vehicle(s): 1, 2, 3?" in page.inner_text("#confirm-text")
    page.click("#confirm-no")  # cancelled: nothing is sent
    assert page.inner_text("#command-result") == ""
    page.click("#rtl-all")
    page.click("#confirm-yes")
    page.wait_for_function("document.querySelector('#command-result').textContent.includes('3 of 3 accepted')")

    def home() -> bool:
        vs = c.get("/vehicles").json()
        return all(not v["in_air"] and not v["armed"] and math.hypot(*v["position_ned_m"][:2]) < 3.0 for v in vs)
    wait_until(home, 120, 0.25, "every vehicle landed at home")
    audit = c.get("/audit").json()
    assert any(a["action"] == "fleet.rtl" and a["officer"] == "alice" for a in audit), audit[:5]
