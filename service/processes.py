"""``lipsdf serve --processes N``: several server processes on one listening socket.

One process answers every request's HTTP and Python work on one event loop
under one interpreter lock, however many query threads it has: on issue 17's
mix (bench/results/load.md, session 24) a single process used 1.4-1.6 of 2
cores, its lock held half the time, while its small requests waited 100-250
ms at the median (at half the threads' time for them). With N
processes the kernel hands each new connection to one of them, and each has
its own event loop, lock, query threads (``query_threads`` each; by default
the cores divided among them), loaded models and certificates. uvicorn's
supervisor binds the socket, starts the children, restarts one that dies or
hangs, and stops them on SIGTERM; this module is what it runs on either side.

The parent (the supervisor) runs the embedded fit workers, so there are
``workers`` of them, not N times as many, and the children start none. The
children read their configuration from the environment the parent leaves
them: the command line's options are exported as ``LIPSDF_*`` first.

Metrics: the request counters, latency histograms and point counters of every
child go to files in one directory (prometheus_client's multiprocess mode,
``PROMETHEUS_MULTIPROC_DIR``, made fresh per run and removed at exit), so
``/metrics`` from any child counts every process's requests. The gauges of
one process's state (models loaded, points in flight, large requests waiting)
are that child's.
"""

from __future__ import annotations

import contextlib
import logging
import logging.config
import os
import shutil
import tempfile
from collections.abc import Iterator

from .api.metrics import MULTIPROCESS_DIRECTORY_VARIABLE
from .config import Settings
from .core.query_activity import ACTIVITY_DIRECTORY_VARIABLE

logger = logging.getLogger("lipsdf.service")

# the import string of the children's app factory (uvicorn imports it in each child)
CHILD_APP = "lipsdf.service.processes:child_app"


def child_environment(settings: Settings, overrides: dict) -> dict[str, str]:
    """``LIPSDF_*`` variables that give a child the parent's configuration: the command line's ``overrides``, the
    threads per process the parent settled on, and no fit workers or processes of its own."""
    environment = {f"LIPSDF_{name.upper()}": str(value) for name, value in overrides.items()}
    environment["LIPSDF_QUERY_THREADS"] = str(settings.query_threads)
    environment["LIPSDF_WORKERS"] = "0"
    environment["LIPSDF_PROCESSES"] = "1"
    return environment


@contextlib.contextmanager
def shared_metrics_directory() -> Iterator[str]:
    """A fresh directory for the children's metric files, named in the environment they inherit, removed after."""
    directory = tempfile.mkdtemp(prefix="lipsdf-metrics-")
    previous = os.environ.get(MULTIPROCESS_DIRECTORY_VARIABLE)
    os.environ[MULTIPROCESS_DIRECTORY_VARIABLE] = directory
    try:
        yield directory
    finally:
        if previous is None:
            os.environ.pop(MULTIPROCESS_DIRECTORY_VARIABLE, None)
        else:
            os.environ[MULTIPROCESS_DIRECTORY_VARIABLE] = previous
        shutil.rmtree(directory, ignore_errors=True)


def serve_processes(settings: Settings, overrides: dict, uvicorn_options: dict) -> None:
    """Run ``settings.processes`` children of uvicorn's supervisor on one socket; return when they have stopped."""
    import uvicorn  # noqa: PLC0415

    from .jobs.supervisor import WorkerSupervisor  # noqa: PLC0415

    os.environ.update(child_environment(settings, overrides))
    supervisor = WorkerSupervisor(settings.store, settings.workers, concurrency=settings.worker_concurrency,
                                  nice=settings.worker_nice, lease_s=settings.job_lease_s,
                                  poll_s=settings.job_poll_s, queue_url=settings.queue_url,
                                  yield_to_queries=settings.fits_yield_to_queries,
                                  activity_directory=settings.query_activity_dir, min_share=settings.fit_min_share)
    logger.info("serving with %d processes of %d query threads each", settings.processes, settings.query_threads)
    with shared_metrics_directory():
        supervisor.start()
        if supervisor.activity_directory is not None:  # every child publishes there (it runs no workers)
            os.environ[ACTIVITY_DIRECTORY_VARIABLE] = str(supervisor.activity_directory)
        try:
            uvicorn.run(CHILD_APP, factory=True, workers=settings.processes, **uvicorn_options)
        finally:
            supervisor.stop()


def child_app():
    """The app of one child process, configured from the environment (uvicorn calls this in the child)."""
    from .allocator import tune_malloc  # noqa: PLC0415
    from .api import create_app  # noqa: PLC0415
    from .api.app import engine_config  # noqa: PLC0415
    from .api.observability import logging_config  # noqa: PLC0415
    from .core.kernel_warmup import compile_kernels  # noqa: PLC0415
    from .garbage_collection import freeze_startup_objects  # noqa: PLC0415

    settings = Settings()
    tune_malloc(settings.malloc_arena_max, settings.malloc_mmap_threshold_bytes)
    logging.config.dictConfig(logging_config(settings.log_format, settings.log_level))
    if settings.compile_kernels_at_start:
        # the parent compiled them into the cache; a child loads them before it answers its first request
        compile_kernels(engine_config(settings))
    app = create_app(settings)
    freeze_startup_objects()
    return app
