"""The embedded job queue: one SQLite file in the store, shared by processes.

The database runs in WAL mode (readers never block the writer) and every
change is one ``BEGIN IMMEDIATE`` transaction, which takes SQLite's write
lock before reading: two workers claiming at the same moment are
serialised, so each queued job is handed out once. Each operation opens its
own connection, which keeps the queue safe to use from any thread and from
processes started at any time.

The file is created by the first submission; until then the queue reads as
empty (an API that never receives a job leaves the store untouched).
"""

from __future__ import annotations

import contextlib
import json
import os
import sqlite3
import statistics
import time
import uuid
from pathlib import Path

from lipsdf.service.core.errors import JobConflict, JobNotFound, QueueFull

from .model import CANCELLED, ERROR_WORKER_LOST, FAILED, QUEUED, STATES, SUCCEEDED, Job, JobSpec, Lease
from .queue import JobQueue

SCHEMA_VERSION = 1
SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    seq INTEGER NOT NULL UNIQUE,          -- submission order
    state TEXT NOT NULL,
    model_id TEXT NOT NULL,
    options TEXT NOT NULL,                -- JSON
    mesh_file TEXT NOT NULL,
    file_name TEXT NOT NULL,
    fingerprint TEXT NOT NULL,
    idempotency_key TEXT UNIQUE,
    created REAL NOT NULL,
    stage TEXT,
    progress REAL NOT NULL DEFAULT 0,
    message TEXT,
    error TEXT,                           -- JSON {"code", "message"}
    started REAL,
    finished REAL,
    attempts INTEGER NOT NULL DEFAULT 0,
    max_attempts INTEGER NOT NULL,
    worker_id TEXT,
    lease_expires REAL,
    installing INTEGER NOT NULL DEFAULT 0,
    details TEXT NOT NULL DEFAULT '{}'    -- JSON: device, timings_s, ...
);
CREATE INDEX IF NOT EXISTS jobs_by_state ON jobs (state, seq);
CREATE TABLE IF NOT EXISTS claims (       -- one row per claim: who ran what, for audits and tests
    job_id TEXT NOT NULL,
    attempt INTEGER NOT NULL,
    worker_id TEXT NOT NULL,
    claimed REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS claims_by_job ON claims (job_id);
"""

# Retry-After when the queue is full and no finished job tells how long fits take.
DEFAULT_RETRY_AFTER_S = 30
RETRY_AFTER_RANGE_S = (1, 600)

_LEASE_GUARD = "id = ? AND state = 'running' AND worker_id = ? AND attempts = ?"


def _guard(lease: Lease) -> tuple:
    return lease.job_id, lease.worker_id, lease.attempt


def _job(row: sqlite3.Row) -> Job:
    return Job(
        id=row["id"], state=row["state"], model_id=row["model_id"], options=json.loads(row["options"]),
        mesh_file=row["mesh_file"], file_name=row["file_name"], created=row["created"], stage=row["stage"],
        progress=row["progress"], message=row["message"],
        error=json.loads(row["error"]) if row["error"] else None, started=row["started"],
        finished=row["finished"], attempts=row["attempts"], max_attempts=row["max_attempts"],
        worker_id=row["worker_id"], lease_expires=row["lease_expires"], installing=bool(row["installing"]),
        details=json.loads(row["details"]),
    )


class SQLiteJobQueue(JobQueue):
    """The :class:`~lipsdf.service.jobs.queue.JobQueue` in one SQLite file.

    Parameters
    ----------
    path : path
      The database file (its folder is created with it).
    clock : callable
      Seconds since the epoch; leases compare across processes, so wall time.
    """

    def __init__(self, path, clock=time.time):
        self.path = Path(path)
        self._clock = clock

    # ------------------------------------------------------------ plumbing
    def _open(self) -> sqlite3.Connection:
        conn = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
        conn.row_factory = sqlite3.Row
        conn.execute("PRAGMA busy_timeout = 30000")
        conn.execute("PRAGMA synchronous = FULL")
        return conn

    def _create(self) -> None:
        """Make the database complete under a temporary name, then link it into place.

        Readers treat a missing file as an empty queue, so the file must never
        be seen without its tables; linking fails if another process won the
        race, and its database is kept.
        """
        self.path.parent.mkdir(parents=True, exist_ok=True)
        staged = self.path.with_name(f"{self.path.name}.new-{uuid.uuid4().hex[:8]}")
        conn = sqlite3.connect(staged, isolation_level=None)
        try:
            conn.executescript(SCHEMA)
            conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            conn.execute("PRAGMA journal_mode = WAL")
        finally:
            conn.close()
        try:
            os.link(staged, self.path)
        except FileExistsError:
            pass
        finally:
            os.unlink(staged)

    @contextlib.contextmanager
    def _read(self):
        """A connection for reading, or None while the database does not exist."""
        if not self.path.exists():
            yield None
            return
        conn = self._open()
        try:
            yield conn
        finally:
            conn.close()

    @contextlib.contextmanager
    def _write(self):
        """One immediate transaction: committed on success, rolled back on any error."""
        if not self.path.exists():
            self._create()
        conn = self._open()
        try:
            conn.execute("BEGIN IMMEDIATE")
            try:
                yield conn
            except BaseException:
                conn.execute("ROLLBACK")
                raise
            conn.execute("COMMIT")
        finally:
            conn.close()

    @staticmethod
    def _fetch(conn: sqlite3.Connection, job_id: str) -> Job:
        row = conn.execute("SELECT * FROM jobs WHERE id = ?", (job_id,)).fetchone()
        if row is None:
            raise JobNotFound(f"no job {job_id!r}")
        return _job(row)

    @staticmethod
    def _merge_details(conn: sqlite3.Connection, job_id: str, details: dict | None) -> str | None:
        """The job's details JSON with ``details`` merged in (None when there is nothing to merge)."""
        if not details:
            return None
        row = conn.execute("SELECT details FROM jobs WHERE id = ?", (job_id,)).fetchone()
        merged = json.loads(row["details"]) if row else {}
        merged.update(details)
        return json.dumps(merged)

    def _retry_after(self, conn: sqlite3.Connection) -> int:
        """Seconds until a slot likely opens: the median run time of recent fits."""
        rows = conn.execute("SELECT finished - started AS took FROM jobs WHERE state = 'succeeded' "
                            "AND started IS NOT NULL ORDER BY finished DESC LIMIT 10").fetchall()
        if not rows:
            return DEFAULT_RETRY_AFTER_S
        low, high = RETRY_AFTER_RANGE_S
        return int(min(high, max(low, round(statistics.median(row["took"] for row in rows)))))

    # ------------------------------------------------------------ API side
    def submit(self, spec: JobSpec, *, idempotency_key: str | None = None,
               max_queued: int | None = None) -> tuple[Job, bool]:
        with self._write() as conn:
            if idempotency_key is not None:
                row = conn.execute("SELECT * FROM jobs WHERE idempotency_key = ?", (idempotency_key,)).fetchone()
                if row is not None:
                    if row["fingerprint"] != spec.fingerprint:
                        raise JobConflict("this Idempotency-Key was already used for a different request "
                                          f"(job {row['id']}); use a new key for a new job")
                    return _job(row), False
            if max_queued is not None:
                waiting = conn.execute("SELECT COUNT(*) FROM jobs WHERE state = 'queued'").fetchone()[0]
                if waiting >= max_queued:
                    raise QueueFull(f"{waiting} jobs are already queued (the limit is {max_queued}); "
                                    "try again later", retry_after_s=self._retry_after(conn))
            job_id = uuid.uuid4().hex[:16]
            seq = conn.execute("SELECT COALESCE(MAX(seq), 0) + 1 FROM jobs").fetchone()[0]
            conn.execute(
                "INSERT INTO jobs (id, seq, state, model_id, options, mesh_file, file_name, fingerprint, "
                "idempotency_key, created, message, max_attempts) VALUES (?, ?, 'queued', ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (job_id, seq, spec.model_id, json.dumps(spec.options), spec.mesh_file, spec.file_name,
                 spec.fingerprint, idempotency_key, self._clock(), "waiting for a worker", spec.max_attempts))
            return self._fetch(conn, job_id), True

    def get(self, job_id: str) -> Job:
        with self._read() as conn:
            if conn is None:
                raise JobNotFound(f"no job {job_id!r}")
            return self._fetch(conn, job_id)

    def list(self, state: str | None = None, limit: int = 100) -> list[Job]:
        if state is not None and state not in STATES:
            raise ValueError(f"unknown job state {state!r}")
        with self._read() as conn:
            if conn is None:
                return []
            if state is None:
                rows = conn.execute("SELECT * FROM jobs ORDER BY seq DESC LIMIT ?", (limit,)).fetchall()
            else:
                rows = conn.execute("SELECT * FROM jobs WHERE state = ? ORDER BY seq DESC LIMIT ?",
                                    (state, limit)).fetchall()
            return [_job(row) for row in rows]

    def cancel(self, job_id: str) -> Job:
        with self._write() as conn:
            job = self._fetch(conn, job_id)
            if job.state == CANCELLED:
                return job
            if job.state in (SUCCEEDED, FAILED):
                raise JobConflict(f"job {job_id} already {job.state}; only queued or running jobs can be cancelled")
            if job.installing:
                raise JobConflict(f"job {job_id} is installing its finished model and can no longer be cancelled")
            message = "cancelled before it started" if job.state == QUEUED else "cancelled while running"
            conn.execute("UPDATE jobs SET state = 'cancelled', finished = ?, message = ?, lease_expires = NULL "
                         "WHERE id = ?", (self._clock(), message, job_id))
            return self._fetch(conn, job_id)

    def counts(self) -> dict[str, int]:
        counts = dict.fromkeys(STATES, 0)
        with self._read() as conn:
            if conn is not None:
                for row in conn.execute("SELECT state, COUNT(*) AS n FROM jobs GROUP BY state"):
                    counts[row["state"]] = row["n"]
        return counts

    def claims(self, job_id: str | None = None) -> list[dict]:
        """The claim log (job_id, attempt, worker_id, claimed), oldest first."""
        with self._read() as conn:
            if conn is None:
                return []
            query = "SELECT * FROM claims" + (" WHERE job_id = ?" if job_id else "") + " ORDER BY claimed"
            return [dict(row) for row in conn.execute(query, (job_id,) if job_id else ())]

    # ------------------------------------------------------------ worker side
    def _requeue_expired(self, conn: sqlite3.Connection, now: float) -> list[str]:
        expired = conn.execute("SELECT * FROM jobs WHERE state = 'running' AND lease_expires < ?", (now,)).fetchall()
        for row in expired:
            if row["attempts"] >= row["max_attempts"]:
                error = {"code": ERROR_WORKER_LOST,
                         "message": f"the worker running this job stopped responding (its lease expired) on "
                                    f"{row['attempts']} of {row['max_attempts']} allowed attempts; giving up"}
                conn.execute("UPDATE jobs SET state = 'failed', finished = ?, error = ?, message = ?, "
                             "lease_expires = NULL, installing = 0 WHERE id = ?",
                             (now, json.dumps(error), error["message"], row["id"]))
            else:
                message = (f"requeued: worker {row['worker_id']} stopped responding "
                           f"(attempt {row['attempts']} of {row['max_attempts']})")
                conn.execute("UPDATE jobs SET state = 'queued', stage = NULL, message = ?, worker_id = NULL, "
                             "lease_expires = NULL, installing = 0 WHERE id = ?", (message, row["id"]))
        return [row["id"] for row in expired]

    def requeue_expired(self) -> list[str]:
        with self._read() as conn:
            # Most calls find nothing: check without taking the write lock.
            if conn is None or conn.execute("SELECT 1 FROM jobs WHERE state = 'running' AND lease_expires < ? "
                                            "LIMIT 1", (self._clock(),)).fetchone() is None:
                return []
        with self._write() as conn:
            return self._requeue_expired(conn, self._clock())

    def claim(self, worker_id: str, lease_s: float) -> tuple[Job, Lease] | None:
        if not self.path.exists():
            return None
        with self._write() as conn:
            now = self._clock()
            self._requeue_expired(conn, now)
            row = conn.execute("SELECT id FROM jobs WHERE state = 'queued' ORDER BY seq LIMIT 1").fetchone()
            if row is None:
                return None
            # a claimed job is in the fit's first stage until its worker reports: never running in no stage
            conn.execute("UPDATE jobs SET state = 'running', worker_id = ?, attempts = attempts + 1, "
                         "lease_expires = ?, started = COALESCE(started, ?), stage = 'loading', "
                         "message = 'starting' WHERE id = ?",
                         (worker_id, now + lease_s, now, row["id"]))
            job = self._fetch(conn, row["id"])
            conn.execute("INSERT INTO claims (job_id, attempt, worker_id, claimed) VALUES (?, ?, ?, ?)",
                         (job.id, job.attempts, worker_id, now))
            return job, Lease(job.id, worker_id, job.attempts)

    def heartbeat(self, lease: Lease, lease_s: float) -> bool:
        with self._write() as conn:
            cursor = conn.execute(f"UPDATE jobs SET lease_expires = ? WHERE {_LEASE_GUARD}",
                                  (self._clock() + lease_s, *_guard(lease)))
            return cursor.rowcount == 1

    def update_progress(self, lease: Lease, lease_s: float, stage: str, progress: float, message: str,
                        details: dict | None = None) -> bool:
        with self._write() as conn:
            merged = self._merge_details(conn, lease.job_id, details)
            cursor = conn.execute(
                "UPDATE jobs SET stage = ?, progress = MAX(progress, ?), message = ?, lease_expires = ?, "
                f"details = COALESCE(?, details) WHERE {_LEASE_GUARD}",
                (stage, min(max(float(progress), 0.0), 1.0), message, self._clock() + lease_s, merged,
                 *_guard(lease)))
            return cursor.rowcount == 1

    def begin_install(self, lease: Lease) -> bool:
        with self._write() as conn:
            cursor = conn.execute(f"UPDATE jobs SET installing = 1, message = 'installing the model' "
                                  f"WHERE {_LEASE_GUARD}", _guard(lease))
            return cursor.rowcount == 1

    def complete(self, lease: Lease, details: dict | None = None) -> bool:
        with self._write() as conn:
            merged = self._merge_details(conn, lease.job_id, details)
            cursor = conn.execute(
                "UPDATE jobs SET state = 'succeeded', progress = 1, message = 'done', finished = ?, "
                f"lease_expires = NULL, installing = 0, details = COALESCE(?, details) WHERE {_LEASE_GUARD}",
                (self._clock(), merged, *_guard(lease)))
            return cursor.rowcount == 1

    def fail(self, lease: Lease, code: str, message: str, details: dict | None = None) -> bool:
        with self._write() as conn:
            merged = self._merge_details(conn, lease.job_id, details)
            cursor = conn.execute(
                "UPDATE jobs SET state = 'failed', error = ?, message = ?, finished = ?, lease_expires = NULL, "
                f"installing = 0, details = COALESCE(?, details) WHERE {_LEASE_GUARD}",
                (json.dumps({"code": code, "message": message}), message, self._clock(), merged, *_guard(lease)))
            return cursor.rowcount == 1

    def release(self, lease: Lease, message: str) -> bool:
        with self._write() as conn:
            cursor = conn.execute(
                "UPDATE jobs SET state = 'queued', stage = NULL, message = ?, worker_id = NULL, "
                f"attempts = attempts - 1, lease_expires = NULL, installing = 0 WHERE {_LEASE_GUARD}",
                (message, *_guard(lease)))
            return cursor.rowcount == 1
