"""Query activity: what server processes publish, and fits that wait for a lull and are still owed their share."""

from __future__ import annotations

import math
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from lipsdf.service.core.query_activity import (CHECK_INTERVAL_S, FitPacer, QueryActivity, make_activity_directory,
                                                seconds_quiet)

from tests.service_fixtures import bumpy_detail


def test_a_directory_nobody_publishes_in_is_quiet(tmp_path):
    assert seconds_quiet(tmp_path) == math.inf
    assert seconds_quiet(tmp_path / "missing") == math.inf
    activity = QueryActivity(tmp_path)
    assert seconds_quiet(tmp_path) == math.inf, "a process that has answered nothing yet is quiet"
    activity.close()
    assert not list(tmp_path.iterdir())


def test_queries_in_flight_are_seen_until_the_last_one_ends(tmp_path):
    activity = QueryActivity(tmp_path)
    with activity.active():
        assert seconds_quiet(tmp_path) == 0.0
        with activity.active():
            assert seconds_quiet(tmp_path) == 0.0
        assert seconds_quiet(tmp_path) == 0.0, "one query still runs"
    ended = time.monotonic()
    quiet = seconds_quiet(tmp_path)
    assert 0.0 <= quiet <= time.monotonic() - ended + 1e-3
    assert seconds_quiet(tmp_path, now=ended + 5.0) == pytest.approx(5.0, abs=0.01)
    activity.close()


