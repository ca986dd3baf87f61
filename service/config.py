"""Service configuration, read from the environment (prefix ``LIPSDF_``).

Example: ``LIPSDF_STORE=/data/models LIPSDF_QUERY_THREADS=4 lipsdf serve``.
Command-line options of ``lipsdf serve`` override the environment.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


def _cgroup_cpu_limit() -> int | None:
    """CPUs allowed by the cgroup quota (``docker run --cpus``), which the affinity mask does not show."""
    try:  # cgroup v2
        quota, period = Path("/sys/fs/cgroup/cpu.max").read_text().split()[:2]
        if quota != "max":
            return max(1, math.ceil(int(quota) / int(period)))
        return None
    except (OSError, ValueError):
        pass
    try:  # cgroup v1
        quota = int(Path("/sys/fs/cgroup/cpu/cpu.cfs_quota_us").read_text())
        period = int(Path("/sys/fs/cgroup/cpu/cpu.cfs_period_us").read_text())
        return max(1, math.ceil(quota / period)) if quota > 0 and period > 0 else None
    except (OSError, ValueError):
        return None


def _cpu_count() -> int:
    """CPUs this process may use: its affinity mask, capped by a container's CPU quota."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cpus = os.cpu_count() or 1
    limit = _cgroup_cpu_limit()
    return min(cpus, limit) if limit else cpus


