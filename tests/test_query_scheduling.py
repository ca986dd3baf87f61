"""The small-first query pool: order by due time, no starvation, futures that behave like ThreadPoolExecutor's."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from fastapi.testclient import TestClient

from lipsdf.service.api.app import create_app
from lipsdf.service.config import Settings
from lipsdf.service.core.engine import EngineConfig, SdfModel
from lipsdf.service.core.query_scheduling import SmallFirstExecutor, request_priority
from tests.service_fixtures import make_sphere_bundle


def blocked_pool(**options):
    """A one-thread pool whose thread waits on the returned event, so that the queue fills before anything runs."""
    pool = SmallFirstExecutor(1, **options)
    started, gate = threading.Event(), threading.Event()
    pool.submit(lambda: (started.set(), gate.wait()))
    assert started.wait(5)
    return pool, gate


def test_a_small_request_overtakes_a_large_one_queued_before_it():
    pool, gate = blocked_pool(small_points=1000)
    ran = []
    with request_priority(250_000):
        large = [pool.submit(ran.append, ("large", index)) for index in range(3)]
    with request_priority(500):
        small = [pool.submit(ran.append, ("small", index)) for index in range(2)]
    gate.set()
    for future in large + small:
        future.result(timeout=5)
    assert ran == [("small", 0), ("small", 1), ("large", 0), ("large", 1), ("large", 2)]
    pool.shutdown()


def test_large_requests_keep_their_share_of_the_threads_under_a_stream_of_small_ones():
    """Both classes backlogged with chunks of equal cost: small ones get ``small_share`` of the runs, not all."""
    pool, gate = blocked_pool(small_points=1000, small_share=0.75)
    ran = []

    def chunk(kind):
        time.sleep(0.002)
        ran.append(kind)

    with request_priority(10**6):
        large = [pool.submit(chunk, "large") for _ in range(40)]
    with request_priority(10):
        small = [pool.submit(chunk, "small") for _ in range(40)]
    gate.set()
    for future in large + small:
        future.result(timeout=10)
    window = ran[10:50]  # past the first few, which the blocking chunk's time (charged to large) gives to small
    assert 6 <= window.count("large") <= 14  # a quarter of 40, with the sleep's jitter
    pool.shutdown()


def test_a_class_that_was_idle_banks_no_credit():
    """Small requests arriving after a long run of large chunks do not then hold the threads alone."""
    pool = SmallFirstExecutor(1, small_points=1000, small_share=0.5)
    with request_priority(10**6):
        for future in [pool.submit(time.sleep, 0.002) for _ in range(20)]:
            future.result(timeout=5)
    started, gate = threading.Event(), threading.Event()
    with request_priority(10**6):
        pool.submit(lambda: (started.set(), gate.wait()))
        assert started.wait(5)
        ran = []
        large = [pool.submit(lambda: (time.sleep(0.002), ran.append("large"))) for _ in range(10)]
    with request_priority(10):
        small = [pool.submit(lambda: (time.sleep(0.002), ran.append("small"))) for _ in range(10)]
    gate.set()
    for future in large + small:
        future.result(timeout=10)
    assert "large" in ran[:6]  # level with the large class, not 40 ms of credit ahead of it
    pool.shutdown()


def test_untagged_work_and_one_class_run_first_in_first_out():
    pool, gate = blocked_pool()
    ran = []
    futures = [pool.submit(ran.append, index) for index in range(5)]
    with request_priority(10):
        futures += [pool.submit(ran.append, index) for index in range(5, 8)]
    gate.set()
    for future in futures:
        future.result(timeout=5)
    assert ran[:3] == [5, 6, 7] and ran[3:] == list(range(5))  # untagged work is large
    pool.shutdown()


def test_results_exceptions_cancellation_and_shutdown():
    pool, gate = blocked_pool()
    value = pool.submit(lambda a, b=0: a + b, 2, b=3)
    failing = pool.submit(lambda: 1 / 0)
    cancelled_ran = []
    cancelled = pool.submit(cancelled_ran.append, 1)
    assert pool.queued == 3 and cancelled.cancel()
    gate.set()
    assert value.result(timeout=5) == 5
    with pytest.raises(ZeroDivisionError):
        failing.result(timeout=5)
    assert cancelled.cancelled() and not cancelled_ran

    started, gate2 = threading.Event(), threading.Event()
    pool.submit(lambda: (started.set(), gate2.wait()))
    assert started.wait(5)
    waiting = pool.submit(time.sleep, 0)
    pool.shutdown(wait=False, cancel_futures=True)
    gate2.set()
    assert waiting.cancelled()
    with pytest.raises(RuntimeError, match="shutdown"):
        pool.submit(time.sleep, 0)
    with pytest.raises(ValueError):
        SmallFirstExecutor(0)
    with pytest.raises(ValueError):
        SmallFirstExecutor(1, small_share=1.0)


def test_the_engine_answers_the_same_on_the_small_first_pool(tmp_path):
    bundle = make_sphere_bundle(tmp_path / "sphere")
    pool = SmallFirstExecutor(2)
    model = SdfModel(bundle, pool, EngineConfig(chunk_points=64))
    points = np.random.default_rng(0).normal(size=(3000, 3))
    with request_priority(len(points)):
        values = model.value(points)
    np.testing.assert_allclose(values, np.linalg.norm(points, axis=1) - 0.5, atol=1e-5)
    pool.shutdown()


def test_the_server_schedules_small_first_unless_configured_fifo(tmp_path):
    make_sphere_bundle(tmp_path / "store" / "sphere", name="sphere")
    points = [[0.0, 0.0, 0.9], [0.1, 0.2, 0.0]]
    for scheduling, pool_type in (("small_first", SmallFirstExecutor), ("fifo", None)):
        settings = Settings(store=tmp_path / "store", query_threads=2, query_scheduling=scheduling)
        with TestClient(create_app(settings)) as api:
            executor = api.app.state.executor
            assert isinstance(executor, SmallFirstExecutor) == (pool_type is SmallFirstExecutor)
            answer = api.post("/v1/models/sphere/value", json={"points": points})
            assert answer.status_code == 200
            np.testing.assert_allclose(answer.json()["distance"], np.linalg.norm(points, axis=1) - 0.5, atol=1e-5)
