"""Scenes over HTTP: CRUD, poses, the union queries in both transports, statuses, persistence."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest
from fastapi.testclient import TestClient

from lipsdf.service.api import create_app
from lipsdf.service.config import Settings
from lipsdf.service.core.bundle import bundle_to_zip
from tests.service_fixtures import SPHERE_RADIUS, bumpy_detail, make_sphere_bundle, npy_bytes, read_npz

NPY_NPZ = {"content-type": "application/x-npy", "accept": "application/x-npz"}
CENTER = np.array([1.0, -2.0, 0.5])
SCALE = 2.0


@pytest.fixture()
def store(tmp_path):
    root = tmp_path / "store"
    make_sphere_bundle(root / "sphere", center=CENTER, scale=SCALE)
    centers, weights, sigma = bumpy_detail(count=100)
    make_sphere_bundle(root / "bumpy", name="bumpy", centers=centers, weights=weights, sigma=sigma)
    return root


def make_api(store):
    return TestClient(create_app(Settings(store=store, query_threads=2, max_points=5000, chunk_points=128)))


@pytest.fixture()
def api(store):
    with make_api(store) as client:
        yield client


def quarter_turn_z(translation):
    return {"translation": translation, "rotation": [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]}


TWO_OBJECTS = [{"model": "sphere", "pose": quarter_turn_z([4.0, 0.0, 0.0])},
               {"model": "bumpy", "pose": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -3.0], [0, 0, 0, 1]]}]


def sphere_world(pose_translation):
    """World centre of the 'sphere' object under quarter_turn_z(translation)."""
    x, y, z = CENTER
    return np.array([-y, x, z]) + pose_translation


def error_code(response, status):
    assert response.status_code == status, response.text
    return response.json()["error"]["code"]


def test_scene_crud_and_both_pose_forms(api):
    created = api.post("/v1/scenes", json={"id": "cell", "objects": TWO_OBJECTS})
    assert created.status_code == 201, created.text
    body = created.json()
    assert body["id"] == "cell" and body["version"] == 1 and body["available"] and body["missing_models"] == []
    first = body["objects"][0]
    assert first["model"] == "sphere"
    np.testing.assert_allclose(np.asarray(first["pose"]["matrix"])[:3, 3], [4.0, 0.0, 0.0])
    np.testing.assert_allclose(first["pose"]["rotation"], TWO_OBJECTS[0]["pose"]["rotation"], atol=1e-12)
    assert api.get("/v1/scenes/cell").json()["objects"] == body["objects"]
    generated = api.post("/v1/scenes", json={"objects": [{"model": "sphere"}]})
    assert generated.status_code == 201 and generated.json()["id"].startswith("scene-")
    listed = api.get("/v1/scenes").json()["scenes"]
    assert sorted(s["id"] for s in listed) == sorted(["cell", generated.json()["id"]])
    # PUT replaces (200) or creates (201)
    replaced = api.put("/v1/scenes/cell", json={"objects": TWO_OBJECTS[::-1]})
    assert replaced.status_code == 200 and replaced.json()["version"] == 2
    assert [o["model"] for o in replaced.json()["objects"]] == ["bumpy", "sphere"]
    assert api.put("/v1/scenes/other", json={"objects": TWO_OBJECTS}).status_code == 201
    assert api.delete("/v1/scenes/other").status_code == 204
    assert error_code(api.get("/v1/scenes/other"), 404) == "scene_not_found"
    assert error_code(api.delete("/v1/scenes/other"), 404) == "scene_not_found"


def test_pose_updates_move_the_objects(api):
    api.post("/v1/scenes", json={"id": "cell", "objects": TWO_OBJECTS})
    centre = sphere_world(np.array([4.0, 0.0, 0.0]))
    probe = [centre.tolist()]
    inside = api.post("/v1/scenes/cell/value", json={"points": probe}).json()
    assert inside["distance"][0] == pytest.approx(-SPHERE_RADIUS * SCALE, abs=1e-5) and inside["object"] == [0]
    moved = api.put("/v1/scenes/cell/poses", json={"poses": [quarter_turn_z([14.0, 0.0, 0.0]),
                                                              TWO_OBJECTS[1]["pose"]]})
    assert moved.status_code == 200 and moved.json()["version"] == 2
    after = api.post("/v1/scenes/cell/value", json={"points": probe}).json()
    # now 10 away from the sphere's centre, and the bumpy sphere is nearer
    bumpy_gap = np.linalg.norm(centre - [0.0, 0.0, -3.0]) - SPHERE_RADIUS
    assert after["object"] == [1] and after["distance"][0] == pytest.approx(bumpy_gap, abs=0.05)
    assert error_code(api.put("/v1/scenes/cell/poses", json={"poses": [TWO_OBJECTS[1]["pose"]]}), 422) \
        == "invalid_input"
    assert error_code(api.put("/v1/scenes/nope/poses", json={"poses": []}), 404) == "scene_not_found"


@pytest.mark.parametrize("objects, status, words", [
    ([{"model": "ghost"}], 404, "ghost"),
    ([{"model": "sphere", "pose": np.diag([1.0, 2.0, 1.0, 1.0]).tolist()}], 422, "not rigid"),
    ([{"model": "sphere", "pose": {"rotation": [1.0, 1.0, 0.0, 0.0]}}], 422, "unit quaternion"),
    ([{"model": "sphere", "pose": {"translation": [0, 0]}}], 422, "translation"),
    ([{"model": "sphere", "scale": 2}], 422, "unknown key"),
    ([], 422, "non-empty"),
    ("sphere", 422, "non-empty"),
])
def test_bad_scenes_are_refused_and_nothing_is_stored(api, store, objects, status, words):
    response = api.post("/v1/scenes", json={"id": "bad", "objects": objects})
    assert response.status_code == status, response.text
    assert words in response.json()["error"]["message"]
    assert api.get("/v1/scenes").json()["scenes"] == []
    assert not list((store / ".scenes").glob("*"))


def test_conflicts_and_malformed_bodies(api):
    assert api.post("/v1/scenes", json={"id": "cell", "objects": TWO_OBJECTS}).status_code == 201
    assert error_code(api.post("/v1/scenes", json={"id": "cell", "objects": TWO_OBJECTS}), 409) == "scene_conflict"
    assert error_code(api.post("/v1/scenes", content=b"{not json", headers={"content-type": "application/json"}),
                      422) == "invalid_input"
    assert error_code(api.post("/v1/scenes", json={"id": "../x", "objects": TWO_OBJECTS}), 422) == "invalid_input"
    assert error_code(api.put("/v1/scenes/cell", json={"id": "other", "objects": TWO_OBJECTS}), 422) \
        == "invalid_input"
    assert error_code(api.post("/v1/scenes/cell/value", json={"points": [[0, 0]]}), 422) == "invalid_input"
    assert error_code(api.post("/v1/scenes/nope/value", json={"points": [[0, 0, 0]]}), 404) == "scene_not_found"
    assert api.get("/v1/scenes/cell").json()["version"] == 1  # untouched by the refused writes


QUERY_BODIES = {
    "value": {"points": [[4.0, 1.0, 0.0], [0.0, 0.0, -2.0], [9.0, 9.0, 9.0]]},
    "gradient": {"points": [[4.0, 1.0, 0.0], [0.0, 0.0, -2.0]]},
    "closest-point": {"points": [[4.0, 1.0, 0.0], [0.0, 0.5, -2.0]], "tolerance": 1e-6},
    "raycast": {"origins": [[-5.0, 0.0, -3.0], [-5.0, 9.0, 9.0]], "directions": [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]]},
    "clearance": {"spheres": [[4.0, 1.0, 0.0, 0.1], [0.0, 0.0, -1.0, 0.2], [9.0, 9.0, 9.0, 0.5]]},
    "collision": {"spheres": [[4.0, 1.0, 0.0, 0.1], [9.0, 9.0, 9.0, 0.5]]},
    "sweep": {"segments": [[-3.0, 0.0, -3.0, 3.0, 0.0, -3.0, 0.05], [9.0, 9.0, 9.0, 9.5, 9.0, 9.0, 0.1]]},
}
INPUT_KEYS = {"value": ["points"], "gradient": ["points"], "closest-point": ["points"],
              "raycast": ["origins", "directions"], "clearance": ["spheres"], "collision": ["spheres"],
              "sweep": ["segments"]}


@pytest.mark.parametrize("query", sorted(QUERY_BODIES))
def test_scene_queries_in_both_transports(api, query):
    api.post("/v1/scenes", json={"id": "cell", "objects": TWO_OBJECTS})
    body = QUERY_BODIES[query]
    as_json = api.post(f"/v1/scenes/cell/{query}", json=body)
    assert as_json.status_code == 200, as_json.text
    answer = as_json.json()
    assert "object" in answer and all(isinstance(k, int) for k in answer["object"])
    rows = np.hstack([np.asarray(body[key], dtype=np.float64) for key in INPUT_KEYS[query]])
    options = {k: v for k, v in body.items() if k not in INPUT_KEYS[query]}
    binary = api.post(f"/v1/scenes/cell/{query}", content=npy_bytes(rows), headers=NPY_NPZ, params=options)
    assert binary.status_code == 200, binary.text
    arrays = read_npz(binary.content)
    assert set(arrays) == set(answer)
    np.testing.assert_array_equal(arrays["object"], answer["object"])
    for name, values in answer.items():
        if arrays[name].dtype != bool and name != "object":
            expected = np.array([np.nan if v is None else v for v in values] if arrays[name].ndim == 1
                                else [[np.nan] * 3 if v is None else v for v in values], dtype=np.float64)
            np.testing.assert_allclose(arrays[name], expected, rtol=1e-12, equal_nan=True)


def test_scene_answers_match_the_posed_models(api):
    """The sweep through the bumpy sphere (at z = -3) is a contact with object 1; the ray hits it first."""
    api.post("/v1/scenes", json={"id": "cell", "objects": TWO_OBJECTS})
    sweep = api.post("/v1/scenes/cell/sweep", json=QUERY_BODIES["sweep"]).json()
    assert sweep["certified_free"] == [False, True] and sweep["object"] == [1, -1]
    assert sweep["t_contact"][0] < 0.5 - (SPHERE_RADIUS - 0.05) / 6.0 + 1e-6 and sweep["t_contact"][1] is None
    ray = api.post("/v1/scenes/cell/raycast", json=QUERY_BODIES["raycast"]).json()
    assert ray["hit"] == [True, False] and ray["object"] == [1, -1] and ray["t"][1] is None
    assert ray["t"][0] == pytest.approx(5.0 - SPHERE_RADIUS, abs=0.05)  # the bumps are 0.03 high
    # the same point asked of the model, moved into its frame by hand
    direct = api.post("/v1/models/bumpy/value", json={"points": [[0.0, 0.0, 1.0]]}).json()["distance"][0]
    scene = api.post("/v1/scenes/cell/value", json={"points": [[0.0, 0.0, -2.0]]}).json()
    assert scene["distance"][0] == pytest.approx(direct, rel=1e-9) and scene["object"] == [1]


def test_a_scene_whose_model_is_deleted_answers_409_until_it_is_back(api, store, tmp_path):
    api.post("/v1/scenes", json={"id": "cell", "objects": TWO_OBJECTS})
    saved = bundle_to_zip(store / "bumpy")
    assert api.delete("/v1/models/bumpy").status_code == 204
    response = api.post("/v1/scenes/cell/value", json={"points": [[0.0, 0.0, 0.0]]})
    assert error_code(response, 409) == "scene_conflict" and "bumpy" in response.json()["error"]["message"]
    described = api.get("/v1/scenes/cell").json()
    assert described["available"] is False and described["missing_models"] == ["bumpy"]
    uploaded = api.post("/v1/models", files={"bundle": ("b.zip", saved, "application/zip")},
                        data={"model_id": "bumpy"})
    assert uploaded.status_code == 201
    assert api.post("/v1/scenes/cell/value", json={"points": [[0.0, 0.0, 0.0]]}).status_code == 200
    # or the scene is replaced by one without it
    shutil.rmtree(store / "bumpy")
    assert api.post("/v1/scenes/cell/value", json={"points": [[0.0, 0.0, 0.0]]}).status_code == 409
    assert api.put("/v1/scenes/cell", json={"objects": TWO_OBJECTS[:1]}).status_code == 200
    assert api.post("/v1/scenes/cell/value", json={"points": [[0.0, 0.0, 0.0]]}).status_code == 200


def test_scenes_survive_a_restart_and_are_shared_by_replicas(store):
    with make_api(store) as first, make_api(store) as second:
        assert first.post("/v1/scenes", json={"id": "cell", "objects": TWO_OBJECTS}).status_code == 201
        # a second replica on the same store sees it, and its pose update
        assert second.get("/v1/scenes/cell").status_code == 200
        second.put("/v1/scenes/cell/poses", json={"poses": [quarter_turn_z([14.0, 0.0, 0.0]),
                                                             TWO_OBJECTS[1]["pose"]]})
        assert first.get("/v1/scenes/cell").json()["version"] == 2
    with make_api(store) as restarted:
        scene = restarted.get("/v1/scenes/cell").json()
        np.testing.assert_allclose(np.asarray(scene["objects"][0]["pose"]["matrix"])[:3, 3], [14.0, 0.0, 0.0])
        assert restarted.post("/v1/scenes/cell/value", json={"points": [[0.0, 0.0, 0.0]]}).status_code == 200
