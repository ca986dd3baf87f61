"""Service configuration, read from the environment (prefix ``LIPSDF_``).

Example: ``LIPSDF_STORE=/data/models LIPSDF_QUERY_THREADS=4 lipsdf serve``.
Command-line options of ``lipsdf serve`` override the environment.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict


def _cpu_count() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


class Settings(BaseSettings):
    """Everything ``lipsdf serve`` can be configured with.

    Every field is also an environment variable: ``LIPSDF_`` + the field name
    in upper case (``store`` -> ``LIPSDF_STORE``).
    """

    model_config = SettingsConfigDict(env_prefix="LIPSDF_", extra="ignore")

    store: Path = Field(Path("store"), description="Directory of model bundles (one sub-directory per model).")
    host: str = Field("127.0.0.1", description="Address to listen on.")
    port: int = Field(8000, ge=0, le=65535, description="TCP port to listen on.")
    query_threads: int = Field(default_factory=_cpu_count, ge=1,
                               description="Worker threads the chunks of all queries run on (default: CPU cores).")
    onnx_threads: int = Field(1, ge=1, description="onnxruntime intra-op threads per chunk.")
    chunk_points: int = Field(8192, ge=1, le=1_000_000, description="Points per chunk (bounds memory per thread).")
    detail_index: Literal["grid", "kdtree"] = Field("grid", description="Spatial index of the detail field.")
    max_points: int = Field(2_000_000, ge=1, description="Most points (rows) per query request.")
    max_request_bytes: int = Field(256 * 1024 * 1024, ge=1024, description="Largest query request body.")
    max_upload_bytes: int = Field(512 * 1024 * 1024, ge=1024, description="Largest bundle upload (zip) body.")
    max_bundle_bytes: int = Field(512 * 1024 * 1024, ge=1024,
                                  description="Largest uncompressed bundle accepted from an upload.")
    max_loaded_models: int = Field(4, ge=1, description="Models kept loaded in memory (least recently used evicted).")
    log_level: str = Field("info", description="uvicorn log level.")
    # --- fit jobs (docs/jobs.md) ---
    workers: int = Field(1, ge=0, description="Embedded worker processes started with the service (0: none; "
                                              "run `lipsdf worker --store DIR` elsewhere).")
    worker_concurrency: int = Field(1, ge=1, description="Fits each worker process runs at once.")
    job_max_upload_bytes: int = Field(256 * 1024 * 1024, ge=1024, description="Largest mesh upload (job submission body).")
    job_max_queued: int = Field(100, ge=1, description="Most jobs waiting in the queue; more are refused with 429.")
    job_max_attempts: int = Field(3, ge=1, description="Claims of a job whose worker keeps dying before it is failed.")
    job_lease_s: float = Field(30.0, gt=0, description="Seconds a worker's claim lasts without a heartbeat.")
    job_poll_s: float = Field(1.0, gt=0, description="Seconds an idle worker waits between looks at the queue.")
