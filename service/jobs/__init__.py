"""Fit jobs: the persistent queue, the files of jobs, submissions and the embedded workers.

The API (``lipsdf.service.api.jobs``) and the worker loop (``lipsdf.worker.jobs``) share
the queue through the :class:`~lipsdf.service.jobs.queue.JobQueue` interface;
:func:`open_queue` picks the backend: the embedded SQLite queue in the store,
or the Redis queue (``lipsdf.service.jobs.redis_queue``) when a ``redis://`` URL is given.
"""

from __future__ import annotations

from pathlib import Path

from .files import JobFiles
from .model import Job, JobSpec, Lease
from .queue import JobQueue
from .sqlite_queue import SQLiteJobQueue


REDIS_SCHEMES = ("redis://", "rediss://", "unix://")


def open_queue(store_root, queue_url: str | None = None) -> JobQueue:
    """The job queue of the store at ``store_root``.

    With ``queue_url`` (``LIPSDF_QUEUE_URL``) a Redis URL, the Redis queue
    shared by every machine; otherwise ``STORE/.jobs/jobs.sqlite3``.
    """
    if queue_url:
        if not queue_url.startswith(REDIS_SCHEMES):
            raise ValueError(f"unsupported queue URL {queue_url!r}: expected redis://, rediss:// or unix://")
        from .redis_queue import RedisJobQueue  # noqa: PLC0415 - redis is only needed when configured

        return RedisJobQueue(queue_url)
    return SQLiteJobQueue(JobFiles(Path(store_root)).queue_path)


__all__ = ["Job", "JobFiles", "JobQueue", "JobSpec", "Lease", "SQLiteJobQueue", "open_queue"]
