"""The job queue interface: what the API and the workers need from a backend.

:class:`~lipsdf.service.jobs.sqlite_queue.SQLiteJobQueue` (the default, a file in
the store) implements it; a distributed backend (Redis) implements the same
methods with the same guarantees:

* **Runs once.** :meth:`JobQueue.claim` hands a queued job to exactly one
  worker (atomically) and returns a :class:`~lipsdf.service.jobs.model.Lease`.
  Every later worker call passes that lease and is a no-op returning False
  once the job is no longer running under it (cancelled, requeued after the
  lease expired, finished), so a stale worker cannot clobber the job.
* **Leases.** A running job's lease must be renewed (:meth:`heartbeat`, and
  every :meth:`update_progress`) before it expires. :meth:`requeue_expired`
  puts a job whose lease expired back in the queue, or fails it with error
  code ``worker_lost`` once it has been claimed ``max_attempts`` times. Each
  claim counts as an attempt; :meth:`release` (a worker shutting down
  cleanly) gives the attempt back.
* **Monotonic progress.** ``progress`` never decreases, across attempts too.
* **Cancel.** A queued job is cancelled at once and is never claimed; a
  running job is marked cancelled at once, and its worker learns it from the
  False answer of its next heartbeat or progress update and stops. Once its
  worker has called :meth:`begin_install` (the finished bundle is being
  moved into the store) a job can no longer be cancelled.
* **Durable.** Submitted jobs survive restarts of the API and the workers.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from .model import Job, JobSpec, Lease


class JobQueue(ABC):
    """A persistent queue of fit jobs shared by the API and any number of workers."""

    # ------------------------------------------------------------ API side
    @abstractmethod
    def submit(self, spec: JobSpec, *, idempotency_key: str | None = None,
               max_queued: int | None = None) -> tuple[Job, bool]:
        """Queue a job; return ``(job, created)``.

        With an ``idempotency_key`` already used, return the job created with
        it and ``created=False`` (nothing is queued); a key reused for a
        different request (other fingerprint) raises JobConflict.

        Raises
        ------
        QueueFull
          ``max_queued`` jobs are already waiting.
        JobConflict
        """

    @abstractmethod
    def get(self, job_id: str) -> Job:
        """The job; raise JobNotFound."""

    @abstractmethod
    def list(self, state: str | None = None, limit: int = 100) -> list[Job]:
        """Jobs, newest first, optionally only those in ``state``."""

    @abstractmethod
    def cancel(self, job_id: str) -> Job:
        """Cancel a queued or running job and return it (cancelling twice is harmless).

        Raises
        ------
        JobNotFound
        JobConflict
          The job already succeeded or failed, or is installing its model.
        """

    @abstractmethod
    def counts(self) -> dict[str, int]:
        """Number of jobs in each state."""

    # ------------------------------------------------------------ worker side
    @abstractmethod
    def claim(self, worker_id: str, lease_s: float) -> tuple[Job, Lease] | None:
        """Atomically take the oldest queued job (after requeueing expired leases), or None."""

    @abstractmethod
    def heartbeat(self, lease: Lease, lease_s: float) -> bool:
        """Extend the lease by ``lease_s`` from now; False: stop, the job is no longer yours."""

    @abstractmethod
    def update_progress(self, lease: Lease, lease_s: float, stage: str, progress: float, message: str,
                        details: dict | None = None) -> bool:
        """Record progress (kept monotonic), merge ``details`` and renew the lease; False: stop."""

    @abstractmethod
    def begin_install(self, lease: Lease) -> bool:
        """Claim the right to install the model (no cancel from now on); False: discard it."""

    @abstractmethod
    def complete(self, lease: Lease, details: dict | None = None) -> bool:
        """Mark the job succeeded (its model is in the store)."""

    @abstractmethod
    def fail(self, lease: Lease, code: str, message: str, details: dict | None = None) -> bool:
        """Mark the job failed with ``{"code", "message"}``."""

    @abstractmethod
    def release(self, lease: Lease, message: str) -> bool:
        """Put a running job back in the queue without using up an attempt (clean shutdown)."""

    @abstractmethod
    def requeue_expired(self) -> list[str]:
        """Requeue (or, past the retry cap, fail) running jobs whose lease expired; return their ids."""
