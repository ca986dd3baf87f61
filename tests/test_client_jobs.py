"""The client against a real server with its embedded worker: fit -> wait -> query, cancel, listing."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from lipsdf import BadRequestError, Client, JobCancelledError, JobFailedError
from lipsdf.service.api import create_app
from lipsdf.service.config import Settings

from tests.jobs_fixtures import SLOW_OPTIONS, TINY_OPTIONS, wait_for
from tests.service_fixtures import running_server


@pytest.fixture(scope="module")
def lipsdf(tmp_path_factory):
    store = tmp_path_factory.mktemp("client-jobs") / "store"
    settings = Settings(store=store, query_threads=1, workers=1, job_poll_s=0.1, job_lease_s=10)
    with running_server(create_app(settings)) as url, Client(url, timeout=30) as client:
        yield client


@pytest.fixture(scope="module")
def sphere():
    return trimesh.creation.icosphere(subdivisions=2, radius=2.0)


def test_fit_wait_and_query_the_model(lipsdf, sphere):
    job = lipsdf.fit(sphere, model_id="orb", **TINY_OPTIONS)
    assert job.state in ("queued", "running") and job.status.model_id == "orb"
    model = job.wait(timeout=180, progress=False, poll_interval=0.1)
    assert job.state == "succeeded" and job.status.progress == 1.0 and model.id == "orb"
    distance = model.value(np.array([[0.0, 0.0, 0.0], [6.0, 0.0, 0.0], [2.0, 0.0, 0.0]]))
    assert distance[0] < 0 < distance[1] and abs(distance[2]) < 0.1, "world units: the sphere has radius 2"
    assert "orb" in [summary.id for summary in lipsdf.models()]
    assert job.id in [listed.id for listed in lipsdf.jobs(state="succeeded")]
    assert job.status.raw["device"] == "cpu" and "training" in job.status.raw["timings_s"]


def test_a_retried_submission_with_one_key_is_one_job(lipsdf, sphere):
    first = lipsdf.fit(sphere, idempotency_key="same-upload", **SLOW_OPTIONS)
    again = lipsdf.fit(sphere, idempotency_key="same-upload", **SLOW_OPTIONS)
    assert again.id == first.id
    first.cancel()


def test_cancel_through_the_client(lipsdf, sphere):
    job = lipsdf.fit(sphere, model_id="never", **SLOW_OPTIONS)
    wait_for(lambda: job.refresh().state == "running", 120, what="the job to start")
    job.cancel()
    assert job.state == "cancelled"
    with pytest.raises(JobCancelledError):
        job.wait(timeout=10, progress=False, poll_interval=0.1)
    assert "never" not in [summary.id for summary in lipsdf.models()]


def test_refused_submissions_raise_with_the_reason(lipsdf, sphere):
    with pytest.raises(BadRequestError, match="epochs"):
        lipsdf.fit(sphere, epochs=0)
    with pytest.raises(BadRequestError, match="NaN"):
        lipsdf.fit(b"v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n", file_type="obj")


def test_a_failed_fit_raises_job_failed(lipsdf, sphere):
    job = lipsdf.fit(sphere, **{**TINY_OPTIONS, "epochs": 1, "region_box": [9, 9, 9, 10, 10, 10]})
    with pytest.raises(JobFailedError, match="region box"):
        job.wait(timeout=180, progress=False, poll_interval=0.1)
