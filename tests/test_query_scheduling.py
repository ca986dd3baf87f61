"""The small-first query pool: order by due time, no starvation, futures that behave like ThreadPoolExecutor's."""

from __future__ import annotations

import asyncio
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from fastapi.testclient import TestClient

from lipsdf.service.api.app import create_app
from lipsdf.service.config import Settings
from lipsdf.service.core.engine import EngineConfig, SdfModel
import lipsdf
from lipsdf.service.core.load_limits import DeadlineExceeded, deadline
from lipsdf.service.core.query_scheduling import LargeRequestGate, SmallFirstExecutor, request_priority
from tests.service_fixtures import make_sphere_bundle, running_server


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


async def test_large_requests_enter_a_few_at_a_time_first_come_first_served():
    gate = LargeRequestGate(1, small_points=1000)
    entered, leave = [], {name: asyncio.Event() for name in ("first", "second", "third")}

    async def request(name, points):
        async with gate.enter(points):
            entered.append(name)
            if name in leave:
                await leave[name].wait()

    first = asyncio.create_task(request("first", 5000))
    await asyncio.sleep(0)
    second = asyncio.create_task(request("second", 5000))
    await asyncio.sleep(0)
    third = asyncio.create_task(request("third", 5000))
    await asyncio.sleep(0)
    await request("small", 1000)  # never waits behind the large ones
    assert entered == ["first", "small"] and gate.waiting == 2
    leave["first"].set()
    await first
    await asyncio.sleep(0)
    assert entered == ["first", "small", "second"] and gate.waiting == 1
    leave["second"].set()
    leave["third"].set()
    await asyncio.gather(second, third)
    assert entered == ["first", "small", "second", "third"] and gate.waiting == 0


async def test_a_large_request_waiting_past_its_deadline_gives_up_its_place():
    gate = LargeRequestGate(1, small_points=10)
    holder_may_leave = asyncio.Event()

    async def holder():
        async with gate.enter(100):
            await holder_may_leave.wait()

    holding = asyncio.create_task(holder())
    await asyncio.sleep(0)
    with deadline(0.05):
        with pytest.raises(DeadlineExceeded, match="waited past"):
            async with gate.enter(100):
                pass
    assert gate.waiting == 0
    holder_may_leave.set()
    await holding
    async with gate.enter(100):  # the slot came back; the timed-out wait took none
        with pytest.raises(DeadlineExceeded):
            with deadline(0.05):
                async with gate.enter(100):
                    pass
    with pytest.raises(ValueError):
        LargeRequestGate(0)


def test_the_server_runs_large_requests_one_at_a_time_when_configured(tmp_path, monkeypatch):
    """Six concurrent 20k-point requests with large_requests_running=1: never two in the engine, all answered."""
    make_sphere_bundle(tmp_path / "store" / "sphere", name="sphere")
    settings = Settings(store=tmp_path / "store", query_threads=2, small_request_points=1000,
                        large_requests_running=1)
    running, most = [0], [0]
    lock = threading.Lock()
    value = SdfModel.value

    def counted_value(self, points):
        with lock:
            running[0] += 1
            most[0] = max(most[0], running[0])
        try:
            time.sleep(0.05)  # long enough that ungated requests would overlap here
            return value(self, points)
        finally:
            with lock:
                running[0] -= 1

    monkeypatch.setattr(SdfModel, "value", counted_value)
    batches = [np.random.default_rng(index).normal(size=(20_000, 3)) for index in range(6)]
    with running_server(create_app(settings)) as url:
        def ask(batch):
            with lipsdf.Client(url) as client:
                return client.model("sphere").value(batch)

        with ThreadPoolExecutor(6) as pool:
            answers = list(pool.map(ask, batches))
        with lipsdf.Client(url) as client:  # a small request is not gated
            client.model("sphere").value(batches[0][:10])
    assert most[0] == 1
    for batch, answer in zip(batches, answers):
        np.testing.assert_allclose(answer, np.linalg.norm(batch, axis=1) - 0.5, atol=1e-5)
