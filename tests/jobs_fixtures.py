"""Helpers for the fit job tests: tiny meshes and options, job specs, worker processes, polling."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from lipsdf.service.jobs.model import JobSpec

if TYPE_CHECKING:
    import httpx

# Fits in a few seconds on one core; the fast preset keeps its quality report. Without the zero-set round and
# the preview picture (about 3 s and 1 s of a tiny fit; the fit tests cover both): these tests are about jobs.
TINY_OPTIONS = {"preset": "fast", "samples": 8000, "epochs": 2, "layers": 3, "width": 16, "centers": 800,
                "threads": 1, "zero_set_rounds": 0, "preview": False}
# Long enough in training to be caught running, still quick to stop.
SLOW_OPTIONS = {**TINY_OPTIONS, "epochs": 400}
REPO = Path(__file__).resolve().parents[1]


def sphere_ply() -> bytes:
    import trimesh  # noqa: PLC0415 - keeps the claim race test's spawned processes light

    return trimesh.creation.icosphere(subdivisions=2, radius=1.0).export(file_type="ply")


def spec(model_id: str = "m", fingerprint: str = "f", max_attempts: int = 3) -> JobSpec:
    return JobSpec(model_id=model_id, options={"preset": "fast"}, mesh_file=f"{model_id}.ply",
                   file_name=f"{model_id}.ply", fingerprint=fingerprint, max_attempts=max_attempts)


def submit(client: httpx.Client, mesh: bytes, options: dict | None = None, *, file_name: str = "sphere.ply",
           model_id: str | None = None, headers: dict | None = None, raw_options: str | None = None) -> httpx.Response:
    data = {}
    if raw_options is not None:
        data["options"] = raw_options
    elif options is not None:
        data["options"] = json.dumps(options)
    if model_id is not None:
        data["model_id"] = model_id
    return client.post("/v1/jobs", files={"mesh": (file_name, mesh, "application/octet-stream")}, data=data,
                       headers=headers or {})


def wait_for(predicate, timeout: float, interval: float = 0.1, what: str = "condition"):
    """Poll ``predicate`` until it returns something truthy; return that."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


def job(client: httpx.Client, job_id: str) -> dict:
    response = client.get(f"/v1/jobs/{job_id}")
    assert response.status_code == 200, response.text
    return response.json()


@contextlib.contextmanager
def worker_process(store: Path, log: Path, *, lease_s: float = 10.0, poll_s: float = 0.1, worker_id: str | None = None,
                   env: dict | None = None):
    """Run ``lipsdf worker`` on ``store`` in a child process (stderr to ``log``); yield the Popen."""
    command = [sys.executable, "-m", "lipsdf.worker.cli", "worker", "--store", str(store), "--lease-seconds", str(lease_s),
               "--poll-seconds", str(poll_s)]
    if worker_id:
        command += ["--worker-id", worker_id]
    with open(log, "wb") as handle:
        process = subprocess.Popen(command, cwd=REPO, stdout=handle, stderr=subprocess.STDOUT,
                                   env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
    try:
        yield process
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
