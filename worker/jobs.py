"""``lipsdf worker --store DIR``: run the fit jobs queued in a store.

Each of ``--concurrency`` slots loops: claim a job (atomically, with a
lease), fit it into the job's staging folder inside the store, then move the
finished bundle to ``STORE/<model_id>`` with one rename, so a model appears
only once complete. While a fit runs, a heartbeat thread renews the lease;
progress goes to the queue at most every PROGRESS_INTERVAL_S (and at every
stage change), and each answer says whether the job is still ours: a job
cancelled through the API, or requeued because our lease lapsed, stops at
the fit's next progress poll and leaves nothing in the store.

SIGTERM or SIGINT stops the worker cleanly: running fits stop and their jobs
go back to the queue without using up an attempt. A worker killed outright
leaves its job running until the lease expires; the next claim (or API read)
requeues it, up to the job's attempt cap (see lipsdf.service.jobs.queue).

Torch and the fitting stack are imported once the first job is waiting, so
an idle worker starts in a fraction of a second.
"""

from __future__ import annotations

import argparse
import importlib.util
import logging
import logging.config
import os
import shutil
import signal
import socket
import sys
import threading
import time
import uuid
from pathlib import Path

from lipsdf.service.core.bundle import install_directory
from lipsdf.service.core.fit_config import config_from_options
from lipsdf.service.core.query_activity import WAITING_MESSAGE, FitPacer
from lipsdf.service.jobs import JobFiles, JobQueue, open_queue
from lipsdf.service.jobs.model import ERROR_FIT_FAILED, ERROR_INTERNAL, Job, Lease

logger = logging.getLogger("lipsdf.worker")

PROGRESS_INTERVAL_S = 0.5  # most frequent progress write per job (stage changes are always written)
SWEEP_INTERVAL_S = 60.0
EXIT_CANNOT_RUN = 3  # the supervisor does not restart a worker exiting with this


class _Attempt:
    """One running attempt of a job: its lease, heartbeat and progress reports.

    ``should_stop`` is what the fit polls; it turns true once the queue says
    the job is no longer ours (``lost``) or the worker is shutting down.
    """

    def __init__(self, queue: JobQueue, lease: Lease, lease_s: float, shutting_down: threading.Event,
                 pacer: FitPacer | None = None):
        self.queue = queue
        self.pacer = pacer
        self._overall = 0.0
        self._message = ""
        self.lease = lease
        self.lease_s = lease_s
        self.lost = threading.Event()
        self._shutting_down = shutting_down
        self._done = threading.Event()
        self._last_write = 0.0
        self._stage = None
        self._stage_started = time.perf_counter()
        self.timings: dict[str, float] = {}
        self.details: dict = {}
        # Renew well before expiry, and often enough that a cancel is seen within seconds.
        self._heartbeat = threading.Thread(target=self._beat, args=(min(lease_s / 3.0, 2.0),), daemon=True,
                                           name=f"heartbeat-{lease.job_id}")
        self._heartbeat.start()

    def _beat(self, interval: float) -> None:
        while not self._done.wait(interval):
            try:
                if not self.queue.heartbeat(self.lease, self.lease_s):
                    self.lost.set()
            except Exception:  # a busy or briefly unreadable database: try again next beat
                logger.warning("heartbeat for job %s failed", self.lease.job_id, exc_info=True)

    def should_stop(self) -> bool:
        return self.lost.is_set() or self._shutting_down.is_set()

    def pause_point(self) -> None:
        """Wait here while the server on this host answers queries (a no-op without a pacer)."""
        if self.pacer is not None:
            self.pacer.pause_point(on_wait=self._on_wait, interrupted=self.should_stop)

    def _on_wait(self, waiting: bool) -> None:
        message = WAITING_MESSAGE if waiting else self._message
        try:
            if not self.queue.update_progress(self.lease, self.lease_s, self._stage or "loading", self._overall,
                                              message, None):
                self.lost.set()
        except Exception:
            logger.warning("progress report for job %s failed", self.lease.job_id, exc_info=True)
        self._last_write = time.perf_counter()

    def on_update(self, stage: str, stage_fraction: float, overall: float, message: str) -> None:
        self._overall, self._message = overall, message
        now = time.perf_counter()
        stage_changed = stage != self._stage
        if stage_changed:
            if self._stage is not None:
                self.timings[self._stage] = round(self.timings.get(self._stage, 0.0) + now - self._stage_started, 3)
            self._stage, self._stage_started = stage, now
        if not stage_changed and now - self._last_write < PROGRESS_INTERVAL_S:
            return
        self._last_write = now
        details = {**self.details, "timings_s": self.timings} if stage_changed else None
        try:
            if not self.queue.update_progress(self.lease, self.lease_s, stage, overall, message, details):
                self.lost.set()
        except Exception:  # a report that cannot be written must not fail the fit; the heartbeat keeps the lease
            logger.warning("progress report for job %s failed", self.lease.job_id, exc_info=True)

    def close(self) -> None:
        self._done.set()
        self._heartbeat.join(timeout=5)


