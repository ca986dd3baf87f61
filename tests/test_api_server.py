"""HTTP API through a real uvicorn server on a free localhost port."""

from __future__ import annotations

import socket
import threading
from concurrent.futures import ThreadPoolExecutor
from urllib.parse import urlparse

import httpx
import numpy as np
import pytest

from lipsdf.service.api import create_app
from lipsdf.service.config import Settings
from lipsdf.service.core.bundle import bundle_to_zip
from tests.service_fixtures import bumpy_detail, make_sphere_bundle, npy_bytes, read_npz, running_server

CENTER = np.array([0.5, 0.0, -1.0])
SCALE = 1.5
MAX_POINTS = 20_000


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = tmp_path_factory.mktemp("store")
    make_sphere_bundle(root / "sphere", center=CENTER, scale=SCALE)
    centers, weights, sigma = bumpy_detail(count=150)
    make_sphere_bundle(root / "bumpy", name="bumpy", center=CENTER, scale=SCALE, centers=centers, weights=weights,
                       sigma=sigma)
    return root


@pytest.fixture(scope="module")
def base_url(store):
    settings = Settings(store=store, query_threads=2, max_points=MAX_POINTS, chunk_points=256,
                        max_request_bytes=2_000_000, max_upload_bytes=200_000)
    with running_server(create_app(settings)) as url:
        yield url


@pytest.fixture()
def http(base_url):
    with httpx.Client(base_url=base_url, timeout=30) as client:
        yield client


rng = np.random.default_rng(3)
POINTS = CENTER + rng.uniform(-1.2, 1.2, size=(500, 3))
DIRECTIONS = CENTER + rng.uniform(-0.5, 0.5, size=(500, 3)) - POINTS
SPHERES = np.column_stack([POINTS, rng.uniform(0, 0.3, size=500)])
SEGMENTS = np.column_stack([POINTS, POINTS + DIRECTIONS, rng.uniform(0, 0.2, size=500)])
ROWS = {"value": POINTS, "gradient": POINTS, "closest-point": POINTS, "raycast": np.hstack([POINTS, DIRECTIONS]),
        "clearance": SPHERES, "collision": SPHERES, "sweep": SEGMENTS}
ARRAYS = {"value": {"points": POINTS}, "gradient": {"points": POINTS}, "closest-point": {"points": POINTS},
          "raycast": {"origins": POINTS, "directions": DIRECTIONS}, "clearance": {"spheres": SPHERES},
          "collision": {"spheres": SPHERES}, "sweep": {"segments": SEGMENTS}}


def binary_query(http, query, rows, model="bumpy", **params):
    response = http.post(f"/v1/models/{model}/{query}", content=npy_bytes(rows), params=params,
                         headers={"content-type": "application/x-npy", "accept": "application/x-npz"})
    assert response.status_code == 200, response.text
    return read_npz(response.content)


@pytest.mark.parametrize("query", sorted(ROWS))
def test_every_query_json_and_binary(http, query):
    # certificates built first: one finishing between the two requests would move a ray hit or a sweep's
    # contact within the tolerance, and the answers are compared exactly
    assert http.post("/v1/models/bumpy/warm", params={"wait_s": 60}).status_code == 200
    binary = binary_query(http, query, ROWS[query])
    body = {name: array.tolist() for name, array in ARRAYS[query].items()}
    as_json = http.post(f"/v1/models/bumpy/{query}", json=body)
    assert as_json.status_code == 200
    for name, values in as_json.json().items():
        expected = binary[name]
        if expected.dtype == bool:
            np.testing.assert_array_equal(values, expected)
        else:
            present = [v is not None for v in values]
            np.testing.assert_array_equal(np.isnan(expected).any(axis=-1) if expected.ndim > 1 else np.isnan(expected),
                                          np.logical_not(present))
            np.testing.assert_array_equal(np.asarray([v for v in values if v is not None]), expected[present])


def test_model_management(http, store):
    assert {m["id"] for m in http.get("/v1/models").json()["models"]} >= {"sphere", "bumpy"}
    assert http.get("/v1/models/sphere").json()["name"] == "sphere"
    archive = http.get("/v1/models/sphere/bundle")
    assert archive.status_code == 200
    created = http.post("/v1/models", files={"bundle": ("b.zip", archive.content)}, data={"model_id": "server-copy"})
    assert created.status_code == 201
    assert http.post("/v1/models/server-copy/value", json={"points": [CENTER.tolist()]}).json()["distance"] == \
        pytest.approx([-0.75], abs=1e-6)
    assert http.delete("/v1/models/server-copy").status_code == 204
    assert http.get("/v1/models/server-copy").status_code == 404
    assert http.get("/healthz").status_code == 200 and http.get("/readyz").status_code == 200


def raw_request(base_url: str, head: bytes, body_prefix: bytes) -> bytes:
    """Send the head and only part of a body, then read what the server answers (it must not wait for the rest)."""
    address = urlparse(base_url)
    with socket.create_connection((address.hostname, address.port), timeout=10) as sock:
        sock.sendall(head + body_prefix)
        answer = b""
        while b"\r\n\r\n" not in answer or not answer.rstrip().endswith(b"}"):
            chunk = sock.recv(65536)
            if not chunk:
                break
            answer += chunk
    return answer


