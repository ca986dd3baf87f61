"""The client's scenes against a real uvicorn server: creation in every pose form, queries, poses, errors."""

from __future__ import annotations

import asyncio
import math

import numpy as np
import pytest

import lipsdf
from lipsdf import errors
from lipsdf.service.api import create_app
from lipsdf.service.config import Settings
from tests.service_fixtures import SPHERE_RADIUS, bumpy_detail, make_sphere_bundle, running_server

CENTER = np.array([1.0, -2.0, 0.5])
SCALE = 2.0
QUARTER_Z = [math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4)]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    store = tmp_path_factory.mktemp("store")
    make_sphere_bundle(store / "sphere", center=CENTER, scale=SCALE)
    centers, weights, sigma = bumpy_detail(count=120)
    make_sphere_bundle(store / "bumpy", name="bumpy", centers=centers, weights=weights, sigma=sigma)
    make_sphere_bundle(store / "spare", name="spare")
    with running_server(create_app(Settings(store=store, query_threads=2, max_points=5000))) as url:
        yield url


def shifted(translation):
    matrix = np.eye(4)
    matrix[:3, 3] = translation
    return matrix


def local(pose, world):
    return (np.linalg.inv(pose) @ np.column_stack([world, np.ones(len(world))]).T).T[:, :3]


@pytest.fixture()
def client(server):
    with lipsdf.Client(server) as client:
        for scene in client.scenes():
            scene.delete()
        yield client


def test_create_query_and_move_a_scene(client):
    sphere = client.model("sphere")
    scene = client.create_scene([(sphere, ([4.0, 0.0, 0.0], QUARTER_Z)), ("bumpy", shifted([0.0, 0.0, -3.0]))],
                                scene_id="cell")
    assert scene.id == "cell" and scene.models == ["sphere", "bumpy"] and scene.version == 1
    quarter = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(scene.poses[0][:3, :3], quarter, atol=1e-12)
    poses = scene.poses
    rng = np.random.default_rng(0)
    points = rng.uniform(-3, 6, size=(600, 3))
    own = np.stack([client.model(m).value(local(pose, points)) for m, pose in zip(scene.models, poses)], axis=1)
    distance, objects = scene.value(points)
    np.testing.assert_allclose(distance, own.min(axis=1), rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(objects, own.argmin(axis=1))
    assert objects.dtype == np.int64
    gradient = scene.gradient(points)
    assert isinstance(gradient, lipsdf.SceneGradient) and gradient.gradient.shape == (600, 3)
    np.testing.assert_array_equal(gradient.object, objects)
    hits = scene.raycast([[-5.0, 0.0, -3.0], [-5.0, 9.0, 9.0]], [[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    assert isinstance(hits, lipsdf.SceneRayHits) and hits.hit.tolist() == [True, False]
    assert hits.object.tolist() == [1, -1] and np.isnan(hits.t[1])
    clearance, free, nearest = scene.clearance(points, 0.1)
    np.testing.assert_allclose(clearance, own.min(axis=1) - 0.1, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(nearest, objects)
    collision = scene.collision(points, 0.1)
    assert (collision.object[collision.certified_free] == -1).all()
    sweep = scene.sweep([[-3.0, 0.0, -3.0]], [[3.0, 0.0, -3.0]], 0.05)
    assert sweep.certified_free.tolist() == [False] and sweep.object.tolist() == [1]
    closest = scene.closest_point(points[:20], tolerance=1e-6)
    assert closest.converged.all() and (closest.object == objects[:20]).all()
    # poses as an array, and as pairs; the second object moves far away
    moved = scene.set_poses(np.stack([poses[0], shifted([0.0, 0.0, -30.0])]))
    assert moved is scene and scene.version == 2
    np.testing.assert_allclose(scene.poses[1][:3, 3], [0.0, 0.0, -30.0])
    assert (scene.value(points)[1] == 0).mean() > (objects == 0).mean()
    scene.set_poses([None, ([0.0, 0.0, -3.0], [1.0, 0.0, 0.0, 0.0])])  # None: the identity
    np.testing.assert_allclose(scene.poses[0], np.eye(4), atol=1e-15)
    inside = scene.value([CENTER])
    assert inside.distance[0] == pytest.approx(-SPHERE_RADIUS * SCALE, abs=1e-5) and inside.object[0] == 0


def test_transports_chunking_and_async_agree(server, client):
    client.create_scene(["sphere", ("bumpy", shifted([0.0, 0.0, -3.0]))], scene_id="cell")
    rng = np.random.default_rng(1)
    spheres = rng.uniform(-3, 3, size=(700, 3))
    reference = client.scene("cell").clearance(spheres, 0.05)
    with lipsdf.Client(server, transport="json", chunk_size=128, concurrency=2) as other:
        answer = other.scene("cell").clearance(spheres, 0.05)
    for left, right in zip(reference, answer):
        np.testing.assert_array_equal(left, right)

    async def run():
        async with lipsdf.AsyncClient(server, chunk_size=200) as async_client:
            scene = await async_client.scene("cell")
            assert isinstance(scene, lipsdf.AsyncScene)
            result = await scene.clearance(spheres, 0.05)
            await scene.set_poses([np.eye(4), shifted([0.0, 0.0, -3.0])])
            return result, [s.id for s in await async_client.scenes()]

    result, listed = asyncio.run(run())
    for left, right in zip(reference, result):
        np.testing.assert_array_equal(left, right)
    assert listed == ["cell"]


def test_scene_errors(client, server, tmp_path):
    with pytest.raises(errors.NotFoundError, match="ghost"):
        client.create_scene(["ghost"])
    with pytest.raises(errors.BadRequestError, match="not rigid"):
        client.create_scene([("sphere", np.diag([2.0, 1.0, 1.0, 1.0]))])
    with pytest.raises(errors.BadRequestError, match="unit quaternion"):
        client.create_scene([("sphere", ([0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0]))])
    with pytest.raises(errors.InvalidInputError, match=r"\(4, 4\)"):
        client.create_scene([("sphere", np.eye(3))])  # refused before any request
    scene = client.create_scene(["sphere"], scene_id="cell")
    with pytest.raises(errors.ConflictError):
        client.create_scene(["sphere"], scene_id="cell")
    replaced = client.create_scene(["sphere", "spare"], scene_id="cell", replace=True)
    assert replaced.models == ["sphere", "spare"]
    with pytest.raises(errors.BadRequestError, match="2 objects"):
        replaced.set_poses([np.eye(4)])
    with pytest.raises(errors.NotFoundError):
        client.scene("nope")
    client.model("spare").delete()
    with pytest.raises(errors.ConflictError, match="spare"):
        scene.value([[0.0, 0.0, 0.0]])
    assert client.scene("cell").info["missing_models"] == ["spare"]
    scene.delete()
    with pytest.raises(errors.NotFoundError):
        scene.refresh()