def test_concurrent_queries_leave_the_count_at_zero(tmp_path):
    activity = QueryActivity(tmp_path)

    def many():
        for _ in range(2000):
            with activity.active():
                pass

    threads = [threading.Thread(target=many) for _ in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert seconds_quiet(tmp_path) > 0.0
    assert activity._in_flight == 0
    activity.close()


def test_the_file_of_a_process_that_exited_busy_is_dropped(tmp_path):
    # a child publishes "in flight" and exits without closing: a crashed server must not hold fits forever
    code = ("import sys; from lipsdf.service.core.query_activity import QueryActivity; "
            f"a = QueryActivity({str(tmp_path)!r}); a.active().__enter__(); sys.exit(0)")
    subprocess.run([sys.executable, "-c", code], check=True)
    [leftover] = list(tmp_path.iterdir())
    assert leftover.name.endswith(".activity")
    assert seconds_quiet(tmp_path) == math.inf
    assert not list(tmp_path.iterdir())


def test_another_process_s_queries_are_seen(tmp_path):
    code = ("import sys, time; from lipsdf.service.core.query_activity import QueryActivity; "
            f"a = QueryActivity({str(tmp_path)!r}); c = a.active(); c.__enter__(); print('busy', flush=True); "
            "sys.stdin.readline(); c.__exit__(None, None, None); print('idle', flush=True); sys.stdin.readline()")
    child = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "busy"
        assert seconds_quiet(tmp_path) == 0.0
        child.stdin.write("\n")
        child.stdin.flush()
        assert child.stdout.readline().strip() == "idle"
        assert 0.0 < seconds_quiet(tmp_path) < 5.0
    finally:
        child.stdin.close()
        child.wait(timeout=10)


def test_a_fresh_directory_is_made_under_shared_memory_where_there_is_one(tmp_path):
    directory = make_activity_directory()
    try:
        assert directory.is_dir() and directory.name.startswith("lipsdf-queries-")
        if Path("/dev/shm").is_dir():
            assert directory.parent == Path("/dev/shm")
    finally:
        directory.rmdir()


class FakeTime:
    """A clock the pacer's sleeps advance; ``busy_until`` says when the fake server's queries stop."""

    def __init__(self, directory):
        self.now = 1000.0
        self.activity = QueryActivity(directory)
        self.busy_until = -math.inf
        self._held = None

    def clock(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.now += seconds
        self.update()

    def update(self) -> None:
        busy = self.now < self.busy_until
        if busy and self._held is None:
            self._held = self.activity.active()
            self._held.__enter__()
        elif not busy and self._held is not None:
            self._held.__exit__(None, None, None)
            self._held = None
            # the real clock stamped the end: publish the fake one
            self.activity._publish(self.now)


@pytest.fixture
def fake(tmp_path):
    fake = FakeTime(tmp_path)
    yield fake
    fake.activity.close()


def pacer(fake, tmp_path, **options):
    return FitPacer(tmp_path, clock=fake.clock, sleep=fake.sleep, **options)


def test_a_fit_waits_while_queries_run_and_goes_on_after_the_quiet_time(fake, tmp_path):
    fit = pacer(fake, tmp_path, min_share=0.1, quiet_s=0.05)
    assert fit.pause_point() == 0.0, "nothing in flight: no wait"
    fake.now += 1.0
    fake.busy_until = fake.now + 3.0
    fake.update()
    events = []
    waited = fit.pause_point(on_wait=events.append)
    assert events == [True, False]
    # the queries end 3 s in, then 0.05 s of quiet
    assert waited == pytest.approx(3.05, abs=2 * CHECK_INTERVAL_S)
    assert fit.waited_s == pytest.approx(waited)


def test_pause_points_between_checks_cost_nothing(fake, tmp_path):
    fit = pacer(fake, tmp_path, min_share=0.1)
    fit.pause_point()
    fake.busy_until = math.inf
    fake.update()
    fake.now += CHECK_INTERVAL_S / 2
    assert fit.pause_point() == 0.0, "checked less than CHECK_INTERVAL_S ago"


def test_under_endless_queries_a_fit_gets_its_share_in_slices(fake, tmp_path):
    fit = pacer(fake, tmp_path, min_share=0.1, slice_s=2.0)
    fake.busy_until = math.inf
    fake.update()
    start = fake.now
    ran = 0.0
    # the fit: pause points every 5 ms of its own work, over 200 s of wall time
    while fake.now - start < 200.0:
        fit.pause_point()
        fake.now += 0.005
        ran += 0.005
    share = ran / (fake.now - start)
    assert 0.09 <= share <= 0.11, share
    # the first wait lasts until 2 s are owed at 0.1 / 0.9 per second waited
    assert fit.waited_s == pytest.approx(fake.now - start - ran, abs=0.05)


def test_with_no_share_a_fit_waits_as_long_as_the_queries_last(fake, tmp_path):
    fit = pacer(fake, tmp_path, min_share=0.0)
    fake.busy_until = fake.now + 500.0
    fake.update()
    assert fit.pause_point() == pytest.approx(500.05, abs=0.05)


def test_a_full_share_never_waits_and_a_cancel_ends_a_wait(fake, tmp_path):
    fake.busy_until = math.inf
    fake.update()
    assert pacer(fake, tmp_path, min_share=1.0).pause_point() == 0.0
    fit = pacer(fake, tmp_path, min_share=0.0)
    start = fake.now
    assert fit.pause_point(interrupted=lambda: fake.now - start > 1.0) == pytest.approx(1.0, abs=0.05)
    with pytest.raises(ValueError, match="min_share"):
        FitPacer(tmp_path, min_share=1.5)


def test_a_server_publishes_its_queries_while_they_run_and_stops_at_shutdown(tmp_path):
    from fastapi.testclient import TestClient

    from lipsdf.service.api import create_app
    from lipsdf.service.config import Settings

    from tests.service_fixtures import make_sphere_bundle, npy_bytes

    store, activity = tmp_path / "store", tmp_path / "activity"
    centers, weights, sigma = bumpy_detail(count=100)
    make_sphere_bundle(store / "bumpy", name="bumpy", centers=centers, weights=weights, sigma=sigma)
    settings = Settings(store=store, query_threads=1, workers=0, query_activity_dir=activity)
    points = np.random.default_rng(0).uniform(-1.5, 1.5, (1_000_000, 3))
    with TestClient(create_app(settings)) as client:
        assert client.post("/v1/models/bumpy/value", json={"points": [[0, 0, 0]]}).status_code == 200
        assert 0.0 < seconds_quiet(activity) < 30.0
        answers = []
        request = threading.Thread(target=lambda: answers.append(client.post(
            "/v1/models/bumpy/value", content=npy_bytes(points), headers={"Content-Type": "application/x-npy"})))
        request.start()
        seen_busy = False
        while request.is_alive() and not seen_busy:
            seen_busy = seconds_quiet(activity) == 0.0
            time.sleep(0.002)
        request.join()
        assert seen_busy, "a running query is published"
        assert answers[0].status_code == 200
        assert seconds_quiet(activity) > 0.0
    assert not list(activity.iterdir()), "the server's file is removed at shutdown"


def test_a_server_without_yielding_fits_publishes_nothing(tmp_path):
    from fastapi.testclient import TestClient

    from lipsdf.service.api import create_app
    from lipsdf.service.config import Settings

    from tests.service_fixtures import make_sphere_bundle

    make_sphere_bundle(tmp_path / "store" / "sphere")
    settings = Settings(store=tmp_path / "store", query_threads=1, workers=0)
    with TestClient(create_app(settings)) as client:
        assert client.post("/v1/models/sphere/value", json={"points": [[0, 0, 0]]}).status_code == 200
        assert client.app.state.workers.activity_directory is None