class Settings(BaseSettings):
    """Everything ``lipsdf serve`` can be configured with.

    Every field is also an environment variable: ``LIPSDF_`` + the field name
    in upper case (``store`` -> ``LIPSDF_STORE``).
    """

    model_config = SettingsConfigDict(env_prefix="LIPSDF_", extra="ignore")

    store: Path = Field(Path("store"), description="Directory of model bundles (one sub-directory per model).")
    host: str = Field("127.0.0.1", description="Address to listen on.")
    port: int = Field(8000, ge=0, le=65535, description="TCP port to listen on.")
    processes: int = Field(1, ge=1, le=64,
                           description="Server processes sharing the listening socket, each with its own event loop, "
                                       "interpreter lock, query threads and loaded models (docs/deploy.md, "
                                       "\"Processes\"); fit workers are started once, by the parent.")
    query_threads: int = Field(default_factory=_cpu_count, ge=1,
                               description="Worker threads the chunks of all queries run on, per process (default: "
                                           "CPU cores divided among the processes).")
    onnx_threads: int = Field(1, ge=1, description="onnxruntime intra-op threads per chunk.")
    chunk_points: int = Field(4096, ge=1, le=1_000_000,
                              description="Points per chunk of value and gradient queries (bounds memory per "
                                          "thread).")
    march_chunk_points: int = Field(8192, ge=1, le=1_000_000,
                                    description="Rays, points or segments per chunk of raycast, closest-point and "
                                                "sweep queries.")
    sphere_chunk_points: int = Field(16384, ge=1, le=1_000_000,
                                     description="Spheres per chunk of clearance and collision queries (their "
                                                 "certificates favour larger chunks).")
    closest_point_search: Literal["nearest", "descent"] = Field(
        "nearest", description="Closest point: 'nearest' projects queries far from the surface from the model's "
                               "zero-set cover's nearest possibly crossed leaf and moves answers by tangent "
                               "steps while they land nearer (the first closest point of a loaded model waits "
                               "for its cover); 'descent' follows F's gradient from the query to F = 0.")
    far_field: Literal["cover", "network"] = Field(
        "cover", description="Value, gradient, clearance, collision and closest point answer with F raised to "
                             "the distance from the zero-set cover's possibly crossed leaves where that is "
                             "larger ('cover': a much tighter lower bound on the distance far from the surface; "
                             "the first such query of a loaded model waits for its certificates), or with F "
                             "itself ('network').")
    far_field_shortcut: bool = Field(
        True, description="With the far field on, keep the network's values at the far field's grid corners "
                          "away from the detail support (up to 9.8 MB a loaded model) and answer value, "
                          "gradient and clearance without the network where they prove the far field's "
                          "distance is the answer: the same answers, 1.3-2x faster on points away from "
                          "the surface.")
    contact_witnesses: bool = Field(
        True, description="With the zero-set cover on, find a point of negative F for each of its leaves (12 "
                          "bytes a cover node, 1-2.5 MB a loaded model) and answer a collision flag without "
                          "evaluating F where the sphere holds its leaf's point: the same flags and margins.")
    query_scheduling: Literal["small_first", "fifo"] = Field(
        "small_first", description="Order of the chunks waiting on the thread pool: small requests' first, "
                                   "sharing the threads with large ones (small_request_points, "
                                   "small_request_share), or first in, first out.")
    small_request_points: int = Field(16_384, ge=1, description="Requests of at most this many rows (points, "
                                                                "rays, spheres) are small in small_first scheduling.")
    small_request_share: float = Field(0.85, gt=0, lt=1,
                                       description="Share of the query threads' time small requests get while "
                                                   "large ones also wait (small_first scheduling); large "
                                                   "requests keep the rest, so neither starves.")
    large_requests_running: int | None = Field(2, ge=1,
                                               description="Large requests (over small_request_points rows) "
                                                           "run at once, first come first served; the others "
                                                           "wait holding only their input, which bounds the "
                                                           "server's memory (unset: all run together).")
    chunks_per_request: int = Field(4, ge=1, description="Chunks of one query waiting on the thread pool at once "
                                                         "(small requests' chunks interleave with a large one's).")
    detail_index: Literal["grid", "kdtree"] = Field("grid", description="Spatial index of the detail field.")
    max_points: int = Field(2_000_000, ge=1, description="Most points (rows) per query request.")
    max_inflight_points: int | None = Field(8_000_000, ge=1,
                                            description="Most query points (rows) the server works on at once, over "
                                                        "all requests; beyond it requests get 503 with Retry-After "
                                                        "(a single larger request runs when nothing else does; "
                                                        "unset: no bound).")
    request_deadline_s: float | None = Field(120.0, gt=0,
                                             description="A query still running after this many seconds is stopped "
                                                         "between chunks and answered 503 (unset: no deadline).")
    max_request_bytes: int = Field(256 * 1024 * 1024, ge=1024, description="Largest query request body.")
    max_upload_bytes: int = Field(512 * 1024 * 1024, ge=1024, description="Largest bundle upload (zip) body.")
    max_bundle_bytes: int = Field(512 * 1024 * 1024, ge=1024,
                                  description="Largest uncompressed bundle accepted from an upload.")
    max_loaded_models: int = Field(4, ge=1, description="Models kept loaded in memory (least recently used evicted).")
    warm_at_start: bool = Field(False, description="Each server process loads the most recently written models "
                                                   "(up to max_loaded_models) and builds their certificates before "
                                                   "it accepts connections, so that no query meets a cold model "
                                                   "(with processes > 1 a child restarted after a crash, too).")
    malloc_arena_max: int = Field(2, ge=0, description="glibc malloc arenas of the server process (0: glibc's "
                                                       "default, 8 per core); few arenas bound fragmentation.")
    malloc_mmap_threshold_bytes: int = Field(1024 * 1024, ge=0, le=32 * 1024 * 1024,
                                             description="Blocks this large or larger are mapped by glibc and given "
                                                         "back to the system when freed; a fixed value stops glibc "
                                                         "from raising it (0: glibc's dynamic threshold).")
    log_level: str = Field("info", description="uvicorn log level.")
    log_format: Literal["json", "text"] = Field("json", description="Logs as one JSON object per line, or plain text.")
    # --- security and connections (docs/deploy.md) ---
    api_keys: SecretStr = Field(SecretStr(""), description="Comma-separated API keys; when set, every endpoint "
                                                           "but /healthz needs `Authorization: Bearer <key>`.")
    metrics_public: bool = Field(False, description="Serve /metrics without an API key.")
    timeout_keep_alive_s: float = Field(5.0, gt=0, description="Idle keep-alive connections are closed after this.")
    graceful_shutdown_s: float = Field(30.0, gt=0, description="On SIGTERM, in-flight requests get this long to finish.")
    compile_kernels_at_start: bool = Field(True, description="`lipsdf serve` compiles the engine's numba kernels on "
                                                            "a small analytic model before it listens (a few "
                                                            "seconds with an empty NUMBA_CACHE_DIR, about 2 with "
                                                            "a warm one), so no request waits for them.")
    limit_concurrency: int | None = Field(None, ge=1, description="Connections or tasks at once; more get 503 "
                                                                  "(default: unlimited).")
    # --- fit jobs (docs/jobs.md) ---
    queue_url: str | None = Field(None, description="Redis URL of a job queue shared by several machines "
                                                    "(redis://host:6379/0); default: the SQLite queue in the store.")
    workers: int = Field(1, ge=0, description="Embedded worker processes started with the service (0: none; "
                                              "run `lipsdf worker --store DIR` elsewhere).")
    worker_concurrency: int = Field(1, ge=1, description="Fits each worker process runs at once.")
    worker_nice: int = Field(10, ge=0, le=19, description="Added to a worker process's CPU niceness at its start: "
                                                         "fits take the cores queries leave idle (0: as the server).")
    fits_yield_to_queries: bool = Field(True, description="A fit on the service's host stops at its next pause "
                                                          "point while a server process there has a query in "
                                                          "flight, and goes on after 50 ms without one "
                                                          "(docs/jobs.md, \"Fits wait while their host's server "
                                                          "answers queries\").")
    fit_min_share: float = Field(0.1, ge=0.0, le=1.0, description="Share of the time a fit waiting for queries is "
                                                                   "owed, run in 2 s slices whatever the queries do "
                                                                   "(0: it waits as long as they last).")
    query_activity_dir: Path | None = Field(None, description="Where server processes publish whether queries are "
                                                               "in flight, for fits on the same host (default: a "
                                                               "fresh directory under /dev/shm while embedded "
                                                               "workers run; set it for `lipsdf worker` beside "
                                                               "`lipsdf serve --workers 0`).")
    job_max_upload_bytes: int = Field(256 * 1024 * 1024, ge=1024, description="Largest mesh upload (job submission body).")
    job_max_queued: int = Field(100, ge=1, description="Most jobs waiting in the queue; more are refused with 429.")
    job_max_attempts: int = Field(3, ge=1, description="Claims of a job whose worker keeps dying before it is failed.")
    job_lease_s: float = Field(30.0, gt=0, description="Seconds a worker's claim lasts without a heartbeat.")
    job_poll_s: float = Field(1.0, gt=0, description="Seconds an idle worker waits between looks at the queue.")

    @model_validator(mode="after")
    def _threads_per_process(self):
        if "query_threads" not in self.model_fields_set and self.processes > 1:
            self.query_threads = max(1, _cpu_count() // self.processes)
        return self

    @field_validator("large_requests_running", "max_inflight_points", "request_deadline_s", "limit_concurrency",
                     "queue_url", "query_activity_dir", mode="before")
    @classmethod
    def _empty_is_unset(cls, value):
        # the documented way to lift a bound from the environment: LIPSDF_MAX_INFLIGHT_POINTS= (or "none")
        if isinstance(value, str) and value.strip().lower() in ("", "none"):
            return None
        return value
