"""Client tests against an injected mock transport (no server): error mapping,
retries, encoding, chunking, sync/async parity, jobs and bundles."""

from __future__ import annotations

import io
import json
import subprocess
import sys
import textwrap
import threading
import zipfile
from pathlib import Path

import httpx
import numpy as np
import pytest

import lipsdf as lipsdf_client
from lipsdf import _async, _base, _sync, errors
from tests.client_fixtures import MODEL_ID, NPY, NPZ, SPHERE_RADIUS, FakeService, error, job_json, sphere_outputs

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def sleeps(monkeypatch):
    """Record backoff waits instead of sleeping (sync and async)."""
    waited: list[float] = []

    async def async_sleep(seconds):
        waited.append(seconds)

    monkeypatch.setattr(_sync, "_sleep", waited.append)
    monkeypatch.setattr(_async, "_sleep", async_sleep)
    return waited


@pytest.fixture
def fake():
    return FakeService()


def make_client(fake, **kwargs):
    return lipsdf_client.Client("http://lipsdf.test", http_client=httpx.Client(transport=fake.transport()), **kwargs)


def make_async_client(fake, **kwargs):
    return lipsdf_client.AsyncClient(
        "http://lipsdf.test", http_client=httpx.AsyncClient(transport=fake.transport()), **kwargs
    )


def random_points(n, seed=0):
    return np.random.default_rng(seed).uniform(-1.0, 1.0, size=(n, 3))


# ---------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("status", "cls"),
    [
        (400, errors.BadRequestError),
        (401, errors.AuthenticationError),
        (403, errors.AuthenticationError),
        (404, errors.NotFoundError),
        (409, errors.ConflictError),
        (413, errors.PayloadTooLargeError),
        (415, errors.BadRequestError),
        (422, errors.BadRequestError),
        (429, errors.RateLimitedError),
        (500, errors.ServerError),
        (503, errors.ServiceUnavailableError),
    ],
)
def test_status_maps_to_error_class_with_server_message(fake, sleeps, status, cls):
    fake.fail_next(*[error(status, "some_code", "the server says why")] * 10)
    with make_client(fake, max_retries=2) as lipsdf:
        with pytest.raises(cls) as caught:
            lipsdf.model(MODEL_ID)
    assert isinstance(caught.value, errors.APIError)
    assert isinstance(caught.value, errors.LipsdfError)
    assert caught.value.status_code == status
    assert caught.value.code == "some_code"
    assert caught.value.message == "the server says why"
    assert "the server says why" in str(caught.value)
    assert caught.value.url == f"http://lipsdf.test/v1/models/{MODEL_ID}"
    retried = status in (429, 503)
    assert len(fake.requests) == (3 if retried else 1)


def test_error_without_json_body_keeps_the_text(fake):
    fake.fail_next(httpx.Response(502, text="Bad gateway from the proxy"))
    with make_client(fake) as lipsdf, pytest.raises(errors.ServerError, match="Bad gateway from the proxy"):
        lipsdf.models()


def test_fastapi_style_detail_is_the_message(fake):
    fake.fail_next(httpx.Response(422, json={"detail": [{"loc": ["body", "points"], "msg": "field required"}]}))
    with make_client(fake) as lipsdf, pytest.raises(errors.BadRequestError, match="field required"):
        lipsdf.model(MODEL_ID)


def test_unknown_model_is_not_found(fake):
    with make_client(fake) as lipsdf, pytest.raises(errors.NotFoundError, match="no model 'nope'"):
        lipsdf.model("nope")


def test_httpx_exceptions_never_escape(fake, sleeps):
    fake.fail_next(httpx.ReadTimeout("slow"))
    with make_client(fake) as lipsdf:
        with pytest.raises(errors.TimeoutError) as caught:
            lipsdf.models()
        assert isinstance(caught.value, TimeoutError)  # also the builtin
        assert not isinstance(caught.value, httpx.HTTPError)
        assert len(fake.requests) == 1, "a read timeout is not retried"
        fake.fail_next(*[httpx.ConnectError("refused")] * 4)
        with pytest.raises(errors.ConnectionError) as caught:
            lipsdf.models()
        assert isinstance(caught.value, ConnectionError)
        assert caught.value.__cause__ is None and caught.value.__suppress_context__


