"""What a fit job is: its states, its record, and the lease a worker holds on it.

Plain data, shared by the queue backends, the HTTP layer and the worker; no
web framework and no storage here.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field

QUEUED = "queued"
RUNNING = "running"
SUCCEEDED = "succeeded"
FAILED = "failed"
CANCELLED = "cancelled"

STATES = (QUEUED, RUNNING, SUCCEEDED, FAILED, CANCELLED)
TERMINAL_STATES = frozenset({SUCCEEDED, FAILED, CANCELLED})

# Error codes a job can end with (``job.error["code"]``).
ERROR_FIT_FAILED = "fit_failed"  # the mesh or the options cannot be fitted (solver, export, degenerate input)
ERROR_WORKER_LOST = "worker_lost"  # the lease expired more than the retry cap allows
ERROR_INTERNAL = "internal_error"  # a bug: the worker logs the traceback


def iso_time(timestamp: float | None) -> str | None:
    """Unix seconds as an ISO 8601 UTC string (None stays None)."""
    if timestamp is None:
        return None
    return _dt.datetime.fromtimestamp(timestamp, _dt.timezone.utc).isoformat(timespec="milliseconds")


@dataclass(frozen=True)
class JobSpec:
    """Everything a submission fixes about a job.

    Attributes
    ----------
    model_id : str
      The model the job installs into the store once it succeeds.
    options : dict
      The user's fit options as submitted (validated), ``{"preset": ..., ...}``.
    mesh_file : str
      Name of the uploaded mesh in the job files' uploads folder.
    file_name : str
      The mesh's original file name (its suffix gives the format).
    fingerprint : str
      Hash of the request, to tell a retried upload from a different one
      sent with the same Idempotency-Key.
    max_attempts : int
      Claims allowed before a job whose worker keeps dying is failed.
    """

    model_id: str
    options: dict
    mesh_file: str
    file_name: str
    fingerprint: str
    max_attempts: int = 3


@dataclass(frozen=True)
class Lease:
    """A worker's hold on one attempt of a job.

    Every worker-side queue operation takes the lease and does nothing (and
    returns False) unless the job is still running under this very attempt:
    a worker whose lease expired and whose job was requeued or cancelled
    cannot overwrite what happened since.
    """

    job_id: str
    worker_id: str
    attempt: int


@dataclass(frozen=True)
class Job:
    """One fit job as stored. Times are Unix seconds; ``to_json`` renders them."""

    id: str
    state: str
    model_id: str
    options: dict
    mesh_file: str
    file_name: str
    created: float
    stage: str | None = None
    progress: float = 0.0
    message: str | None = None
    error: dict | None = None
    started: float | None = None
    finished: float | None = None
    attempts: int = 0
    max_attempts: int = 3
    worker_id: str | None = None
    lease_expires: float | None = None
    installing: bool = False
    details: dict = field(default_factory=dict)

    @property
    def done(self) -> bool:
        return self.state in TERMINAL_STATES

    def to_json(self) -> dict:
        """The job as the API returns it."""
        return {
            "id": self.id,
            "state": self.state,
            # a job waiting for a worker is in its own stage, not in none
            "stage": self.stage if self.stage is not None or self.state != "queued" else "queued",
            "progress": round(self.progress, 6),
            "message": self.message,
            "model_id": self.model_id,
            "error": self.error,
            "created": iso_time(self.created),
            "started": iso_time(self.started),
            "finished": iso_time(self.finished),
            "options": self.options,
            "file_name": self.file_name,
            "attempts": self.attempts,
            "max_attempts": self.max_attempts,
            "device": self.details.get("device"),
            "timings_s": self.details.get("timings_s", {}),
            # seconds the fit waited while its host's server answered queries (null: its worker does not yield)
            "waited_for_queries_s": self.details.get("waited_for_queries_s"),
        }
