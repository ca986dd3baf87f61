"""Fit jobs as the API sees them: check a submission, queue it, look jobs up, cancel.

Framework-free: the HTTP routes only parse the request and call these
methods. Nothing here imports the worker or torch; the mesh is checked with
``lipsdf.service.core.mesh_input`` (trimesh), imported on first use so that an
image without trimesh still serves queries and answers job submissions with
a clear 503.
"""

from __future__ import annotations

import hashlib
import json
import re
import uuid
from dataclasses import dataclass
from pathlib import Path

from lipsdf.service.core.errors import FeatureUnavailable, InvalidInput
from lipsdf.service.core.fit_config import config_from_options
from lipsdf.service.core.store import check_model_id

from .files import JobFiles
from .model import STATES, Job, JobSpec
from .queue import JobQueue


@dataclass(frozen=True)
class JobLimits:
    """Limits on submissions, from the service configuration."""

    max_queued: int = 100
    max_attempts: int = 3


def _load_mesh_checker():
    try:
        from lipsdf.service.core.mesh_input import MeshError, load_mesh_bytes  # noqa: PLC0415 - needs trimesh
    except ImportError as exc:
        raise FeatureUnavailable(
            f"fit jobs are not available in this installation ({exc.name or 'trimesh'} is missing: "
            "install lipsdf[worker]); queries still work") from None
    return MeshError, load_mesh_bytes


def parse_options(text: str | None) -> dict:
    """The ``options`` form field (a JSON object of ``lipsdf fit`` options), validated."""
    if text is None or not text.strip():
        options = {}
    else:
        try:
            options = json.loads(text)
        except ValueError as exc:
            raise InvalidInput(f"options are not valid JSON ({exc})") from None
        if not isinstance(options, dict):
            raise InvalidInput("options must be a JSON object such as {\"preset\": \"fast\"}")
    try:
        config_from_options(options)
    except (ValueError, TypeError) as exc:
        raise InvalidInput(f"options: {exc}") from None
    return options


def default_model_id(file_name: str) -> str:
    """A fresh id from the mesh's file name: ``spot.obj`` -> ``spot-1a2b3c4d``."""
    stem = re.sub(r"[^A-Za-z0-9._-]+", "-", Path(file_name).stem).strip("-._")[:100] or "model"
    return f"{stem}-{uuid.uuid4().hex[:8]}"


def fingerprint(data: bytes, file_name: str, options: dict, model_id: str | None) -> str:
    """Identity of a submission, to recognise a retried upload."""
    digest = hashlib.sha256(data)
    digest.update(json.dumps([Path(file_name).suffix.lower(), options, model_id], sort_keys=True).encode())
    return digest.hexdigest()


class JobService:
    """Submission, lookup and cancellation of the jobs of one store."""

    def __init__(self, queue: JobQueue, files: JobFiles, limits: JobLimits = JobLimits()):
        self.queue = queue
        self.files = files
        self.limits = limits

    def submit(self, data: bytes, file_name: str, options_text: str | None, model_id: str | None,
               idempotency_key: str | None = None) -> tuple[Job, bool]:
        """Check and queue a fit of the uploaded mesh; return ``(job, created)``.

        The mesh is parsed and checked here (unreadable, empty, no faces, NaN,
        flat, unknown format: InvalidInput) so a job that is queued can be
        fitted. ``created`` is False when ``idempotency_key`` named an
        existing job, which is returned instead of queueing a second one.

        Raises
        ------
        InvalidInput, InvalidModelId, QueueFull, JobConflict, FeatureUnavailable
        """
        options = parse_options(options_text)
        requested_id = check_model_id(model_id) if model_id else None
        if idempotency_key is not None and not 0 < len(idempotency_key) <= 200:
            raise InvalidInput("Idempotency-Key must be 1-200 characters")
        mesh_error, load_mesh_bytes = _load_mesh_checker()
        try:
            load_mesh_bytes(data, file_name or "mesh")
        except mesh_error as exc:
            raise InvalidInput(f"mesh: {exc}") from None
        stored = self.files.save_upload(data, file_name)
        spec = JobSpec(model_id=requested_id or default_model_id(file_name), options=options, mesh_file=stored,
                       file_name=Path(file_name).name, fingerprint=fingerprint(data, file_name, options, requested_id),
                       max_attempts=self.limits.max_attempts)
        try:
            job, created = self.queue.submit(spec, idempotency_key=idempotency_key, max_queued=self.limits.max_queued)
        except BaseException:
            self.files.remove_upload(stored)
            raise
        if not created:
            self.files.remove_upload(stored)
        return job, created

    def get(self, job_id: str) -> Job:
        # Leases are checked on reads too: with every worker gone, a dead
        # worker's job still stops showing as running.
        self.queue.requeue_expired()
        return self.queue.get(job_id)

    def list(self, state: str | None = None, limit: int = 100) -> list[Job]:
        if state is not None and state not in STATES:
            raise InvalidInput(f"state must be one of {', '.join(STATES)}, got {state!r}")
        self.queue.requeue_expired()
        return self.queue.list(state, limit)

    def cancel(self, job_id: str) -> Job:
        """Cancel a queued job (it never starts) or a running one (its worker stops and writes nothing)."""
        job = self.queue.cancel(job_id)
        # Nobody reads a cancelled job's mesh again: a worker that had not loaded it yet
        # fails to, and its report on a cancelled job is ignored.
        self.files.remove_upload(job.mesh_file)
        return job
