"""Prometheus metrics: requests and latency by route, job queue depth, places per database."""

from __future__ import annotations

import time

from prometheus_client import CollectorRegistry, Counter, Histogram
from prometheus_client.core import GaugeMetricFamily

from lidarplace.service.errors import NotFound

LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class ServiceCollector:
    """Gauges read when scraped: job queue depth and places per database."""

    def __init__(self, app):
        self.app = app

    def collect(self):
        depth = GaugeMetricFamily("lidarplace_job_queue_depth", "Jobs queued and not yet started.")
        depth.add_metric([], self.app.state.jobs.queue_depth())
        yield depth
        places = GaugeMetricFamily("lidarplace_database_places", "Places stored per database.", labels=["database"])
        databases = self.app.state.databases
        for name in databases.names():
            try:
                with databases.reading(name) as database:
                    places.add_metric([name], len(database))
            except NotFound:  # deleted since it was listed
                continue
        yield places


class Metrics:
    def __init__(self, app):
        self.registry = CollectorRegistry()
        self.requests = Counter("lidarplace_requests", "HTTP requests by route and status.",
                                ["method", "route", "status"], registry=self.registry)
        self.latency = Histogram("lidarplace_request_seconds", "HTTP request latency by route.", ["method", "route"],
                                 buckets=LATENCY_BUCKETS, registry=self.registry)
        self.registry.register(ServiceCollector(app))


def route_template(scope) -> str:
    """The matched route's path template (/v1/databases/{name}/query), so that labels stay few."""
    route = scope.get("route")
    return getattr(route, "path", None) or "unmatched"


class MetricsMiddleware:
    def __init__(self, app, metrics: Metrics):
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        started, status = time.perf_counter(), [500]

        async def tracking_send(message):
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, tracking_send)
        finally:
            route = route_template(scope)
            self.metrics.requests.labels(scope["method"], route, str(status[0])).inc()
            self.metrics.latency.labels(scope["method"], route).observe(time.perf_counter() - started)
