"""Prometheus metrics of one service instance (its own registry, so tests can run several).

Besides the request, mission and MAVLink counters: per-vehicle gauges read from the fleet state at
each scrape (battery, link age, flight mode, mission item progress) and the figures of every
formation loop flying (ticks, overruns, tick time), labelled by what flies it."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector


class Metrics:
    def __init__(self) -> None:
        r = self.registry = CollectorRegistry()
        self.requests = Counter("uavc_http_requests", "HTTP requests", ["method", "route", "status"], registry=r)
        self.latency = Histogram("uavc_http_request_seconds", "HTTP request latency", ["route"], registry=r,
                                 buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5))
        self.missions_created = Counter("uavc_missions_created", "missions accepted", ["type"], registry=r)
        self.missions_rejected = Counter("uavc_missions_rejected", "missions rejected by validation", registry=r)
        self.missions_finished = Counter("uavc_missions_finished", "missions finished", ["type", "status"],
                                         registry=r)
        self.samples = Counter("uavc_samples_stored", "payload samples and track points stored", registry=r)
        self.commands = Counter("uavc_fleet_commands", "fleet commands", ["action"], registry=r)
        self.vehicles = Gauge("uavc_vehicles_connected", "vehicles heard in the last 3 s", registry=r)
        self.missions_active = Gauge("uavc_missions_active", "missions in flight", registry=r)

    def track_mavlink(self, gcs) -> None:
        """Export the ground station's MAVLink drop counters (read at each scrape)."""
        self.registry.register(_MavlinkDrops(gcs))

    def track_service(self, svc) -> None:
        """Export the fleet's and the formation loops' state (read at each scrape)."""
        self.registry.register(_FleetState(svc))

    def track_forwarding(self, forwarders: list) -> None:
        """Export the --forward endpoints' counters (gcs.forwarding; the list fills as they open)."""
        self.registry.register(_Forwarding(forwarders))

    def render(self) -> bytes:
        return generate_latest(self.registry)


class _MavlinkDrops(Collector):
    """uavc_mavlink_dropped_total{reason, message}: frames the GCS did not believe (gcs.trust,
    gcs.state), and reason="bad_frame" for what no parser could read (corrupt, bad CRC or
    signature) per link."""

    def __init__(self, gcs) -> None:
        self.gcs = gcs

    def collect(self):
        family = CounterMetricFamily("uavc_mavlink_dropped", "MAVLink frames dropped by the GCS",
                                     labels=["reason", "message"])
        for (reason, message), n in sorted(self.gcs.trust.dropped.items()):
            family.add_metric([reason, message], n)
        bad = sum(link.bad_frames for link in self.gcs.links)
        family.add_metric(["bad_frame", ""], bad)
        yield family
        # The same per MAVLink network (gcs.networks: one link each), and how many vehicles each carries.
        per_network = CounterMetricFamily("uavc_mavlink_network_dropped", "MAVLink frames dropped, per network",
                                          labels=["network", "reason"])
        for (network, reason), n in sorted(self.gcs.trust.dropped_by_link.items()):
            per_network.add_metric([network, reason], n)
        for link in self.gcs.links:
            per_network.add_metric([link.name, "bad_frame"], link.bad_frames)
        yield per_network
        vehicles = GaugeMetricFamily("uavc_network_vehicles", "vehicles heard, per MAVLink network", labels=["network"])
        counts = {link.name: 0 for link in self.gcs.links}
        for v in self.gcs.vehicles():
            counts[v.link] = counts.get(v.link, 0) + 1
        for network, n in sorted(counts.items()):
            vehicles.add_metric([network], n)
        yield vehicles


class _Forwarding(Collector):
    """uavc_mavlink_forward_frames_total{forward, kind}: frames a --forward endpoint passed each way, and
    the ones it dropped (malformed, read-only, unroutable)."""

    def __init__(self, forwarders: list) -> None:
        self.forwarders = forwarders

    def collect(self):
        family = CounterMetricFamily("uavc_mavlink_forward_frames", "MAVLink frames of the --forward endpoints",
                                     labels=["forward", "kind"])
        for forwarder in self.forwarders:
            for kind, n in dataclasses.asdict(forwarder.stats).items():
                family.add_metric([forwarder.name, kind], n)
        yield family


LOOP_TICKS_KEPT = 200  # the tick-time quantiles are over each loop's last ticks


