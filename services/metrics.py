"""Prometheus metrics of one API process, served at `/metrics` (prometheus-client).

Each app has its own `CollectorRegistry` (no import-time globals: tests build many apps):

    kiln_jobs{state}                               gauge, read from the job database at
                                                   each scrape (every replica reports all jobs)
    kiln_stage_duration_seconds{method,stage}      histogram of the wall seconds of each stage
                                                   that ran (not cached) in a job this
                                                   process's dispatcher drove, from its
                                                   `report/timings.json`
    kiln_queue_wait_seconds                        histogram, committed -> claimed by a driver
    kiln_upload_bytes_total{via}                   bytes accepted into jobs' uploads, `multipart`
                                                   or `chunked` (a repeated chunk counts again)
    kiln_http_request_duration_seconds{method,route}   histogram; `route` is the route's
                                                   template (`/v1/jobs/{job_id}`), `unmatched`
                                                   for paths no route serves
    kiln_http_errors_total{method,route,status}    responses with status >= 400 (500 for an
                                                   exception no handler answered)

`HttpMetrics` is a plain ASGI middleware, so streamed responses are timed to their last byte.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

STAGE_BUCKETS_S = (1, 5, 15, 30, 60, 120, 300, 600, 1800, 3600, 3 * 3600, 12 * 3600, 48 * 3600)
QUEUE_BUCKETS_S = (0.5, 1, 2, 5, 10, 30, 60, 300, 900, 3600, 4 * 3600)
HTTP_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60)


class _JobStates(Collector):
    def __init__(self, counts_by_state: Callable[[], dict[str, int]]):
        self._counts = counts_by_state

    def collect(self) -> Iterator[Metric]:
        family = GaugeMetricFamily("kiln_jobs", "Jobs in the database by state", labels=["state"])
        for state, count in self._counts().items():
            family.add_metric([state], count)
        yield family


class ServiceMetrics:
    """The API's metrics; `exposition()` is the `/metrics` body."""

    def __init__(self, counts_by_state: Callable[[], dict[str, int]]):
        self.registry = CollectorRegistry()
        self.registry.register(_JobStates(counts_by_state))
        self.stage_duration = Histogram(
            "kiln_stage_duration_seconds",
            "Wall seconds of each stage that ran, by method and stage",
            ["method", "stage"],
            buckets=STAGE_BUCKETS_S,
            registry=self.registry,
        )
        self.queue_wait = Histogram(
            "kiln_queue_wait_seconds",
            "Seconds from commit (queued) to a driver claiming the job",
            buckets=QUEUE_BUCKETS_S,
            registry=self.registry,
        )
        self.upload_bytes = Counter(
            "kiln_upload_bytes",
            "Bytes accepted into job uploads, by how they came",
            ["via"],
            registry=self.registry,
        )
        self.http_duration = Histogram(
            "kiln_http_request_duration_seconds",
            "HTTP request latency to the last byte, by method and route template",
            ["method", "route"],
            buckets=HTTP_BUCKETS_S,
            registry=self.registry,
        )
        self.http_errors = Counter(
            "kiln_http_errors",
            "HTTP responses with status >= 400, by method, route template and status",
            ["method", "route", "status"],
            registry=self.registry,
        )

    def exposition(self) -> bytes:
        return generate_latest(self.registry)

    def job_claimed(self, queued_wait_s: float) -> None:
        self.queue_wait.observe(max(queued_wait_s, 0.0))

    def job_timings(self, timings: dict[str, Any]) -> None:
        """Observe the stages of a finished job's time table that ran in this run."""
        for row in timings.get("stages", []):
            if row.get("status") in ("ran", "failed") and row.get("wall_s") is not None:
                self.stage_duration.labels(timings["method"], row["stage"]).observe(row["wall_s"])


class HttpMetrics:
    """ASGI middleware: each HTTP request's latency and, for status >= 400, an error count."""

    def __init__(self, app, metrics: ServiceMetrics):
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start, status = time.perf_counter(), 500

        async def send_status(message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_status)
        finally:
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            method = scope["method"]
            self.metrics.http_duration.labels(method, template).observe(time.perf_counter() - start)
            if status >= 400:
                self.metrics.http_errors.labels(method, template, str(status)).inc()
