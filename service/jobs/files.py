"""The files of fit jobs, kept in the store under ``.jobs/`` (hidden from the model store).

* ``.jobs/jobs.sqlite3``: the embedded queue.
* ``.jobs/uploads/``: the uploaded meshes, as sent (bytes only: nothing
  uploaded is ever unpickled or executed), until the job ends.
* ``.jobs/staging/<job>-<attempt>/``: where a worker writes a bundle before it
  is moved into the store with one rename; a worker killed mid-fit leaves
  only this folder, which :meth:`JobFiles.sweep` removes.

Uploads and staging live in the store, not the queue, so that any queue
backend works with workers that share the store's volume.
"""

from __future__ import annotations

import os
import shutil
import time
import uuid
from pathlib import Path

from lipsdf.service.core.errors import storage_guard

from .model import QUEUED, RUNNING
from .queue import JobQueue

JOBS_FOLDER = ".jobs"
QUEUE_FILE = "jobs.sqlite3"

# Files younger than this are never swept: an upload is saved before its job
# is submitted, and a staging folder is made just after the claim.
SWEEP_GRACE_S = 120.0


class JobFiles:
    """Uploads and staging folders of the jobs of the store at ``store_root``."""

    def __init__(self, store_root):
        self.root = Path(store_root) / JOBS_FOLDER
        self.uploads = self.root / "uploads"
        self.staging = self.root / "staging"

    @property
    def queue_path(self) -> Path:
        return self.root / QUEUE_FILE

    def save_upload(self, data: bytes, file_name: str) -> str:
        """Write an uploaded mesh atomically; return its stored name (keeps the format's suffix)."""
        name = uuid.uuid4().hex + Path(file_name).suffix.lower()
        partial = self.uploads / f".{name}.partial"
        with storage_guard("the uploaded mesh"):
            self.uploads.mkdir(parents=True, exist_ok=True)
            try:
                with open(partial, "wb") as handle:
                    handle.write(data)
                    handle.flush()
                    os.fsync(handle.fileno())
                os.rename(partial, self.uploads / name)
            except BaseException:
                partial.unlink(missing_ok=True)
                raise
        return name

    def upload_path(self, name: str) -> Path:
        # Stored names are ours, but a path never leads out of the folder.
        return self.uploads / Path(name).name

    def remove_upload(self, name: str) -> None:
        self.upload_path(name).unlink(missing_ok=True)

    def staging_folder(self, job_id: str, attempt: int) -> Path:
        """A fresh, empty folder for one attempt of a job."""
        folder = self.staging / f"{job_id}-{attempt}"
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        return folder

    def sweep(self, queue: JobQueue) -> None:
        """Remove uploads of finished jobs and staging folders no running attempt owns."""
        now = time.time()

        def stale(path: Path) -> bool:
            try:
                return now - path.stat().st_mtime > SWEEP_GRACE_S
            except OSError:
                return False

        running_jobs = queue.list(RUNNING, limit=10**9)
        active = {job.mesh_file for job in queue.list(QUEUED, limit=10**9) + running_jobs}
        for path in self.uploads.glob("*") if self.uploads.is_dir() else ():
            if path.name not in active and stale(path):
                path.unlink(missing_ok=True)
        running = {f"{job.id}-{job.attempts}" for job in running_jobs}
        for path in self.staging.glob("*") if self.staging.is_dir() else ():
            if path.name not in running and stale(path):
                shutil.rmtree(path, ignore_errors=True)