class JobWorker:
    """Runs the jobs of one store's queue until stopped.

    Parameters
    ----------
    store : path
    queue : JobQueue
    worker_id : str
      Unique per process; each slot appends ``/<slot>``.
    concurrency : int
      Fits run at once.
    lease_s, poll_s : float
    parent_pid : int, optional
      Stop when this process is gone (embedded workers follow their service).
    """

    def __init__(self, store, queue: JobQueue, *, worker_id: str, concurrency: int = 1, lease_s: float = 30.0,
                 poll_s: float = 1.0, parent_pid: int | None = None, pacer: FitPacer | None = None):
        self.store = Path(store)
        self.pacer = pacer
        self.queue = queue
        self.files = JobFiles(self.store)
        self.worker_id = worker_id
        self.concurrency = int(concurrency)
        self.lease_s = float(lease_s)
        self.poll_s = float(poll_s)
        self.parent_pid = parent_pid
        self.stopping = threading.Event()
        self._stack_loaded = threading.Event()
        self._stack_lock = threading.Lock()

    def stop(self) -> None:
        self.stopping.set()

    def run(self) -> None:
        """Run ``concurrency`` slots until :meth:`stop` (or the parent process is gone)."""
        slots = [threading.Thread(target=self._slot, args=(index,), name=f"fit-slot-{index}", daemon=True)
                 for index in range(self.concurrency)]
        for slot in slots:
            slot.start()
        next_sweep = 0.0
        while any(slot.is_alive() for slot in slots):
            if self.parent_pid is not None and os.getppid() != self.parent_pid:
                logger.info("worker %s: the service (pid %d) is gone; stopping", self.worker_id, self.parent_pid)
                self.stop()
            if time.monotonic() >= next_sweep:
                self._sweep()
                next_sweep = time.monotonic() + SWEEP_INTERVAL_S
            for slot in slots:
                slot.join(timeout=self.poll_s / max(1, len(slots)))

    def _sweep(self) -> None:
        try:
            self.files.sweep(self.queue)
        except Exception:
            logger.warning("worker %s: sweeping job files failed", self.worker_id, exc_info=True)

    def _load_fitting_stack_when_needed(self) -> None:
        """Import torch and the fit pipeline once a job is waiting, before claiming it.

        Importing holds the interpreter for seconds at a time; done under a
        lease it could starve the heartbeat and let a short lease lapse.
        """
        if self._stack_loaded.is_set() or not self.queue.counts()["queued"]:
            return
        if self.pacer is not None:  # importing torch is seconds of CPU: not while queries run
            self.pacer.pause_point(interrupted=self.stopping.is_set)
        with self._stack_lock:
            if not self._stack_loaded.is_set():
                import lipsdf.worker.fit  # noqa: F401, PLC0415
                import lipsdf.service.core.mesh_input  # noqa: F401, PLC0415

                self._stack_loaded.set()

    def _slot(self, index: int) -> None:
        slot_id = f"{self.worker_id}/{index}"
        while not self.stopping.is_set():
            try:
                self._load_fitting_stack_when_needed()
                claimed = self.queue.claim(slot_id, self.lease_s)
            except Exception:
                logger.warning("worker %s: claiming failed; retrying", slot_id, exc_info=True)
                claimed = None
            if claimed is None:
                self.stopping.wait(self.poll_s)
                continue
            job, lease = claimed
            logger.info("worker %s: job %s claimed (attempt %d of %d), model %s", slot_id, job.id, lease.attempt,
                        job.max_attempts, job.model_id)
            self.run_job(job, lease)

    def run_job(self, job: Job, lease: Lease) -> None:
        """Fit one claimed job and record how it ended."""
        attempt = _Attempt(self.queue, lease, self.lease_s, self.stopping, self.pacer)
        staging = self.files.staging_folder(job.id, lease.attempt)
        try:
            outcome = self._fit(job, lease, attempt, staging)
        finally:
            attempt.close()
            shutil.rmtree(staging, ignore_errors=True)
        logger.info("worker %s: job %s %s", lease.worker_id, job.id, outcome)
        try:
            if self.queue.get(job.id).done:
                self.files.remove_upload(job.mesh_file)
        except Exception:
            logger.warning("worker %s: could not check job %s", lease.worker_id, job.id, exc_info=True)

    def _fit(self, job: Job, lease: Lease, attempt: _Attempt, staging: Path) -> str:
        started = time.perf_counter()
        attempt.on_update("loading", 0.0, 0.0, f"reading {job.file_name}")
        waited_before = self.pacer.waited_s if self.pacer is not None else 0.0
        from lipsdf.service.core.mesh_input import MeshError, load_mesh_bytes  # noqa: PLC0415 - the fitting stack
        from lipsdf.worker.detail import SolverError  # noqa: PLC0415
        from lipsdf.worker.export import ExportError  # noqa: PLC0415
        from lipsdf.worker.fit import FitCancelled, FitError, Reporter, fit_mesh  # noqa: PLC0415
        from lipsdf.worker.train import resolve_device  # noqa: PLC0415

        # a job claimed before the worker saw it queued imports the stack here: later claims must not wait to
        # import it again (beside a busy server they waited a whole 18 s min-share slice before claiming)
        self._stack_loaded.set()
        try:
            config = config_from_options(job.options)
            attempt.details["device"] = resolve_device(config.device).type
            if attempt.details["device"] != "cpu":  # a GPU fit leaves the server's cores alone: it need not wait
                attempt.pacer = None
            attempt.pause_point()
            mesh = load_mesh_bytes(self.files.upload_path(job.mesh_file).read_bytes(), job.file_name)
            result = fit_mesh(mesh, staging / job.model_id, config, name=job.model_id,
                              reporter=Reporter(attempt.on_update, attempt.should_stop, attempt.pause_point),
                              timings={"loading": time.perf_counter() - started})
            fit = result.bundle.manifest["fit"]
            # The summary's timings include writing the bundle, which the manifest cannot.
            details = {"device": fit["device"], "threads": fit["threads"],
                       "timings_s": result.summary.get("timings_s", fit["timings_s"]), "worker_id": lease.worker_id}
            if attempt.pacer is not None:  # the process's total: exact with one slot, an upper bound with several
                details["waited_for_queries_s"] = round(self.pacer.waited_s - waited_before, 3)
            if not self.queue.begin_install(lease):
                return "finished but is no longer ours (cancelled or requeued): bundle discarded"
            install_directory(staging / job.model_id, self.store / job.model_id)
            self.queue.complete(lease, details)
            return f"succeeded: model {job.model_id} installed"
        except FitCancelled:
            if attempt.lost.is_set():
                return "stopped: cancelled or no longer ours; nothing written"
            self.queue.release(lease, "requeued: its worker shut down")
            return "stopped by shutdown: requeued"
        except FileNotFoundError as exc:
            if attempt.lost.is_set() or self.queue.get(job.id).done:
                return "stopped: cancelled before its mesh was read"
            self.queue.fail(lease, ERROR_INTERNAL, f"the job's files are missing: {exc}", attempt.details)
            return "failed: files missing"
        except (MeshError, FitError, SolverError, ExportError, ValueError, RuntimeError, OSError) as exc:
            self.queue.fail(lease, ERROR_FIT_FAILED, str(exc) or exc.__class__.__name__, attempt.details)
            return f"failed: {exc}"
        except Exception as exc:
            logger.exception("worker %s: job %s crashed", lease.worker_id, job.id)
            self.queue.fail(lease, ERROR_INTERNAL, f"internal error: {exc.__class__.__name__}: {exc}",
                            attempt.details)
            return "failed: internal error"