def test_bad_base_url_is_an_input_error():
    with lipsdf_client.Client("ftp://nowhere") as lipsdf, pytest.raises(errors.InvalidInputError):
        lipsdf.models()


def test_unreadable_success_body_is_unexpected_response(fake):
    fake.fail_next(httpx.Response(200, content=b"<html>proxy</html>"))
    with make_client(fake) as lipsdf, pytest.raises(errors.UnexpectedResponseError):
        lipsdf.models()
    with make_client(fake) as lipsdf:
        model = lipsdf.model(MODEL_ID)
        fake.fail_next(httpx.Response(200, content=b"not an npz"))
        with pytest.raises(errors.UnexpectedResponseError):
            model.value(random_points(3))


# ---------------------------------------------------------------- retries


def test_503_is_retried_honouring_retry_after(fake, sleeps):
    fake.fail_next(error(503, "busy", "warming up", {"Retry-After": "2"}), error(429, "busy", "slow down"))
    with make_client(fake, max_retries=3, retry_backoff=0.01) as lipsdf:
        assert lipsdf.model(MODEL_ID).id == MODEL_ID
    assert len(fake.requests) == 3  # 503, 429, then the manifest
    assert sleeps[0] >= 2.0
    assert sleeps[1] < 1.0


def test_connection_errors_are_retried_then_raised(fake, sleeps):
    fake.fail_next(httpx.ConnectError("refused"), httpx.RemoteProtocolError("dropped"))
    with make_client(fake, max_retries=2) as lipsdf:
        np.testing.assert_allclose(lipsdf.model(MODEL_ID).value([[1.0, 0, 0]]), [0.5])
    assert len(sleeps) == 2
    fake.fail_next(*[httpx.ConnectError("refused")] * 3)
    with make_client(fake, max_retries=2) as lipsdf, pytest.raises(errors.ConnectionError, match="refused"):
        lipsdf.models()


def test_backoff_grows_exponentially_with_jitter(fake, sleeps):
    fake.fail_next(*[error(503, "busy", "busy")] * 5)
    with make_client(fake, max_retries=4, retry_backoff=0.1) as lipsdf, pytest.raises(errors.ServiceUnavailableError):
        lipsdf.models()
    assert len(sleeps) == 4
    for attempt, waited in enumerate(sleeps):
        cap = 0.1 * 2**attempt
        assert cap / 2 <= waited <= cap


def test_retry_after_longer_than_the_limit_is_not_waited_for(fake, sleeps):
    fake.fail_next(error(429, "queue_full", "queue full", {"Retry-After": "3600"}))
    with make_client(fake, max_retry_after=60) as lipsdf, pytest.raises(errors.RateLimitedError) as caught:
        lipsdf.models()
    assert caught.value.retry_after == 3600
    assert sleeps == []


def test_500_and_4xx_are_not_retried(fake, sleeps):
    fake.fail_next(error(500, "internal", "boom"))
    with make_client(fake) as lipsdf, pytest.raises(errors.ServerError):
        lipsdf.models()
    assert len(fake.requests) == 1 and sleeps == []


def test_non_idempotent_requests_retry_only_unsent_connections(fake, sleeps):
    spec = _base.RequestSpec("POST", "/v1/models", idempotent=False)
    with make_client(fake) as lipsdf:
        fake.fail_next(error(503, "busy", "busy"))
        with pytest.raises(errors.ServiceUnavailableError):
            lipsdf._send(spec)
        fake.fail_next(httpx.RemoteProtocolError("dropped mid-request"))
        with pytest.raises(errors.ConnectionError):
            lipsdf._send(spec)
        fake.fail_next(httpx.ConnectError("refused"), error(503, "busy", "busy"))
        with pytest.raises(errors.ServiceUnavailableError):
            lipsdf._send(spec)
    assert len(fake.requests) == 4 and len(sleeps) == 1


def test_retry_after_http_date():
    assert _base.parse_retry_after("Wed, 21 Oct 2015 07:28:00 GMT", now=1445412470.0) == pytest.approx(10.0)
    assert _base.parse_retry_after("1.5") == 1.5
    assert _base.parse_retry_after("soon") is None
    assert _base.parse_retry_after(None) is None