class _FleetState(Collector):
    """uavc_vehicle_*{vehicle}: battery, link age, mode, armed, mission progress; uavc_mission_progress;
    uavc_loop_*{flight}: each formation loop in the air (a patrol mission's, "mission/ID", or an
    ad-hoc formation's, "formation/IDS")."""

    def __init__(self, svc) -> None:
        self.svc = svc

    def collect(self):
        svc = self.svc
        now = svc.gcs.now()
        busy = svc.busy()
        battery = GaugeMetricFamily("uavc_vehicle_battery_remaining", "battery left, 0-1 (NaN: not reported)",
                                    labels=["vehicle"])
        volts = GaugeMetricFamily("uavc_vehicle_battery_volts", "battery voltage (NaN: not reported)",
                                  labels=["vehicle"])
        age = GaugeMetricFamily("uavc_vehicle_link_age_seconds", "seconds since the vehicle was last heard",
                                labels=["vehicle"])
        mode = GaugeMetricFamily("uavc_vehicle_mode", "1 for the vehicle's current flight mode",
                                 labels=["vehicle", "mode"])
        armed = GaugeMetricFamily("uavc_vehicle_armed", "1 if armed", labels=["vehicle"])
        progress = GaugeMetricFamily("uavc_vehicle_mission_progress",
                                     "fraction of the vehicle's uploaded mission items passed (current / total); "
                                     "mission: the service's mission it flies, 0 an ad-hoc formation, empty none",
                                     labels=["vehicle", "mission"])
        for v in sorted(svc.gcs.vehicles(), key=lambda v: v.sysid):
            sysid = str(v.sysid)
            battery.add_metric([sysid], float(v.battery_remaining))
            volts.add_metric([sysid], float(v.battery_v))
            age.add_metric([sysid], max(now - v.last_heard_s, 0.0))
            mode.add_metric([sysid, str(v.mode)], 1.0)
            armed.add_metric([sysid], 1.0 if v.armed else 0.0)
            passed = min(max(v.mission_seq, 0), v.mission_total) / v.mission_total if v.mission_total > 0 else 0.0
            progress.add_metric([sysid, str(busy.get(v.sysid, ""))], passed)
        missions = GaugeMetricFamily("uavc_mission_progress", "fraction of a mission in flight done",
                                     labels=["mission"])
        for mid, fraction in svc.missions.progress().items():
            missions.add_metric([str(mid)], fraction)
        yield from (battery, volts, age, mode, armed, progress, missions)
        yield from _loop_families(_flights(svc))


def _flights(svc) -> dict[str, object]:
    """Every formation loop in the air, by what flies it."""
    flights = {f"mission/{mid}": run.executor.formation_flight for mid, run in svc.missions.running.items()
               if run.executor.formation_flight is not None}
    vehicles_of: dict[int, tuple[object, list[int]]] = {}  # one ad-hoc flight flies several vehicles
    for sysid, flight in svc.fleet.flights.items():
        vehicles_of.setdefault(id(flight), (flight, []))[1].append(sysid)
    for flight, sysids in vehicles_of.values():
        flights[f"formation/{','.join(map(str, sorted(sysids)))}"] = flight
    return flights


def _loop_families(flights: dict[str, object]):
    ticks = GaugeMetricFamily("uavc_loop_ticks", "control ticks of a formation loop so far", labels=["flight"])
    overruns = GaugeMetricFamily("uavc_loop_overruns", "ticks that took longer than the loop period, or came "
                                 "more than two periods after the last", labels=["flight"])
    tick_s = GaugeMetricFamily("uavc_loop_tick_seconds", f"tick compute time over the last {LOOP_TICKS_KEPT} ticks",
                               labels=["flight", "quantile"])
    for name, flight in sorted(flights.items()):
        stats = flight.stats
        ticks.add_metric([name], stats.ticks)
        overruns.add_metric([name], stats.overruns)
        recent = stats.tick_ms[-LOOP_TICKS_KEPT:]
        for q in (0.5, 0.99) if recent else ():
            tick_s.add_metric([name, str(q)], float(np.quantile(recent, q)) / 1e3)
    yield from (ticks, overruns, tick_s)


class MetricsMiddleware:
    """Request counts and latency per route template; plain ASGI (BaseHTTPMiddleware costs more per request)."""

    def __init__(self, app, metrics: Metrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500

        async def send_wrapper(message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            path = route_label(scope)
            self.metrics.requests.labels(scope["method"], path, str(status)).inc()
            self.metrics.latency.labels(path).observe(time.perf_counter() - t0)


def route_label(scope) -> str:
    """The route template that answered; a plain Starlette route or mount (the docs pages, static
    files) sets no scope["route"], so it is found by its endpoint. "unmatched": no route did (a 404)."""
    route = scope.get("route")
    if route is not None:
        return getattr(route, "path", "unmatched")
    endpoint = scope.get("endpoint")
    if endpoint is None or scope.get("app") is None:
        return "unmatched"
    for candidate in scope["app"].routes:
        if getattr(candidate, "endpoint", None) is endpoint:
            return candidate.path
        if getattr(candidate, "app", None) is endpoint:  # a Mount: its prefix
            return candidate.path + "/{path}"
    return "unmatched"