def _default_worker_id() -> str:
    return f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:6]}"


def lower_priority(increment: int) -> None:
    """Add ``increment`` to the niceness of every thread of this process.

    Linux keeps a niceness per thread, and a thread takes its niceness from the one that starts it: the threads
    that exist now (numpy's BLAS pool starts at import) are set one by one, and those started later (torch's)
    follow the main thread.
    """
    if not increment:
        return
    tasks = Path("/proc/self/task")
    if not tasks.is_dir():
        if hasattr(os, "nice"):  # not on Windows
            os.nice(increment)
        return
    for task in tasks.iterdir():
        thread = int(task.name)
        try:
            os.setpriority(os.PRIO_PROCESS, thread, min(os.getpriority(os.PRIO_PROCESS, thread) + increment, 19))
        except ProcessLookupError:  # the thread ended while listed
            continue


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lipsdf worker",
        description="Run the fit jobs queued in a store (submitted through POST /v1/jobs). Several workers, on "
                    "one machine or sharing the store's volume, can serve one store; each job runs once. "
                    "Defaults come from the LIPSDF_ environment like `lipsdf serve`.")
    parser.add_argument("--store", type=Path, metavar="DIR", help="store directory (default: ./store)")
    parser.add_argument("--concurrency", type=int, metavar="N", help="fits run at once (default: 1)")
    parser.add_argument("--nice", type=int, metavar="N",
                        help="add N (0-19) to this process's CPU niceness, so fits yield the cores to a service "
                             "on the same machine (default: 10, LIPSDF_WORKER_NICE)")
    parser.add_argument("--lease-seconds", type=float, metavar="S",
                        help="a claim lapses after S seconds without a heartbeat (default: 30)")
    parser.add_argument("--poll-seconds", type=float, metavar="S", help="idle wait between looks at the queue (default: 1)")
    parser.add_argument("--query-activity-dir", type=Path, metavar="DIR",
                        help="fits wait while a server publishing in DIR (LIPSDF_QUERY_ACTIVITY_DIR, set for "
                             "`lipsdf serve` too) answers queries; embedded workers get their service's")
    parser.add_argument("--fit-min-share", type=float, metavar="S",
                        help="share of the time a fit waiting for queries is owed (default: 0.1, "
                             "LIPSDF_FIT_MIN_SHARE)")
    parser.add_argument("--worker-id", help="name in logs and job records (default: host-pid-random)")
    parser.add_argument("--parent-pid", type=int, help=argparse.SUPPRESS)  # embedded workers follow their service
    return parser