def test_fit_is_retried_with_the_same_idempotency_key(fake, sleeps, tmp_path):
    mesh = tmp_path / "cube.obj"
    mesh.write_text("v 0 0 0\n")
    fake.fail_next(error(503, "busy", "busy"), httpx.RemoteProtocolError("dropped"))
    with make_client(fake) as lipsdf:
        lipsdf.fit(mesh)
        lipsdf.fit(mesh)
    keys = [r.headers["Idempotency-Key"] for r in fake.requests]
    assert keys[0] == keys[1] == keys[2], "retries of one fit resend its key"
    assert keys[3] != keys[0], "each fit call gets a fresh key"


async def test_async_retries_like_sync(fake, sleeps):
    fake.fail_next(error(503, "busy", "busy", {"Retry-After": "1"}), httpx.ConnectError("refused"))
    async with make_async_client(fake) as lipsdf:
        model = await lipsdf.model(MODEL_ID)
    assert model.info["name"] == MODEL_ID
    assert len(sleeps) == 2 and sleeps[0] >= 1.0
    fake.fail_next(error(404, "not_found", "gone"))
    async with make_async_client(fake) as lipsdf:
        with pytest.raises(errors.NotFoundError, match="gone"):
            await lipsdf.models()


# ---------------------------------------------------------------- queries


def all_queries(model, points, spheres, origins, directions):
    """Every query's result as a flat dict of arrays."""
    value = model.value(points)
    distance, gradient = model.gradient(points)
    closest, closest_distance, converged = model.closest_point(points, max_iterations=20, tolerance=1e-6)
    hits = model.raycast(origins, directions, max_distance=10.0)
    clearance, free = model.clearance(spheres[:, :3], spheres[:, 3])
    return {
        "value": value, "distance": distance, "gradient": gradient, "closest": closest,
        "closest_distance": closest_distance, "converged": converged, "hit": hits.hit, "t": hits.t,
        "hit_points": hits.points, "normals": hits.normals, "clearance": clearance, "free": free,
    }


async def all_queries_async(model, points, spheres, origins, directions):
    value = await model.value(points)
    distance, gradient = await model.gradient(points)
    closest, closest_distance, converged = await model.closest_point(points, max_iterations=20, tolerance=1e-6)
    hits = await model.raycast(origins, directions, max_distance=10.0)
    clearance, free = await model.clearance(spheres[:, :3], spheres[:, 3])
    return {
        "value": value, "distance": distance, "gradient": gradient, "closest": closest,
        "closest_distance": closest_distance, "converged": converged, "hit": hits.hit, "t": hits.t,
        "hit_points": hits.points, "normals": hits.normals, "clearance": clearance, "free": free,
    }


@pytest.fixture
def inputs():
    rng = np.random.default_rng(1)
    points = rng.uniform(-1, 1, size=(50, 3))
    spheres = np.hstack([rng.uniform(-1, 1, size=(50, 3)), rng.uniform(0, 0.3, size=(50, 1))])
    origins = rng.uniform(-2, 2, size=(50, 3))
    directions = rng.normal(size=(50, 3))
    return points, spheres, origins, directions


def assert_same(left: dict, right: dict):
    assert left.keys() == right.keys()
    for name in left:
        assert left[name].dtype == right[name].dtype, name
        np.testing.assert_array_equal(left[name], right[name], err_msg=name)


def test_queries_shapes_dtypes_and_values(fake, inputs):
    points, spheres, origins, directions = inputs
    with make_client(fake) as lipsdf:
        out = all_queries(lipsdf.model(MODEL_ID), *inputs)
    n = len(points)
    for name in ("value", "distance", "closest_distance", "t", "clearance"):
        assert out[name].shape == (n,) and out[name].dtype == np.float64, name
    for name in ("gradient", "closest", "hit_points", "normals"):
        assert out[name].shape == (n, 3) and out[name].dtype == np.float64, name
    for name in ("converged", "hit", "free"):
        assert out[name].shape == (n,) and out[name].dtype == bool, name
    np.testing.assert_allclose(out["value"], np.linalg.norm(points, axis=1) - SPHERE_RADIUS)
    np.testing.assert_allclose(np.linalg.norm(out["closest"], axis=1), SPHERE_RADIUS)
    assert out["hit"].any() and not out["hit"].all()
    assert np.isnan(out["t"][~out["hit"]]).all() and np.isnan(out["normals"][~out["hit"]]).all()


