"""`uavcluster bench console`: the officer's web console in headless Chromium against a fleet.

A stack of --vehicles emulated quadrotors and a service is started (bench/api_stack.py), the console
is opened logged in as a commander, and for --seconds the page's own counters (window.uavcConsole)
and an in-page frame counter are read. What is reported, all measured in the browser:

- first_paint_ms: navigation start to the first telemetry frame painted with the whole fleet on the
  map and in the list (the console being usable), in a fresh tab of a running browser with the HTTP
  cache off; first_paint_cold_ms is the same for the browser's first load (its network process and
  the service's first connection start then); first_contentful_paint_ms is the browser's own Paint
  Timing figure (the page's first pixels, before the fleet arrives).
- map_update_fps_p5: the page's animation frames per second, per 1 s window while telemetry is
  applied to the map and the list; the 5th percentile over the windows.
- telemetry_to_screen_ms_p99: a telemetry message's arrival in the page to the animation frame after
  the one that applied it (that frame has been painted then); the 99th percentile.
- telemetry_age_ms_p99: how old each vehicle's newest MAVLink message was when the service sent the
  frame (its last_heard_age_s), so the two together bound MAVLink-to-screen.
- ws_messages_per_s: telemetry messages received per second.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from .api_stack import StackStartError, local_stack
from .browser import chromium, missing

GOALS = {"first_paint_ms": ("<=", 1000.0), "map_update_fps_p5": (">=", 30.0),
         "telemetry_to_screen_ms_p99": ("<=", 250.0)}

# Counts animation frames per 1 s window and keeps each frame's vehicle link ages; installed before
# the page's own scripts run.
_FRAME_COUNTER = """
window.uavcBench = { windows: [], ages: [] };
(() => {
  let start = null, count = 0;
  const tick = (now) => {
    if (start === null) start = now;
    count += 1;
    if (now - start >= 1000) { window.uavcBench.windows.push(count * 1000 / (now - start)); start = now; count = 0; }
    requestAnimationFrame(tick);
  };
  requestAnimationFrame(tick);
})();
"""


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--vehicles", type=int, default=100, help="emulated quadrotors of the stack (1-250)")
    p.add_argument("--seconds", type=float, default=30.0, help="how long the console is measured")
    p.add_argument("--speedup", type=float, default=1.0, help="emulator speed-up")
    p.add_argument("--json", action="store_true", help="only the JSON line on stdout")


def _percentile(values, q: float) -> float | None:
    return round(float(np.percentile(values, q)), 1) if len(values) else None


def _open(context, url: str, token: str, vehicles: int, errors: list[str]):
    """A new tab with the console logged in (the token put where the login form puts it), once the
    whole fleet has been drawn."""
    page = context.new_page()
    page.context.new_cdp_session(page).send("Network.setCacheDisabled", {"cacheDisabled": True})
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.add_init_script(f"sessionStorage.setItem('uavc.token', {json.dumps(token)});" + _FRAME_COUNTER)
    page.goto(url + "/")
    page.wait_for_function(f"window.uavcConsole?.stats?.lastFrameVehicles >= {vehicles} "
                           "&& window.uavcConsole.stats.firstFrameAt !== null", timeout=60000)
    return page


def measure(url: str, token: str, vehicles: int, seconds: float) -> dict:
    with chromium() as context:
        # The first load also starts Chromium's network process and the service's first connection
        # (seconds on a loaded host): it is reported as first_paint_cold_ms. The measured load is a
        # fresh tab of the running browser with the HTTP cache off, so every file is fetched again.
        errors: list[str] = []
        cold = _open(context, url, token, vehicles, errors)
        cold_ms = cold.evaluate("() => window.uavcConsole.stats.firstFrameAt")
        cold.close()
        page = _open(context, url, token, vehicles, errors)
        first = page.evaluate("""() => ({
            first: window.uavcConsole.stats.firstFrameAt,
            fcp: performance.getEntriesByName('first-contentful-paint')[0]?.startTime ?? null,
            rows: document.querySelectorAll('.vrow').length,
            messages: window.uavcConsole.stats.messages,
            latencies: window.uavcConsole.stats.latenciesMs.length,
            windows: window.uavcBench.windows.length})""")
        # the fleet's link ages, frame by frame, from the page's own socket traffic
        page.evaluate("""() => { const fleet = window.uavcConsole.fleet;
            const original = fleet.update.bind(fleet);
            fleet.update = (v) => { window.uavcBench.ages.push(v.last_heard_age_s); original(v); }; }""")
        t0 = time.monotonic()
        time.sleep(seconds)
        elapsed = time.monotonic() - t0
        end = page.evaluate("""() => ({
            messages: window.uavcConsole.stats.messages,
            latencies: window.uavcConsole.stats.latenciesMs,
            windows: window.uavcBench.windows,
            ages: window.uavcBench.ages,
            rows: document.querySelectorAll('.vrow').length})""")
    latencies = end["latencies"][first["latencies"]:]
    windows = end["windows"][first["windows"]:]
    ages_ms = [1000.0 * a for a in end["ages"] if a is not None]
    out = {
        "vehicles": vehicles, "seconds": round(elapsed, 1),
        "first_paint_ms": round(first["first"], 1), "first_paint_cold_ms": round(cold_ms, 1),
        "first_contentful_paint_ms": None if first["fcp"] is None else round(first["fcp"], 1),
        "map_update_fps_p5": _percentile(windows, 5), "map_update_fps_median": _percentile(windows, 50),
        "telemetry_to_screen_ms_p50": _percentile(latencies, 50),
        "telemetry_to_screen_ms_p99": _percentile(latencies, 99),
        "telemetry_age_ms_p99": _percentile(ages_ms, 99),
        "ws_messages_per_s": round((end["messages"] - first["messages"]) / elapsed, 2),
        "vehicles_listed": end["rows"], "page_errors": errors,
    }
    out["goals_met"] = {k: (out[k] <= v if op == "<=" else out[k] >= v) if out[k] is not None else None
                        for k, (op, v) in GOALS.items()}
    return out


def run(args: argparse.Namespace) -> int:
    why = missing()
    if why:
        print(f"bench console: {why}", file=sys.stderr)
        return 2
    if not 1 <= args.vehicles <= 250:
        print(f"bench console: --vehicles must be between 1 and 250, not {args.vehicles}", file=sys.stderr)
        return 2
    if not 0 < args.seconds <= 3600:
        print(f"bench console: --seconds must be in (0, 3600], not {args.seconds}", file=sys.stderr)
        return 2
    if not args.speedup > 0:
        print(f"bench console: --speedup must be positive, not {args.speedup}", file=sys.stderr)
        return 2
    if not args.json:
        print(f"starting a stack: {args.vehicles} vehicles at {args.speedup:g}x ...", file=sys.stderr, flush=True)
    try:
        with local_stack(args.vehicles, args.speedup, ready_timeout_s=240.0) as stack:
            result = measure(stack.url, stack.token, args.vehicles, args.seconds)
    except StackStartError as exc:
        print(f"bench console: {exc}", file=sys.stderr)
        return 2
    result["speedup"] = args.speedup
    if not args.json:
        goals = ", ".join(f"{k} {'met' if v else 'MISSED'}" for k, v in result["goals_met"].items() if v is not None)
        print(f"first paint {result['first_paint_ms']} ms, fps p5 {result['map_update_fps_p5']}, telemetry to "
              f"screen p99 {result['telemetry_to_screen_ms_p99']} ms, {result['ws_messages_per_s']} msg/s ({goals})",
              file=sys.stderr)
    print(json.dumps(result))
    return 0
