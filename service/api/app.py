"""The FastAPI application factory."""

from __future__ import annotations

import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi_offline import FastAPIOffline
from starlette.concurrency import run_in_threadpool

from lipsdf.service.core.load_limits import Admission
from lipsdf.service.core.query_activity import NoQueryActivity, QueryActivity
from lipsdf.service.core.query_scheduling import LargeRequestGate, SmallFirstExecutor

from lipsdf.service.config import Settings
from lipsdf.service.core.engine import EngineConfig
from lipsdf.service.core.errors import ModelNotFound, ModelUnavailable
from lipsdf.service.core.scenes import SceneStore
from lipsdf.service.core.store import ModelStore
from lipsdf.service.jobs import JobFiles, open_queue
from lipsdf.service.jobs.service import JobLimits, JobService
from lipsdf.service.jobs.supervisor import WorkerSupervisor

from .errors import install_error_handlers
from .jobs import router as jobs_router
from .metrics import router as metrics_router
from .observability import RequestContextMiddleware
from .open_inference import router as open_inference_router
from .routes import router
from .scenes import router as scenes_router
from .security import APIKeyMiddleware, parse_api_keys
from .visual import router as visual_router

logger = logging.getLogger("lipsdf.service")

# how long warm_at_start waits for one model's certificates before it lets the process serve anyway
WARM_AT_START_WAIT_S = 120.0

DESCRIPTION = """Signed distance queries on fitted lipsdf models (1-Lipschitz network + RBF detail field).

All inputs and outputs are in the world units of the original mesh. Query bodies are JSON, or an
`application/x-npy` array with options as query parameters; send `Accept: application/x-npz` for
binary outputs. Errors are `{"error": {"code", "message"}}`. See docs/api.md."""


def engine_config(settings: Settings) -> EngineConfig:
    """The engine configuration ``settings`` name (what every loaded model runs with)."""
    return EngineConfig(onnx_threads=settings.onnx_threads, chunk_points=settings.chunk_points,
                        march_chunk_points=settings.march_chunk_points,
                        sphere_chunk_points=settings.sphere_chunk_points,
                        contact_witnesses=settings.contact_witnesses,
                        closest_point_search=settings.closest_point_search, far_field=settings.far_field,
                        far_field_shortcut=settings.far_field_shortcut,
                        detail_index=settings.detail_index, chunks_per_request=settings.chunks_per_request,
                        parallel_chunks=settings.query_threads)


def warm_recent_models(store: ModelStore, count: int) -> list[str]:
    """Load the ``count`` most recently written models of ``store`` and build their certificates; their ids.

    A bundle that does not load is skipped (``/readyz`` and its queries report it as they would without this).
    """
    def written(model_id: str) -> float:
        try:
            return os.stat(store.root / model_id).st_mtime
        except OSError:
            return 0.0

    warmed = []
    for model_id in sorted(store.model_ids(), key=written, reverse=True)[:count]:
        started = time.monotonic()
        try:
            store.get_model(model_id).warm(WARM_AT_START_WAIT_S)
        except (ModelNotFound, ModelUnavailable) as exc:
            logger.warning("warm at start: skipped %s: %s", model_id, exc)
            continue
        logger.info("warm at start: %s in %.1f s", model_id, time.monotonic() - started)
        warmed.append(model_id)
    return warmed


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app serving the store named in ``settings``.

    One thread pool of ``settings.query_threads`` workers runs the chunks of
    every query, small requests' first (``settings.query_scheduling``); it is
    shut down with the app. ``settings.workers`` embedded
    ``lipsdf worker`` processes run the fit jobs, started and stopped with
    the app (never inside this process: the service does not import torch).
    """
    settings = settings or Settings()
    if settings.query_scheduling == "small_first":
        executor = SmallFirstExecutor(settings.query_threads, small_points=settings.small_request_points,
                                      small_share=settings.small_request_share)
    else:
        executor = ThreadPoolExecutor(settings.query_threads, thread_name_prefix="lipsdf-query")
    store = ModelStore(
        settings.store,
        executor,
        engine_config(settings),
        max_loaded=settings.max_loaded_models,
        max_bundle_bytes=settings.max_bundle_bytes,
    )

    jobs = JobService(open_queue(settings.store, settings.queue_url), JobFiles(settings.store),
                      JobLimits(max_queued=settings.job_max_queued, max_attempts=settings.job_max_attempts))
    supervisor = WorkerSupervisor(settings.store, settings.workers, concurrency=settings.worker_concurrency,
                                  nice=settings.worker_nice,
                                  lease_s=settings.job_lease_s, poll_s=settings.job_poll_s,
                                  queue_url=settings.queue_url, yield_to_queries=settings.fits_yield_to_queries,
                                  activity_directory=settings.query_activity_dir, min_share=settings.fit_min_share)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        supervisor.start()
        if supervisor.activity_directory is not None:
            app.state.query_activity = QueryActivity(supervisor.activity_directory)
        if settings.warm_at_start:
            # before the first connection is accepted: uvicorn listens once the lifespan has started
            await run_in_threadpool(warm_recent_models, store, settings.max_loaded_models)
        yield
        app.state.query_activity.close()
        app.state.query_activity = NoQueryActivity()
        await run_in_threadpool(supervisor.stop)
        executor.shutdown(wait=False, cancel_futures=True)

    # the Swagger UI and ReDoc assets come from an installed package: /docs works on an offline network
    app = FastAPIOffline(title="lipsdf", version="0.1.0", description=DESCRIPTION, lifespan=lifespan)
    app.state.settings = settings
    app.state.store = store
    app.state.scenes = SceneStore(settings.store, store.manifest)
    app.state.jobs = jobs
    app.state.workers = supervisor
    app.state.admission = Admission(settings.max_inflight_points)
    app.state.query_activity = NoQueryActivity()  # published from the lifespan's start
    app.state.large_requests = LargeRequestGate(settings.large_requests_running,
                                                small_points=settings.small_request_points)
    app.state.executor = executor
    install_error_handlers(app)
    app.include_router(router)
    app.include_router(scenes_router)
    app.include_router(visual_router)
    app.include_router(jobs_router)
    app.include_router(metrics_router)
    app.include_router(open_inference_router)
    # The last added runs first: request ids, logs and metrics cover refused requests too.
    app.add_middleware(APIKeyMiddleware, keys=parse_api_keys(settings.api_keys.get_secret_value()),
                       metrics_public=settings.metrics_public)
    app.add_middleware(RequestContextMiddleware)
    return app