def worker_main(argv: list[str]) -> int:
    """Entry point of ``lipsdf worker``; returns the exit status."""
    args = build_parser().parse_args(argv)
    from pydantic import ValidationError  # noqa: PLC0415

    from lipsdf.service.api.observability import logging_config  # noqa: PLC0415
    from lipsdf.service.cli_support import unwritable_store  # noqa: PLC0415
    from lipsdf.service.config import Settings  # noqa: PLC0415

    overrides = {"store": args.store, "worker_concurrency": args.concurrency,
                 "worker_nice": args.nice, "job_lease_s": args.lease_seconds,
                 "job_poll_s": args.poll_seconds, "query_activity_dir": args.query_activity_dir,
                 "fit_min_share": args.fit_min_share}
    try:
        settings = Settings(**{name: value for name, value in overrides.items() if value is not None})
    except ValidationError as exc:
        print(f"lipsdf worker: invalid configuration:\n{exc}", file=sys.stderr)
        return 2
    missing = [name for name in ("torch", "trimesh") if importlib.util.find_spec(name) is None]
    if missing:
        print(f"lipsdf worker: cannot fit here: {', '.join(missing)} not installed (install lipsdf[worker])",
              file=sys.stderr)
        return EXIT_CANNOT_RUN
    problem = unwritable_store(settings.store)
    if problem:
        print(f"lipsdf worker: error: {problem}", file=sys.stderr)
        return EXIT_CANNOT_RUN
    lower_priority(settings.worker_nice)
    # the same lines as the server's (LIPSDF_LOG_FORMAT: json or text), so one output holds one format
    logging.config.dictConfig(logging_config(settings.log_format, settings.log_level))
    worker = JobWorker(settings.store, open_queue(settings.store, settings.queue_url), worker_id=args.worker_id or _default_worker_id(),
                       concurrency=settings.worker_concurrency, lease_s=settings.job_lease_s,
                       poll_s=settings.job_poll_s, parent_pid=args.parent_pid,
                       pacer=(FitPacer(settings.query_activity_dir, min_share=settings.fit_min_share)
                              if settings.fits_yield_to_queries and settings.query_activity_dir is not None else None))
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: worker.stop())
    logger.info("worker %s: serving store %s (%d slot(s), lease %.3g s)", worker.worker_id, settings.store,
                worker.concurrency, worker.lease_s)
    worker.run()
    logger.info("worker %s: stopped", worker.worker_id)
    return 0