def test_binary_and_json_agree_and_use_their_wire_formats(fake, inputs):
    with make_client(fake) as binary, make_client(fake, transport="json") as plain:
        from_binary = all_queries(binary.model(MODEL_ID), *inputs)
        fake.requests.clear()
        from_json = all_queries(plain.model(MODEL_ID), *inputs)
    assert_same(from_binary, from_json)
    query = fake.requests[1]
    assert query.headers["content-type"] == "application/json"
    body = json.loads(fake.requests[3].content)
    assert body["max_iterations"] == 20 and body["tolerance"] == 1e-6
    raycast_body = json.loads(fake.requests[4].content)
    assert set(raycast_body) == {"origins", "directions", "max_distance"}


def test_binary_requests_send_npy_and_options_as_query_parameters(fake, inputs):
    points, *_ = inputs
    with make_client(fake) as lipsdf:
        model = lipsdf.model(MODEL_ID)
        model.closest_point(points.astype(np.float32), max_iterations=7)
        model.raycast([[2.0, 0, 0]], [[-1.0, 0, 0]])
    closest, raycast = fake.requests[1], fake.requests[2]
    assert closest.headers["content-type"] == NPY and closest.headers["accept"] == NPZ
    assert dict(closest.url.params) == {"max_iterations": "7"}, "unset options are not sent"
    sent = np.load(io.BytesIO(closest.content))
    assert sent.dtype == np.float32 and sent.shape == (50, 3), "float32 stays float32 on the wire"
    rays = np.load(io.BytesIO(raycast.content))
    assert rays.dtype == np.float64 and rays.shape == (1, 6)
    assert "max_distance" not in raycast.url.params


@pytest.mark.parametrize("transport", ["binary", "json"])
@pytest.mark.parametrize("concurrency", [1, 3])
def test_chunked_equals_single_request(fake, inputs, transport, concurrency):
    with make_client(fake, transport=transport) as single, make_client(
        fake, transport=transport, chunk_size=7, concurrency=concurrency
    ) as chunked:
        whole = all_queries(single.model(MODEL_ID), *inputs)
        fake.requests.clear()
        pieces = all_queries(chunked.model(MODEL_ID), *inputs)
    assert_same(whole, pieces)
    value_requests = [r for r in fake.requests if r.url.path.endswith("/value")]
    assert len(value_requests) == 8  # ceil(50 / 7)


def test_chunk_failure_raises_the_error(fake, sleeps):
    with make_client(fake, chunk_size=10, concurrency=4) as lipsdf:
        model = lipsdf.model(MODEL_ID)
        fake.fail_next(error(422, "bad_input", "NaN in points"))
        with pytest.raises(errors.BadRequestError, match="NaN in points"):
            model.value(random_points(40))


async def test_async_equals_sync(fake, inputs):
    with make_client(fake, chunk_size=9) as lipsdf:
        from_sync = all_queries(lipsdf.model(MODEL_ID), *inputs)
    async with make_async_client(fake, chunk_size=9, concurrency=4) as lipsdf:
        from_async = await all_queries_async(await lipsdf.model(MODEL_ID), *inputs)
    assert_same(from_sync, from_async)


@pytest.mark.parametrize("transport", ["binary", "json"])
def test_empty_batches(fake, transport):
    with make_client(fake, transport=transport) as lipsdf:
        model = lipsdf.model(MODEL_ID)
        assert model.value([]).shape == (0,)
        distance, gradient = model.gradient(np.zeros((0, 3)))
        assert distance.shape == (0,) and gradient.shape == (0, 3)
        hits = model.raycast(np.zeros((0, 3)), np.zeros((0, 3)))
        assert len(hits) == 0 and hits.points.shape == (0, 3)
        clearance, free = model.clearance(np.zeros((0, 3)), [])
        assert clearance.shape == (0,) and free.dtype == bool


