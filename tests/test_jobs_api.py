"""Job submission over HTTP through a real server with no worker: checks, limits, idempotency, cancel, restarts."""

from __future__ import annotations

import sys

import httpx
import pytest

from lipsdf.service.api import create_app
from lipsdf.service.config import Settings

from tests.jobs_fixtures import TINY_OPTIONS, job, sphere_ply, submit
from tests.service_fixtures import running_server

MAX_UPLOAD = 64 * 1024
MAX_QUEUED = 3


def _settings(store, **changes) -> Settings:
    return Settings(store=store, query_threads=1, workers=0, job_max_upload_bytes=MAX_UPLOAD,
                    job_max_queued=MAX_QUEUED, **changes)


@pytest.fixture
def server(tmp_path):
    store = tmp_path / "store"
    with running_server(create_app(_settings(store))) as url, httpx.Client(base_url=url, timeout=30) as client:
        yield client, store


@pytest.fixture(scope="module")
def mesh() -> bytes:
    return sphere_ply()


def test_a_submitted_job_is_queued_with_a_location(server, mesh):
    client, store = server
    response = submit(client, mesh, TINY_OPTIONS, model_id="ball")
    assert response.status_code == 202, response.text
    body = response.json()
    assert response.headers["location"] == f"/v1/jobs/{body['id']}"
    assert body["state"] == "queued" and body["stage"] == "queued" and body["progress"] == 0.0
    assert body["model_id"] == "ball"
    assert body["options"] == TINY_OPTIONS and body["error"] is None and body["created"] and body["started"] is None
    assert set(body) >= {"id", "state", "stage", "progress", "message", "model_id", "error", "created", "started",
                         "finished"}
    assert job(client, body["id"]) == body
    assert list((store / ".jobs" / "uploads").iterdir()), "the mesh is kept for the worker"
    assert client.get("/v1/models").json()["models"] == []


def test_a_default_model_id_comes_from_the_file_name(server, mesh):
    client, _ = server
    body = submit(client, mesh, file_name="my spot.ply").json()
    assert body["model_id"].startswith("my-spot-") and body["options"] == {}


