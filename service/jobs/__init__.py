"""Fit jobs: the persistent queue, the files of jobs, submissions and the embedded workers.

The API (``service.api.jobs``) and the worker loop (``worker.jobs``) share
the queue through the :class:`~service.jobs.queue.JobQueue` interface;
:func:`open_queue` picks the backend (the embedded SQLite queue in the store).
"""

from __future__ import annotations

from pathlib import Path

from .files import JobFiles
from .model import Job, JobSpec, Lease
from .queue import JobQueue
from .sqlite_queue import SQLiteJobQueue


def open_queue(store_root) -> JobQueue:
    """The job queue of the store at ``store_root``: ``STORE/.jobs/jobs.sqlite3``."""
    return SQLiteJobQueue(JobFiles(Path(store_root)).queue_path)


__all__ = ["Job", "JobFiles", "JobQueue", "JobSpec", "Lease", "SQLiteJobQueue", "open_queue"]
