"""A full disk: every write through the API answers 507 insufficient_storage and leaves the store as it was.

The disk fills at the first write of the operation (ENOSPC from the file
layer, as a full filesystem or quota raises it); what was stored before must
be unchanged and no partial file may remain.
"""

from __future__ import annotations

import errno
import os

import pytest
from fastapi.testclient import TestClient

from lipsdf.service.api import create_app
from lipsdf.service.config import Settings
from lipsdf.service.core import bundle as bundle_module
from lipsdf.service.core import scenes as scenes_module
from lipsdf.service.core.bundle import bundle_to_zip
from lipsdf.service.core.errors import StorageFull, storage_guard
from tests.jobs_fixtures import sphere_ply
from tests.service_fixtures import make_sphere_bundle


def snapshot(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and ".jobs" not in p.parts}


def disk_full(*_, **__):
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


@pytest.fixture()
def api(tmp_path):
    store = tmp_path / "store"
    make_sphere_bundle(store / "sphere")
    with TestClient(create_app(Settings(store=store, query_threads=1, workers=0))) as client:
        assert client.post("/v1/scenes", json={"id": "cell", "objects": [{"model": "sphere"}]}).status_code == 201
        yield client, store


def assert_507(response):
    assert response.status_code == 507, response.text
    body = response.json()["error"]
    assert body["code"] == "insufficient_storage" and "no space left" in body["message"]


def test_a_bundle_upload_on_a_full_disk_is_507_and_the_old_model_stays(api, monkeypatch):
    client, store = api
    before = snapshot(store)
    data = bundle_to_zip(store / "sphere")
    writes = []

    def fills_up(path, payload):
        writes.append(path.name)
        if len(writes) == 2:  # the first file went in, the second does not fit
            disk_full()
        original(path, payload)

    original = bundle_module._write_file
    monkeypatch.setattr(bundle_module, "_write_file", fills_up)
    for model_id in ("sphere", "copy"):  # replacing, and new
        writes.clear()
        assert_507(client.post("/v1/models", files={"bundle": ("b.zip", data, "application/zip")},
                               data={"model_id": model_id}))
    assert snapshot(store) == before
    assert not [p.name for p in store.iterdir() if p.name.startswith(".") and p.name != ".scenes"]
    assert client.post("/v1/models/sphere/value", json={"points": [[0, 0, 0]]}).status_code == 200


def test_scene_writes_on_a_full_disk_are_507_and_the_scene_stays(api, monkeypatch):
    client, store = api
    before = snapshot(store)
    monkeypatch.setattr(scenes_module, "write_atomically", disk_full)
    assert_507(client.put("/v1/scenes/cell/poses", json={"poses": [{"translation": [1.0, 0.0, 0.0]}]}))
    assert_507(client.put("/v1/scenes/cell", json={"objects": [{"model": "sphere"}, {"model": "sphere"}]}))
    assert_507(client.post("/v1/scenes", json={"id": "other", "objects": [{"model": "sphere"}]}))
    assert snapshot(store) == before
    assert client.get("/v1/scenes/cell").json()["version"] == 1
    assert [s["id"] for s in client.get("/v1/scenes").json()["scenes"]] == ["cell"]


def test_a_fit_job_on_a_full_disk_is_507_and_leaves_no_partial_upload(api, monkeypatch):
    client, store = api
    monkeypatch.setattr(os, "fsync", disk_full)
    response = client.post("/v1/jobs", files={"mesh": ("ball.ply", sphere_ply(), "application/octet-stream")})
    assert_507(response)
    uploads = store / ".jobs" / "uploads"
    assert not uploads.exists() or not list(uploads.iterdir())
    monkeypatch.undo()
    assert client.get("/v1/jobs").json()["jobs"] == []


def test_storage_guard_passes_other_errors_through():
    with pytest.raises(StorageFull):
        with storage_guard("x"):
            raise OSError(errno.EDQUOT, "quota")
    with pytest.raises(PermissionError):
        with storage_guard("x"):
            raise PermissionError(errno.EACCES, "denied")