@pytest.mark.parametrize("file_name, content, reason", [
    ("empty.ply", b"", "empty"),
    ("junk.ply", b"this is not a mesh at all", "cannot read"),
    ("nan.obj", b"v 0 0 0\nv 1 0 0\nv nan 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n", "NaN"),
    ("points.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\n", "no faces"),
    ("flat.obj", b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n", "flat"),
    ("mesh.xyz", b"0 0 0\n", "unsupported mesh format"),
])
def test_bad_meshes_are_refused_at_submission(server, file_name, content, reason):
    client, store = server
    response = submit(client, content, TINY_OPTIONS, file_name=file_name)
    assert response.status_code == 422, response.text
    assert response.json()["error"]["code"] == "invalid_input" and reason in response.json()["error"]["message"]
    assert client.get("/v1/jobs").json()["jobs"] == []
    uploads = store / ".jobs" / "uploads"
    assert not uploads.exists() or not list(uploads.iterdir())


@pytest.mark.parametrize("raw_options, reason", [
    ('{"epochs": 0}', "epochs"),
    ('{"preset": "nope"}', "unknown preset"),
    ('{"colour": "red"}', "unknown option"),
    ('{"samples": "many"}', "samples"),
    ('{"region_box": [0, 0, 0, 1, 1]}', "region_box"),
    ('{"kernel": "gauss"}', "kernel"),
    ("{not json", "not valid JSON"),
    ("[1, 2]", "JSON object"),
])
def test_bad_options_are_refused_at_submission(server, mesh, raw_options, reason):
    client, _ = server
    response = submit(client, mesh, raw_options=raw_options)
    assert response.status_code == 422, response.text
    assert reason in response.json()["error"]["message"]
    assert client.get("/v1/jobs").json()["jobs"] == []


def test_bad_model_ids_and_missing_files_are_refused(server, mesh):
    client, _ = server
    assert submit(client, mesh, model_id="../escape").status_code == 422
    response = client.post("/v1/jobs", data={"options": "{}"}, files={"other": ("a.ply", mesh)})
    assert response.status_code == 422 and "'mesh'" in response.json()["error"]["message"]
    assert client.post("/v1/jobs", json={"mesh": "x"}).status_code == 415


def test_too_large_an_upload_is_refused_with_413(server):
    client, _ = server
    response = submit(client, b"ply\n" + b"0" * (MAX_UPLOAD + 1))
    assert response.status_code == 413 and response.json()["error"]["code"] == "payload_too_large"


def test_a_full_queue_answers_429_with_retry_after(server, mesh):
    client, _ = server
    for _ in range(MAX_QUEUED):
        assert submit(client, mesh, TINY_OPTIONS).status_code == 202
    response = submit(client, mesh, TINY_OPTIONS)
    assert response.status_code == 429 and response.json()["error"]["code"] == "queue_full"
    assert int(response.headers["retry-after"]) >= 1
    assert len(client.get("/v1/jobs").json()["jobs"]) == MAX_QUEUED
    client.delete(f"/v1/jobs/{client.get('/v1/jobs').json()['jobs'][0]['id']}")
    assert submit(client, mesh, TINY_OPTIONS).status_code == 202, "cancelling frees a place"


def test_an_idempotency_key_returns_the_same_job(server, mesh):
    client, store = server
    first = submit(client, mesh, TINY_OPTIONS, headers={"Idempotency-Key": "upload-1"})
    again = submit(client, mesh, TINY_OPTIONS, headers={"Idempotency-Key": "upload-1"})
    assert first.status_code == 202 and again.status_code == 200 and again.json()["id"] == first.json()["id"]
    assert len(client.get("/v1/jobs").json()["jobs"]) == 1
    assert len(list((store / ".jobs" / "uploads").iterdir())) == 1, "the repeated upload is not kept"
    other = submit(client, mesh, {"preset": "fast"}, headers={"Idempotency-Key": "upload-1"})
    assert other.status_code == 409 and other.json()["error"]["code"] == "job_conflict"


def test_listing_filters_by_state_newest_first(server, mesh):
    client, _ = server
    ids = [submit(client, mesh, TINY_OPTIONS).json()["id"] for _ in range(3)]
    client.delete(f"/v1/jobs/{ids[1]}")
    assert [j["id"] for j in client.get("/v1/jobs").json()["jobs"]] == ids[::-1]
    assert [j["id"] for j in client.get("/v1/jobs", params={"state": "queued"}).json()["jobs"]] == [ids[2], ids[0]]
    assert [j["id"] for j in client.get("/v1/jobs", params={"state": "cancelled"}).json()["jobs"]] == [ids[1]]
    assert client.get("/v1/jobs", params={"state": "bogus"}).status_code == 422


def test_cancel_a_queued_job(server, mesh):
    client, store = server
    job_id = submit(client, mesh, TINY_OPTIONS).json()["id"]
    response = client.delete(f"/v1/jobs/{job_id}")
    assert response.status_code == 200 and response.json()["state"] == "cancelled"
    assert response.json()["finished"] is not None
    assert client.delete(f"/v1/jobs/{job_id}").json()["state"] == "cancelled"
    assert not list((store / ".jobs" / "uploads").iterdir()), "its mesh is removed"
    assert client.get("/v1/jobs/nope").status_code == 404
    assert client.delete("/v1/jobs/nope").json()["error"]["code"] == "job_not_found"


def test_queued_jobs_survive_a_server_restart(tmp_path, mesh):
    store = tmp_path / "store"
    with running_server(create_app(_settings(store))) as url, httpx.Client(base_url=url) as client:
        ids = [submit(client, mesh, TINY_OPTIONS, headers={"Idempotency-Key": f"k{i}"}).json()["id"]
               for i in range(2)]
    with running_server(create_app(_settings(store))) as url, httpx.Client(base_url=url) as client:
        assert [j["id"] for j in client.get("/v1/jobs", params={"state": "queued"}).json()["jobs"]] == ids[::-1]
        again = submit(client, mesh, TINY_OPTIONS, headers={"Idempotency-Key": "k0"})
        assert again.status_code == 200 and again.json()["id"] == ids[0]


def test_submissions_answer_503_without_trimesh(server, mesh, monkeypatch):
    client, _ = server
    monkeypatch.delitem(sys.modules, "lipsdf.service.core.mesh_input", raising=False)
    monkeypatch.setitem(sys.modules, "trimesh", None)
    response = submit(client, mesh, TINY_OPTIONS)
    assert response.status_code == 503, response.text
    assert "trimesh" in response.json()["error"]["message"]
    assert client.get("/healthz").status_code == 200


def test_the_service_process_never_imports_torch_or_the_worker(tmp_path):
    """Submitting a job checks the mesh with trimesh only; fits run in other processes."""
    script = f"""
import sys
import httpx
from lipsdf.service.api import create_app
from lipsdf.service.config import Settings
from tests.jobs_fixtures import TINY_OPTIONS, sphere_ply, submit
from tests.service_fixtures import running_server
with running_server(create_app(Settings(store={str(tmp_path / 'store')!r}, workers=1))) as url:
    with httpx.Client(base_url=url) as client:
        assert submit(client, sphere_ply(), TINY_OPTIONS).status_code == 202
loaded = [name for name in sys.modules if name == "torch" or name.startswith("lipsdf.worker")]
assert not loaded, loaded
"""
    import subprocess

    from tests.jobs_fixtures import REPO

    result = subprocess.run([sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
