"""Load limits: the admission bound, the per-request deadline, fair chunk scheduling, and retrying clients."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

import lipsdf
from lipsdf.service.api.app import create_app
from lipsdf.service.config import Settings
from lipsdf.service.core.engine import EngineConfig, SdfModel
from lipsdf.service.core.load_limits import (Admission, DeadlineExceeded, Overloaded, check_deadline, deadline,
                                             no_deadline)
from tests.service_fixtures import make_sphere_bundle, npy_bytes, running_server

CENTER = np.zeros(3)


def test_admission_bounds_the_points_in_flight():
    admission = Admission(max_points=100)
    with admission.admit(60):
        with admission.admit(40):
            assert admission.in_flight == 100
            with pytest.raises(Overloaded) as refused:
                with admission.admit(1):
                    pass
            assert refused.value.retry_after_s >= 1
        assert admission.in_flight == 60
    # a single request larger than the bound runs when nothing else does
    with admission.admit(1000):
        with pytest.raises(Overloaded):
            with admission.admit(1):
                pass
    with pytest.raises(RuntimeError):
        with admission.admit(50):
            raise RuntimeError("the query failed")
    assert admission.in_flight == 0
    with Admission(None).admit(10**12):
        pass
    with pytest.raises(ValueError):
        Admission(0)


def test_deadline_passes_and_nests():
    check_deadline()  # no deadline outside a block
    with deadline(0.05):
        check_deadline()
        time.sleep(0.06)
        with pytest.raises(DeadlineExceeded):
            check_deadline()
        with no_deadline():
            check_deadline()
    check_deadline()
    with deadline(None):
        check_deadline()


class CountingExecutor(ThreadPoolExecutor):
    """Records the most futures one caller had submitted and not yet finished."""

    def __init__(self):
        super().__init__(1)
        self.outstanding = 0
        self.most = 0
        self._lock = threading.Lock()

    def submit(self, function, *args):
        with self._lock:
            self.outstanding += 1
            self.most = max(self.most, self.outstanding)
        future = super().submit(function, *args)
        future.add_done_callback(self._done)
        return future

    def _done(self, _):
        with self._lock:
            self.outstanding -= 1


def test_a_large_query_keeps_only_a_few_chunks_queued_and_stops_at_its_deadline(tmp_path):
    executor = CountingExecutor()
    bundle = make_sphere_bundle(tmp_path / "sphere")
    model = SdfModel(bundle, executor, EngineConfig(chunk_points=16, chunks_per_request=3))
    model.warm(timeout=None)  # the certificates' builds submit chunks of their own
    executor.most = 0
    points = np.random.default_rng(0).normal(size=(1600, 3))
    values = model.value(points)
    np.testing.assert_allclose(values, np.linalg.norm(points, axis=1) - 0.5, atol=1e-5)
    assert executor.most <= 3  # 100 chunks, never more than three waiting: others' chunks interleave
    with deadline(1e-9):
        time.sleep(0.001)
        with pytest.raises(DeadlineExceeded):
            model.value(points)
    executor.shutdown()


@pytest.fixture()
def store(tmp_path):
    make_sphere_bundle(tmp_path / "store" / "sphere", name="sphere")
    return tmp_path / "store"


def test_an_overloaded_server_answers_503_with_retry_after_and_recovers(store):
    settings = Settings(store=store, query_threads=2, max_inflight_points=1000)
    points = np.random.default_rng(1).normal(size=(500, 3))
    with TestClient(create_app(settings)) as api:
        admission = api.app.state.admission
        with admission.admit(800):  # another request's work in flight
            refused = api.post("/v1/models/sphere/value", json={"points": points.tolist()})
            assert refused.status_code == 503 and int(refused.headers["Retry-After"]) >= 1
            assert refused.json()["error"]["code"] == "overloaded"
            v2 = api.post("/v2/models/sphere/infer", json={"inputs": [
                {"name": "points", "shape": [500, 3], "datatype": "FP64", "data": points.ravel().tolist()}]})
            assert v2.status_code == 503 and "Retry-After" in v2.headers
        answered = api.post("/v1/models/sphere/value", json={"points": points.tolist()})
        assert answered.status_code == 200 and admission.in_flight == 0


def test_a_query_past_the_deadline_answers_503(store):
    settings = Settings(store=store, query_threads=1, chunk_points=8, request_deadline_s=1e-6)
    rows = np.random.default_rng(2).normal(size=(4000, 3))
    with TestClient(create_app(settings)) as api:
        response = api.post("/v1/models/sphere/value", content=npy_bytes(rows),
                            headers={"content-type": "application/x-npy", "accept": "application/x-npz"})
        assert response.status_code == 503 and response.json()["error"]["code"] == "deadline_exceeded"
        assert "Retry-After" in response.headers
        assert api.get("/healthz").status_code == 200 and api.app.state.admission.in_flight == 0


def test_retrying_clients_get_every_answer_from_an_overloaded_server(store):
    """Eight clients at once against a bound that fits two of their requests: all of them end with answers."""
    settings = Settings(store=store, query_threads=2, chunk_points=256, max_inflight_points=2 * 20_000)
    rng = np.random.default_rng(3)
    batches = [rng.normal(size=(20_000, 3)) for _ in range(8)]
    statuses = []
    lock = threading.Lock()

    def record(response):
        with lock:
            statuses.append(response.status_code)

    with running_server(create_app(settings)) as url:
        def ask(batch):
            http = httpx.Client(base_url=url, event_hooks={"response": [record]}, timeout=60)
            with lipsdf.Client(url, max_retries=50, retry_backoff=0.05, http_client=http) as client:
                return client.model("sphere").value(batch)

        with ThreadPoolExecutor(8) as pool:
            answers = list(pool.map(ask, batches))
    for batch, answer in zip(batches, answers):
        np.testing.assert_allclose(answer, np.linalg.norm(batch, axis=1) - 0.5, atol=1e-5)
    assert 503 in statuses  # the bound did refuse some attempts, and the retries got through
    assert set(statuses) <= {200, 503}
