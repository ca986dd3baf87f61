"""The mesh and preview endpoints through FastAPI's TestClient."""

from __future__ import annotations

import io
import sys

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient
from PIL import Image

from lipsdf.service.api import create_app
from lipsdf.service.config import Settings
from lipsdf.service.core.bundle import PREVIEW_FILE
from lipsdf.service.core.extract import MEDIA_TYPES
from tests.service_fixtures import SPHERE_RADIUS, bumpy_detail, make_sphere_bundle

CENTER = np.array([1.0, -2.0, 0.5])
SCALE = 2.0
MAX_RESOLUTION = 40


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("store")
    make_sphere_bundle(root / "sphere", center=CENTER, scale=SCALE)
    centers, weights, sigma = bumpy_detail(count=100, amplitude=0.04)
    make_sphere_bundle(root / "bumpy", name="bumpy", center=CENTER, scale=SCALE, centers=centers, weights=weights,
                       sigma=sigma)
    return root


@pytest.fixture(scope="module")
def api(store):
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("LIPSDF_MAX_MESH_RESOLUTION", str(MAX_RESOLUTION))
        with TestClient(create_app(Settings(store=store, query_threads=2))) as client:
            yield client


def assert_error(response, status, code=None):
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error"} and body["error"]["message"]
    if code:
        assert body["error"]["code"] == code


def load_mesh(response, mesh_format):
    return trimesh.load(io.BytesIO(response.content), file_type=mesh_format, force="mesh", process=False)


def test_mesh_is_streamed_in_world_units(api):
    with api.stream("GET", "/v1/models/sphere/mesh", params={"resolution": 32}) as response:
        assert response.status_code == 200
        assert response.headers["content-type"] == "application/x-ply"
        assert "content-length" not in response.headers  # streamed
        body = b"".join(response.iter_bytes())
    mesh = trimesh.load(io.BytesIO(body), file_type="ply", force="mesh", process=False)
    assert len(mesh.faces) == int(response.headers["x-lipsdf-faces"]) > 500
    voxel = float(response.headers["x-lipsdf-voxel-world"])
    radii = np.linalg.norm(mesh.vertices - CENTER, axis=1)
    assert np.abs(radii - SPHERE_RADIUS * SCALE).max() < voxel
    assert 'filename="sphere.ply"' in response.headers["content-disposition"]


@pytest.mark.parametrize("mesh_format", ["obj", "stl", "glb"])
def test_every_format_has_its_content_type(api, mesh_format):
    response = api.get("/v1/models/sphere/mesh", params={"resolution": 12, "format": mesh_format})
    assert response.status_code == 200, response.text
    assert response.headers["content-type"].split(";")[0] == MEDIA_TYPES[mesh_format]
    assert len(load_mesh(response, mesh_format).faces) == int(response.headers["x-lipsdf-faces"])


def test_level_and_detail_options(api):
    offset = api.get("/v1/models/sphere/mesh", params={"resolution": 24, "level": 0.2})
    radii = np.linalg.norm(load_mesh(offset, "ply").vertices - CENTER, axis=1)
    assert np.abs(radii - (SPHERE_RADIUS * SCALE + 0.2)).max() < float(offset.headers["x-lipsdf-voxel-world"])
    network = api.get("/v1/models/bumpy/mesh", params={"resolution": 24, "detail": "false"})
    full = api.get("/v1/models/bumpy/mesh", params={"resolution": 24})
    voxel = float(full.headers["x-lipsdf-voxel-world"])
    network_error = np.abs(np.linalg.norm(load_mesh(network, "ply").vertices - CENTER, axis=1) - SCALE * SPHERE_RADIUS)
    full_error = np.abs(np.linalg.norm(load_mesh(full, "ply").vertices - CENTER, axis=1) - SCALE * SPHERE_RADIUS)
    assert network_error.max() < 0.25 * voxel < 0.5 * full_error.max()


def test_mesh_errors(api):
    assert_error(api.get("/v1/models/sphere/mesh", params={"resolution": MAX_RESOLUTION + 1}), 422, "invalid_input")
    assert api.get("/v1/models/sphere/mesh", params={"resolution": MAX_RESOLUTION}).status_code == 200
    assert_error(api.get("/v1/models/sphere/mesh", params={"resolution": 1}), 422, "invalid_input")
    assert_error(api.get("/v1/models/sphere/mesh", params={"resolution": "many"}), 422, "invalid_input")
    assert_error(api.get("/v1/models/sphere/mesh", params={"format": "fbx"}), 422, "invalid_input")
    assert_error(api.get("/v1/models/sphere/mesh", params={"resolution": 8, "level": "nan"}), 422, "invalid_input")
    assert_error(api.get("/v1/models/nothing/mesh"), 404, "model_not_found")
    assert_error(api.get("/v1/models/..bad/mesh"), 422, "invalid_model_id")


def test_preview_is_a_png_of_the_requested_size(api):
    response = api.get("/v1/models/bumpy/preview.png", params={"axis": "y", "offset": 0.3, "width": 700,
                                                               "height": 350})
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "image/png"
    assert response.headers["x-lipsdf-preview"] == "rendered"
    assert Image.open(io.BytesIO(response.content)).size == (700, 350)


def test_stored_preview_is_served_without_parameters(api, store):
    stored = b"\x89PNG\r\n\x1a\nstored"
    (store / "sphere" / PREVIEW_FILE).write_bytes(stored)
    try:
        response = api.get("/v1/models/sphere/preview.png")
        assert response.status_code == 200 and response.content == stored
        assert response.headers["x-lipsdf-preview"] == "stored"
        rendered = api.get("/v1/models/sphere/preview.png", params={"width": 600, "height": 300})
        assert rendered.headers["x-lipsdf-preview"] == "rendered"
    finally:
        (store / "sphere" / PREVIEW_FILE).unlink()


def test_preview_errors(api):
    assert_error(api.get("/v1/models/sphere/preview.png", params={"axis": "w"}), 422, "invalid_input")
    assert_error(api.get("/v1/models/sphere/preview.png", params={"width": 10}), 422, "invalid_input")
    assert_error(api.get("/v1/models/sphere/preview.png", params={"offset": "inf"}), 422, "invalid_input")
    assert_error(api.get("/v1/models/nothing/preview.png"), 404, "model_not_found")


def test_missing_libraries_give_503(api, monkeypatch):
    monkeypatch.setitem(sys.modules, "skimage.measure", None)
    assert_error(api.get("/v1/models/sphere/mesh", params={"resolution": 8}), 503, "unavailable")
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    assert_error(api.get("/v1/models/sphere/preview.png", params={"axis": "z"}), 503, "unavailable")