def test_413_before_the_body_is_read(base_url):
    declared = (
        b"POST /v1/models/sphere/value HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
        b"Content-Length: 5000000000\r\n\r\n"
    )
    answer = raw_request(base_url, declared, b'{"points": [')
    assert answer.startswith(b"HTTP/1.1 413") and b"payload_too_large" in answer
    # An .npy header announcing too many rows: refused after the header, with the payload unsent.
    too_many = npy_bytes(np.zeros((MAX_POINTS + 1, 3)))
    header = too_many[:128]
    head = (b"POST /v1/models/sphere/value HTTP/1.1\r\nHost: x\r\nContent-Type: application/x-npy\r\n"
            b"Content-Length: %d\r\n\r\n" % len(too_many))
    answer = raw_request(base_url, head, header)
    assert answer.startswith(b"HTTP/1.1 413") and b"payload_too_large" in answer
    upload = (b"POST /v1/models HTTP/1.1\r\nHost: x\r\nContent-Type: multipart/form-data; boundary=xyz\r\n"
              b"Content-Length: 900000000\r\n\r\n")
    assert raw_request(base_url, upload, b"--xyz\r\n").startswith(b"HTTP/1.1 413")


def test_errors_over_http(http):
    assert http.post("/v1/models/nope/value", json={"points": []}).status_code == 404
    assert http.post("/v1/models/sphere/value", content=b"x", headers={"content-type": "text/csv"}).status_code == 415
    for body in ({"points": [[0, 0]]}, {"points": [[0, 0, 0]], "max_iterations": 3}):
        response = http.post("/v1/models/sphere/value", json=body)
        assert response.status_code == 422 and response.json()["error"]["code"] == "invalid_input"
    response = http.post("/v1/models/sphere/raycast", json={"origins": [[0, 0, 0]], "directions": [[0, 0, 0]]})
    assert response.status_code == 422 and "non-zero" in response.json()["error"]["message"]


def test_concurrent_clients_get_their_own_answers(base_url, store):
    """Many clients at once, mixing transports, models, good and bad requests and uploads."""
    expected = {query: binary_query(httpx.Client(base_url=base_url), query, ROWS[query]) for query in ROWS}
    before = {p.name for p in store.iterdir()}
    bad_zip = bundle_to_zip(store / "bumpy")[:300]
    errors: list[str] = []

    def worker(index: int) -> None:
        with httpx.Client(base_url=base_url, timeout=60) as client:
            for round_ in range(3):
                query = sorted(ROWS)[(index + round_) % len(ROWS)]
                kind = (index + round_) % 3
                if kind == 0:
                    got = binary_query(client, query, ROWS[query])
                    for name, array in expected[query].items():
                        if not np.array_equal(got[name], array, equal_nan=True):
                            errors.append(f"{query} {name} differs")
                elif kind == 1:
                    bad = client.post(f"/v1/models/bumpy/{query}", content=npy_bytes(np.zeros((3, 2))),
                                      headers={"content-type": "application/x-npy"})
                    if bad.status_code != 422:
                        errors.append(f"bad request answered {bad.status_code}")
                else:
                    response = client.post("/v1/models", files={"bundle": ("b.zip", bad_zip)}, data={"model_id": "bumpy"})
                    if response.status_code != 422:
                        errors.append(f"bad upload answered {response.status_code}")
                    value = client.post("/v1/models/sphere/value", json={"points": [CENTER.tolist()]}).json()
                    if abs(value["distance"][0] + 0.75) > 1e-6:
                        errors.append("sphere value wrong")

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(12)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=120)
    assert not errors, errors[:5]
    assert {p.name for p in store.iterdir()} == before
    assert binary_query(httpx.Client(base_url=base_url), "value", POINTS)["distance"].tolist() == \
        expected["value"]["distance"].tolist()


def test_large_binary_batch_is_chunked(http):
    points = CENTER + np.random.default_rng(4).uniform(-1, 1, size=(MAX_POINTS, 3)).astype(np.float32)
    distance = binary_query(http, "value", points, model="sphere")["distance"]
    np.testing.assert_allclose(distance, np.linalg.norm(points.astype(np.float64) - CENTER, axis=1) - 0.75, atol=2e-6)


def test_requests_run_in_parallel_off_the_event_loop(base_url):
    """A slow query must not block health checks (the event loop stays free)."""
    heavy = np.hstack([CENTER + np.random.default_rng(5).uniform(-1.2, 1.2, size=(MAX_POINTS, 3)),
                       np.tile([1e-3, 1.0, 0.0], (MAX_POINTS, 1))])
    with ThreadPoolExecutor(2) as pool, httpx.Client(base_url=base_url, timeout=60) as client:
        slow = pool.submit(binary_query, client, "raycast", heavy)
        health = [client.get("/healthz").status_code for _ in range(5)]
        assert health == [200] * 5 and not slow.done()
        assert slow.result()["hit"].shape == (MAX_POINTS,)
