"""Prometheus metrics of one service instance (its own registry, so tests can run several)."""

from __future__ import annotations

import time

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
            path = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.requests.labels(scope["method"], path, str(status)).inc()
            self.metrics.latency.labels(path).observe(time.perf_counter() - t0)
