"""Prometheus metrics: ``GET /metrics``, and the hooks the rest of the service records through.

Process-wide counters and histograms live in :data:`REGISTRY` (one per
process, shared by every app a test builds, so tests compare deltas). What
belongs to one app's store and queue (models loaded, jobs by state, fit
durations) is read from that app when ``/metrics`` is scraped.

Under ``lipsdf serve --processes N`` (:mod:`lipsdf.service.processes`) the
counters and histograms of every process are kept in files of one shared
directory (prometheus_client's multiprocess mode) and a scrape of any process
sums them; the gauges read from the app are that process's.

Hooks: :func:`observe_request` (the request middleware), :func:`record_points`
(the query routes).
"""

from __future__ import annotations

import os
import threading

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Histogram, generate_latest, multiprocess
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily
from starlette.concurrency import run_in_threadpool

from lipsdf.service.jobs.model import FAILED, STATES, SUCCEEDED

# prometheus_client reads it as it is first imported: set by the parent of ``lipsdf serve --processes N``
MULTIPROCESS_DIRECTORY_VARIABLE = "PROMETHEUS_MULTIPROC_DIR"
REGISTRY = CollectorRegistry()

REQUESTS = Counter("lipsdf_http_requests_total", "HTTP requests by route template, method and status.",
                   ["route", "method", "status"], registry=REGISTRY)
REQUEST_SECONDS = Histogram("lipsdf_http_request_duration_seconds", "HTTP request latency by route template.",
                            ["route", "method"], registry=REGISTRY,
                            buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60))
POINTS = Counter("lipsdf_query_points_total", "Points (rows: points, rays or spheres) processed, by query type.",
                 ["query"], registry=REGISTRY)

FIT_BUCKETS = (1, 5, 10, 30, 60, 120, 300, 600, 1800, 3600, 7200)
FINISHED_STATES = (SUCCEEDED, FAILED)
RECENT_JOBS_SCANNED = 500


def observe_request(route: str, method: str, status: int, seconds: float) -> None:
    REQUESTS.labels(route, method, str(status)).inc()
    REQUEST_SECONDS.labels(route, method).observe(seconds)


def record_points(query: str, count: int) -> None:
    POINTS.labels(query).inc(count)


class FitDurations:
    """Durations of the fits this app's queue has seen finish, each counted once.

    Fits run in worker processes, possibly on other machines; the queue is
    what they share, so durations come from its finished job records.
    """

    def __init__(self):
        self._seen: set[str] = set()
        self._counts = {state: [0] * len(FIT_BUCKETS) for state in FINISHED_STATES}
        self._totals = {state: [0, 0.0] for state in FINISHED_STATES}  # count, sum
        self._lock = threading.Lock()

    def update(self, queue) -> None:
        for state in FINISHED_STATES:
            for job in queue.list(state, RECENT_JOBS_SCANNED):
                if job.started is None or job.finished is None:
                    continue
                with self._lock:
                    if job.id in self._seen:
                        continue
                    self._seen.add(job.id)
                    seconds = max(0.0, job.finished - job.started)
                    for index, bound in enumerate(FIT_BUCKETS):
                        if seconds <= bound:
                            self._counts[state][index] += 1
                    self._totals[state][0] += 1
                    self._totals[state][1] += seconds

    def family(self) -> HistogramMetricFamily:
        family = HistogramMetricFamily("lipsdf_fit_duration_seconds",
                                       "Wall time of finished fits (last attempt), by outcome.", labels=["outcome"])
        with self._lock:
            for state in FINISHED_STATES:
                buckets = [(str(bound), count) for bound, count in zip(FIT_BUCKETS, self._counts[state])]
                buckets.append(("+Inf", self._totals[state][0]))
                family.add_metric([state], buckets, self._totals[state][1])
        return family


class AppCollector:
    """Gauges read from one app's store and job queue at scrape time."""

    def __init__(self, app):
        self._app = app
        self._fits = FitDurations()

    def collect(self):
        state = self._app.state
        loaded = GaugeMetricFamily("lipsdf_models_loaded", "Models held loaded in memory.")
        loaded.add_metric([], len(state.store.loaded_ids()))
        yield loaded
        stored = GaugeMetricFamily("lipsdf_models_stored", "Model bundles in the store.")
        stored.add_metric([], len(state.store.model_ids()))
        yield stored
        in_flight = GaugeMetricFamily("lipsdf_query_points_in_flight",
                                      "Query points (rows) admitted and not yet answered.")
        in_flight.add_metric([], state.admission.in_flight)
        yield in_flight
        waiting = GaugeMetricFamily("lipsdf_large_requests_waiting",
                                    "Large query requests waiting for their turn to run.")
        waiting.add_metric([], state.large_requests.waiting)
        yield waiting
        queue = state.jobs.queue
        counts = queue.counts()
        jobs = GaugeMetricFamily("lipsdf_jobs", "Fit jobs by state.", labels=["state"])
        for job_state in STATES:
            jobs.add_metric([job_state], counts.get(job_state, 0))
        yield jobs
        self._fits.update(queue)
        yield self._fits.family()


def _app_registry(app) -> CollectorRegistry:
    registry = getattr(app.state, "metrics_registry", None)
    if registry is None:
        registry = CollectorRegistry(auto_describe=False)
        registry.register(AppCollector(app))
        app.state.metrics_registry = registry
    return registry


def _process_wide_registry() -> CollectorRegistry:
    """:data:`REGISTRY`, or with a shared metrics directory every process's counters summed from its files."""
    if not os.environ.get(MULTIPROCESS_DIRECTORY_VARIABLE):
        return REGISTRY
    registry = CollectorRegistry()
    multiprocess.MultiProcessCollector(registry)
    return registry


def _exposition(app) -> bytes:
    return generate_latest(_process_wide_registry()) + generate_latest(_app_registry(app))


router = APIRouter()


@router.get("/metrics", summary="Prometheus metrics", response_class=Response,
            responses={200: {"content": {CONTENT_TYPE_LATEST: {"schema": {"type": "string"}}}}})
async def metrics(request: Request) -> Response:
    return Response(await run_in_threadpool(_exposition, request.app), media_type=CONTENT_TYPE_LATEST)
