"""Client against a real uvicorn server on a free localhost port.

The store holds analytic sphere bundles (tests/service_fixtures.py): one
without detail field, for exact answers, and one with a bumpy detail field, so
that JSON/binary, chunked/single and sync/async comparisons are made on a
field that is not trivially smooth.
"""

from __future__ import annotations

import asyncio
import json
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("lipsdf.service.api", reason="the query service (issue 3) is not installed")
uvicorn = pytest.importorskip("uvicorn")

import lipsdf as lipsdf_client  # noqa: E402
from lipsdf import errors  # noqa: E402
from lipsdf.service.api import create_app  # noqa: E402
from lipsdf.service.config import Settings  # noqa: E402
from tests.service_fixtures import SPHERE_RADIUS, bumpy_detail, make_sphere_bundle  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
CENTER = np.array([1.0, -2.0, 0.5])
SCALE = 2.0
MAX_POINTS = 5000


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """Base URL of a uvicorn server (in a thread) over a store with 'sphere' and 'bumpy'."""
    store = tmp_path_factory.mktemp("store")
    make_sphere_bundle(store / "sphere", name="sphere", center=CENTER, scale=SCALE)
    centers, weights, sigma = bumpy_detail(count=120)
    make_sphere_bundle(
        store / "bumpy", name="bumpy", center=CENTER, scale=SCALE, centers=centers, weights=weights, sigma=sigma
    )
    settings = Settings(store=store, query_threads=2, max_points=MAX_POINTS, chunk_points=512)
    port = free_port()
    config = uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning")
    uvicorn_server = uvicorn.Server(config)
    thread = threading.Thread(target=uvicorn_server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not uvicorn_server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    url = f"http://127.0.0.1:{port}"
    # certificates built up front, so that two calls compared below are marched with the same ones
    with lipsdf_client.Client(url) as lipsdf:
        for model_id in ("sphere", "bumpy"):
            assert lipsdf.model(model_id).warm(wait_s=60)["ready"]
    yield url
    uvicorn_server.should_exit = True
    thread.join(timeout=10)


def world(normalised) -> np.ndarray:
    return CENTER + SCALE * np.asarray(normalised, dtype=np.float64)


@pytest.fixture(scope="module")
def inputs():
    """World-space points, spheres and rays around the model."""
    rng = np.random.default_rng(7)
    n = 300
    points = world(rng.uniform(-1.0, 1.0, size=(n, 3)))
    spheres = np.hstack([world(rng.uniform(-1.0, 1.0, size=(n, 3))), rng.uniform(0.0, 0.4, size=(n, 1))])
    origins = world(rng.uniform(-1.5, 1.5, size=(n, 3)))
    targets = world(rng.normal(scale=0.3, size=(n, 3)))
    directions = (targets - origins) * rng.uniform(0.5, 3.0, size=(n, 1))  # not unit length
    return points, spheres, origins, directions


def run_all(model, points, spheres, origins, directions) -> dict[str, np.ndarray]:
    distance, gradient = model.gradient(points)
    closest, closest_distance, converged = model.closest_point(points, max_iterations=80)
    hits = model.raycast(origins, directions, max_distance=8.0)
    clearance, free = model.clearance(spheres[:, :3], spheres[:, 3])
    flags, margin = model.collision(spheres[:, :3], spheres[:, 3])
    swept, t_contact, swept_clearance = model.sweep(origins, origins + directions, spheres[:, 3])
    return {"flags": flags, "margin": margin, "swept": swept, "t_contact": t_contact,
            "swept_clearance": swept_clearance,
        "value": model.value(points), "distance": distance, "gradient": gradient, "closest": closest,
        "closest_distance": closest_distance, "converged": converged, "hit": hits.hit, "t": hits.t,
        "hit_points": hits.points, "normals": hits.normals, "clearance": clearance, "free": free,
    }


async def run_all_async(model, points, spheres, origins, directions) -> dict[str, np.ndarray]:
    distance, gradient = await model.gradient(points)
    closest, closest_distance, converged = await model.closest_point(points, max_iterations=80)
    hits = await model.raycast(origins, directions, max_distance=8.0)
    clearance, free = await model.clearance(spheres[:, :3], spheres[:, 3])
    flags, margin = await model.collision(spheres[:, :3], spheres[:, 3])
    swept, t_contact, swept_clearance = await model.sweep(origins, origins + directions, spheres[:, 3])
    return {"flags": flags, "margin": margin, "swept": swept, "t_contact": t_contact,
            "swept_clearance": swept_clearance,
        "value": await model.value(points), "distance": distance, "gradient": gradient, "closest": closest,
        "closest_distance": closest_distance, "converged": converged, "hit": hits.hit, "t": hits.t,
        "hit_points": hits.points, "normals": hits.normals, "clearance": clearance, "free": free,
    }


def assert_same(left: dict, right: dict) -> None:
    assert left.keys() == right.keys()
    for name in left:
        assert left[name].shape == right[name].shape, name
        assert left[name].dtype == right[name].dtype, name
        np.testing.assert_array_equal(left[name], right[name], err_msg=name)


@pytest.fixture(scope="module")
def reference(server, inputs):
    """Every query on 'bumpy' in one binary request each."""
    with lipsdf_client.Client(server) as lipsdf:
        return run_all(lipsdf.model("bumpy"), *inputs)


def test_listing_and_manifest(server):
    with lipsdf_client.Client(server) as lipsdf:
        assert {m.id for m in lipsdf.models()} >= {"sphere", "bumpy"}
        model = lipsdf.model("sphere")
        assert model.info["name"] == "sphere"
        assert model.info["normalisation"]["scale"] == SCALE
        assert model.lipschitz_bound == pytest.approx(1.0)
        with pytest.raises(errors.NotFoundError) as caught:
            lipsdf.model("no-such-model")
        assert caught.value.status_code == 404 and caught.value.message


def test_exact_answers_on_the_analytic_sphere(server, inputs):
    points, spheres, origins, directions = inputs
    normalised = (points - CENTER) / SCALE
    norm = np.linalg.norm(normalised, axis=1)
    with lipsdf_client.Client(server) as lipsdf:
        out = run_all(lipsdf.model("sphere"), *inputs)
    tolerance = 1e-5 * SCALE  # float32 network
    np.testing.assert_allclose(out["value"], SCALE * (norm - SPHERE_RADIUS), atol=tolerance)
    np.testing.assert_allclose(out["gradient"], normalised / norm[:, None], atol=1e-5)
    assert out["converged"].all()
    np.testing.assert_allclose(
        out["closest"], CENTER + SCALE * SPHERE_RADIUS * normalised / norm[:, None], atol=1e-4 * SCALE
    )
    sphere_distance = np.linalg.norm(spheres[:, :3] - CENTER, axis=1) - SCALE * SPHERE_RADIUS
    np.testing.assert_allclose(out["clearance"], sphere_distance - spheres[:, 3], atol=tolerance)
    assert not (out["free"] & (out["clearance"] <= 0)).any()
    np.testing.assert_array_equal(out["flags"], out["free"])
    # the exact sphere: the margin is a lower bound on the gap between sphere and surface
    assert (out["margin"] <= np.maximum(sphere_distance - spheres[:, 3], 0.0) + tolerance).all()
    assert (out["margin"][out["flags"]] > 0).mean() > 0.9
    # sweeps on the exact sphere: free only when the moving sphere misses it, with a true lower bound
    starts, ends = origins, origins + directions
    offset = ends - starts
    along = np.clip(np.einsum("ij,ij->i", CENTER - starts, offset) / np.einsum("ij,ij->i", offset, offset), 0, 1)
    gap = np.linalg.norm(starts + along[:, None] * offset - CENTER, axis=1) - SCALE * SPHERE_RADIUS - spheres[:, 3]
    assert not out["swept"][gap <= 0].any() and out["swept"].any() and not out["swept"].all()
    assert (out["swept_clearance"][out["swept"]] <= gap[out["swept"]] + tolerance).all()
    hit = out["hit"]
    assert hit.any() and not hit.all()
    np.testing.assert_allclose(np.linalg.norm(out["hit_points"][hit] - CENTER, axis=1), SCALE * SPHERE_RADIUS,
                               atol=1e-3 * SCALE)
    unit = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    np.testing.assert_allclose(out["hit_points"][hit], origins[hit] + out["t"][hit, None] * unit[hit],
                               atol=1e-6 * SCALE)
    assert np.isnan(out["t"][~hit]).all() and np.isnan(out["normals"][~hit]).all()


def test_json_and_binary_agree(server, inputs, reference):
    with lipsdf_client.Client(server, transport="json") as lipsdf:
        from_json = run_all(lipsdf.model("bumpy"), *inputs)
    assert_same(reference, from_json)


@pytest.mark.parametrize("transport", ["binary", "json"])
def test_chunked_equals_single(server, inputs, reference, transport):
    with lipsdf_client.Client(server, transport=transport, chunk_size=37, concurrency=3) as lipsdf:
        assert_same(reference, run_all(lipsdf.model("bumpy"), *inputs))


def test_async_equals_sync(server, inputs, reference):
    async def main():
        async with lipsdf_client.AsyncClient(server, chunk_size=64, concurrency=4) as lipsdf:
            return await run_all_async(await lipsdf.model("bumpy"), *inputs)

    assert_same(reference, asyncio.run(main()))


def test_one_client_shared_by_threads(server, inputs, reference):
    points = inputs[0]
    results, failures = [None] * 6, []
    with lipsdf_client.Client(server, chunk_size=50, concurrency=2) as lipsdf:
        model = lipsdf.model("bumpy")

        def work(index):
            try:
                results[index] = model.value(points[index::2])
            except Exception as exc:  # surfaced by the assertion below
                failures.append(exc)

        threads = [threading.Thread(target=work, args=(i,)) for i in range(len(results))]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    assert not failures
    for index, value in enumerate(results):
        np.testing.assert_array_equal(value, reference["value"][index::2])


def test_float32_input(server, inputs):
    points = inputs[0].astype(np.float32)
    with lipsdf_client.Client(server) as binary, lipsdf_client.Client(server, transport="json") as plain:
        value = binary.model("bumpy").value(points)
        assert value.dtype == np.float64 and value.shape == (len(points),)
        np.testing.assert_allclose(value, plain.model("bumpy").value(points), atol=1e-6)


def test_empty_batches(server):
    with lipsdf_client.Client(server) as lipsdf:
        model = lipsdf.model("sphere")
        assert model.value(np.zeros((0, 3))).shape == (0,)
        hits = model.raycast([], [])
        assert hits.hit.shape == (0,) and hits.normals.shape == (0, 3)
        clearance, free = model.clearance(np.zeros((0, 3)), np.zeros(0))
        assert clearance.shape == (0,) and free.shape == (0,)


@pytest.mark.parametrize("transport", ["binary", "json"])
def test_server_refusals_map_to_errors_with_the_servers_message(server, transport):
    with lipsdf_client.Client(server, transport=transport) as lipsdf:
        model = lipsdf.model("sphere")
        if transport == "binary":
            with pytest.raises(errors.BadRequestError) as caught:
                model.value([[0.0, np.nan, 0.0]])
            assert caught.value.status_code == 422 and caught.value.message
        else:
            with pytest.raises(errors.InvalidInputError, match="NaN"):
                model.value([[0.0, np.nan, 0.0]])
        with pytest.raises(errors.BadRequestError):
            model.raycast([[0.0, 0.0, 5.0]], [[0.0, 0.0, 0.0]])
        with pytest.raises(errors.BadRequestError):
            model.clearance([[0.0, 0.0, 5.0]], [-1.0])
        with pytest.raises(errors.BadRequestError):
            model.closest_point([[0.0, 0.0, 5.0]], max_iterations=-3)
        with pytest.raises(errors.NotFoundError):
            lipsdf_client.Model(lipsdf, "gone", {}).value([[0.0, 0.0, 0.0]])


def test_too_many_points_is_payload_too_large_and_chunking_avoids_it(server):
    points = world(np.random.default_rng(3).uniform(-1, 1, size=(MAX_POINTS + 1, 3)))
    with lipsdf_client.Client(server, chunk_size=MAX_POINTS + 1) as lipsdf:
        with pytest.raises(errors.PayloadTooLargeError) as caught:
            lipsdf.model("sphere").value(points)
        assert caught.value.status_code == 413
    with lipsdf_client.Client(server, chunk_size=MAX_POINTS) as lipsdf:
        assert lipsdf.model("sphere").value(points).shape == (MAX_POINTS + 1,)


def test_bundle_round_trip(server, tmp_path, inputs):
    points = inputs[0]
    with lipsdf_client.Client(server) as lipsdf:
        original = lipsdf.model("bumpy")
        archive = original.download_bundle(tmp_path / "bumpy.zip")
        directory = original.download_bundle(tmp_path / "bumpy")
        assert {p.name for p in directory.iterdir()} >= {"manifest.json", "network.onnx", "detail.npz"}
        from_zip = lipsdf.upload_bundle(archive, model_id="bumpy-zip")
        from_dir = lipsdf.upload_bundle(directory, model_id="bumpy-dir")
        again = lipsdf.upload_bundle(directory, model_id="bumpy-dir")  # replaces, same content
        for copy in (from_zip, from_dir, again):
            np.testing.assert_array_equal(copy.value(points), original.value(points))
        assert {"bumpy-zip", "bumpy-dir"} <= {m.id for m in lipsdf.models()}
        from_zip.delete()
        from_dir.delete()
        with pytest.raises(errors.NotFoundError):
            from_zip.value(points)
        with pytest.raises(errors.NotFoundError):
            from_dir.delete()
        with pytest.raises(errors.BadRequestError):
            lipsdf.upload_bundle(b"not a zip", model_id="broken")
        assert "broken" not in {m.id for m in lipsdf.models()}


def test_unreachable_server_is_a_connection_error():
    with lipsdf_client.Client(f"http://127.0.0.1:{free_port()}", max_retries=1, retry_backoff=0.01) as lipsdf:
        with pytest.raises(errors.ConnectionError):
            lipsdf.models()


def test_collision_check_example(server):
    result = subprocess.run(
        [sys.executable, str(REPO / "examples" / "collision_check.py"), "--url", server, "--model", "sphere",
         "--steps", "12", "--json"],
        capture_output=True, text=True, timeout=60, cwd=REPO,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert len(report["min_clearance"]) == 12
    free = np.array(report["certified_free"])
    assert free.any() and not free.all(), "the arm passes through the model part of the way"
    assert (np.array(report["max_push"])[~free] > 0).all()
    table = subprocess.run(
        [sys.executable, str(REPO / "examples" / "collision_check.py"), "--url", server, "--model", "sphere",
         "--steps", "5"],
        capture_output=True, text=True, timeout=60, cwd=REPO,
    )
    assert table.returncode == 0 and "certified collision-free" in table.stdout



def _run_collision_example(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "examples" / "collision_check.py"), *args],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("case", ["unknown model", "no server"])
def test_collision_example_prints_one_line_on_a_client_error(server, case):
    url = server if case == "unknown model" else f"http://127.0.0.1:{free_port()}"
    result = _run_collision_example("--url", url, "--model", "nope")
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("collision_check: error:"), result.stderr
    assert ("nope" in lines[0]) if case == "unknown model" else True


def test_warm_builds_the_certificates_that_queries_never_wait_for(server, tmp_path):
    """A freshly uploaded model is not loaded; warm loads it and builds its cover and far-field bound (sync and
    async report the same states); bad waits and unknown ids are refused."""
    import httpx

    centers, weights, sigma = bumpy_detail(count=120)
    make_sphere_bundle(tmp_path / "warm", name="warm", center=CENTER, scale=SCALE, centers=centers, weights=weights,
                       sigma=sigma)
    with lipsdf_client.Client(server) as lipsdf:
        model = lipsdf.upload_bundle(tmp_path / "warm", model_id="warm-me")
        cold = model.certificates()
        assert cold == {"model": "warm-me", "loaded": False, "ready": False, "certificates": None}
        warm = model.warm(wait_s=60)
        assert warm["loaded"] and warm["ready"]
        cover, bound = warm["certificates"]["zero_set_cover"], warm["certificates"]["far_field_bound"]
        assert cover["state"] == "ready" and cover["nodes"] > 0 and cover["bytes"] > 0
        assert bound["state"] == "ready" and bound["cells"] > 0
        assert model.certificates() == warm
        with pytest.raises(ValueError):
            model.warm(wait_s=-1.0)
    assert asyncio.run(_async_certificates(server, "warm-me")) == warm
    for wait in ("nan", "-1", "601", "soon"):
        response = httpx.post(f"{server}/v1/models/warm-me/warm", params={"wait_s": wait})
        assert response.status_code == 422, wait
    assert httpx.get(f"{server}/v1/models/no-such-model/certificates").status_code == 404
    assert httpx.post(f"{server}/v1/models/no-such-model/warm").status_code == 404


async def _async_certificates(server: str, model_id: str) -> dict:
    async with lipsdf_client.AsyncClient(server) as lipsdf:
        model = await lipsdf.model(model_id)
        await model.warm()
        return await model.certificates()