def test_input_shapes_are_checked_before_sending(fake):
    with make_client(fake) as lipsdf:
        model = lipsdf.model(MODEL_ID)
        sent = len(fake.requests)
        with pytest.raises(errors.InvalidInputError, match=r"\(n, 3\)"):
            model.value([1.0, 2.0, 3.0])
        with pytest.raises(errors.InvalidInputError):
            model.value([["a", "b", "c"]])
        with pytest.raises(errors.InvalidInputError, match="same shape"):
            model.raycast(np.zeros((2, 3)), np.ones((3, 3)))
        with pytest.raises(ValueError, match="radii"):
            model.clearance(np.zeros((2, 3)), [0.1, 0.2, 0.3])
        assert len(fake.requests) == sent


def test_one_radius_for_all_spheres(fake):
    with make_client(fake) as lipsdf:
        clearance, free = lipsdf.model(MODEL_ID).clearance([[1.0, 0, 0], [0, 0.6, 0]], 0.25)
    np.testing.assert_allclose(clearance, [0.25, -0.15])
    np.testing.assert_array_equal(free, [True, False])


def test_client_is_safe_to_share_between_threads(fake):
    results, failures = {}, []
    with make_client(fake, chunk_size=5, concurrency=2) as lipsdf:
        model = lipsdf.model(MODEL_ID)

        def work(seed):
            try:
                points = random_points(23, seed)
                results[seed] = (points, model.value(points))
            except Exception as exc:  # surfaced by the assertion below
                failures.append(exc)

        threads = [threading.Thread(target=work, args=(seed,)) for seed in range(8)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join()
    assert not failures
    for points, value in results.values():
        np.testing.assert_array_equal(value, sphere_outputs("value", points, {})["distance"])


def test_model_listing_and_api_key(fake):
    with make_client(fake, api_key="secret") as lipsdf:
        summaries = lipsdf.models()
    assert [s.id for s in summaries] == [MODEL_ID]
    assert fake.requests[0].headers["authorization"] == "Bearer secret"
    assert fake.requests[0].headers["user-agent"].startswith("lipsdf-client/")


def test_injected_http_client_is_not_closed_but_own_one_is(fake):
    http = httpx.Client(transport=fake.transport())
    with lipsdf_client.Client("http://lipsdf.test", http_client=http) as lipsdf:
        lipsdf.models()
    assert not http.is_closed
    own = lipsdf_client.Client("http://lipsdf.test")
    own.close()
    assert own._http.is_closed


def test_constructor_arguments_are_keyword_only_and_checked():
    with pytest.raises(TypeError):
        lipsdf_client.Client("http://x", "key")
    with pytest.raises(errors.InvalidInputError):
        lipsdf_client.Client("http://x", transport="xml")
    with pytest.raises(errors.InvalidInputError):
        lipsdf_client.Client("http://x", chunk_size=0)


# ---------------------------------------------------------------- bundles


def test_upload_directory_and_download_bundle(fake, tmp_path):
    bundle = tmp_path / "bundle"
    bundle.mkdir()
    for name in ("manifest.json", "network.onnx", "detail.npz"):
        (bundle / name).write_bytes(name.encode())
    with make_client(fake) as lipsdf:
        model = lipsdf.upload_bundle(bundle, model_id="copy")
        assert model.id == "copy"
        with zipfile.ZipFile(io.BytesIO(fake.bundles["copy"])) as archive:
            assert sorted(archive.namelist()) == ["detail.npz", "manifest.json", "network.onnx"]
        archive_path = model.download_bundle(tmp_path / "out" / "copy.zip")
        assert zipfile.is_zipfile(archive_path)
        directory = model.download_bundle(tmp_path / "out" / "copy")
        assert sorted(p.name for p in directory.iterdir()) == ["detail.npz", "manifest.json", "network.onnx"]
        model.download_bundle(directory)  # replaces the directory as a whole
        model.delete()
    assert fake.paths()[-1] == "DELETE /v1/models/copy"
    assert [p.name for p in (tmp_path / "out").iterdir() if p.name.startswith(".")] == []


def test_download_refuses_unsafe_archive_names(fake, tmp_path):
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        archive.writestr("../escape.txt", b"x")
    with make_client(fake) as lipsdf:
        model = lipsdf.model(MODEL_ID)
        fake.fail_next(httpx.Response(200, content=buffer.getvalue()))
        with pytest.raises(errors.UnexpectedResponseError, match="unsafe"):
            model.download_bundle(tmp_path / "bundle")
    assert not (tmp_path / "escape.txt").exists()
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------- jobs


class ExportableMesh:
    """Duck-typed stand-in for a trimesh object."""

    def export(self, file_type):
        return f"ply exported as {file_type}".encode()


def test_fit_sends_mesh_options_model_id_and_key(fake, tmp_path):
    mesh = tmp_path / "part.stl"
    mesh.write_bytes(b"solid part")
    with make_client(fake) as lipsdf:
        job = lipsdf.fit(mesh, model_id="part", preset="fast", epochs=3, region_box=np.array([0.0, 1.0]))
        assert job.id == "job-1" and job.state == "queued" and not job.done
        created = fake.job_created
        assert created["files"]["mesh"] == ("part.stl", b"solid part")
        assert created["fields"]["model_id"] == "part"
        assert json.loads(created["fields"]["options"]) == {"preset": "fast", "epochs": 3, "region_box": [0.0, 1.0]}
        assert len(created["headers"]["idempotency-key"]) == 36

        lipsdf.fit(ExportableMesh())
        assert fake.job_created["files"]["mesh"] == ("mesh.ply", b"ply exported as ply")
        assert "options" not in fake.job_created["fields"]
        lipsdf.fit(b"v 0 0 0", file_type="obj", idempotency_key="mine")
        assert fake.job_created["files"]["mesh"] == ("mesh.obj", b"v 0 0 0")
        assert fake.job_created["headers"]["idempotency-key"] == "mine"
        with pytest.raises(errors.InvalidInputError, match="file_type"):
            lipsdf.fit(b"v 0 0 0")
        with pytest.raises(errors.InvalidInputError):
            lipsdf.fit(tmp_path / "missing.obj")


def running(progress, stage):
    return job_json("job-1", "running", progress, stage)


def test_wait_follows_progress_and_returns_the_model(fake, sleeps, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "tqdm.auto", None)  # the plain stderr line
    fake.job_states = [
        running(0.1, "sampling"),
        running(0.5, "training"),
        job_json("job-1", "succeeded", 1.0, "writing", model_id=MODEL_ID),
    ]
    with make_client(fake) as lipsdf:
        job = lipsdf.fit(b"v 0 0 0", file_type="obj")
        model = job.wait(poll_interval=0.01)
    assert model.id == MODEL_ID and job.state == "succeeded" and job.done
    err = capsys.readouterr().err
    assert "sampling" in err and "training" in err and "100.0%" in err
    assert fake.paths()[-1] == f"GET /v1/models/{MODEL_ID}"


def test_wait_with_tqdm(fake, sleeps, capsys):
    pytest.importorskip("tqdm")
    fake.job_states = [running(0.4, "training"), job_json("job-1", "succeeded", 1.0, model_id=MODEL_ID)]
    with make_client(fake) as lipsdf:
        lipsdf.fit(b"v", file_type="obj").wait(poll_interval=0)
    assert "training" in capsys.readouterr().err


def test_wait_raises_the_jobs_error(fake, sleeps):
    reason = {"code": "fit_failed", "message": "mesh is not watertight"}
    fake.job_states = [job_json("job-1", "failed", 0.3, "labelling", error=reason)]
    with make_client(fake) as lipsdf:
        job = lipsdf.fit(b"v", file_type="obj")
        with pytest.raises(errors.JobFailedError, match="mesh is not watertight") as caught:
            job.wait(progress=False)
    assert caught.value.job.state == "failed"


def test_cancel_and_cancelled_wait(fake, sleeps):
    with make_client(fake) as lipsdf:
        job = lipsdf.fit(b"v", file_type="obj")
        job.cancel()
        assert job.state == "cancelled"
        assert fake.paths()[-1] == "DELETE /v1/jobs/job-1"
        with pytest.raises(errors.JobCancelledError):
            job.wait(progress=False)


def test_wait_timeout(fake, monkeypatch):
    fake.job_states = [running(0.2, "training")]
    with make_client(fake) as lipsdf:
        job = lipsdf.fit(b"v", file_type="obj")
        with pytest.raises(errors.TimeoutError, match="still running"):
            job.wait(timeout=0.05, progress=False, poll_interval=0.01)


def test_job_listing(fake):
    with make_client(fake) as lipsdf:
        jobs = lipsdf.jobs(state="queued")
        fake.job_states = [running(0.3, "training")]
        job = lipsdf.job("job-1")
    assert [j.id for j in jobs] == ["job-1"]
    assert fake.requests[0].url.params["state"] == "queued"
    assert job.stage == "training" and job.progress == 0.3


async def test_async_fit_and_wait(fake, sleeps):
    fake.job_states = [running(0.5, "training"), job_json("job-1", "succeeded", 1.0, model_id=MODEL_ID)]
    async with make_async_client(fake) as lipsdf:
        job = await lipsdf.fit(ExportableMesh(), preset="fast")
        model = await job.wait(progress=False, poll_interval=0)
        assert isinstance(model, lipsdf_client.AsyncModel)
        np.testing.assert_allclose(await model.value([[0.0, 2.0, 0.0]]), [1.5])
        await (await lipsdf.fit(b"v", file_type="obj")).cancel()
    assert fake.paths()[-1] == "DELETE /v1/jobs/job-1"


# ---------------------------------------------------------------- imports


def test_client_imports_without_server_or_worker_packages():
    """torch, fastapi and onnxruntime (and the rest of the server stack) unimportable."""
    script = textwrap.dedent(
        """
        import sys
        BLOCKED = {"torch", "fastapi", "onnxruntime", "onnx", "scipy", "numba", "uvicorn",
                   "pydantic", "trimesh", "lipsdf.service", "lipsdf.worker"}

        def blocked(name):
            return any(name == b or name.startswith(b + ".") for b in BLOCKED)

        class Blocker:
            def find_spec(self, name, path=None, target=None):
                if blocked(name):
                    raise ImportError(f"{name} is blocked")
                return None

        sys.meta_path.insert(0, Blocker())
        import lipsdf
        from lipsdf import AsyncClient, Client, RayHits, errors
        with Client("http://127.0.0.1:9") as lipsdf:
            pass
        loaded = sorted(m for m in sys.modules if blocked(m))
        assert not loaded, loaded
        print("ok")
        """
    )
    result = subprocess.run(
        [sys.executable, "-c", script], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "ok"


# ---------------------------------------------------------------- example


def test_collision_check_example_pushes_spheres_out(fake):
    sys.path.insert(0, str(REPO / "examples"))
    try:
        import collision_check
    finally:
        sys.path.remove(str(REPO / "examples"))
    with make_client(fake) as lipsdf:
        result = collision_check.check(lipsdf.model(MODEL_ID), steps=20, spheres_per_link=4)
    report = collision_check.summarize(result)
    free = np.array(report["certified_free"])
    assert free.any() and not free.all(), "the trajectory passes the model"
    assert all((c > 0) == f for c, f in zip(report["min_clearance"], free))
    assert result["centers"].shape == (20, 8, 3) and result["pushes"].shape == (20, 8, 3)
    # For the analytic sphere the first-order push is exact: pushed spheres clear it by the margin.
    pushed = result["centers"] + result["pushes"]
    clearance = np.linalg.norm(pushed, axis=2) - SPHERE_RADIUS - result["radii"]
    assert clearance[~result["certified_free"]].min() == pytest.approx(0.01)
    assert (result["pushes"][result["certified_free"]] == 0).all()


def test_json_transport_refuses_non_finite_input_before_sending(fake):
    with make_client(fake, transport="json") as lipsdf:
        model = lipsdf.model(MODEL_ID)
        with pytest.raises(errors.InvalidInputError, match="NaN"):
            model.value([[0.0, np.inf, 0.0]])
    assert len(fake.requests) == 1
