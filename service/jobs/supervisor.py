"""Embedded workers: ``lipsdf worker`` child processes kept alive by the service.

``lipsdf serve`` runs its fits in separate processes, never in the API
process: fitting imports torch (the service must run without it) and is
CPU-heavy, and a crashed or killed fit must not take the API down. The
supervisor starts the children, restarts one that dies (its job is requeued
by the lease mechanism), and stops them on shutdown: SIGTERM first, so a
running fit is put back in the queue, then SIGKILL after a grace period.
Each child also exits on its own when the service process disappears.
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

from lipsdf.service.core.query_activity import DEFAULT_MIN_SHARE, make_activity_directory

logger = logging.getLogger("lipsdf.service")

# ``lipsdf worker`` exits with this when it cannot fit here (no torch or trimesh): not restarted.
EXIT_CANNOT_RUN = 3
RESTART_DELAY_S = 2.0
CHECK_INTERVAL_S = 0.5


class WorkerSupervisor:
    """Run ``count`` ``lipsdf worker`` processes on ``store`` for as long as the service runs.

    Parameters
    ----------
    store : path
    count : int
      Worker processes.
    concurrency : int
      Fits each worker runs at once.
    nice : int
      Added to each worker's CPU niceness (``--nice``): on a machine shared
      with the service, a fit then runs on the cores queries leave idle.
    lease_s, poll_s : float
      Passed to each worker (``--lease-seconds``, ``--poll-seconds``).
    queue_url : str, optional
      The shared queue (``LIPSDF_QUEUE_URL``) the workers claim from; passed in
      their environment, not their command line, as it may hold a password.
    yield_to_queries : bool
      The workers' fits wait while the service answers queries
      (:mod:`lipsdf.service.core.query_activity`); the service publishes in
      :attr:`activity_directory`, ``activity_directory`` if given, else one
      made at :meth:`start` and removed at :meth:`stop`.
    min_share : float
      Share of the time a waiting fit is owed (``--fit-min-share``).
    """

    def __init__(self, store, count: int, *, concurrency: int = 1, nice: int = 0, lease_s: float = 30.0,
                 poll_s: float = 1.0, stop_grace_s: float = 15.0, queue_url: str | None = None,
                 yield_to_queries: bool = False, activity_directory: str | os.PathLike | None = None,
                 min_share: float = DEFAULT_MIN_SHARE):
        self.store = Path(store)
        self.count = int(count)
        self.concurrency = int(concurrency)
        self.nice = int(nice)
        self.lease_s = float(lease_s)
        self.poll_s = float(poll_s)
        self.stop_grace_s = float(stop_grace_s)
        self.queue_url = queue_url
        self.yield_to_queries = bool(yield_to_queries)
        self.activity_directory = Path(activity_directory) if activity_directory is not None else None
        self.min_share = float(min_share)
        self._made_activity_directory = False
        self._processes: list[subprocess.Popen | None] = [None] * self.count
        self._next_start = [0.0] * self.count
        self._given_up: set[int] = set()
        self._stopping = threading.Event()
        self._lock = threading.Lock()
        self._monitor: threading.Thread | None = None
        self._tag = f"{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:4]}"

    def command(self, index: int) -> list[str]:
        return [sys.executable, "-m", "lipsdf.worker.cli", "worker", "--store", str(self.store),
                "--concurrency", str(self.concurrency), "--nice", str(self.nice), "--lease-seconds", str(self.lease_s),
                "--poll-seconds", str(self.poll_s), "--parent-pid", str(os.getpid()),
                "--worker-id", f"{self._tag}-w{index}",
                *(["--query-activity-dir", str(self.activity_directory), "--fit-min-share", str(self.min_share)]
                  if self.yield_to_queries and self.activity_directory is not None else [])]

    def _spawn(self, index: int) -> None:
        env = {**os.environ, "LIPSDF_QUEUE_URL": self.queue_url} if self.queue_url else None
        process = subprocess.Popen(self.command(index), stdin=subprocess.DEVNULL, cwd=os.getcwd(), env=env)
        self._processes[index] = process
        logger.info("embedded worker %d started (pid %d)", index, process.pid)

    def start(self) -> None:
        """Start the workers and the thread that restarts dead ones."""
        if self.count == 0:
            return
        if self.yield_to_queries and self.activity_directory is None:
            self.activity_directory = make_activity_directory()
            self._made_activity_directory = True
        with self._lock:
            for index in range(self.count):
                self._spawn(index)
        self._monitor = threading.Thread(target=self._watch, name="lipsdf-worker-supervisor", daemon=True)
        self._monitor.start()

    def pids(self) -> list[int]:
        """Process ids of the running workers."""
        with self._lock:
            return [p.pid for p in self._processes if p is not None and p.poll() is None]

    def _watch(self) -> None:
        while not self._stopping.wait(CHECK_INTERVAL_S):
            with self._lock:
                if self._stopping.is_set():
                    return
                for index, process in enumerate(self._processes):
                    if index in self._given_up or process is None or process.poll() is None:
                        continue
                    code = process.returncode
                    if code == EXIT_CANNOT_RUN:
                        logger.error("embedded worker %d cannot run fits here (exit %d); not restarting it",
                                     index, code)
                        self._given_up.add(index)
                        continue
                    now = time.monotonic()
                    if self._next_start[index] == 0.0:
                        logger.warning("embedded worker %d exited with %s; restarting it", index, code)
                        self._next_start[index] = now + RESTART_DELAY_S
                    if now >= self._next_start[index]:
                        self._next_start[index] = 0.0
                        self._spawn(index)

    def stop(self) -> None:
        """SIGTERM every worker (their running fits are requeued), SIGKILL what remains after the grace period."""
        self._stopping.set()
        if self._monitor is not None:
            self._monitor.join(timeout=5)
        with self._lock:
            running = [p for p in self._processes if p is not None and p.poll() is None]
            for process in running:
                process.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + self.stop_grace_s
            for process in running:
                try:
                    process.wait(timeout=max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    logger.warning("embedded worker pid %d did not stop in %.0f s; killing it",
                                   process.pid, self.stop_grace_s)
                    process.kill()
                    process.wait()
        if self._made_activity_directory:
            shutil.rmtree(self.activity_directory, ignore_errors=True)
