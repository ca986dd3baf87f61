"""``lipsdf serve``: run the HTTP query service over a store of bundles."""

from __future__ import annotations

import argparse
import logging
import logging.config
import sys
from pathlib import Path

from pydantic import ValidationError

from .cli_support import EXIT_FAILED, unwritable_store

logger = logging.getLogger("lipsdf.service")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lipsdf serve",
        description="Serve the model bundles in a store directory over HTTP. Every option can also be set "
                    "through the environment (LIPSDF_STORE, LIPSDF_HOST, ...); options given here win.")
    parser.add_argument("--store", type=Path, metavar="DIR", help="directory of bundles (default: ./store)")
    parser.add_argument("--host", help="address to listen on (default: 127.0.0.1)")
    parser.add_argument("--port", type=int, help="TCP port (default: 8000)")
    parser.add_argument("--processes", type=int, metavar="N",
                        help="server processes sharing the port, each with its own query threads (default: 1)")
    parser.add_argument("--query-threads", type=int, metavar="N",
                        help="threads running query chunks, per process (default: CPU cores / processes)")
    parser.add_argument("--onnx-threads", type=int, metavar="N", help="onnxruntime threads per chunk (default: 1)")
    parser.add_argument("--max-points", type=int, metavar="N", help="most points per request (default: 2000000)")
    parser.add_argument("--max-loaded-models", type=int, metavar="N", help="models kept loaded (default: 4)")
    parser.add_argument("--workers", type=int, metavar="N",
                        help="embedded worker processes running fit jobs (default: 1)")
    parser.add_argument("--no-worker", dest="workers", action="store_const", const=0,
                        help="start no worker: fit jobs wait for a separate `lipsdf worker --store DIR`")
    parser.add_argument("--log-level", choices=["critical", "error", "warning", "info", "debug"],
                        help="log level (default: info)")
    return parser


def serve_main(argv: list[str]) -> int:
    """Entry point of ``lipsdf serve``; returns the exit status."""
    args = build_parser().parse_args(argv)
    from lipsdf.service.config import Settings  # noqa: PLC0415 - keep --help fast

    overrides = {name: value for name, value in vars(args).items() if value is not None}
    try:
        settings = Settings(**overrides)
    except ValidationError as exc:
        print(f"lipsdf serve: invalid configuration:\n{exc}")
        return 2
    problem = unwritable_store(settings.store)
    if problem:
        print(f"lipsdf serve: error: {problem}", file=sys.stderr)
        return EXIT_FAILED
    from lipsdf.service.allocator import tune_malloc  # noqa: PLC0415

    # before any thread exists: arenas are made per thread as they start allocating
    tune_malloc(settings.malloc_arena_max, settings.malloc_mmap_threshold_bytes)
    import uvicorn  # noqa: PLC0415

    from lipsdf.service.api import create_app  # noqa: PLC0415
    from lipsdf.service.api.app import engine_config  # noqa: PLC0415
    from lipsdf.service.api.observability import logging_config  # noqa: PLC0415
    from lipsdf.service.core.kernel_warmup import compile_kernels  # noqa: PLC0415
    from lipsdf.service.garbage_collection import freeze_startup_objects  # noqa: PLC0415

    logging.config.dictConfig(logging_config(settings.log_format, settings.log_level))
    if settings.compile_kernels_at_start:
        # before the socket opens: a first request must not wait seconds for the kernels (kernel_warmup)
        logger.info("compiled the query kernels in %.1f s", compile_kernels(engine_config(settings)))
    # The app logs one line per request itself (with its request id), so uvicorn's access log is off.
    uvicorn_options = dict(host=settings.host, port=settings.port, log_level=settings.log_level,
                           log_config=logging_config(settings.log_format, settings.log_level), access_log=False,
                           timeout_keep_alive=settings.timeout_keep_alive_s,
                           timeout_graceful_shutdown=settings.graceful_shutdown_s,
                           limit_concurrency=settings.limit_concurrency)
    if settings.processes > 1:
        from lipsdf.service.processes import serve_processes  # noqa: PLC0415

        serve_processes(settings, overrides, uvicorn_options)
        return 0
    app = create_app(settings)
    freeze_startup_objects()
    uvicorn.run(app, **uvicorn_options)
    return 0
