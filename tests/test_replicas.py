"""Stateless replicas: two `lipsdf serve` processes on different ports share one store and answer identically."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from lipsdf.service.core.bundle import bundle_to_zip
from tests.service_fixtures import bumpy_detail, free_port, make_sphere_bundle, npy_bytes, read_npz

REPO = Path(__file__).resolve().parents[1]
API_KEY = "replica-test-key"
AUTH = {"Authorization": f"Bearer {API_KEY}"}


def start_serve(store: Path, log: Path) -> tuple[subprocess.Popen, str]:
    """Start `lipsdf serve` in a child process on a free port (configured only through the environment)."""
    port = free_port()
    env = {**os.environ, "LIPSDF_STORE": str(store), "LIPSDF_PORT": str(port), "LIPSDF_WORKERS": "0",
           "LIPSDF_QUERY_THREADS": "1", "LIPSDF_API_KEYS": API_KEY, "LIPSDF_LOG_LEVEL": "warning"}
    with log.open("wb") as stderr:
        process = subprocess.Popen([sys.executable, "-m", "lipsdf.worker.cli", "serve"], cwd=REPO, env=env,
                                   stdout=subprocess.DEVNULL, stderr=stderr)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        try:
            if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                return process, url
        except httpx.TransportError:
            pass
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            raise AssertionError(f"lipsdf serve did not start:\n{log.read_text()}")
        time.sleep(0.1)


@contextlib.contextmanager
def serve_process(store: Path, log: Path):
    """`lipsdf serve` in a child process, stopped with SIGTERM at the end; yields its URL."""
    process, url = start_serve(store, log)
    try:
        yield url
    finally:
        process.terminate()
        process.wait(timeout=20)


@pytest.fixture(scope="module")
def replicas(tmp_path_factory):
    store = tmp_path_factory.mktemp("shared-store")
    centers, weights, sigma = bumpy_detail(count=120)
    make_sphere_bundle(store / "bumpy", name="bumpy", center=(1.0, 0.0, 0.0), scale=2.0, centers=centers,
                       weights=weights, sigma=sigma)
    logs = tmp_path_factory.mktemp("logs")
    with serve_process(store, logs / "a.log") as first, serve_process(store, logs / "b.log") as second:
        assert first != second
        yield store, (first, second)


def test_same_answers_bit_for_bit(replicas):
    _, urls = replicas
    rng = np.random.default_rng(3)
    points = rng.uniform(-1.5, 3.5, size=(500, 3))
    rays = np.hstack([np.tile([[-4.0, 0.0, 0.0]], (64, 1)), rng.normal(size=(64, 3)) * [0.1, 1, 1] + [1, 0, 0]])
    answers = []
    for url in urls:
        with httpx.Client(base_url=url, headers=AUTH, timeout=30) as client:
            listing = client.get("/v1/models").json()
            value = client.post("/v1/models/bumpy/gradient", content=npy_bytes(points),
                                headers={"Content-Type": "application/x-npy", "Accept": "application/x-npz"})
            raycast = client.post("/v1/models/bumpy/raycast", content=npy_bytes(rays),
                                  headers={"Content-Type": "application/x-npy", "Accept": "application/x-npz"})
            closest = client.post("/v1/models/bumpy/closest-point", json={"points": points[:50].tolist()})
            assert value.status_code == raycast.status_code == closest.status_code == 200
            answers.append((listing, read_npz(value.content), read_npz(raycast.content), closest.json()))
    (listing_a, value_a, ray_a, closest_a), (listing_b, value_b, ray_b, closest_b) = answers
    assert listing_a == listing_b
    for a, b in ((value_a, value_b), (ray_a, ray_b)):
        assert a.keys() == b.keys()
        for name in a:
            np.testing.assert_array_equal(a[name], b[name])
    assert closest_a == closest_b
    assert ray_a["hit"].any()


def test_a_model_written_through_one_replica_is_served_by_the_other(replicas, tmp_path):
    store, (first, second) = replicas
    make_sphere_bundle(tmp_path / "ball", name="ball", scale=3.0)
    upload = httpx.post(f"{first}/v1/models", files={"bundle": ("ball.zip", bundle_to_zip(tmp_path / "ball"))},
                        data={"model_id": "ball"}, headers=AUTH, timeout=30)
    assert upload.status_code == 201, upload.text
    query = {"points": [[0.0, 0.0, 0.0], [6.0, 0.0, 0.0]]}
    for url in (first, second):
        response = httpx.post(f"{url}/v1/models/ball/value", json=query, headers=AUTH, timeout=30)
        assert response.json()["distance"] == pytest.approx([-1.5, 4.5])
    assert httpx.delete(f"{second}/v1/models/ball", headers=AUTH, timeout=30).status_code == 204
    for url in (first, second):
        assert httpx.post(f"{url}/v1/models/ball/value", json=query, headers=AUTH, timeout=30).status_code == 404
    assert not (store / "ball").exists()


def test_a_server_killed_mid_upload_leaves_the_old_model_whole(tmp_path):
    """kill -9 while a replacing bundle is being uploaded: after a restart the old model answers, nothing is left over."""
    store = tmp_path / "store"
    make_sphere_bundle(store / "sphere", name="sphere")
    replacement = tmp_path / "replacement"
    make_sphere_bundle(replacement, name="sphere", scale=3.0)
    body = bundle_to_zip(replacement)
    process, url = start_serve(store, tmp_path / "first.log")
    sent = []

    def slow_body():
        boundary = b"--lipsdf-test-boundary"
        yield boundary + b'\r\nContent-Disposition: form-data; name="bundle"; filename="b.zip"\r\n\r\n'
        for start in range(0, len(body), 64):
            if start >= len(body) // 2 and not sent:
                sent.append(start)
                os.kill(process.pid, 9)  # the server dies with half the archive received
                process.wait(timeout=20)
            yield body[start:start + 64]
        yield b"\r\n" + boundary + b"--\r\n"

    try:
        with pytest.raises(httpx.TransportError):
            httpx.post(f"{url}/v1/models", content=slow_body(), timeout=10,
                       headers={**AUTH, "content-type": "multipart/form-data; boundary=lipsdf-test-boundary"})
    finally:
        process.kill()
        process.wait(timeout=20)
    assert sent
    with serve_process(store, tmp_path / "second.log") as restarted:
        assert httpx.get(f"{restarted}/readyz", headers=AUTH).json() == {"status": "ready", "problems": {}}
        value = httpx.post(f"{restarted}/v1/models/sphere/value", json={"points": [[0.0, 0.0, 0.0]]},
                           headers=AUTH).json()["distance"]
        np.testing.assert_allclose(value, [-0.5], atol=1e-6)  # the old model (scale 1), whole
    assert sorted(p.name for p in store.iterdir()) == ["sphere"]


def test_a_server_killed_mid_deletion_leaves_no_partial_model(tmp_path):
    """kill -9 while a model's directory is being removed: after a restart it is gone whole, the others answer."""
    store = tmp_path / "store"
    make_sphere_bundle(store / "doomed", name="doomed")
    make_sphere_bundle(store / "kept", name="kept")
    # files the deletion must remove one by one: long enough to stop the server in the middle of it
    ballast = store / "doomed" / "ballast"
    ballast.mkdir()
    for index in range(20_000):
        (ballast / str(index)).touch()
    process, url = start_serve(store, tmp_path / "first.log")
    try:
        def delete():
            with contextlib.suppress(httpx.TransportError):  # the server dies before it answers
                httpx.delete(f"{url}/v1/models/doomed", headers=AUTH, timeout=30)

        threading.Thread(target=delete, daemon=True).start()
        retired = wait_for_path(store, ".doomed.deleted-*", timeout=20)
        deadline = time.monotonic() + 20
        while remaining(retired / "ballast") == 20_000 and time.monotonic() < deadline:
            time.sleep(0.001)
        os.kill(process.pid, 9)  # renamed aside, some of its files removed
        process.wait(timeout=20)
        assert 0 < remaining(retired / "ballast") < 20_000, "killed in the middle of the removal"
    finally:
        process.kill()
        process.wait(timeout=20)
    with serve_process(store, tmp_path / "second.log") as restarted:
        assert httpx.get(f"{restarted}/readyz", headers=AUTH).json() == {"status": "ready", "problems": {}}
        assert [m["id"] for m in httpx.get(f"{restarted}/v1/models", headers=AUTH).json()["models"]] == ["kept"]
        assert httpx.get(f"{restarted}/v1/models/doomed", headers=AUTH).status_code == 404
        value = httpx.post(f"{restarted}/v1/models/kept/value", json={"points": [[0.0, 0.0, 0.0]]},
                           headers=AUTH).json()["distance"]
        np.testing.assert_allclose(value, [-0.5], atol=1e-6)
    assert sorted(p.name for p in store.iterdir()) == ["kept"], "the retired directory is removed at reopening"


def wait_for_path(directory: Path, pattern: str, timeout: float) -> Path:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = next(directory.glob(pattern), None)
        if found is not None:
            return found
        time.sleep(0.0005)
    raise AssertionError(f"nothing matched {pattern} in {directory} within {timeout} s")


def remaining(directory: Path) -> int:
    try:
        return sum(1 for _ in os.scandir(directory))
    except FileNotFoundError:
        return 0
